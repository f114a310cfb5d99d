"""The base install is what a rollout worker needs, and nothing of the server.

The package is installed without extras into a fresh virtual environment (from a copy of the tracked
sources, so the working tree gets no build files), and its ``mboa worker`` runs episodes against a server
started from the test environment. This is what a robot's machine gets from ``pip install mboa``.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import venv
from pathlib import Path

import pytest

from mboa.client.http import Client
from tests.conftest import ROOT

SERVER_ONLY = ("fastapi", "uvicorn", "scipy", "starlette")
GENERIC_NAMES = ("client", "service", "sims", "bench")


def _tracked_sources(destination: Path) -> Path:
    listed = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True)
    for name in listed.stdout.splitlines():
        if (ROOT / name).is_file() and not name.startswith(("tests/", "docs/")):
            target = destination / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, target)
    return destination


@pytest.fixture(scope="module")
def base_install(tmp_path_factory) -> Path:
    """A fresh venv with ``pip install <project>`` and no extras; returns its bin directory."""
    if shutil.which("git") is None:
        pytest.fail("git is needed to list the project's tracked files")
    root = tmp_path_factory.mktemp("base-install")
    sources = _tracked_sources(root / "src")
    venv.create(root / "venv", with_pip=True)
    bin_dir = root / "venv" / "bin"
    pip = [str(bin_dir / "python"), "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    for command in (pip + ["--upgrade", "pip"], pip + [str(sources)]):
        result = subprocess.run(command, capture_output=True, text=True, timeout=900)
        assert result.returncode == 0, f"{' '.join(command)} failed:\n{result.stdout}\n{result.stderr}"
    return bin_dir


def _python(bin_dir: Path, code: str, tmp_path: Path) -> subprocess.CompletedProcess:
    # Run from an empty folder: the repository root on sys.path would hide what the install holds.
    return subprocess.run(
        [str(bin_dir / "python"), "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )


def test_the_base_install_has_no_server_dependencies_and_no_generic_top_level_packages(
    base_install, tmp_path
):
    code = (
        "import importlib.util, json; "
        f"print(json.dumps({{n: importlib.util.find_spec(n) is not None for n in {SERVER_ONLY + GENERIC_NAMES}}}))"
    )
    result = _python(base_install, code, tmp_path)
    assert result.returncode == 0, result.stderr
    present = {name for name, found in json.loads(result.stdout).items() if found}
    assert not present, f"the base install should not provide {sorted(present)}"
    metadata = _python(
        base_install,
        "import importlib.metadata as m, mboa; print(mboa.__version__, m.version('mboa'))",
        tmp_path,
    )
    assert metadata.returncode == 0, metadata.stderr
    module_version, distribution_version = metadata.stdout.split()
    assert module_version == distribution_version, "the version is written in one place"


def test_the_base_install_imports_the_whole_client(base_install, tmp_path):
    code = (
        "import mboa.client, mboa.client.gym, mboa.client.policies, mboa.client.worker, mboa.sims.cartpole; "
        "print(sorted(mboa.client.__all__))"
    )
    result = _python(base_install, code, tmp_path)
    assert result.returncode == 0, result.stderr
    assert "Client" in result.stdout and "run_worker" in result.stdout
    # The dashboard's pages, script and style are package data: an install holds them.
    files = _python(
        base_install,
        "import importlib.resources as r; d = r.files('mboa.service') / 'dashboard'; "
        "print(sorted(p.name for p in d.iterdir()))",
        tmp_path,
    )
    assert files.returncode == 0, files.stderr
    assert files.stdout.strip() == str(sorted(p.name for p in (ROOT / "service" / "dashboard").iterdir()))


def test_serve_in_the_base_install_names_the_missing_extra(base_install, tmp_path):
    result = subprocess.run(
        [str(base_install / "mboa"), "serve", "--storage", f"sqlite:///{tmp_path}/x.db"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert "pip install 'mboa[server]'" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "x.db").exists(), "a refused serve should create nothing"


def test_a_worker_from_the_base_install_runs_episodes_against_a_server(base_install, server, tmp_path):
    result = subprocess.run(
        [str(base_install / "mboa"), "worker", "--task", "cartpole", "--study", "base-install"]
        + ["--http", server.url, "--create", "--episodes", "3", "--worker-id", "robot-1"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert [line["worker"] for line in lines] == ["robot-1"] * 3
    with Client(server.url) as client:
        trials = client.get_study("base-install").trials(state="complete")
    assert [t.id for t in trials] == [line["trial"] for line in lines]
    assert [t.return_ for t in trials] == pytest.approx([line["return"] for line in lines])
    # mboa study runs from the base install too; plot names the extra it needs.
    listed = subprocess.run(
        [str(base_install / "mboa"), "study", "list", "--json", "--http", server.url],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert listed.returncode == 0, listed.stderr
    assert [(s["name"], s["n_complete"]) for s in json.loads(listed.stdout)] == [("base-install", 3)]
    plotted = subprocess.run(
        [str(base_install / "mboa"), "study", "plot", "base-install", "--out", "p.png", "--http", server.url],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert plotted.returncode == 2 and "pip install 'mboa[plot]'" in plotted.stderr, plotted.stderr
    assert "Traceback" not in plotted.stderr and not (tmp_path / "p.png").exists()

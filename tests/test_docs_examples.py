"""Every code example in docs/*.md runs, as written, against a real server (or is run by a named test).

Each fenced block of every docs/*.md file (found at collection, so a new file or block is picked up with no
change here) is taken by its language:

- ``python``: run in a fresh interpreter; a block holding the docs' example address ``http://127.0.0.1:8080``
  runs against a server of its own (fixture ``server``), its address put in place of the example's, as
  tests/test_readme.py does for the README;
- ``sh``, ``bash``, ``shell``: run by bash (``set -e``), with this environment's ``mboa`` first on the PATH;
  ``console``: its ``$ `` lines, the rest being their output. The same address replacement, and
  ``--episodes N`` runs 2 episodes, to keep the suite short;
- ``json``: parsed; one with ``name`` and ``policy`` is a study spec and must validate as one.

Blocks of another language or none (diagrams, log lines, fragments) are not code. A block is not run here
when an HTML comment on the line before it says why, invisible where the Markdown is rendered:
``<!-- run by tests/test_x.py::test_name -->`` (that test must exist; it runs the example, or the same
command with fewer episodes) or, for a shell block only, ``<!-- not run: the reason -->``. Every other block
runs: an example added without a test fails here until it runs or says where it is run.

Examples run in a temporary folder holding a link to docs/, so that ``docs/specs/...`` paths resolve and
whatever an example writes stays out of the repository.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from mboa.client.schema import StudySpec
from tests.conftest import ROOT

DOCS = ROOT / "docs"
EXAMPLE_URL = "http://127.0.0.1:8080"
EXAMPLE_HOST = "127.0.0.1:8080"
PYTHON = ("python", "py")
SHELL = ("sh", "bash", "shell", "console")
EPISODES = re.compile(r"--episodes[ =]\d+")
SHORT_EPISODES = "--episodes 2"
TIMEOUT_SECONDS = 120

FENCE = re.compile(r"^```(?P<language>[^\n`]*)\n(?P<body>.*?)^```[ \t]*$", re.S | re.M)
MARKER = re.compile(
    r"<!--\s*(?:run by (?P<test>tests/[\w/.-]+\.py::\w+)|not run: (?P<reason>[^>]+?))\s*-->\s*\Z"
)


@dataclass(frozen=True)
class Block:
    path: Path
    line: int
    language: str
    body: str
    run_by: str | None
    not_run: str | None

    @property
    def name(self) -> str:
        return f"{self.path.name}:{self.line}"


def docs_blocks() -> list[Block]:
    blocks = []
    for path in sorted(DOCS.glob("*.md")):
        text = path.read_text()
        for match in FENCE.finditer(text):
            before = text[: match.start()].rstrip("\n").rsplit("\n", 1)[-1]
            marker = MARKER.search(before)
            blocks.append(
                Block(
                    path=path,
                    line=text.count("\n", 0, match.start()) + 1,
                    language=match.group("language").strip().lower(),
                    body=match.group("body"),
                    run_by=marker.group("test") if marker else None,
                    not_run=marker.group("reason").strip() if marker and marker.group("reason") else None,
                )
            )
    return blocks


BLOCKS = docs_blocks()
RUN_HERE = [b for b in BLOCKS if b.run_by is None and b.not_run is None]


def _params(language: tuple[str, ...]) -> list:
    return [pytest.param(b, id=b.name) for b in RUN_HERE if b.language in language]


def _workspace(tmp_path: Path) -> Path:
    (tmp_path / "docs").symlink_to(DOCS, target_is_directory=True)
    return tmp_path


def _run(command: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """``command`` in its own process group, killed whole (servers and workers it started included) when it
    ends or runs out of time."""
    env = {
        **os.environ,
        "OPENBLAS_NUM_THREADS": "1",
        "OMP_NUM_THREADS": "1",
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
    }
    process = subprocess.Popen(
        command,
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = process.communicate(timeout=TIMEOUT_SECONDS)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        stdout, stderr = process.communicate()
        pytest.fail(
            f"{command[:2]} ran over {TIMEOUT_SECONDS} s (an example that starts a server or runs without "
            f"end needs a marker, see this module's docstring)\nstdout:\n{stdout}\nstderr:\n{stderr}"
        )
    finally:
        with contextlib.suppress(ProcessLookupError):  # whatever the block left running in its group
            os.killpg(process.pid, signal.SIGKILL)
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def _with_server(text: str, request) -> str:
    """``text`` with the example address replaced by a fresh server's, when it holds the address."""
    if EXAMPLE_HOST not in text:
        return text
    server = request.getfixturevalue("server")
    return text.replace(EXAMPLE_URL, server.url).replace(EXAMPLE_HOST, server.url.removeprefix("http://"))


def test_the_docs_have_the_examples_this_test_runs():
    names = {b.path.name for b in BLOCKS}
    assert {"byoe.md", "gymnasium.md"} <= names
    byoe = [b for b in RUN_HERE if b.path.name == "byoe.md" and b.language in PYTHON]
    assert len(byoe) >= 4, "docs/byoe.md: the Gymnasium, registered-task, REST and policy examples"
    assert any("urllib.request" in b.body for b in byoe), "the REST example uses the standard library only"


@pytest.mark.parametrize("block", [pytest.param(b, id=b.name) for b in BLOCKS if b.run_by or b.not_run])
def test_a_block_not_run_here_says_where_it_runs_or_why_not(block):
    if block.run_by is not None:
        file, test = block.run_by.split("::")
        source = ROOT / file
        assert source.is_file(), f"{block.name}: {file} does not exist"
        assert re.search(rf"^def {test}\(", source.read_text(), re.M), f"{block.name}: no {block.run_by}"
    else:
        assert block.language in SHELL, (
            f"{block.name}: only a shell block may go unrun (a {block.language or 'plain'} block is run here "
            "or by a named test)"
        )
        assert len(block.not_run) >= 20, f"{block.name}: say why the block is not run"


@pytest.mark.parametrize("block", _params(PYTHON))
def test_python_example_runs(block, request, tmp_path):
    code = _with_server(block.body, request)
    result = _run([sys.executable, "-c", code], _workspace(tmp_path))
    assert result.returncode == 0, f"{block.name} failed:\n{result.stderr}"


@pytest.mark.parametrize("block", _params(SHELL))
def test_shell_example_runs(block, request, tmp_path):
    if block.language == "console":
        lines = [line[2:] for line in block.body.splitlines() if line.startswith("$ ")]
        assert lines, f"{block.name}: a console block shows its commands as '$ ' lines"
        script = "\n".join(lines)
    else:
        script = block.body
    script = EPISODES.sub(SHORT_EPISODES, _with_server(script, request))
    result = _run(["bash", "-e", "-c", script], _workspace(tmp_path))
    assert result.returncode == 0, f"{block.name} failed:\n{result.stdout}\n{result.stderr}"


@pytest.mark.parametrize("block", _params(("json",)))
def test_json_example_parses_and_a_spec_validates(block):
    value = json.loads(block.body)
    if isinstance(value, dict) and {"name", "policy"} <= set(value):
        StudySpec.model_validate(value)

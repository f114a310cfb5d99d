"""Configuration by environment variables (mboa.environment) and the server's log lines.

A real ``mboa serve`` configured only by ``MBOA_*`` variables serves a real worker, and its log has one line
per ask and per tell with the study, the trial, the worker, the seconds and beta; docs/configuration.md's
table names every option of ``mboa serve`` and its variable.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys

import pytest

from mboa import environment
from mboa.cli import _serve_arguments
from tests.conftest import ROOT, free_port, wait_until_healthy


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mboa serve")
    _serve_arguments(parser)
    return parser


def test_a_variable_sets_an_option_the_command_line_does_not_give():
    environ = {"MBOA_HTTP": "0.0.0.0:9000", "MBOA_STORAGE": "sqlite:///x.db", "MBOA_MAX_STUDIES": "7"}
    added = environment.arguments(_parser(), ["--http", "127.0.0.1:8000"], environ)
    assert added == ["--storage", "sqlite:///x.db", "--max-studies", "7"]  # --http: the command line wins
    args = _parser().parse_args([*added, "--http", "127.0.0.1:8000"])
    assert (args.http, args.storage, args.max_studies) == ("127.0.0.1:8000", "sqlite:///x.db", 7)


def test_flags_and_repeatable_options():
    environ = {
        "MBOA_NO_PREFETCH": "yes",
        "MBOA_ACCESS_LOG": "0",
        "MBOA_ZENOH_LISTEN": "tcp/127.0.0.1:7447, tcp/127.0.0.1:7448",
    }
    args = _parser().parse_args(environment.arguments(_parser(), [], environ))
    assert args.no_prefetch and not args.access_log
    assert args.zenoh_listen == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"]
    # An option given as --option=value counts as given.
    assert environment.arguments(_parser(), ["--zenoh-listen=tcp/h:1"], environ) == ["--no-prefetch"]


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("MBOA_MAX_STUDIES", "zero"),
        ("MBOA_MAX_STUDIES", "0"),
        ("MBOA_LOG_LEVEL", "loud"),
        ("MBOA_NO_ZENOH", "2"),
    ],
)
def test_a_bad_value_is_named_by_its_variable(name, value):
    with pytest.raises(environment.BadVariable, match=f"^{name}: "):
        environment.arguments(_parser(), [], {name: value})


def test_the_command_refuses_a_bad_variable_in_one_line_without_echoing_it():
    secret = "postgresql://u:hunter2@h/db"
    env = {**os.environ, "MBOA_MAX_STUDIES": "many", "MBOA_STORAGE": secret}
    result = subprocess.run(
        [sys.executable, "-m", "mboa", "serve"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["mboa serve: MBOA_MAX_STUDIES: not an integer: 'many'"]
    assert "hunter2" not in result.stderr


def test_the_configuration_reference_lists_every_option():
    text = (ROOT / "docs" / "configuration.md").read_text()
    for action in environment.options(_parser()):
        option = max(action.option_strings, key=len)
        row = re.search(rf"^\| `{option}` \| `{environment.variable(option)}` \|", text, re.M)
        assert row, f"docs/configuration.md has no row for {option}"


def test_a_server_configured_by_the_environment_logs_a_line_per_ask_and_tell(tmp_path):
    port = free_port()
    log_path = tmp_path / "server.log"
    env = {
        **os.environ,
        "PYTHONUNBUFFERED": "1",
        "MBOA_HTTP": f"127.0.0.1:{port}",
        "MBOA_STORAGE": f"sqlite:///{tmp_path / 'env.db'}",
        "MBOA_NO_ZENOH": "true",
        "MBOA_COMPUTE_PROCESSES": "0",
    }
    env.pop("MBOA_TOKEN_FILE", None)
    with open(log_path, "w") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "mboa", "serve"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log
        )
    try:
        url = f"http://127.0.0.1:{port}"
        wait_until_healthy(url, process, log_path)
        worker = subprocess.run(
            [
                sys.executable, "-m", "mboa", "worker", "--task", "mountain_car", "--study", "logged",
                "--http", url, "--create", "--episodes", "3", "--worker-id", "w-1",
            ],
            cwd=ROOT, capture_output=True, text=True, timeout=180,
        )  # fmt: skip
        assert worker.returncode == 0, worker.stderr
    finally:
        process.terminate()
        process.wait(timeout=30)
    lines = log_path.read_text().splitlines()
    asks = [line for line in lines if " ask study=logged " in line]
    tells = [line for line in lines if " tell study=logged " in line]
    assert len(asks) == 3 and len(tells) == 3, "\n".join(lines)
    field = r"study=logged trial=(\d+) worker=w-1 seconds=(\d+\.\d{3}) beta=(-|[0-9.e+-]+) "
    assert [int(re.search(field, line).group(1)) for line in asks] == [0, 1, 2]
    assert [int(re.search(field, line).group(1)) for line in tells] == [0, 1, 2]
    assert re.search(field + r"return=-?[0-9.e+]+ length=\d+$", tells[-1])
    assert re.search(field, asks[0]).group(3) == "-"  # the initial design has no beta
    assert float(re.search(field, asks[-1]).group(3)) >= 0  # an MBOA acquisition's does
    assert any("create study=logged algorithm=mboa" in line for line in lines)

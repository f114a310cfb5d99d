"""The demo command: in-process JSON output, and the whole system (server + two worker processes over Zenoh,
as `make demo` runs it, or over HTTP)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import ROOT


def mboa(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mboa", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_demo_json_prints_one_object_with_a_value_per_episode():
    result = mboa("demo", "--task", "cartpole", "--episodes", "3", "--seed", "1", "--workers", "0", "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert set(data) == {"returns", "lengths", "best", "beta", "ask_seconds"}
    assert all(len(data[k]) == 3 for k in ("returns", "lengths", "beta", "ask_seconds"))
    assert data["best"] == max(data["returns"])
    again = json.loads(mboa("demo", "--episodes", "3", "--seed", "1", "--workers", "0", "--json").stdout)
    assert again["returns"] == data["returns"], "the in-process demo should be deterministic for a seed"


@pytest.mark.parametrize("transport", ["zenoh", "http"])
def test_demo_with_two_worker_processes_runs_every_episode(transport):
    result = mboa(
        "demo",
        "--task",
        "cartpole",
        "--episodes",
        "5",
        "--seed",
        "0",
        "--workers",
        "2",
        "--transport",
        transport,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    lines = result.stdout.strip().splitlines()
    assert lines[0].endswith(f"over {'Zenoh' if transport == 'zenoh' else 'HTTP'}"), lines[0]
    episode_lines = [line for line in lines if line.split() and line.split()[0].isdigit()]
    assert len(episode_lines) == 5, result.stdout
    assert lines[-1].startswith("summary: 5 episodes"), result.stdout
    trials = sorted(int(line.split()[1]) for line in episode_lines)
    assert trials == list(range(5)), f"each trial should be reported once: {trials}"


def test_demo_json_with_worker_processes():
    result = mboa("demo", "--episodes", "3", "--seed", "2", "--workers", "2", "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert len(data["returns"]) == 3 and data["best"] == max(data["returns"])


def test_the_in_process_demo_prints_a_line_per_episode_and_the_ask_times():
    result = mboa("demo", "--task", "cartpole", "--episodes", "3", "--seed", "0", "--workers", "0")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len([line for line in lines if line.split() and line.split()[0].isdigit()]) == 3
    assert "median ask" in lines[-1] and "(expected improvement)" in lines[-1], lines[-1]


def test_a_wrong_task_or_episode_count_is_one_line_not_a_traceback(capsys):
    from mboa.cli import main

    with pytest.raises(SystemExit) as exited:  # argparse's usage error
        main(["demo", "--task", "nosuch"])
    assert exited.value.code == 2
    assert "invalid choice: 'nosuch'" in capsys.readouterr().err
    assert main(["demo", "--episodes", "0"]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["mboa demo: --episodes must be at least 1 and --workers at least 0"]

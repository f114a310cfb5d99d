"""``mboa worker --zenoh``: real worker processes against real servers, and ``--processes K``."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import psutil
import pytest

from mboa.client import Client, ZenohClient
from mboa.sims.cartpole import preset
from tests.conftest import ROOT, free_zenoh_endpoint


def worker(*args: str) -> list[str]:
    return [sys.executable, "-m", "mboa", "worker", *args]


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def cartpole_worker(zenoh_server, study: str, processes: int) -> subprocess.Popen:
    """``mboa worker`` on cart-pole over Zenoh with worker id ``rig``, its output piped."""
    command = worker("--task", "cartpole", "--study", study, "--zenoh", zenoh_server.zenoh_endpoint)
    return subprocess.Popen(
        [*command, "--worker-id", "rig", "--processes", str(processes)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # Ctrl-C as a terminal gives it, even where this run was started in the background of a
        # non-interactive shell, which starts it (and so every child) with SIGINT ignored
        preexec_fn=_default_sigint,
    )


def episode_lines(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]


def test_one_worker_gets_the_same_thetas_and_returns_over_zenoh_as_over_http(server_factory):
    """The same seeds, a fresh server each: the transport changes nothing the optimizer or episodes see."""
    over_http = server_factory("http.db")
    over_zenoh = server_factory("zenoh.db", zenoh_endpoint=free_zenoh_endpoint())
    results = {}
    for transport, server, flag in (
        ("http", over_http, ["--http", over_http.url]),
        ("zenoh", over_zenoh, ["--zenoh", over_zenoh.zenoh_endpoint]),
    ):
        run = subprocess.run(
            worker("--task", "cartpole", "--study", "pole", "--create", "--episodes", "3")
            + ["--seed", "7", "--worker-id", "w", *flag],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert run.returncode == 0, f"{transport}: {run.stderr}"
        lines = episode_lines(run.stdout)
        assert [line["worker"] for line in lines] == ["w"] * 3, run.stdout
        with Client(server.url) as client:
            trials = client.get_study("pole").trials()
        assert [t.state for t in trials] == ["complete"] * 3
        assert [line["return"] for line in lines] == [t.return_ for t in trials]
        results[transport] = [(t.theta, t.return_, t.length, t.source) for t in trials]
    assert results["zenoh"] == results["http"], "Zenoh and HTTP runs of the same seeds differ"
    assert results["zenoh"][-1][3] == "acquisition"


def test_processes_run_parallel_workers_with_their_own_ids_and_seeds(zenoh_server):
    with Client(zenoh_server.url) as client:
        client.create_study(
            preset(
                name="pole",
                algorithm="boa",
                acquisition={"budget": 60},
                max_trials=6,
                initial_design={"n_random": 1},
            )
        )
    run = subprocess.run(
        worker("--task", "cartpole", "--study", "pole", "--zenoh", zenoh_server.zenoh_endpoint)
        + ["--worker-id", "rig", "--processes", "2", "--seed", "3"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    lines = episode_lines(run.stdout)
    with Client(zenoh_server.url) as client:
        complete = client.get_study("pole").trials(state="complete")
    assert len(complete) == 6 and sorted(line["trial"] for line in lines) == sorted(t.id for t in complete)
    assert {t.worker_id for t in complete} <= {"rig-0", "rig-1"}
    assert {line["worker"] for line in lines} <= {"rig-0", "rig-1"}


def test_the_exit_status_of_processes_reflects_a_failed_worker(zenoh_server):
    run = subprocess.run(
        worker("--task", "cartpole", "--study", "nope", "--zenoh", zenoh_server.zenoh_endpoint)
        + ["--processes", "2"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2, (run.returncode, run.stderr)
    assert "no study named 'nope'" in run.stderr and "process 0" in run.stderr


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_or_ctrl_c_stops_every_process_and_gives_their_trials_back(zenoh_server, stop):
    with Client(zenoh_server.url) as client:
        client.create_study(
            preset(name="pole", algorithm="boa", acquisition={"budget": 60}, initial_design={"n_random": 1})
        )
    process = cartpole_worker(zenoh_server, "pole", processes=2)
    seen: set[str] = set()
    deadline = time.monotonic() + 120
    while seen != {"rig-0", "rig-1"} and time.monotonic() < deadline:
        line = process.stdout.readline()
        if line.startswith("{"):
            seen.add(json.loads(line)["worker"])
    assert seen == {"rig-0", "rig-1"}, "both processes should be running episodes"
    process.send_signal(stop)
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        pytest.fail("the worker command did not stop")
    assert process.returncode == (143 if stop == signal.SIGTERM else 130)
    with ZenohClient(zenoh_server.zenoh_endpoint) as client:
        study = client.get_study("pole")
        deadline = time.monotonic() + 5
        while study.trials(state="running") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert study.trials(state="running") == [], "a stopped worker left a trial running"
        stopped = study.trials(state="abandoned") + study.trials(state="failed")
        assert {t.worker_id for t in stopped} <= {"rig-0", "rig-1"}


def test_a_worker_stopped_while_asking_gives_back_the_trial_its_ask_created(zenoh_server):
    """Ctrl-C while the worker waits for its ask: the server creates the trial all the same, and the stopping
    worker repeats the ask with its request id and gives that trial up (abandoned: its theta is asked again),
    so no trial of the stopped worker is left running until its lease runs out. The ask is held in flight
    by freezing the server's compute processes (SIGSTOP) as soon as the worker has told its first episode
    and asks again, and they are let go 1 s after the worker's Ctrl-C."""
    with Client(zenoh_server.url) as client:
        client.create_study(preset(name="slow", algorithm="boa", initial_design={"n_random": 1}))
    process = cartpole_worker(zenoh_server, "slow", processes=1)
    computing = psutil.Process(zenoh_server.process.pid).children(recursive=True)
    assert computing, "the server should compute asks in processes of its own"
    try:
        while not process.stdout.readline().startswith("{"):  # the first (random) trial's episode is told
            assert process.poll() is None, process.stderr.read()
        for child in computing:  # the worker's second ask now waits for them
            child.suspend()
        time.sleep(0.5)
        with ZenohClient(zenoh_server.zenoh_endpoint) as client:
            assert len(client.get_study("slow").trials()) == 1, (
                "the second ask was answered before the freeze"
            )
        process.send_signal(signal.SIGINT)
        time.sleep(1.0)
    finally:
        for child in computing:
            child.resume()
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        pytest.fail("the worker command did not stop")
    assert process.returncode == 130
    with ZenohClient(zenoh_server.zenoh_endpoint) as client:
        study = client.get_study("slow")
        deadline = time.monotonic() + 5
        while len(trials := study.trials()) < 2 and time.monotonic() < deadline:  # the ask's trial exists
            time.sleep(0.05)
    states = [(t.id, t.state) for t in trials]
    assert [t.state for t in trials] == ["complete", "abandoned"], (states, process.stderr.read())
    assert trials[1].worker_id == "rig"

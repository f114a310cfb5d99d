"""Asks computed in worker processes (service/compute.py): the same thetas as in one process, replicas kept
between asks, work computed ahead paused, promoted and cancelled through shared memory, and processes that
are replaced when killed and die with the server. Real spawned processes throughout."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from mboa.client.policies import Policy
from mboa.client.worker import run_episode
from mboa.service.compute import AheadControl, Cancelled, Compute
from mboa.service.optimizer import Optimizer
from mboa.service.store import open_store
from mboa.service.studies import Studies
from mboa.sims.cartpole import CartPoleEnv, preset
from tests.conftest import secret_of


def played(spec, episodes: int, seed: int = 0) -> Optimizer:
    optimizer = Optimizer(spec)
    env, policy, rng = CartPoleEnv(), Policy(spec.policy), np.random.default_rng(seed)
    for _ in range(episodes):
        s = optimizer.ask()
        optimizer.tell(s.key, *run_episode(env, policy, s.theta, rng, 60))
    return optimizer


@pytest.fixture
def compute():
    made: list[Compute] = []

    def make(processes: int) -> Compute:
        made.append(Compute(processes))
        return made[-1]

    yield make
    for pool in made:
        pool.close()


def slow_spec(name: str = "slow"):
    """An MBOA ask of several seconds: room to pause, cancel or kill it midway (the compiled rollout kernel
    takes about 0.5 s for 6 rollouts and a budget of 1500, so 30 rollouts and a budget of 3000)."""
    return preset(
        name=name, acquisition={"budget": 3000}, model={**preset().model.model_dump(), "rollouts": 30}
    )


@pytest.mark.parametrize("algorithm", ["mboa", "boa"])
def test_a_process_computes_what_the_optimizer_computes_and_keeps_its_replica(compute, algorithm):
    spec = preset(name="p", algorithm=algorithm, acquisition={"budget": 60})
    live = played(spec, 4)
    pool = compute(1)
    env, policy, rng = CartPoleEnv(), Policy(spec.policy), np.random.default_rng(1)
    for step in range(3):
        keys = [live.n_complete + len(live.running) + k for k in range(2)]
        expected = live.snapshot().ask_batch(keys)
        first = list(pool.iter_batch("p", live.snapshot(), keys))
        again = list(pool.iter_batch("p", live.snapshot(), keys))  # the same data version, kept there
        for suggestion in (*first, *again):
            assert suggestion.data_version is None  # the server never holds the steps 1-4 of an ask
        for mine, theirs, repeated in zip(expected, first, again, strict=True):
            assert mine.key == theirs.key == repeated.key
            np.testing.assert_array_equal(mine.theta, theirs.theta)
            np.testing.assert_array_equal(mine.theta, repeated.theta)
        assert again[0].info.timings.get("gp_fit", 0.0) == 0.0, "the replica fitted its GP again"
        live.adopt(first)
        if step == 0:
            live.abandon(first[1].key)  # requeued: sent to the replica, which hands it out first
        ret, trajectory = run_episode(env, policy, first[0].theta, rng, 60)
        live.tell(first[0].key, ret, trajectory)
    assert pool.processes == 1


def test_studies_on_processes_hand_out_the_thetas_of_studies_in_threads(tmp_path):
    """Asks, prefetches after tells, batches of concurrent asks and a requeue: the same trials either way."""
    runs = {}
    for processes in (0, 2):
        studies = Studies(open_store(f"sqlite:///{tmp_path}/{processes}.db"), compute_processes=processes)
        try:
            studies.create(preset(name="p", acquisition={"budget": 60}))
            env, policy, rng = CartPoleEnv(), Policy(studies.get("p").spec.policy), np.random.default_rng(0)
            for _ in range(4):
                trial = studies.ask("p", worker_id="w")
                studies.tell("p", trial.id, *run_episode(env, policy, trial.theta, rng, 60), secret_of(trial))
            with ThreadPoolExecutor(3) as threads:
                batch = list(threads.map(studies.ask, ["p"] * 3, [f"b{k}" for k in range(3)]))
            studies.fail("p", batch[0].id, secret_of(batch[0]))
            for trial in batch[1:]:
                studies.tell("p", trial.id, *run_episode(env, policy, trial.theta, rng, 60), secret_of(trial))
            studies.ask("p", worker_id="w")
            runs[processes] = {t.id: (t.state, t.theta.tobytes()) for t in studies.trials("p")}
        finally:
            studies.close()
    assert runs[0] == runs[2]
    assert len(runs[2]) == 8 and runs[2][7][1] == runs[2][4][1]  # the failed trial's theta asked again


def test_a_killed_process_is_replaced_and_the_ask_computed_again(compute):
    spec = slow_spec()
    live = played(spec, 3)
    expected = live.snapshot().ask(live.n_complete)
    pool = compute(1)
    [victim] = pool.pids()
    small = played(preset(name="q", acquisition={"budget": 40}), 2)
    list(pool.iter_batch("q", small.snapshot(), [small.n_complete]))  # the process is up and serving
    with ThreadPoolExecutor(1) as thread:
        future = thread.submit(lambda: list(pool.iter_batch("slow", live.snapshot(), [live.n_complete])))
        time.sleep(1.0)  # it computes now
        os.kill(victim, signal.SIGKILL)
        [suggestion] = future.result(timeout=120)
    np.testing.assert_array_equal(suggestion.theta, expected.theta)
    assert pool.pids() != [victim] and pool.processes == 1


def test_work_computed_ahead_pauses_while_an_ask_computes_until_promoted(compute):
    pool = compute(1)
    live = played(preset(name="p", acquisition={"budget": 60}), 3)
    control = AheadControl()
    with ThreadPoolExecutor(1) as thread, pool.computing_ask():
        ahead = thread.submit(pool.ask_ahead, "p", live.snapshot(), live.n_complete, control)
        time.sleep(2.0)  # an ask of this size takes well under a second
        assert not ahead.done(), "work computed ahead ran while an ask computed"
        control.promote()  # an ask waits for it: it runs, the ask still counted as computing
        np.testing.assert_array_equal(
            ahead.result(timeout=60).theta, live.snapshot().ask(live.n_complete).theta
        )


def test_cancelled_work_stops_at_its_next_checkpoint_and_the_process_is_free_again(compute):
    pool = compute(1)
    live = played(slow_spec(), 3)
    control = AheadControl()
    with ThreadPoolExecutor(1) as thread:
        ahead = thread.submit(pool.ask_ahead, "slow", live.snapshot(), live.n_complete, control)
        time.sleep(0.5)
        control.cancel()
        with pytest.raises(Cancelled):
            ahead.result(timeout=60)
    small = played(preset(name="q", acquisition={"budget": 40}), 2)
    [suggestion] = pool.iter_batch("q", small.snapshot(), [small.n_complete])
    np.testing.assert_array_equal(suggestion.theta, small.snapshot().ask(small.n_complete).theta)


def test_the_optimizers_errors_come_back_and_the_process_stays(compute):
    pool = compute(1)
    live = played(preset(name="p", acquisition={"budget": 40}), 2)
    running = live.ask()
    with pytest.raises(KeyError, match="already running"):
        list(pool.iter_batch("p", live.snapshot(), [running.key]))
    [suggestion] = pool.iter_batch("p", live.snapshot(), [running.key + 1])
    np.testing.assert_array_equal(suggestion.theta, live.snapshot().ask(running.key + 1).theta)


def test_processes_pin_blas_to_one_thread_and_die_with_the_server(tmp_path):
    """A program with four BLAS threads starts a Compute, then is SIGKILLed: its worker processes had one
    BLAS thread each, and are gone soon after it."""
    program = (
        "import sys, time\n"
        "from mboa.service.compute import Compute\n"
        "pool = Compute(2)\n"
        "print(*pool.pids(), flush=True)\n"
        "time.sleep(600)\n"
    )
    environment = {**os.environ, "OPENBLAS_NUM_THREADS": "4", "OMP_NUM_THREADS": "4"}
    server = subprocess.Popen(
        [sys.executable, "-c", program], stdout=subprocess.PIPE, text=True, env=environment
    )
    try:
        pids = [int(pid) for pid in server.stdout.readline().split()]
        assert len(pids) == 2
        for pid in pids:
            variables = _environment(pid)
            assert b"OPENBLAS_NUM_THREADS=1" in variables and b"OMP_NUM_THREADS=1" in variables
        server.send_signal(signal.SIGKILL)
        server.wait(timeout=10)
        deadline = time.monotonic() + 10
        while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(pid) for pid in pids), "a compute process outlived the server"
    finally:
        server.kill()


def _environment(pid: int) -> list[bytes]:
    """The environment a process started with (empty until its exec is done: read again until then)."""
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with open(f"/proc/{pid}/environ", "rb") as environ:
            variables = environ.read().split(b"\0")
        if variables != [b""]:
            return variables
        time.sleep(0.05)
    raise AssertionError(f"process {pid} never showed its environment")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split(") ")[-1][0] != "Z"
    except FileNotFoundError:
        return False

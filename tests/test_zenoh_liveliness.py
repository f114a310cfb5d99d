"""Workers' liveliness over Zenoh: a worker SIGKILLed mid-episode loses its trial at once, and its theta
goes to the next ask (target: within 2 s of the kill), with every episode counted exactly once. A worker
frozen with SIGSTOP (its TCP connection stays open, like a silent network loss) is dropped when its 1 s
link lease runs out, within the same target."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from mboa.client import Client
from mboa.sims.cartpole import preset
from tests.conftest import ROOT

# A real worker process (the client library's run_worker over Zenoh) whose episodes are slow enough to be
# killed in the middle of one (a step takes 10 s, a slow robot's): it prints "episode" when one starts.
SLOW_WORKER = """
import sys, time
from mboa.client import ZenohClient, run_worker
from mboa.sims.cartpole import CartPoleEnv

class SlowCartPole(CartPoleEnv):
    def reset(self, *, seed=None, options=None):
        print("episode", flush=True)
        return super().reset(seed=seed, options=options)

    def step(self, action):
        time.sleep(10)
        return super().step(action)

with ZenohClient(sys.argv[1]) as client:
    run_worker(client.get_study(sys.argv[2]), SlowCartPole(), worker_id="victim")
"""


@pytest.mark.parametrize("stop", [signal.SIGKILL, signal.SIGSTOP], ids=["SIGKILL", "SIGSTOP"])
def test_a_lost_worker_s_theta_goes_to_another_worker_within_two_seconds(zenoh_server, stop):
    endpoint = zenoh_server.zenoh_endpoint
    with Client(zenoh_server.url) as client:
        study = client.create_study(
            preset(name="pole", algorithm="boa", acquisition={"budget": 60}, max_trials=16)
        )
        victim = subprocess.Popen(
            [sys.executable, "-c", SLOW_WORKER, endpoint, "pole"], cwd=ROOT, stdout=subprocess.PIPE, text=True
        )
        survivor = None
        try:
            assert victim.stdout.readline().strip() == "episode", "the slow worker did not start an episode"
            [held] = study.trials(state="running")
            assert held.worker_id == "victim"
            survivor = subprocess.Popen(
                [sys.executable, "-m", "mboa", "worker", "--task", "cartpole", "--study", "pole"]
                + ["--zenoh", endpoint, "--worker-id", "survivor", "--seed", "1"],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            first = json.loads(survivor.stdout.readline())
            assert first["worker"] == "survivor", "the other worker should be running episodes"
            assert study.trial(held).state == "running", "the slow episode should still be running"
            killed_at = time.time()
            os.kill(victim.pid, stop)
            failed_at = reasked = None
            deadline = time.monotonic() + 30
            while reasked is None and time.monotonic() < deadline:
                trials = study.trials()
                if failed_at is None and trials[held.id].state == "failed":
                    failed_at = time.time()
                reasked = next((t for t in trials if t.requeued_from == held.id), None)
                time.sleep(0.01)
            assert reasked is not None, "the killed worker's theta was not asked again"
            kill_to_failed = (failed_at or time.time()) - killed_at
            kill_to_reask = reasked.created_at - killed_at
            print(f"\n{stop.name} -> failed: {kill_to_failed:.3f} s; -> re-asked: {kill_to_reask:.3f} s")
            assert reasked.theta == held.theta and reasked.worker_id == "survivor"
            # The 2 s target, measured on the server's clock (the same host). Measured here: 0.1-0.25 s
            # after a SIGKILL (the token goes when the TCP connection closes), about 1 s after a SIGSTOP.
            assert kill_to_reask < 2.0, f"{kill_to_reask:.2f} s from the kill to the theta's next ask"
            out, err = survivor.communicate(timeout=120)
            assert survivor.returncode == 0, err
        finally:
            for process in (victim, survivor):
                if process is not None and process.poll() is None:
                    process.kill()  # a SIGSTOPped process too
                    process.wait()
        lines = [first] + [json.loads(line) for line in out.splitlines() if line.startswith("{")]
        trials = study.trials()
    complete = [t for t in trials if t.state == "complete"]
    assert len(complete) == 16, [(t.id, t.state) for t in trials]
    told = [line["trial"] for line in lines]
    assert sorted(told) == sorted(t.id for t in complete) and len(set(told)) == len(told), (
        "every episode should be counted exactly once"
    )
    assert trials[held.id].state == "failed" and trials[held.id].return_ is None
    assert [t.id for t in trials if t.requeued_from == held.id] == [reasked.id]
    assert trials[reasked.id].state == "complete"
    assert not [t for t in trials if t.state == "running"]


def test_a_worker_s_token_is_undeclared_once_its_study_answers_study_finished(zenoh_server):
    """A long-lived Zenoh client moving from study to study (as a fleet does when each study finishes) does
    not keep every finished study's liveliness token alive in itself and in the routers."""
    import zenoh

    from mboa.client import StudyFinishedError, ZenohClient
    from mboa.client.wire import worker_token_key
    from tests.conftest import episode

    spec = preset(name="short", algorithm="boa", model=None, max_trials=1)
    with ZenohClient(zenoh_server.zenoh_endpoint) as client:
        study = client.create_study(spec)
        trial = study.ask(worker_id="fleet-1")
        with zenoh.open(
            zenoh.Config.from_json5(json.dumps({"connect": {"endpoints": [zenoh_server.zenoh_endpoint]}}))
        ) as observer:

            def tokens() -> list[str]:
                return [
                    str(r.ok.key_expr) for r in observer.liveliness().get("mboa/workers/short/**", timeout=2)
                ]

            assert tokens() == [worker_token_key("short", "fleet-1")]  # held while its trial runs
            study.tell(trial, *episode(spec, trial.theta))
            with pytest.raises(StudyFinishedError):
                study.ask(worker_id="fleet-1")
            deadline = time.monotonic() + 5
            while tokens() and time.monotonic() < deadline:
                time.sleep(0.1)
            assert tokens() == []

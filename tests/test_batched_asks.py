"""Batched asks and the lock split (service/studies.py, Optimizer.ask_batch) on real SQLite files.

Asks that wait together are answered in one batch computed outside the study's lock. These tests check
what that must never change (a batch hands out the thetas the same asks made one after another would,
distinct and within budget) and what it is for (reads, heartbeats and tells do not wait for an ask's
computation). To make "waiting together" and "during a computation" deterministic, two real mechanisms are
held: the one ask thread of a ``Studies(ask_threads=1)`` kept busy by another study's ask blocked on that
study's lock (:func:`asks_held`), and the one prefetch thread kept busy, so that a batch which takes the
suggestion computed ahead after a tell waits for it outside the lock (:func:`computation_held`).
"""

from __future__ import annotations

import json
import select
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import httpx
import numpy as np

from mboa.client.policies import Policy
from mboa.client.worker import run_episode
from mboa.service.optimizer import Optimizer
from mboa.service.optimizer.mboa import ACQUISITION_REFINE_FRACTION, ModelMeanMemo
from mboa.service.store import open_store
from mboa.service.studies import Studies, StudyFinished
from mboa.sims.cartpole import CartPoleEnv, preset
from tests.conftest import secret_of

SPEC = preset(name="p", acquisition={"budget": 40})


def episode(theta, seed: int, steps: int = 25):
    """A real (short) cart-pole episode of the policy theta: (return, trajectory)."""
    return run_episode(
        CartPoleEnv(), Policy(SPEC.policy), np.asarray(theta), np.random.default_rng(seed), steps
    )


def open_studies(tmp_path, name: str, **options) -> Studies:
    studies = Studies(open_store(f"sqlite:///{tmp_path / name}.db"), **options)
    studies.create(SPEC)
    return studies


def complete(studies: Studies, n: int) -> None:
    """n ask/tell cycles, one after another, episode k with seed k."""
    for k in range(n):
        trial = studies.ask("p")
        studies.tell("p", trial.id, *episode(trial.theta, seed=k), secret=secret_of(trial))


def theta_bytes(trials) -> list[bytes]:
    return [np.ascontiguousarray(t.theta, dtype="<f8").tobytes() for t in trials]


def info(trial) -> dict:
    return json.loads(trial.info_json)


def assert_distinct(thetas) -> None:
    thetas = np.array([np.asarray(t) for t in thetas])
    distance = np.abs(thetas[:, None] - thetas[None]).max(axis=2) + np.eye(len(thetas))
    assert distance.min() > 1e-9, f"two asks got the same theta:\n{thetas}"


@contextmanager
def asks_held(studies: Studies):
    """Asks queued inside wait, and are served together as one batch on leaving.

    ``studies`` must have one ask thread: it is kept busy by an ask of another study, blocked on that
    study's lock, which this thread holds until the end.
    """
    assert studies._askers._max_workers == 1
    studies.create(preset(name="holder", acquisition={"budget": 40}))
    holder = studies.get("holder")
    with holder.lock:
        blocker = studies.ask_future("holder")
        yield
    blocker.exception()  # waits; the holder's own trial does not matter


@contextmanager
def computation_held(studies: Studies):
    """Inside, a suggestion computed ahead after a tell starts and then stops at its first checkpoint (where
    it would pause for other studies' asks) until the gate is set: it is not ready."""
    gate = threading.Event()
    studies._compute._ahead_checkpoint = lambda control: gate.wait()
    try:
        yield gate
    finally:
        gate.set()


def wait_until_taken(studies: Studies) -> None:
    """Until the batch has taken the suggestion computed ahead (and so waits for it, outside the lock)."""
    while studies.get("p").prefetch is not None:
        time.sleep(0.001)


# ---------------------------------------------------------------------------------------------------------
# Optimizer.ask_batch


def test_ask_batch_equals_asks_one_after_another_and_shares_one_data_version():
    optimizer = Optimizer(SPEC)
    env, policy, rng = CartPoleEnv(), Policy(SPEC.policy), np.random.default_rng(0)
    for _ in range(3):
        s = optimizer.ask()
        optimizer.tell(s.key, *run_episode(env, policy, s.theta, rng, 25))
    one_by_one = optimizer.snapshot()
    sequential = [one_by_one.ask(key) for key in range(3, 9)]
    batched = optimizer.snapshot().ask_batch(list(range(3, 9)))
    assert [s.theta.tobytes() for s in batched] == [s.theta.tobytes() for s in sequential]
    assert_distinct([s.theta for s in batched])
    assert [s.info.source for s in batched] == ["acquisition"] * 6
    # One model fit, one GP fit and one base search of DIRECT, all made (and timed) by the first member;
    # the others only go on from the base search's rectangles for their share of the budget.
    assert batched[0].info.timings["gp_fit"] > 0 and batched[0].info.timings["model_fit"] > 0
    assert all(s.info.timings["gp_fit"] == 0.0 and s.info.timings["model_fit"] == 0.0 for s in batched[1:])
    refine = max(int(SPEC.acquisition.budget * ACQUISITION_REFINE_FRACTION), 1)
    assert batched[0].info.n_evaluations > refine >= max(s.info.n_evaluations for s in batched[1:])
    assert len({(s.info.beta, json.dumps(s.info.hyperparameters)) for s in batched}) == 1


def test_the_memo_of_the_model_mean_gives_the_values_it_memoizes_and_counts_what_it_knew():
    calls = []

    def model_mean(thetas):  # any deterministic function of theta stands for eq. 11 here
        calls.append(len(thetas))
        return np.sin(thetas).sum(axis=1)

    memo = ModelMeanMemo(model_mean, 3)
    rng = np.random.default_rng(0)
    first = rng.uniform(-1, 1, (5, 3))
    values, hits = memo(first)
    assert hits == 0 and calls == [5] and values.tobytes() == model_mean(first).tobytes()
    again = np.vstack([first[[3, 1]], rng.uniform(-1, 1, (2, 3)), first[[3]]])  # 3 known, 2 new, 1 twice
    values, hits = memo(again)
    assert hits == 3 and calls[-1] == 2 and values.tobytes() == model_mean(again).tobytes()
    copy = memo.copy()
    memo(rng.uniform(-1, 1, (4, 3)))
    assert len(memo) == 11 and len(copy) == 7
    nudged = first[:1].copy()
    nudged[0, 0] = np.nextafter(nudged[0, 0], 2.0)  # one bit away is another theta
    assert memo(nudged)[1] == 0


def test_the_data_version_depends_on_the_completed_trials_not_on_keys_or_earlier_asks():
    optimizer = Optimizer(SPEC)
    env, policy, rng = CartPoleEnv(), Policy(SPEC.policy), np.random.default_rng(1)
    history = []
    for _ in range(3):
        s = optimizer.ask()
        ret, trajectory = run_episode(env, policy, s.theta, rng, 25)
        optimizer.tell(s.key, ret, trajectory)
        history.append((s.theta, ret, trajectory))
    fresh = Optimizer(SPEC)
    for theta, ret, trajectory in history:
        fresh.observe(theta, ret, trajectory)
    asked_often = optimizer.snapshot()
    asked_often.ask_batch([50, 51, 52])
    first, second = fresh.snapshot().ask(900), asked_often.ask(53)
    assert (first.info.beta, first.info.hyperparameters) == (second.info.beta, second.info.hyperparameters)
    data_fresh, data_used = fresh.data_version(), asked_often.data_version()
    assert data_fresh.m_observed.tobytes() == data_used.m_observed.tobytes()


# ---------------------------------------------------------------------------------------------------------
# Studies: one batch, the same thetas as one after another, reproducible


def test_asks_waiting_together_are_one_batch_of_distinct_thetas(tmp_path):
    studies = open_studies(tmp_path, "s", ask_threads=1)
    complete(studies, 3)
    with asks_held(studies):
        futures = [studies.ask_future("p", worker_id=f"w{i}") for i in range(8)]
        assert not any(f.done() for f in futures)
    trials = [f.result() for f in futures]
    assert [t.id for t in trials] == list(range(3, 11))
    assert [t.worker_id for t in trials] == [f"w{i}" for i in range(8)]
    assert [(info(t)["batch_position"], info(t)["batch_size"]) for t in trials] == [(i, 8) for i in range(8)]
    assert {info(t)["source"] for t in trials} == {"acquisition"}
    assert_distinct([t.theta for t in trials])
    stored = {t.id: t for t in studies.store.trials("p")}
    assert [stored[t.id].state for t in trials] == ["running"] * 8
    assert theta_bytes(stored[t.id] for t in trials) == theta_bytes(trials)
    assert sorted(studies.get("p").optimizer.running) == list(range(3, 11))
    studies.close()


def test_a_batch_hands_out_the_thetas_of_the_same_asks_one_after_another_reproducibly(tmp_path):
    thetas = []
    for run in range(2):
        batched = open_studies(tmp_path, f"batched{run}", ask_threads=1)
        complete(batched, 3)
        with asks_held(batched):
            futures = [batched.ask_future("p", worker_id=f"w{i}") for i in range(6)]
        trials = [f.result() for f in futures]
        assert {info(t)["batch_size"] for t in trials} == {6}
        thetas.append(theta_bytes(trials))
        batched.close()
    assert thetas[0] == thetas[1], "the same arrival order gave other thetas"

    sequential = open_studies(tmp_path, "sequential", prefetch=False)
    complete(sequential, 3)
    one_by_one = [sequential.ask("p", worker_id=f"w{i}") for i in range(6)]
    assert {info(t)["batch_size"] for t in one_by_one} == {1}
    assert theta_bytes(one_by_one) == thetas[0]
    sequential.close()


def test_concurrent_asks_from_threads_get_distinct_thetas_and_the_budget_holds(tmp_path):
    spec = preset(name="b", acquisition={"budget": 40}, max_trials=7)
    studies = Studies(open_store(f"sqlite:///{tmp_path / 'budget.db'}"))
    studies.create(spec)
    for k in range(2):
        trial = studies.ask("b")
        studies.tell("b", trial.id, *episode(trial.theta, seed=k), secret=secret_of(trial))
    start = threading.Barrier(10)

    def ask(i: int):
        start.wait()
        try:
            return studies.ask("b", worker_id=f"w{i}")
        except StudyFinished as error:
            return error

    with ThreadPoolExecutor(10) as pool:
        answers = list(pool.map(ask, range(10)))
    trials = [a for a in answers if not isinstance(a, Exception)]
    assert len(trials) == 5 and sum(isinstance(a, StudyFinished) for a in answers) == 5
    assert sorted(t.id for t in trials) == list(range(2, 7))
    assert_distinct([t.theta for t in trials])
    assert len(studies.store.trials("b")) == 7
    summary = studies.summary("b")
    assert (summary.n_trials, summary.n_complete, summary.n_running) == (7, 2, 5)
    studies.close()


def test_a_batch_larger_than_the_budget_hands_out_only_what_max_trials_allows(tmp_path):
    studies = Studies(open_store(f"sqlite:///{tmp_path / 's.db'}"), ask_threads=1)
    studies.create(preset(name="p", acquisition={"budget": 40}, max_trials=5))
    complete(studies, 2)
    with asks_held(studies):
        futures = [studies.ask_future("p") for _ in range(6)]
    outcomes = [f.exception() or f.result() for f in futures]
    assert [type(o).__name__ for o in outcomes] == ["TrialRecord"] * 3 + ["StudyFinished"] * 3
    assert [o.id for o in outcomes[:3]] == [2, 3, 4]
    assert len(studies.store.trials("p")) == 5
    studies.close()


# ---------------------------------------------------------------------------------------------------------
# The lock split: nothing waits for an ask's computation; changes during a batch


def test_reads_heartbeats_tells_and_fails_do_not_wait_for_an_asks_computation(tmp_path):
    """While a batch waits for its first suggestion (computed ahead, held back), every other call on the
    study returns; the changes they make are ordered after the batch's asks, so the batch's thetas are
    those of a server that took the asks first."""
    studies = open_studies(tmp_path, "held", ask_threads=1)
    complete(studies, 3)
    r3, r4, r5 = (studies.ask("p", worker_id=f"r{k}") for k in (3, 4, 5))
    with computation_held(studies) as gate:
        studies.tell(
            "p", r3.id, *episode(r3.theta, seed=3), secret=secret_of(r3)
        )  # its next suggestion is computed ahead
        with asks_held(studies):
            futures = [studies.ask_future("p", worker_id=f"w{i}") for i in range(3)]
        wait_until_taken(studies)
        summary = studies.summary("p")
        assert (summary.n_trials, summary.n_complete, summary.n_running) == (6, 4, 2)
        assert studies.heartbeat("p", r4.id, secret_of(r4)).state == "running"
        assert [t.id for t in studies.trials("p", "running")] == [r4.id, r5.id]
        assert studies.trial("p", r3.id).state == "complete" and studies.best("p") is not None
        studies.tell("p", r4.id, *episode(r4.theta, seed=4), secret=secret_of(r4))  # a tell during the batch
        assert studies.fail("p", r5.id, secret_of(r5), "robot fell over").state == "abandoned"  # and a fail
        assert not any(f.done() for f in futures), "a call waited for the batch's computation"
        gate.set()
        trials = [f.result() for f in futures]
    assert [t.id for t in trials] == [6, 7, 8]
    assert [info(t)["prefetched"] for t in trials] == [True, False, False]
    assert_distinct([t.theta for t in trials] + [r4.theta, r5.theta])
    optimizer = studies.get("p").optimizer
    assert optimizer.n_complete == 5 and sorted(optimizer.running) == [6, 7, 8]
    assert [k for k, _ in optimizer.requeued] == [r5.id]

    reference = open_studies(tmp_path, "reference", prefetch=False)
    complete(reference, 3)
    q3, q4, q5 = (reference.ask("p") for _ in range(3))
    reference.tell("p", q3.id, *episode(q3.theta, seed=3), secret=secret_of(q3))
    expected = [reference.ask("p") for _ in range(3)]
    reference.tell("p", q4.id, *episode(q4.theta, seed=4), secret=secret_of(q4))
    reference.fail("p", q5.id, secret_of(q5), "robot fell over")
    assert theta_bytes(trials) == theta_bytes(expected)
    # Afterwards both go on alike: the theta failed during the batch first, then the next data version.
    for _ in range(2):
        got, want = studies.ask("p"), reference.ask("p")
        assert (got.id, got.requeued_from, got.theta.tobytes()) == (
            want.id,
            want.requeued_from,
            want.theta.tobytes(),
        )
    studies.close()
    reference.close()


def test_a_tell_during_a_batch_computes_ahead_only_once_the_batch_is_committed(tmp_path):
    """A suggestion computed while a batch computes would be for a state its commits replace (and would
    take the prefetch thread from the one that counts): the tell asks for one, started at the commit."""
    studies = open_studies(tmp_path, "held", ask_threads=1)
    complete(studies, 3)
    r3, r4 = studies.ask("p", worker_id="r3"), studies.ask("p", worker_id="r4")
    with computation_held(studies) as gate:
        studies.tell("p", r3.id, *episode(r3.theta, seed=3), secret=secret_of(r3))
        with asks_held(studies):
            futures = [studies.ask_future("p", worker_id=f"w{i}") for i in range(2)]
        wait_until_taken(studies)
        studies.tell("p", r4.id, *episode(r4.theta, seed=4), secret=secret_of(r4))  # during the batch
        state = studies.get("p")
        assert state.prefetch is None and state.prefetch_wanted, "nothing is computed ahead mid-batch"
        gate.set()
        trials = [f.result() for f in futures]
    state = studies.get("p")
    with state.lock:
        assert state.prefetch is not None, "the tell's suggestion is computed once the batch is committed"
        version, trial_id, future, *_ = state.prefetch
        assert (version, trial_id) == (state.version, max(t.id for t in trials) + 1)
    future.result()
    following = studies.ask("p", worker_id="next")
    assert info(following)["prefetched"] is True
    assert_distinct([t.theta for t in trials] + [following.theta])
    studies.close()


def test_a_trial_added_during_a_batch_makes_the_batch_compute_again_on_the_new_state(tmp_path):
    studies = open_studies(tmp_path, "held", ask_threads=1)
    complete(studies, 3)
    r3 = studies.ask("p")
    user_theta = [0.1, -0.2, 0.3, -0.4]
    with computation_held(studies) as gate:
        studies.tell("p", r3.id, *episode(r3.theta, seed=3), secret=secret_of(r3))
        with asks_held(studies):
            futures = [studies.ask_future("p", worker_id=f"w{i}") for i in range(2)]
        wait_until_taken(studies)
        added = studies.add_trial("p", user_theta)  # takes the id the batch reserved first
        assert added.id == 4 and not any(f.done() for f in futures)
        gate.set()
        trials = [f.result() for f in futures]
    assert [t.id for t in trials] == [5, 6]
    assert [info(t)["prefetched"] for t in trials] == [False, False]
    assert_distinct([t.theta for t in trials] + [added.theta])

    reference = open_studies(tmp_path, "reference", prefetch=False)
    complete(reference, 3)
    q3 = reference.ask("p")
    reference.tell("p", q3.id, *episode(q3.theta, seed=3), secret=secret_of(q3))
    reference.add_trial("p", user_theta)
    assert theta_bytes(trials) == theta_bytes([reference.ask("p"), reference.ask("p")])
    studies.close()
    reference.close()


def test_a_store_failure_in_a_batch_answers_its_asks_with_the_error_and_changes_nothing(tmp_path):
    studies = open_studies(tmp_path, "s", ask_threads=1)
    complete(studies, 2)
    lost = studies.ask("p")
    studies.fail("p", lost.id, secret_of(lost), "robot fell over")  # its theta is the next ask's
    before = {t.id: (t.state, t.requeued) for t in studies.trials("p")}
    with asks_held(studies):
        futures = [studies.ask_future("p") for _ in range(3)]
        studies.store.close()  # a real failure under the batch: every write now raises
    assert all(f.exception() is not None for f in futures)
    table = studies.get("p").table  # what the server holds (the store is closed): as it was
    assert {t.id: (t.state, t.requeued) for t in table.open_trials()} == {
        k: v for k, v in before.items() if v[0] != "complete"
    }
    assert table.count("complete") == 2 and table.next_id == len(before)
    optimizer = studies.get("p").optimizer
    assert optimizer.running == {} and [k for k, _ in optimizer.requeued] == [lost.id]


# ---------------------------------------------------------------------------------------------------------
# HTTP: a burst of asks holds none of the sync routes' threads


def send_ask(url: str, study: str, worker_id: str) -> socket.socket:
    """An HTTP ask sent whole on its own connection; its reply is read later with :func:`read_reply`."""
    host, port = url.removeprefix("http://").split(":")
    connection = socket.create_connection((host, int(port)))
    body = json.dumps({"worker_id": worker_id}).encode()
    head = (
        f"POST /v1/studies/{study}/ask HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
    )
    connection.sendall(head.encode() + body)
    return connection


def read_reply(connection: socket.socket) -> tuple[int, dict]:
    data = b""
    while chunk := connection.recv(65536):
        data += chunk
    connection.close()
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


def test_health_and_reads_answer_during_a_burst_of_48_http_asks(server):
    """48 asks are on the server before the reads are sent; every read is answered while no ask has been
    answered yet (before the change, the asks held every thread of the sync routes' pool, so a read
    waited for at least the first ask's computation)."""
    # The first ask of the burst fits the GP from 100 starting points and makes the data version's DIRECT
    # base search with 120 model rollouts per theta (seconds here, and it slows down with the machine's load
    # as the reads do); the others reuse both and only refine, and a model horizon of 200 keeps their
    # rollouts short, so the 48 asks take some seconds.
    spec = preset(name="burst", acquisition={"budget": 400}, gp={"restarts": 100}).model_dump(
        mode="json", by_alias=True
    )
    spec["model"]["horizon"] = 200
    spec["model"]["rollouts"] = 120
    with httpx.Client(base_url=server.url, timeout=300) as client:
        assert client.post("/v1/studies", json=spec).status_code == 201
        for k in range(3):
            trial = client.post("/v1/studies/burst/ask", json={}).json()
            ret, trajectory = episode(trial["theta"], seed=k)
            body = {
                "return": ret,
                "trajectory": trajectory.model_dump(mode="json"),
                "secret": trial["secret"],
            }
            assert client.post(f"/v1/studies/burst/trials/{trial['id']}/tell", json=body).status_code == 200
        running = client.post("/v1/studies/burst/ask", json={}).json()

        asks = [send_ask(server.url, "burst", f"w{i}") for i in range(48)]
        reads = [
            client.get("/healthz"),
            client.get("/v1/studies/burst"),
            client.post(
                f"/v1/studies/burst/trials/{running['id']}/heartbeat", json={"secret": running["secret"]}
            ),
            client.get("/v1/studies/burst/trials", params={"state": "complete"}),
            client.get(f"/v1/studies/burst/trials/{running['id']}"),
        ]
        answered, _, _ = select.select(asks, [], [], 0)
        assert answered == [], "an ask was answered before the reads: the reads may have waited for it"
        assert [r.status_code for r in reads] == [200] * 5
        assert reads[1].json()["n_trials"] == 4  # no ask of the burst was committed yet
    replies = [read_reply(connection) for connection in asks]
    assert [status for status, _ in replies] == [200] * 48
    trials = [reply for _, reply in replies]
    assert sorted(t["id"] for t in trials) == list(range(4, 52))
    assert_distinct([t["theta"] for t in trials] + [running["theta"]])

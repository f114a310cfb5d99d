"""Study state in process (service/studies.py) on a real SQLite file: leases, retries, rebuilding."""

from __future__ import annotations

import json
import sqlite3
import time

import numpy as np
import pytest

from mboa.client.policies import Policy
from mboa.client.schema import StudySpec, Trajectory
from mboa.client.worker import run_episode
from mboa.service.store import open_store
from mboa.service.studies import (
    Conflict,
    InvalidRequest,
    Studies,
    StudyFinished,
    StudyNotFound,
    TrialNotFound,
)
from mboa.sims.cartpole import CartPoleEnv, preset
from tests.conftest import secret_of


class FakeClock:
    def __init__(self, now: float = 1_000_000.0):
        self.now = now

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


def small_spec(name: str = "p", **overrides) -> StudySpec:
    """The cart-pole preset with a small acquisition budget, so every ask is quick."""
    return preset(name=name, acquisition={"budget": 40}, **overrides)


SPEC = small_spec()


def episode(theta, seed: int = 0, steps: int = 25) -> tuple[float, Trajectory]:
    """A real (short) cart-pole episode of the policy with parameters theta."""
    return run_episode(
        CartPoleEnv(), Policy(SPEC.policy), np.asarray(theta), np.random.default_rng(seed), steps
    )


def fields(record) -> tuple:
    """A trial record as a comparable tuple (theta as its exact bytes)."""
    data = dict(record.__dict__)
    theta = np.ascontiguousarray(data.pop("theta"), dtype="<f8").tobytes()
    return (theta, *sorted(data.items()))


def store_snapshot(store, study: str = "p") -> tuple:
    trials = [fields(t) for t in store.trials(study)]
    trajectories = {
        k: (t.states.tobytes(), t.actions.tobytes(), t.rewards.tobytes(), t.terminated)
        for k, t in store.trajectories(study).items()
    }
    return trials, trajectories


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def url(tmp_path) -> str:
    return f"sqlite:///{tmp_path / 'studies.db'}"


@pytest.fixture
def opened(url, clock):
    """open() -> a Studies on the test's SQLite file with the fake clock; all are closed at the end."""
    made: list[Studies] = []

    def open_studies() -> Studies:
        studies = Studies(open_store(url), clock=clock)
        made.append(studies)
        return studies

    yield open_studies
    for studies in made:
        studies.close()  # closing twice is harmless


@pytest.fixture
def studies(opened) -> Studies:
    studies = opened()
    studies.create(SPEC)
    return studies


# ---------------------------------------------------------------------------------------------------------
# Creating.


def test_create_is_idempotent_for_the_same_spec_and_a_conflict_for_another(opened, url):
    studies = opened()
    state, created = studies.create(SPEC)
    assert created is True and state.spec == SPEC
    again, created = studies.create(small_spec())
    assert created is False and again is state
    same_from_json, created = studies.create(StudySpec.model_validate_json(SPEC.model_dump_json()))
    assert created is False and same_from_json is state
    with pytest.raises(Conflict, match="different spec"):
        studies.create(small_spec(seed=1))
    with pytest.raises(Conflict):
        studies.create(preset(name="p"))  # same name, another acquisition budget
    assert [s.name for s in studies.store.studies()] == ["p"]
    assert StudySpec.model_validate_json(studies.store.studies()[0].spec_json) == SPEC
    _, created = studies.create(small_spec(name="q"))
    assert created is True and studies.names() == ["p", "q"]


def test_creating_the_same_spec_after_a_rebuild_returns_the_stored_study(opened):
    first = opened()
    first.create(SPEC)
    first.close()
    rebuilt = opened()
    _, created = rebuilt.create(small_spec())
    assert created is False
    with pytest.raises(Conflict):
        rebuilt.create(small_spec(seed=3))


def test_unknown_studies_and_trials_are_lookup_errors(studies):
    with pytest.raises(StudyNotFound):
        studies.ask("nobody")
    with pytest.raises(TrialNotFound):
        studies.tell("p", 7, 1.0, episode(np.zeros(4))[1])
    with pytest.raises(TrialNotFound):
        studies.heartbeat("p", 7)


# ---------------------------------------------------------------------------------------------------------
# Ask and tell.


def test_an_ask_tell_cycle(studies, clock):
    trial = studies.ask("p", worker_id="w1", lease_seconds=30.0)
    assert trial.id == 0 and trial.state == "running" and trial.worker_id == "w1"
    assert trial.lease_deadline == clock.now + 30.0 and trial.created_at == clock.now
    assert trial.theta.shape == (4,) and np.all(np.abs(trial.theta) <= 1.0)
    assert json.loads(trial.info_json)["source"] == "initial"
    assert [fields(t) for t in studies.store.trials("p")] == [fields(trial)]

    value, trajectory = episode(trial.theta)
    clock.advance(2.0)
    done, replayed = studies.tell("p", trial.id, value, trajectory, secret=secret_of(trial))
    assert replayed is False
    assert done.state == "complete" and done.value == value and done.completed_at == clock.now
    assert done.length == len(trajectory.rewards) and done.terminated is trajectory.terminated
    assert done.lease_deadline is None and done.content_hash
    assert [fields(t) for t in studies.store.trials("p")] == [fields(done)]
    stored = studies.trajectory("p", trial.id)
    for got, want in zip((stored.states, stored.actions, stored.rewards), trajectory.arrays(), strict=True):
        assert got.tobytes() == want.tobytes()
    assert stored.terminated is trajectory.terminated
    assert studies.best("p").id == 0
    summary = studies.summary("p")
    assert (summary.n_trials, summary.n_complete, summary.n_running, summary.best_return) == (1, 1, 0, value)

    following = studies.ask("p", worker_id="w1")
    assert following.id == 1
    assert json.loads(following.info_json)["source"] == "acquisition"
    assert not np.array_equal(following.theta, trial.theta)


def test_a_retold_trial_with_the_same_content_is_a_replay_stored_once(studies, url):
    trial = studies.ask("p")
    value, trajectory = episode(trial.theta)
    first, replayed = studies.tell("p", trial.id, value, trajectory, secret=secret_of(trial))
    assert replayed is False
    snapshot = store_snapshot(studies.store)
    same = Trajectory.model_validate_json(trajectory.model_dump_json())
    again, replayed = studies.tell("p", trial.id, value, same, secret=secret_of(trial))
    assert replayed is True and fields(again) == fields(first)
    assert store_snapshot(studies.store) == snapshot
    with sqlite3.connect(url.removeprefix("sqlite:///")) as db:
        assert db.execute("SELECT COUNT(*) FROM trajectories WHERE study='p'").fetchone()[0] == 1
    assert studies.get("p").optimizer.n_complete == 1


@pytest.mark.parametrize("change", ["value", "rewards", "terminated", "no trajectory"])
def test_a_retold_trial_with_different_content_is_a_conflict_and_changes_nothing(studies, change):
    trial = studies.ask("p")
    value, trajectory = episode(trial.theta)
    studies.tell("p", trial.id, value, trajectory, secret=secret_of(trial))
    snapshot = store_snapshot(studies.store)
    data = trajectory.model_dump()
    if change == "value":
        value += 1e-9
    elif change == "rewards":
        data["rewards"][0] += 1.0
    elif change == "terminated":
        data["terminated"] = not data["terminated"]
    other = None if change == "no trajectory" else Trajectory.model_validate(data)
    with pytest.raises(Conflict, match="already complete"):
        studies.tell("p", trial.id, value, other, secret=secret_of(trial))
    assert store_snapshot(studies.store) == snapshot
    assert studies.get("p").optimizer.n_complete == 1


def test_an_mboa_tell_without_a_trajectory_is_invalid(studies):
    trial = studies.ask("p")
    snapshot = store_snapshot(studies.store)
    with pytest.raises(InvalidRequest, match="trajectory"):
        studies.tell("p", trial.id, 12.0, None, secret=secret_of(trial))
    assert studies.trial("p", trial.id).state == "running"
    assert store_snapshot(studies.store) == snapshot


def test_a_boa_tell_needs_no_trajectory(opened):
    studies = opened()
    studies.create(small_spec(name="b", algorithm="boa", model=None))
    trial = studies.ask("b")
    done, replayed = studies.tell("b", trial.id, 3.0, None, secret=secret_of(trial))
    assert replayed is False and done.state == "complete" and done.length is None and done.terminated is None
    assert studies.trajectory("b", trial.id) is None
    assert studies.tell("b", trial.id, 3.0, None, secret=secret_of(trial))[1] is True


def synthetic(T: int, S: int = 4, A: int = 1) -> Trajectory:
    rng = np.random.default_rng(T)
    return Trajectory.from_arrays(
        rng.normal(size=(T + 1, S)) * 0.01, rng.normal(size=(T, A)), np.ones(T), True
    )


@pytest.mark.parametrize(
    ("trajectory", "reason"),
    [
        (synthetic(10, S=3), "states rows have 3 values"),
        (synthetic(10, S=5), "states rows have 5 values"),
        (synthetic(10, A=2), "actions rows have 2 values"),
        (synthetic(1001), "horizon is 1000"),
    ],
)
def test_a_trajectory_that_does_not_fit_is_invalid_and_changes_nothing(studies, trajectory, reason):
    trial = studies.ask("p")
    snapshot = store_snapshot(studies.store)
    with pytest.raises(InvalidRequest, match=reason):
        studies.tell("p", trial.id, 5.0, trajectory, secret=secret_of(trial))
    assert studies.trial("p", trial.id).state == "running"
    assert store_snapshot(studies.store) == snapshot
    assert studies.get("p").optimizer.n_complete == 0
    assert list(studies.get("p").optimizer.running) == [trial.id]
    # The trial can still be told properly afterwards.
    value, good = episode(trial.theta)
    assert studies.tell("p", trial.id, value, good, secret=secret_of(trial))[0].state == "complete"


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_a_non_finite_return_is_invalid_and_changes_nothing(studies, opened, bad):
    """Studies.tell must refuse a non-finite return before it writes anything.

    The optimizer refuses it only after the store has committed the completed trial (with the NaN stored
    as NULL), so the trial is 'complete' in memory and in the store, the optimizer does not know it, and
    every later rebuild of the service from that store fails.
    """
    trial = studies.ask("p")
    _, trajectory = episode(trial.theta)
    snapshot = store_snapshot(studies.store)
    with pytest.raises(InvalidRequest):
        studies.tell("p", trial.id, bad, trajectory, secret=secret_of(trial))
    assert studies.trial("p", trial.id).state == "running"
    assert store_snapshot(studies.store) == snapshot
    studies.close()
    rebuilt = opened()
    assert rebuilt.trial("p", trial.id).state == "running"


def test_a_tell_of_an_abandoned_trial_is_a_conflict(studies):
    trial = studies.ask("p")
    studies.fail("p", trial.id, secret_of(trial), "robot fell over")
    with pytest.raises(Conflict, match="abandoned"):
        studies.tell("p", trial.id, *episode(trial.theta), secret=secret_of(trial))


# ---------------------------------------------------------------------------------------------------------
# Leases.


def test_an_expired_lease_fails_the_trial_and_its_theta_is_asked_again(studies, clock):
    trial = studies.ask("p", worker_id="w1", lease_seconds=10.0)
    clock.advance(9.0)
    assert studies.expire_leases() == []
    clock.advance(2.0)
    expired = studies.expire_leases()
    assert [t.id for t in expired] == [trial.id]
    assert studies.trial("p", trial.id).state == "failed"
    stored = studies.store.trials("p")[0]
    assert stored.state == "failed" and stored.lease_deadline is None and stored.requeued is False
    assert json.loads(stored.info_json)["end_reason"] == "lease expired"
    assert studies.expire_leases() == []

    again = studies.ask("p", worker_id="w2")
    assert again.id == trial.id + 1
    assert again.requeued_from == trial.id
    assert again.theta.tobytes() == trial.theta.tobytes()
    assert json.loads(again.info_json)["source"] == "requeued"
    stored = {t.id: t for t in studies.store.trials("p")}
    assert stored[trial.id].requeued is True and stored[trial.id].state == "failed"
    assert stored[again.id].requeued_from == trial.id
    assert studies.trial("p", trial.id).requeued is True


def test_ask_expires_leases_itself(studies, clock):
    trial = studies.ask("p", lease_seconds=10.0)
    clock.advance(11.0)
    again = studies.ask("p")
    assert studies.trial("p", trial.id).state == "failed"
    assert again.requeued_from == trial.id


def test_a_heartbeat_extends_the_lease(studies, clock):
    trial = studies.ask("p", lease_seconds=10.0)
    clock.advance(8.0)
    beaten = studies.heartbeat("p", trial.id, secret_of(trial))
    assert beaten.lease_deadline == clock.now + 10.0
    assert studies.store.trials("p")[0].lease_deadline == clock.now + 10.0
    clock.advance(8.0)
    assert studies.expire_leases() == []
    assert (
        studies.heartbeat("p", trial.id, secret_of(trial), lease_seconds=100.0).lease_deadline
        == clock.now + 100.0
    )
    clock.advance(99.0)
    assert studies.expire_leases() == []
    clock.advance(2.0)
    assert [t.id for t in studies.expire_leases()] == [trial.id]
    with pytest.raises(Conflict, match="failed, not running"):
        studies.heartbeat("p", trial.id, secret_of(trial))


def test_a_late_tell_of_a_failed_trial_is_accepted_and_its_theta_not_asked_again(studies, clock):
    trial = studies.ask("p", lease_seconds=10.0)
    clock.advance(11.0)
    assert [t.id for t in studies.expire_leases()] == [trial.id]
    value, trajectory = episode(trial.theta)
    done, replayed = studies.tell("p", trial.id, value, trajectory, secret=secret_of(trial))
    assert replayed is False and done.state == "complete" and done.value == value
    assert studies.store.trials("p")[0].state == "complete"
    assert studies.get("p").optimizer.n_complete == 1
    assert studies.tell("p", trial.id, value, trajectory, secret=secret_of(trial))[1] is True

    following = studies.ask("p")
    assert following.requeued_from is None
    assert json.loads(following.info_json)["source"] == "acquisition"
    assert not np.array_equal(following.theta, trial.theta)


def test_a_late_tell_after_the_theta_was_asked_again_keeps_both(studies, clock):
    trial = studies.ask("p", lease_seconds=10.0)
    clock.advance(11.0)
    again = studies.ask("p", lease_seconds=60.0)
    assert again.requeued_from == trial.id
    value, trajectory = episode(trial.theta)
    assert studies.tell("p", trial.id, value, trajectory, secret=secret_of(trial))[0].state == "complete"
    assert studies.trial("p", again.id).state == "running"
    assert list(studies.get("p").optimizer.running) == [again.id]
    value, trajectory = episode(again.theta, seed=1)
    assert studies.tell("p", again.id, value, trajectory, secret=secret_of(again))[0].state == "complete"
    assert studies.summary("p").n_complete == 2


def test_fail_abandons_the_trial_and_its_theta_is_asked_again(studies):
    trial = studies.ask("p", worker_id="w1")
    failed = studies.fail("p", trial.id, secret_of(trial), "operator stopped the robot")
    assert failed.state == "abandoned" and failed.lease_deadline is None
    stored = studies.store.trials("p")[0]
    assert stored.state == "abandoned"
    assert json.loads(stored.info_json)["end_reason"] == "operator stopped the robot"
    assert studies.fail("p", trial.id, secret_of(trial)).state == "abandoned"  # failing again is harmless
    again = studies.ask("p")
    assert again.requeued_from == trial.id and again.theta.tobytes() == trial.theta.tobytes()
    assert studies.store.trials("p")[0].requeued is True
    studies.tell("p", again.id, *episode(again.theta), secret=secret_of(again))
    with pytest.raises(Conflict, match="complete, not running"):
        studies.fail("p", again.id, secret_of(again))


def test_fail_worker_fails_only_that_workers_running_trials(studies):
    a = studies.ask("p", worker_id="w1")
    b = studies.ask("p", worker_id="w2")
    c = studies.ask("p", worker_id="w1")
    d = studies.ask("p", worker_id="w1")
    studies.tell("p", d.id, *episode(d.theta), secret=secret_of(d))
    held = studies.fail_worker("p", "w1")
    assert sorted(t.id for t in held) == [a.id, c.id]
    states = {t.id: t.state for t in studies.store.trials("p")}
    assert states == {a.id: "failed", b.id: "running", c.id: "failed", d.id: "complete"}
    assert {t.id: t.state for t in studies.trials("p")} == states
    assert studies.fail_worker("p", "w1") == []
    assert studies.fail_worker("p", "nobody") == []
    first, second = studies.ask("p"), studies.ask("p")
    assert (first.requeued_from, second.requeued_from) == (a.id, c.id)
    assert first.theta.tobytes() == a.theta.tobytes() and second.theta.tobytes() == c.theta.tobytes()


# ---------------------------------------------------------------------------------------------------------
# Rebuilding from the store.


def test_a_rebuilt_studies_has_the_same_state_and_goes_on(opened, clock):
    studies = opened()
    studies.create(SPEC)
    t0 = studies.ask("p", worker_id="w0", lease_seconds=100.0)
    studies.tell("p", t0.id, *episode(t0.theta, seed=0, steps=40), secret=secret_of(t0))
    t1 = studies.add_trial("p", [0.1, 0.2, 0.9, 0.4], worker_id="w1")
    studies.tell("p", t1.id, *episode(t1.theta, seed=1, steps=40), secret=secret_of(t1))
    t2 = studies.add_trial("p", [0.0, 0.1, 0.5, 0.2], worker_id="w2", lease_seconds=1000.0)
    t3 = studies.add_trial("p", [0.3, -0.3, 0.3, -0.3], worker_id="w3", lease_seconds=5.0)
    t4 = studies.add_trial("p", [-0.4, 0.4, -0.4, 0.4], worker_id="w4", lease_seconds=5.0)
    clock.advance(6.0)
    assert [t.id for t in studies.expire_leases()] == [t3.id, t4.id]
    t5 = studies.ask("p", worker_id="w5", lease_seconds=1000.0)
    assert t5.requeued_from == t3.id
    before = [fields(t) for t in studies.trials("p")]
    assert before == [fields(t) for t in studies.store.trials("p")]
    best = studies.best("p")
    studies.close()

    rebuilt = opened()
    assert rebuilt.names() == ["p"] and rebuilt.get("p").spec == SPEC
    assert [fields(t) for t in rebuilt.trials("p")] == before
    assert fields(rebuilt.best("p")) == fields(best)
    assert [t.id for t in rebuilt.trials("p", "running")] == [t2.id, t5.id]
    assert [t.id for t in rebuilt.trials("p", "failed")] == [t3.id, t4.id]
    optimizer = rebuilt.get("p").optimizer
    assert optimizer.n_complete == 2
    assert sorted(optimizer.running) == [t2.id, t5.id]
    stored = rebuilt.trajectory("p", t1.id)
    assert stored is not None and len(stored.rewards) == rebuilt.trial("p", t1.id).length

    # The failed trial whose theta was not handed out again is next; t3's was, so it is not.
    t6 = rebuilt.ask("p", worker_id="w6")
    assert t6.id == t5.id + 1
    assert t6.requeued_from == t4.id and t6.theta.tobytes() == t4.theta.tobytes()
    assert rebuilt.store.trials("p")[t4.id].requeued is True
    t7 = rebuilt.ask("p", worker_id="w7")
    assert t7.id == t6.id + 1 and t7.requeued_from is None
    assert json.loads(t7.info_json)["source"] == "acquisition"
    # The running trials of before the rebuild can still be told, and leases still run on the same clock.
    done, replayed = rebuilt.tell("p", t2.id, *episode(t2.theta, seed=2, steps=40), secret=secret_of(t2))
    assert done.state == "complete" and replayed is False
    clock.advance(1001.0)
    assert sorted(t.id for t in rebuilt.expire_leases()) == [t5.id, t6.id, t7.id]


def test_a_rebuilt_completed_trial_is_still_replayable(opened):
    studies = opened()
    studies.create(SPEC)
    trial = studies.ask("p")
    value, trajectory = episode(trial.theta)
    studies.tell("p", trial.id, value, trajectory, secret=secret_of(trial))
    studies.close()
    rebuilt = opened()
    assert rebuilt.tell("p", trial.id, value, trajectory, secret=secret_of(trial))[1] is True
    with pytest.raises(Conflict):
        rebuilt.tell("p", trial.id, value + 1.0, trajectory, secret=secret_of(trial))
    assert len(rebuilt.store.trajectories("p")) == 1


def test_a_rebuilt_studies_asks_an_abandoned_trials_theta_again(opened):
    """fail() abandons a trial and requeues its theta; a restart must not forget that requeue.

    In memory the abandoned theta is the next ask (test_fail_abandons_...); rebuilt from the store, it has
    to be too, since nothing may live only in memory (docs/design.md section 7).
    """
    studies = opened()
    studies.create(SPEC)
    trial = studies.ask("p")
    studies.fail("p", trial.id, secret_of(trial), "operator stopped the robot")
    studies.close()
    rebuilt = opened()
    again = rebuilt.ask("p")
    assert again.requeued_from == trial.id
    assert again.theta.tobytes() == trial.theta.tobytes()


# ---------------------------------------------------------------------------------------------------------
# Budget and user trials.


def test_max_trials_finishes_the_study(opened):
    studies = opened()
    studies.create(small_spec(max_trials=2))
    a, b = studies.ask("p"), studies.ask("p")
    with pytest.raises(StudyFinished, match="max_trials=2"):
        studies.ask("p")
    with pytest.raises(StudyFinished):
        studies.add_trial("p", [0.0, 0.0, 0.0, 0.0])
    assert issubclass(StudyFinished, Conflict)
    studies.tell("p", a.id, *episode(a.theta), secret=secret_of(a))
    studies.fail("p", b.id, secret_of(b))
    c = studies.ask("p")  # a failed trial frees its place in the budget
    assert c.requeued_from == b.id
    assert studies.summary("p").finished is False
    studies.tell("p", c.id, *episode(c.theta), secret=secret_of(c))
    assert studies.summary("p").finished is True
    n_stored = len(studies.store.trials("p"))
    with pytest.raises(StudyFinished):
        studies.ask("p")
    assert len(studies.store.trials("p")) == n_stored
    studies.close()
    with pytest.raises(StudyFinished):
        opened().ask("p")


@pytest.mark.parametrize(
    ("theta", "reason"),
    [
        ([0.0, 0.0, 0.0], "3 values"),
        ([0.0] * 5, "5 values"),
        ([], "0 values"),
        ([[0.0, 0.0], [0.0, 0.0]], "parameters"),
        ([0.0, 0.0, 1.0001, 0.0], r"\[-1, 1\]"),
        ([-1.5, 0.0, 0.0, 0.0], r"\[-1, 1\]"),
        ([0.0, float("nan"), 0.0, 0.0], "finite"),
        ([0.0, 0.0, float("inf"), 0.0], "finite"),
    ],
)
def test_add_trial_rejects_a_bad_theta_and_changes_nothing(studies, theta, reason):
    with pytest.raises(InvalidRequest, match=reason):
        studies.add_trial("p", theta)
    assert studies.store.trials("p") == [] and studies.trials("p") == []
    assert studies.get("p").optimizer.running == {}


def test_add_trial_creates_a_running_trial_told_like_any_other(studies, clock):
    trial = studies.add_trial("p", [1.0, -1.0, 0.5, 0.0], worker_id="me", lease_seconds=30.0)
    assert trial.state == "running" and trial.worker_id == "me" and trial.lease_deadline == clock.now + 30.0
    assert trial.theta.tolist() == [1.0, -1.0, 0.5, 0.0]
    assert json.loads(trial.info_json)["source"] == "user"
    assert [fields(t) for t in studies.store.trials("p")] == [fields(trial)]
    assert list(studies.get("p").optimizer.running) == [trial.id]
    value, trajectory = episode(trial.theta)
    done, _ = studies.tell("p", trial.id, value, trajectory, secret=secret_of(trial))
    assert done.state == "complete" and studies.best("p").id == trial.id
    assert studies.ask("p").id == trial.id + 1


def test_the_ask_after_a_tell_takes_the_suggestion_computed_ahead_and_it_equals_a_cold_ask(tmp_path):
    """Prefetching changes when the work is done, never the theta: a server that computes the next
    suggestion after each tell hands out exactly the thetas of one that computes them at each ask."""
    ahead = Studies(open_store(f"sqlite:///{tmp_path / 'ahead.db'}"), prefetch=True)
    cold = Studies(open_store(f"sqlite:///{tmp_path / 'cold.db'}"), prefetch=False)
    for studies in (ahead, cold):
        studies.create(SPEC)
    for k in range(4):
        a, c = ahead.ask("p"), cold.ask("p")
        np.testing.assert_array_equal(a.theta, c.theta, err_msg=f"ask {k} differs with prefetching")
        if k >= 2:
            assert json.loads(a.info_json)["prefetched"], f"ask {k} did not use the suggestion computed ahead"
        assert not json.loads(c.info_json)["prefetched"]
        ret, trajectory = episode(a.theta, seed=k)
        ahead.tell("p", a.id, ret, trajectory, secret=secret_of(a))
        cold.tell("p", c.id, ret, trajectory, secret=secret_of(c))
        # A suggestion computed ahead that has not started when the ask comes is dropped (the ask computes
        # it itself): wait for the prefetch thread to have taken it, which on a loaded machine can be late.
        prefetch = ahead.get("p").prefetch
        deadline = time.monotonic() + 10
        while prefetch is not None and not (prefetch[2].running() or prefetch[2].done()):
            assert time.monotonic() < deadline, "the prefetch never started"
            time.sleep(0.001)
    ahead.close()
    cold.close()


def test_a_suggestion_computed_ahead_is_not_used_once_the_state_has_changed(tmp_path):
    studies = Studies(open_store(f"sqlite:///{tmp_path / 's.db'}"), prefetch=True)
    studies.create(SPEC)
    for k in range(2):
        trial = studies.ask("p")
        studies.tell("p", trial.id, *episode(trial.theta, seed=k), secret=secret_of(trial))
    extra = studies.add_trial("p", [0.1, 0.2, 0.3, 0.4])  # a new running trial after the tell
    trial = studies.ask("p")
    assert not json.loads(trial.info_json)["prefetched"], "a stale suggestion ignored the new running trial"
    assert np.abs(trial.theta - extra.theta).max() > 1e-9
    studies.close()

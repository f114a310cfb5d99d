"""Studies under hostile or unlucky clients: trial secrets, repeated asks (request ids), leases that a tell on
its way outlives, the server's limits, and a suggestion computed ahead that gives way to other studies' asks.

All on a real SQLite store, with the real optimizer (cart-pole preset, small budgets)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from mboa.service.auth import Forbidden
from mboa.service.store import open_store
from mboa.service.studies import InvalidRequest, Limits, Overloaded, Studies, max_tell_bytes
from mboa.sims.cartpole import preset
from tests.conftest import secret_of
from tests.test_studies import FakeClock, episode, small_spec, store_snapshot


@pytest.fixture
def made(tmp_path):
    """make(**options) -> a Studies on the test's SQLite file; all are closed at the end."""
    opened: list[Studies] = []

    def make(**options) -> Studies:
        studies = Studies(open_store(f"sqlite:///{tmp_path / 'studies.db'}"), **options)
        opened.append(studies)
        return studies

    yield make
    for studies in opened:
        studies.close()


def complete(studies: Studies, n: int, name: str = "p") -> None:
    for k in range(n):
        trial = studies.ask(name, worker_id=f"c{k}")
        studies.tell(name, trial.id, *episode(trial.theta, seed=k), secret=secret_of(trial))


# ---------------------------------------------------------------------------------------------------------
# Trial secrets


def test_every_trial_has_its_own_random_secret(made):
    studies = made()
    studies.create(small_spec())
    secrets = [secret_of(studies.ask("p", worker_id=f"w{k}")) for k in range(5)]
    secrets.append(secret_of(studies.add_trial("p", [0.1, 0.2, 0.3, 0.4])))
    assert len(set(secrets)) == 6 and all(len(s) >= 40 for s in secrets)


@pytest.mark.parametrize("secret", [None, "", "not-the-secret"])
def test_a_forged_tell_heartbeat_or_fail_is_refused_and_changes_nothing(made, secret):
    clock = FakeClock()
    studies = made(clock=clock)
    studies.create(small_spec())
    trial = studies.ask("p", worker_id="owner")
    before = store_snapshot(studies.store)
    with pytest.raises(Forbidden, match="secret"):
        studies.tell("p", trial.id, 1e12, episode(trial.theta)[1], secret=secret)
    with pytest.raises(Forbidden):
        studies.heartbeat("p", trial.id, secret)
    with pytest.raises(Forbidden):
        studies.fail("p", trial.id, secret, "forged")
    assert store_snapshot(studies.store) == before
    assert studies.best("p") is None
    # The owner's tell is taken afterwards, as if nothing had happened.
    done, replayed = studies.tell("p", trial.id, *episode(trial.theta), secret=secret_of(trial))
    assert done.state == "complete" and not replayed
    with pytest.raises(Forbidden):  # and a replay needs the secret too
        studies.tell("p", trial.id, *episode(trial.theta), secret="not-the-secret")


def test_secrets_survive_a_restart(made):
    first = made()
    first.create(small_spec())
    trial = first.ask("p")
    first.close()
    rebuilt = made()
    with pytest.raises(Forbidden):
        rebuilt.tell("p", trial.id, *episode(trial.theta), secret="wrong")
    assert rebuilt.tell("p", trial.id, *episode(trial.theta), secret=secret_of(trial))[0].state == "complete"


# ---------------------------------------------------------------------------------------------------------
# Request ids: a repeated ask returns the same trial


def test_a_repeated_ask_with_the_same_request_id_returns_the_same_trial(made):
    studies = made()
    studies.create(small_spec())
    complete(studies, 2)
    first = studies.ask("p", worker_id="w", request_id="a" * 32)
    again = studies.ask("p", worker_id="w", request_id="a" * 32)
    assert again.id == first.id and secret_of(again) == secret_of(first)
    assert np.array_equal(again.theta, first.theta)
    other = studies.ask("p", worker_id="w", request_id="b" * 32)
    assert other.id == first.id + 1
    assert len(studies.store.trials("p")) == 4


def test_a_repeated_ask_while_the_first_is_computing_gets_the_first_ones_trial(made):
    studies = made(ask_threads=1, prefetch=False)
    studies.create(small_spec())
    complete(studies, 2)
    gate = threading.Event()
    studies.get("p").optimizer.checkpoint = gate.wait  # the ask's snapshot stops at its first checkpoint
    first = studies.ask_future("p", request_id="c" * 32)
    while not studies.get("p").computing:
        time.sleep(0.001)
    again = studies.ask_future("p", request_id="c" * 32)
    assert again is first and not first.done()
    gate.set()
    assert first.result().id == 2 and len(studies.store.trials("p")) == 3


def test_request_ids_are_remembered_across_a_restart(made):
    first = made()
    first.create(small_spec())
    trial = first.ask("p", request_id="d" * 32)
    first.close()
    rebuilt = made()
    again = rebuilt.ask("p", request_id="d" * 32)
    assert again.id == trial.id and secret_of(again) == secret_of(trial)
    assert len(rebuilt.store.trials("p")) == 1


def test_an_ask_that_failed_can_be_asked_again_with_its_request_id(made):
    studies = made()
    studies.create(small_spec(max_trials=1))
    complete(studies, 1)
    for _ in range(2):  # refused both times: the refusal is not remembered as the id's answer
        with pytest.raises(Exception, match="max_trials"):
            studies.ask("p", request_id="e" * 32)
    assert studies.get("p").asking == {}


# ---------------------------------------------------------------------------------------------------------
# Leases


def test_a_lease_does_not_expire_under_a_tell_that_has_arrived(made):
    clock = FakeClock()
    studies = made(clock=clock)
    studies.create(small_spec())
    trial = studies.ask("p", lease_seconds=2.0)
    with studies.arrival("p", trial.id):  # the tell's body is being parsed, say
        clock.advance(10.0)
        assert studies.expire_leases() == []
        done, _ = studies.tell("p", trial.id, *episode(trial.theta), secret=secret_of(trial))
    assert done.state == "complete"
    assert studies.get("p").optimizer.requeued == []  # its theta is not asked again


def test_a_heartbeat_extends_the_lease_from_its_arrival(made):
    clock = FakeClock()
    studies = made(clock=clock)
    studies.create(small_spec())
    trial = studies.ask("p", lease_seconds=5.0)
    arrived = clock()
    clock.advance(7.0)  # it waited (for the lock, say) past the deadline it arrived before
    beaten = studies.heartbeat("p", trial.id, secret_of(trial), arrived=arrived)
    assert beaten.state == "running" and beaten.lease_deadline == arrived + 5.0


def test_without_an_arrival_the_lease_expires_as_before(made):
    clock = FakeClock()
    studies = made(clock=clock)
    studies.create(small_spec())
    trial = studies.ask("p", lease_seconds=2.0)
    clock.advance(2.5)
    assert [t.id for t in studies.expire_leases()] == [trial.id]


def test_leases_under_the_minimum_are_refused(made):
    studies = made()
    studies.create(small_spec())
    with pytest.raises(InvalidRequest, match="at least 2.0 s"):
        studies.ask("p", lease_seconds=1.0)
    with pytest.raises(InvalidRequest, match="at least 2.0 s"):
        studies.add_trial("p", [0.0, 0.0, 0.0, 0.0], lease_seconds=0.5)
    assert studies.store.trials("p") == []


# ---------------------------------------------------------------------------------------------------------
# Limits


def test_a_study_over_the_rollout_limits_is_refused_at_creation_with_the_limit(made):
    studies = made()
    heavy = preset(name="heavy", model={**preset().model.model_dump(), "rollouts": 400})
    with pytest.raises(InvalidRequest, match="allows at most 25000000"):
        studies.create(heavy)
    huge = preset(name="huge", model={**preset().model.model_dump(), "rollouts": 10_000, "horizon": 100_000})
    with pytest.raises(InvalidRequest, match="model steps per ask"):
        studies.create(huge)
    wide = preset(
        name="wide", model={**preset().model.model_dump(), "rollouts": 2000}, acquisition={"budget": 1}
    )
    with pytest.raises(InvalidRequest, match="MiB of rollouts"):
        made(limits=Limits(max_rollout_bytes=8 * 2**20)).create(wide)
    assert studies.names() == [] and studies.store.studies() == []


def test_the_number_of_studies_is_capped(made):
    studies = made(limits=Limits(max_studies=2))
    studies.create(small_spec("a"))
    studies.create(small_spec("b"))
    with pytest.raises(InvalidRequest, match="max_studies"):
        studies.create(small_spec("c"))
    studies.create(small_spec("a"))  # the same spec again is still fine


def test_running_trials_are_capped_per_study_with_a_retry_after(made):
    studies = made(limits=Limits(max_running_trials=2))
    studies.create(small_spec())
    held = [studies.ask("p", worker_id=f"w{k}") for k in range(2)]
    with pytest.raises(Overloaded, match="max_running_trials") as refused:
        studies.ask("p")
    assert refused.value.retry_after >= 1
    with pytest.raises(Overloaded):
        studies.add_trial("p", [0.0, 0.0, 0.0, 0.0])
    studies.tell("p", held[0].id, *episode(held[0].theta), secret=secret_of(held[0]))
    assert studies.ask("p").state == "running"


def test_asks_queued_over_the_limit_are_refused_at_once(made):
    studies = made(limits=Limits(max_queued_asks=3), ask_threads=1, prefetch=False)
    studies.create(small_spec())
    complete(studies, 2)
    gate = threading.Event()
    studies.get("p").optimizer.checkpoint = gate.wait
    computing = studies.ask_future("p")  # taken off the queue and computing
    while not studies.get("p").computing:
        time.sleep(0.001)
    queued = [studies.ask_future("p") for _ in range(3)]
    with pytest.raises(Overloaded, match="max_queued_asks"):
        studies.ask_future("p")
    gate.set()
    assert len({f.result().id for f in [computing, *queued]}) == 4


def test_the_tell_size_bound_follows_the_spec():
    cartpole = preset()
    bound = max_tell_bytes(cartpole)
    assert 200_000 < bound < 1_000_000  # 1000 steps of 4 states, 1 action and 1 reward
    boa = preset(algorithm="boa", model=None, max_episode_steps=10)
    assert max_tell_bytes(boa) < 70_000
    assert max_tell_bytes(preset(algorithm="boa", model=None)) > bound


def test_a_tell_of_more_steps_than_the_study_has_is_refused_before_it_is_read(made):
    studies = made()
    studies.create(preset(name="b", algorithm="boa", model=None, max_episode_steps=10))
    studies.check_tell_steps("b", 10)
    with pytest.raises(InvalidRequest, match="max_episode_steps is 10"):
        studies.check_tell_steps("b", 11)


# ---------------------------------------------------------------------------------------------------------
# A suggestion computed ahead gives way to other studies' asks


def test_a_prefetch_pauses_while_another_studys_ask_computes(made):
    studies = made(ask_threads=2)
    studies.create(small_spec("a"))
    studies.create(small_spec("b"))
    complete(studies, 2, "a")
    complete(studies, 2, "b")
    gate = threading.Event()
    studies.get("b").optimizer.checkpoint = gate.wait  # b's next ask computes until the gate opens
    b_ask = studies.ask_future("b")
    while not studies._compute._asks_computing.value:
        time.sleep(0.001)
    last = studies.ask("a")  # a's tell below starts a's prefetch while b's ask computes
    studies.tell("a", last.id, *episode(last.theta, seed=9), secret=secret_of(last))
    prefetch = studies.get("a").prefetch[2]
    time.sleep(0.5)
    assert not prefetch.done(), "the prefetch of a computed while b's ask did"
    gate.set()
    b_ask.result()
    prefetch.result(timeout=60)
    assert studies.ask("a").id == last.id + 1


def test_an_ask_that_waits_for_its_own_prefetch_lets_it_run(made):
    """The prefetch is promoted by the ask that takes it: it no longer pauses for other asks (the ask that
    waits for it is one), so the ask does not wait forever."""
    studies = made(ask_threads=2)
    studies.create(small_spec())
    complete(studies, 3)
    with ThreadPoolExecutor(4) as pool:
        trials = list(pool.map(lambda k: studies.ask("p", worker_id=f"w{k}"), range(4)))
    assert sorted(t.id for t in trials) == [3, 4, 5, 6]


def test_studies_take_turns_on_the_ask_threads(made):
    """A study whose asks keep coming serves one batch, then goes to the back of the ask threads' queue: an
    ask of another study that arrived meanwhile is answered before the busy study's next batch."""
    studies = made(ask_threads=1, prefetch=False)
    for name in ("a", "b"):
        studies.create(small_spec(name))
        complete(studies, 2, name)
    gate = threading.Event()
    studies.get("a").optimizer.checkpoint = gate.wait
    first = studies.ask_future("a")
    while not studies.get("a").computing:
        time.sleep(0.001)
    order: list[str] = []
    second = studies.ask_future("a")  # a's next batch
    other = studies.ask_future("b")
    second.add_done_callback(lambda _: order.append("a"))
    other.add_done_callback(lambda _: order.append("b"))
    gate.set()
    first.result(), second.result(), other.result()
    assert order == ["b", "a"]

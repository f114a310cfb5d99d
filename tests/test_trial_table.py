"""What a server holds per trial: the open trials whole, the complete ones in the store (TrialTable), request
ids as digests (RequestIndex), the optimizer's data as columns (Observations). Checked against plain
oracles (a dict, the store's own rows, arrays built from the told values) on real SQLite files, and the
memory an open study holds per complete trial measured with tracemalloc."""

from __future__ import annotations

import gc
import json
import pickle
import secrets
import tracemalloc

import numpy as np
import pytest

import mboa.service.trial_table as trial_table
from mboa.service.optimizer import Optimizer
from mboa.service.optimizer.observations import Observations
from mboa.service.store import open_store
from mboa.service.studies import Studies, trial_view
from mboa.service.trial_table import RequestIndex
from mboa.sims.cartpole import preset
from tests.conftest import secret_of
from tests.test_studies import FakeClock, episode, small_spec


@pytest.fixture
def studies(tmp_path):
    made = Studies(open_store(f"sqlite:///{tmp_path / 't.db'}"), prefetch=False, clock=FakeClock())
    yield made
    made.close()


def run(studies: Studies, name: str, n: int, prefix: str = "r") -> list:
    told = []
    for k in range(n):
        trial = studies.ask(name, worker_id=f"w{k % 3}", request_id=f"{prefix}-{k:05d}")
        ret, trajectory = episode(trial.theta, seed=k)
        told.append(studies.tell(name, trial.id, ret, trajectory, secret=secret_of(trial))[0])
    return told


def views(trials) -> list[dict]:
    return [trial_view(t).model_dump() for t in trials]


# -- TrialTable ---------------------------------------------------------------------------------------------
def test_an_open_study_holds_only_its_open_trials_and_answers_from_the_store(studies):
    studies.create(small_spec())
    told = run(studies, "p", 6)
    lost = studies.ask("p", worker_id="gone", request_id="lost")
    studies.fail("p", lost.id, secret_of(lost), "robot fell over")
    running = studies.ask("p", worker_id="w", request_id="running")  # the failed theta, asked again
    state = studies.get("p")
    assert sorted(t.id for t in state.table.open_trials()) == [lost.id, running.id]
    stored = studies.store.trials("p")
    assert views(studies.trials("p")) == views(stored)  # every read equals the store's rows
    assert views(studies.trials("p", "complete")) == views(t for t in stored if t.state == "complete")
    assert [views([studies.trial("p", t.id)]) for t in stored] == [views([t]) for t in stored]
    summary = studies.summary("p")
    assert (summary.n_trials, summary.n_complete, summary.n_running) == (8, 6, 1)
    best = max(told, key=lambda t: t.value)
    assert studies.best("p").id == best.id and summary.best_return == best.value
    # A replayed tell of a complete trial (read back from the store) is a replay; a repeated ask gets its trial.
    again, replayed = studies.tell(
        "p", told[2].id, *episode(told[2].theta, seed=2), secret=secret_of(told[2])
    )
    assert replayed and views([again]) == views([told[2]])
    assert studies.ask("p", request_id="r-00003").id == told[3].id
    assert studies.ask("p", request_id="lost").id == lost.id
    assert studies.summary("p").n_trials == 8  # neither made a trial


def test_the_table_after_a_restart_equals_the_one_before(tmp_path):
    url = f"sqlite:///{tmp_path / 'restart.db'}"
    first = Studies(open_store(url), prefetch=False)
    first.create(small_spec())
    run(first, "p", 5)
    open_trial = first.ask("p", request_id="open")
    expected = (first.summary("p"), views(first.trials("p")), first.best("p").id)
    first.close()
    second = Studies(open_store(url), prefetch=False)
    try:
        table = second.get("p").table
        assert [t.id for t in table.open_trials()] == [open_trial.id] and table.next_id == 6
        assert (second.summary("p"), views(second.trials("p")), second.best("p").id) == expected
        assert second.ask("p", request_id="r-00001").id == 1 and second.ask("p").id == 6
    finally:
        second.close()


def test_putting_a_complete_trial_twice_is_refused(studies):
    studies.create(small_spec())
    (done,) = run(studies, "p", 1)
    with pytest.raises(ValueError, match="already complete"):
        studies.get("p").table.put(done)


def test_best_is_the_highest_return_and_the_lowest_id_on_a_tie(studies):
    studies.create(small_spec())
    trials = [studies.add_trial("p", [0.1 * k, 0.0, 0.0, 0.0]) for k in range(3)]
    for trial in reversed(trials):  # completed last first: the tie goes to the lowest id all the same
        ret, trajectory = episode(trials[0].theta, seed=0)  # the same episode, the same return
        studies.tell("p", trial.id, ret, trajectory, secret=secret_of(trial))
    assert studies.best("p").id == trials[0].id


# -- RequestIndex -------------------------------------------------------------------------------------------
def test_the_request_index_answers_as_a_dict_across_merges():
    rng = np.random.default_rng(0)
    oracle: dict[str, int] = {}
    index = RequestIndex(merge_every=64)
    for trial_id in range(3000):
        request_id = secrets.token_hex(int(rng.integers(1, 20)))
        oracle.setdefault(request_id, trial_id)
        if oracle[request_id] == trial_id:
            index.add(request_id, trial_id)
        if trial_id % 250 == 0:  # asked while it fills
            assert all(index.candidate(r) == t for r, t in oracle.items())
    assert len(index) == len(oracle)
    assert all(index.candidate(r) == t for r, t in oracle.items())
    assert all(index.candidate(secrets.token_hex(24)) is None for _ in range(200))


def test_request_ids_of_one_digest_are_told_apart(studies, monkeypatch):
    """With every digest the same, a new request id's candidate is another's trial: the study compares the
    trial's own request id, makes a new trial, and keeps the new id whole."""
    monkeypatch.setattr(trial_table, "request_digest", lambda request_id: 7)
    studies.create(small_spec())
    told = run(studies, "p", 4, prefix="same-digest")
    assert studies.get("p").requests.candidate("never-asked") == told[0].id  # the digest's first id
    fresh = studies.ask("p", request_id="never-asked")
    assert fresh.id == 4  # a new trial, not told[0]
    assert [studies.ask("p", request_id=f"same-digest-{k:05d}").id for k in range(4)] == [t.id for t in told]
    assert studies.ask("p", request_id="never-asked").id == 4


# -- Observations -------------------------------------------------------------------------------------------
def test_observations_are_the_told_data_and_a_snapshot_never_sees_later_ones():
    rng = np.random.default_rng(1)
    thetas, values = rng.uniform(-1, 1, (40, 3)), rng.normal(size=40)
    observations = Observations(3)
    for k in range(20):
        observations.append(thetas[k], values[k], None)
    snapshot = observations.snapshot()
    for k in range(20, 40):  # the owner grows past the snapshot, through a reallocation
        observations.append(thetas[k], values[k], None)
    np.testing.assert_array_equal(observations.thetas, thetas)
    np.testing.assert_array_equal(observations.values, values)
    np.testing.assert_array_equal(snapshot.thetas, thetas[:20])
    snapshot.append(np.zeros(3), 99.0, None)  # a snapshot's own append copies the shared arrays first
    np.testing.assert_array_equal(observations.thetas, thetas)
    np.testing.assert_array_equal(snapshot.values, [*values[:20], 99.0])
    with pytest.raises(ValueError, match="read-only"):
        observations.thetas[0, 0] = 5.0
    part = observations.since(30)
    np.testing.assert_array_equal(part.values, values[30:])
    rebuilt = observations.since(0).since(0)
    rebuilt.extend(Observations(3))
    np.testing.assert_array_equal(rebuilt.thetas, thetas)
    sent = pickle.loads(pickle.dumps(observations))  # the rows reserved and not written are not sent
    assert len(sent._values) == 40 and len(observations._values) > 40
    np.testing.assert_array_equal(sent.thetas, thetas)


def test_a_replica_from_states_equals_the_optimizer_it_follows():
    spec = small_spec()
    optimizer, replica = Optimizer(spec), Optimizer(spec)
    for k in range(6):
        suggestion = optimizer.ask()
        ret, trajectory = episode(suggestion.theta, seed=k)
        optimizer.tell(suggestion.key, ret, trajectory)
        if k % 2:
            replica.load_state(pickle.loads(pickle.dumps(optimizer.state_since(replica.n_complete))))
    assert replica.n_complete == optimizer.n_complete == 6
    np.testing.assert_array_equal(replica._observations.thetas, optimizer._observations.thetas)
    np.testing.assert_array_equal(replica._observations.values, optimizer._observations.values)
    assert [len(e.rewards) for e in replica._observations.episodes] == [
        len(e.rewards) for e in optimizer._observations.episodes
    ]
    np.testing.assert_array_equal(replica.ask(6).theta, optimizer.ask(6).theta)


# -- memory -------------------------------------------------------------------------------------------------
def test_an_open_study_holds_about_its_data_per_complete_trial(studies):
    """Open BOA studies of 4 parameters (every ask a random theta, every tell a 25-step episode and a
    request id; not retired): after 3000 complete trials they hold under 150 bytes each, where a trial
    record with its info, a request id in a dict and an observation object took about 1.5 kB."""
    spec = preset(name="b", algorithm="boa", model=None, initial_design={"n_random": 1000}, max_trials=1000)
    ret, trajectory = episode(np.zeros(4), seed=0)

    def complete(name: str, n: int) -> None:
        studies.create(spec.model_copy(update={"name": name}))
        for k in range(n):
            trial = studies.ask(name, request_id=f"{name}-{k:032x}")
            studies.tell(name, trial.id, ret, trajectory, secret=json.loads(trial.info_json)["secret"])

    complete("warm", 100)  # the first asks' one-off allocations
    gc.collect()
    tracemalloc.start()
    try:
        start = tracemalloc.get_traced_memory()[0]
        for k in range(3):
            complete(f"b{k}", 1000)
        gc.collect()
        held = tracemalloc.get_traced_memory()[0] - start
    finally:
        tracemalloc.stop()
    assert [studies.summary(f"b{k}").n_complete for k in range(3)] == [1000] * 3
    assert not any(studies.get(f"b{k}").retired for k in range(3))
    assert 0 < held < 3000 * 150, f"{held / 3000:.0f} bytes per complete trial"

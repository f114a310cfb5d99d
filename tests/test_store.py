"""Storage (service/store, docs/design.md section 7), SQLite and PostgreSQL alike: durability, blobs, atomic
writes, reopening. The PostgreSQL cases run on a fresh database each (tests/stores.py)."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mboa.service.store import SQLiteStore, StoredTrajectory, StudyExists, TrialRecord, open_store
from tests.stores import KINDS, integrity_error, query, store_url

ROOT = Path(__file__).resolve().parents[1]
SPEC_JSON = '{"name": "pole", "algorithm": "mboa"}'


def awkward_floats(rng: np.random.Generator, shape) -> np.ndarray:
    """Random float64 values with a few that text formats tend to lose: -0.0, subnormals, 0.1 + 0.2."""
    values = rng.normal(size=shape) * 10.0 ** rng.integers(-300, 300, size=shape)
    flat = values.reshape(-1)
    specials = [-0.0, 5e-324, 0.1 + 0.2, np.nextafter(1.0, 2.0), -1.7976931348623157e308]
    flat[: min(len(specials), flat.size)] = specials[: flat.size]
    return values


def make_trial(study: str, trial_id: int, n_params: int = 4, seed: int = 0, **fields) -> TrialRecord:
    rng = np.random.default_rng([seed, trial_id])
    record = TrialRecord(
        study=study,
        id=trial_id,
        theta=rng.uniform(-1.0, 1.0, n_params),
        state="running",
        created_at=1000.0 + trial_id,
        worker_id=f"worker-{trial_id}",
        lease_deadline=1060.0 + trial_id,
        info_json='{"source": "initial", "beta": null, "lease_seconds": 60.0}',
    )
    for name, value in fields.items():
        setattr(record, name, value)
    return record


def make_trajectory(
    T: int = 7, S: int = 4, A: int = 1, seed: int = 0, terminated: bool = True
) -> StoredTrajectory:
    rng = np.random.default_rng(seed)
    return StoredTrajectory(
        awkward_floats(rng, (T + 1, S)), awkward_floats(rng, (T, A)), awkward_floats(rng, (T,)), terminated
    )


def completed(trial: TrialRecord, value: float, trajectory: StoredTrajectory | None) -> TrialRecord:
    done = TrialRecord(**trial.__dict__)
    done.state, done.value, done.completed_at, done.lease_deadline = (
        "complete",
        value,
        trial.created_at + 5,
        None,
    )
    done.length = None if trajectory is None else len(trajectory.rewards)
    done.terminated = None if trajectory is None else trajectory.terminated
    done.content_hash = f"hash-{trial.id}-{value}"
    done.info_json = '{"source": "acquisition", "beta": 0.5, "note": "caf\\u00e9"}'
    return done


def record_fields(record: TrialRecord) -> dict:
    fields = dict(record.__dict__)
    theta = fields.pop("theta")
    fields["theta_bytes"] = np.ascontiguousarray(theta, dtype="<f8").tobytes()
    fields["theta_dtype"] = np.asarray(theta).dtype
    return fields


def assert_same_trajectory(got: StoredTrajectory, want: StoredTrajectory) -> None:
    for name in ("states", "actions", "rewards"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == np.float64, name
        assert a.shape == b.shape, name
        assert a.tobytes() == np.ascontiguousarray(b, dtype=np.float64).tobytes(), f"{name} is not bit-exact"
    assert got.terminated is want.terminated


@pytest.fixture
def db_path(tmp_path) -> Path:
    return tmp_path / "nested" / "dir" / "x.db"


@pytest.fixture
def sqlite_url(db_path) -> str:
    return f"sqlite:///{db_path}"


@pytest.fixture(params=KINDS)
def url(request, tmp_path):
    """A store URL of each kind, nothing stored yet."""
    with store_url(request.param, tmp_path) as url:
        yield url


@pytest.fixture
def store(url):
    opened = open_store(url)
    yield opened
    opened.close()


# ---------------------------------------------------------------------------------------------------------
# Opening.


def test_open_store_creates_the_file_and_its_directories(sqlite_url, db_path):
    assert not db_path.exists()
    store = open_store(sqlite_url)
    try:
        assert isinstance(store, SQLiteStore)
        assert db_path.is_file()
        assert store.studies() == []
    finally:
        store.close()


def test_wal_journal_and_full_synchronous_are_set(sqlite_url, db_path):
    store = open_store(sqlite_url)
    connection = store._db
    assert connection.execute("PRAGMA journal_mode").fetchone()[0].lower() == "wal"
    assert connection.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert connection.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    with sqlite3.connect(db_path) as other:  # WAL is a property of the database file
        assert other.execute("PRAGMA journal_mode").fetchone()[0].lower() == "wal"
    store.close()


def test_a_memory_store_works():
    store = open_store("sqlite:///:memory:")
    try:
        store.create_study("pole", SPEC_JSON, 1.0)
        assert [s.name for s in store.studies()] == ["pole"]
    finally:
        store.close()


@pytest.mark.parametrize(
    "bad", ["mysql://host/db", "sqlite://x.db", "x.db", "", "file:///tmp/x.db", "SQLITE:///x.db"]
)
def test_an_unknown_url_scheme_is_a_clear_value_error(bad):
    with pytest.raises(ValueError) as info:
        open_store(bad)
    message = str(info.value)
    assert "unknown storage URL" in message
    assert repr(bad) in message
    assert "sqlite:///" in message
    assert "postgresql://" in message


@pytest.mark.parametrize("scheme", ["postgresql", "postgres"])
def test_both_postgresql_schemes_open_a_postgres_store(scheme, tmp_path):
    from mboa.service.store.postgres import PostgresStore

    with store_url("postgresql", tmp_path) as url:
        store = open_store(scheme + url[url.index(":") :])
        try:
            assert isinstance(store, PostgresStore)
            assert store.studies() == []
            store.create_study("pole", SPEC_JSON, 1.0)
        finally:
            store.close()
        assert query(url, "SELECT name FROM studies") == [("pole",)]


def test_an_unreachable_postgresql_server_is_an_error_naming_it_without_its_password():
    import psycopg

    from mboa.service.store.postgres import PostgresStore

    with pytest.raises(psycopg.OperationalError) as info:
        PostgresStore("postgresql://someone:secret@127.0.0.1:1/nothing", connect_timeout=2)
    assert "postgresql://someone:***@127.0.0.1:1/nothing" in str(info.value)
    assert "secret" not in str(info.value)


# ---------------------------------------------------------------------------------------------------------
# Writing and reading back.


def test_everything_written_is_read_back_equal_after_reopening(url):
    store = open_store(url)
    store.create_study("pole", SPEC_JSON, 123.25)
    store.create_study("other", '{"name": "other"}', 124.5)
    running = make_trial("pole", 0)
    trajectory_1 = make_trajectory(T=9, seed=1, terminated=True)
    trajectory_2 = make_trajectory(T=1000, S=4, A=2, seed=2, terminated=False)
    one = completed(make_trial("pole", 1), 21484.30879607884, trajectory_1)
    two = completed(make_trial("pole", 2), -17.125, trajectory_2)
    failed = make_trial(
        "pole", 3, state="failed", lease_deadline=None, info_json='{"end_reason": "lease expired"}'
    )
    requeued = make_trial("pole", 4, requeued_from=3)
    requeued.theta = failed.theta.copy()
    boa_trial = completed(make_trial("other", 0, n_params=7), 3.5, None)
    for trial in (running, make_trial("pole", 1), make_trial("pole", 2), failed):
        store.insert_trial(trial)
    store.complete_trial(one, trajectory_1)
    store.complete_trial(two, trajectory_2)
    failed.requeued = True
    store.insert_trial(requeued, failed)
    store.insert_trial(make_trial("other", 0, n_params=7))
    store.complete_trial(boa_trial, None)
    store.close()

    again = open_store(url)
    try:
        assert [(s.name, s.spec_json, s.created_at) for s in again.studies()] == [
            ("pole", SPEC_JSON, 123.25),
            ("other", '{"name": "other"}', 124.5),
        ]
        got = again.trials("pole")
        assert [t.id for t in got] == [0, 1, 2, 3, 4]
        for read, written in zip(got, (running, one, two, failed, requeued), strict=True):
            assert record_fields(read) == record_fields(written)
        assert got[1].terminated is True and got[2].terminated is False and got[0].terminated is None
        assert got[3].requeued is True and got[4].requeued is False and got[4].requeued_from == 3
        assert [record_fields(t) for t in again.trials("other")] == [record_fields(boa_trial)]
        for written in (running, one, two, failed, requeued):  # one trial by its id: the same record
            assert record_fields(again.trial("pole", written.id)) == record_fields(written)
        assert record_fields(again.trial("other", 0)) == record_fields(boa_trial)
        assert again.trial("pole", 5) is None and again.trial("nobody", 0) is None

        trajectories = again.trajectories("pole")
        assert sorted(trajectories) == [1, 2]
        assert_same_trajectory(trajectories[1], trajectory_1)
        assert_same_trajectory(trajectories[2], trajectory_2)
        assert_same_trajectory(again.trajectory("pole", 2), trajectory_2)
        assert again.trajectory("pole", 0) is None
        assert again.trajectory("other", 0) is None
        assert again.trajectories("other") == {}
        assert again.trials("nobody") == []
    finally:
        again.close()


def test_arrays_are_stored_as_float64_blobs(store, url):
    store.create_study("pole", SPEC_JSON, 1.0)
    trial = make_trial("pole", 0, n_params=6)
    trajectory = make_trajectory(T=11, S=4, A=2)
    store.insert_trial(trial)
    store.complete_trial(completed(trial, 1.0, trajectory), trajectory)
    sqlite = url.startswith("sqlite:")
    type_of, blob = ("typeof", "blob") if sqlite else ("pg_typeof", "bytea")
    cast = "" if sqlite else "::text"
    [row] = query(url, f"SELECT {type_of}(theta){cast}, length(theta), theta FROM trials")
    assert row[:2] == (blob, 8 * 6)
    assert bytes(row[2]) == trial.theta.astype("<f8").tobytes()
    [row] = query(
        url,
        f"SELECT {type_of}(states){cast}, length(states), {type_of}(actions){cast}, length(actions), "
        f"{type_of}(rewards){cast}, length(rewards), steps, state_size, action_size FROM trajectories",
    )
    assert row == (blob, 8 * 12 * 4, blob, 8 * 11 * 2, blob, 8 * 11, 11, 4, 2)
    [row] = query(url, "SELECT states, rewards FROM trajectories")
    assert bytes(row[0]) == trajectory.states.astype("<f8").tobytes()
    assert bytes(row[1]) == trajectory.rewards.astype("<f8").tobytes()


def test_a_duplicate_study_is_study_exists_and_keeps_the_first(store):
    store.create_study("pole", SPEC_JSON, 1.0)
    with pytest.raises(StudyExists):
        store.create_study("pole", '{"something": "else"}', 2.0)
    assert [(s.name, s.spec_json, s.created_at) for s in store.studies()] == [("pole", SPEC_JSON, 1.0)]
    store.create_study("pole-2", SPEC_JSON, 3.0)  # the store still writes after the failed insert
    assert [s.name for s in store.studies()] == ["pole", "pole-2"]


def test_a_trial_of_an_unknown_study_is_refused(store, url):
    with pytest.raises(integrity_error(url)):
        store.insert_trial(make_trial("nobody", 0))
    assert store.trials("nobody") == []


def test_update_trial_writes_every_mutable_field(store):
    store.create_study("pole", SPEC_JSON, 1.0)
    trial = make_trial("pole", 0)
    store.insert_trial(trial)
    trial.state, trial.worker_id, trial.lease_deadline = "failed", None, None
    trial.info_json = '{"end_reason": "worker w is gone"}'
    store.update_trial(trial)
    assert record_fields(store.trials("pole")[0]) == record_fields(trial)


def test_complete_trial_is_atomic(store, url):
    """A trajectory insert that fails rolls the trial's update back with it."""
    store.create_study("pole", SPEC_JSON, 1.0)
    trial = make_trial("pole", 0)
    store.insert_trial(trial)
    first_trajectory = make_trajectory(seed=1)
    first = completed(trial, 10.0, first_trajectory)
    store.complete_trial(first, first_trajectory)

    second_trajectory = make_trajectory(T=3, seed=2, terminated=False)
    second = completed(trial, 99.0, second_trajectory)
    second.content_hash, second.info_json = "another-hash", '{"second": true}'
    with pytest.raises(integrity_error(url)):
        store.complete_trial(second, second_trajectory)

    assert record_fields(store.trials("pole")[0]) == record_fields(first)
    assert_same_trajectory(store.trajectory("pole", 0), first_trajectory)
    assert query(url, "SELECT value, content_hash FROM trials") == [(10.0, first.content_hash)]
    assert query(url, "SELECT COUNT(*) FROM trajectories") == [(1,)]
    # No transaction was left open: the next write commits and is visible to another connection.
    store.create_study("after", SPEC_JSON, 2.0)
    assert query(url, "SELECT COUNT(*) FROM studies") == [(2,)]


def test_insert_trial_marks_the_requeued_parent_in_the_same_write(store, url):
    store.create_study("pole", SPEC_JSON, 1.0)
    parent = make_trial("pole", 0, state="failed", lease_deadline=None)
    store.insert_trial(parent)
    parent.requeued = True
    child = make_trial("pole", 1, requeued_from=0)
    child.theta = parent.theta.copy()
    store.insert_trial(child, parent)
    rows = store.trials("pole")
    assert rows[0].requeued is True and rows[1].requeued_from == 0
    assert rows[1].theta.tobytes() == rows[0].theta.tobytes()
    # A duplicate id fails as a whole: the parent's update in the same write is not applied either.
    parent.requeued = False
    with pytest.raises(integrity_error(url)):
        store.insert_trial(make_trial("pole", 1), parent)
    assert store.trials("pole")[0].requeued is True


CHILD = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    sys.path.insert(0, sys.argv[2])
    from tests.test_store import SPEC_JSON, completed, make_trajectory, make_trial
    from mboa.service.store import open_store

    store = open_store(sys.argv[1])
    store.create_study("pole", SPEC_JSON, 42.0)
    trial = make_trial("pole", 0)
    store.insert_trial(trial)
    trajectory = make_trajectory(T=50, seed=5, terminated=False)
    store.complete_trial(completed(trial, 1234.5, trajectory), trajectory)
    store.insert_trial(make_trial("pole", 1))
    print("done", flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_a_committed_write_survives_the_writer_being_killed(url):
    child = subprocess.run(
        [sys.executable, "-c", CHILD, url, str(ROOT)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert child.stdout.strip() == "done", child.stderr
    assert child.returncode == -signal.SIGKILL
    store = open_store(url)
    try:
        assert [(s.name, s.spec_json, s.created_at) for s in store.studies()] == [("pole", SPEC_JSON, 42.0)]
        trajectory = make_trajectory(T=50, seed=5, terminated=False)
        trials = store.trials("pole")
        assert [record_fields(t) for t in trials] == [
            record_fields(completed(make_trial("pole", 0), 1234.5, trajectory)),
            record_fields(make_trial("pole", 1)),
        ]
        assert_same_trajectory(store.trajectory("pole", 0), trajectory)
    finally:
        store.close()


# ---------------------------------------------------------------------------------------------------------
# Deleting a study.


def fill_study(store, name: str, n_trials: int, seed: int = 0) -> dict[int, StoredTrajectory]:
    """A study with ``n_trials`` trials, the even ones complete with a trajectory; returns the trajectories."""
    store.create_study(name, f'{{"name": "{name}"}}', 10.0 + seed)
    trajectories = {}
    for trial_id in range(n_trials):
        trial = make_trial(name, trial_id, seed=seed)
        store.insert_trial(trial)
        if trial_id % 2 == 0:
            trajectories[trial_id] = make_trajectory(T=5 + trial_id, seed=seed + trial_id)
            store.complete_trial(
                completed(trial, float(trial_id), trajectories[trial_id]), trajectories[trial_id]
            )
    return trajectories


def test_delete_study_removes_it_whole_and_leaves_the_others_untouched(url):
    store = open_store(url)
    fill_study(store, "pole", 5)
    kept_trajectories = fill_study(store, "other", 3, seed=7)
    kept_trials = [record_fields(t) for t in store.trials("other")]
    assert store.delete_study("pole") == 5
    assert [s.name for s in store.studies()] == ["other"]
    assert store.trials("pole") == [] and store.trajectories("pole") == {}
    assert query(url, "SELECT COUNT(*) FROM trials WHERE study='pole'") == [(0,)]
    assert query(url, "SELECT COUNT(*) FROM trajectories WHERE study='pole'") == [(0,)]
    assert store.delete_study("pole") is None, "deleting it again finds nothing"
    assert store.delete_study("nobody") is None
    # The name is free again: a different spec, trial ids from 0 (no row of the old study is in the way).
    store.create_study("pole", '{"name": "pole", "second": true}', 99.0)
    store.insert_trial(make_trial("pole", 0, n_params=2))
    store.close()

    again = open_store(url)  # a restart does not bring the old study back
    try:
        assert [(s.name, s.spec_json) for s in again.studies()] == [
            ("other", '{"name": "other"}'),
            ("pole", '{"name": "pole", "second": true}'),
        ]
        assert [len(t.theta) for t in again.trials("pole")] == [2]
        assert again.trajectories("pole") == {}
        assert [record_fields(t) for t in again.trials("other")] == kept_trials
        stored = again.trajectories("other")
        assert sorted(stored) == sorted(kept_trajectories)
        for trial_id, trajectory in kept_trajectories.items():
            assert_same_trajectory(stored[trial_id], trajectory)
    finally:
        again.close()


def test_delete_study_is_one_transaction(store, url):
    """A delete that fails at its last statement (a trigger refuses to delete the study's row) leaves every
    trial and trajectory where it was."""
    trajectories = fill_study(store, "pole", 4)
    if url.startswith("sqlite:"):
        query(url, "CREATE TRIGGER keep BEFORE DELETE ON studies BEGIN SELECT RAISE(ABORT, 'kept'); END")
    else:
        query(
            url,
            "CREATE FUNCTION keep() RETURNS trigger AS $$ BEGIN RAISE EXCEPTION 'kept'; END $$ LANGUAGE plpgsql",
        )
        query(url, "CREATE TRIGGER keep BEFORE DELETE ON studies FOR EACH ROW EXECUTE FUNCTION keep()")
    with pytest.raises(Exception, match="kept"):
        store.delete_study("pole")
    assert [s.name for s in store.studies()] == ["pole"]
    assert [t.id for t in store.trials("pole")] == [0, 1, 2, 3]
    assert sorted(store.trajectories("pole")) == sorted(trajectories)
    query(url, "DROP TRIGGER keep" + ("" if url.startswith("sqlite:") else " ON studies"))
    assert store.delete_study("pole") == 4, "no transaction was left open"
    assert query(url, "SELECT COUNT(*) FROM trials") == [(0,)]

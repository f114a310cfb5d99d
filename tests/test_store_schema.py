"""Schema versions of both stores: recorded when created, an older store upgraded in place, a newer one
refused with a message saying so (by the store and by ``mboa serve``)."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import threading

import pytest

from mboa.service.store import SCHEMA_VERSION, SchemaTooNew, open_store
from tests.conftest import ROOT, free_port
from tests.stores import KINDS, query, store_url
from tests.test_store import (
    SPEC_JSON,
    assert_same_trajectory,
    completed,
    make_trajectory,
    make_trial,
    record_fields,
)

# The SQLite schema of before versions (user_version 0), as the first release wrote it.
LEGACY_SQLITE_SCHEMA = """
CREATE TABLE IF NOT EXISTS studies (
    name TEXT PRIMARY KEY,
    spec_json TEXT NOT NULL,
    created_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS trials (
    study TEXT NOT NULL REFERENCES studies(name),
    id INTEGER NOT NULL,
    theta BLOB NOT NULL,
    n_params INTEGER NOT NULL,
    state TEXT NOT NULL,
    created_at REAL NOT NULL,
    worker_id TEXT,
    lease_deadline REAL,
    completed_at REAL,
    value REAL,
    length INTEGER,
    terminated INTEGER,
    content_hash TEXT,
    requeued_from INTEGER,
    requeued INTEGER NOT NULL DEFAULT 0,
    info_json TEXT NOT NULL DEFAULT '{}',
    PRIMARY KEY (study, id)
);
CREATE TABLE IF NOT EXISTS trajectories (
    study TEXT NOT NULL,
    trial_id INTEGER NOT NULL,
    steps INTEGER NOT NULL,
    state_size INTEGER NOT NULL,
    action_size INTEGER NOT NULL,
    states BLOB NOT NULL,
    actions BLOB NOT NULL,
    rewards BLOB NOT NULL,
    terminated INTEGER NOT NULL,
    PRIMARY KEY (study, trial_id),
    FOREIGN KEY (study, trial_id) REFERENCES trials(study, id)
);
"""


def set_version(url: str, version: int) -> None:
    """Write a schema version into a store behind its back (another mboa's doing)."""
    if url.startswith("sqlite:///"):
        query(url, f"PRAGMA user_version = {version}")
    else:
        query(url, "UPDATE schema_version SET version = %s", (version,))


def recorded_version(url: str) -> int:
    if url.startswith("sqlite:///"):
        return query(url, "PRAGMA user_version")[0][0]
    return query(url, "SELECT version FROM schema_version")[0][0]


@pytest.fixture(params=KINDS)
def url(request, tmp_path):
    with store_url(request.param, tmp_path) as url:
        yield url


def test_a_new_store_records_the_current_schema_version(url):
    store = open_store(url)
    try:
        assert store.schema_version() == SCHEMA_VERSION == 1
    finally:
        store.close()
    assert recorded_version(url) == SCHEMA_VERSION
    store = open_store(url)  # reopening the current version changes nothing
    store.close()
    assert recorded_version(url) == SCHEMA_VERSION


def test_a_store_of_a_newer_version_is_refused_and_left_as_it_is(url):
    store = open_store(url)
    store.create_study("pole", SPEC_JSON, 1.0)
    store.close()
    set_version(url, SCHEMA_VERSION + 1)
    with pytest.raises(SchemaTooNew) as info:
        open_store(url)
    message = str(info.value)
    assert f"schema version {SCHEMA_VERSION + 1}" in message
    assert "newer than this mboa" in message and "upgrade mboa" in message
    assert info.value.version == SCHEMA_VERSION + 1
    assert "mboa:mboa@" not in message, "the message shows the password"
    assert recorded_version(url) == SCHEMA_VERSION + 1
    assert query(url, "SELECT name FROM studies") == [("pole",)]


def test_the_server_refuses_to_start_on_a_newer_store(url):
    open_store(url).close()
    set_version(url, SCHEMA_VERSION + 1)
    server = subprocess.run(
        [sys.executable, "-m", "mboa", "serve", "--storage", url, "--http", f"127.0.0.1:{free_port()}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert server.returncode != 0
    assert f"has schema version {SCHEMA_VERSION + 1}, newer than this mboa" in server.stderr


def test_an_unversioned_sqlite_file_of_before_versions_is_upgraded_in_place_with_its_data(tmp_path):
    path = tmp_path / "legacy.db"
    with sqlite3.connect(path) as db:
        db.executescript(LEGACY_SQLITE_SCHEMA)
    assert query(f"sqlite:///{path}", "PRAGMA user_version") == [(0,)]
    # The legacy file's rows, written as the first release wrote them.
    legacy = open_store(f"sqlite:///{path}")
    trial = make_trial("pole", 0)
    trajectory = make_trajectory(T=20, seed=3)
    done = completed(trial, 7.5, trajectory)
    legacy.create_study("pole", SPEC_JSON, 5.0)
    legacy.insert_trial(trial)
    legacy.complete_trial(done, trajectory)
    legacy.close()
    query(f"sqlite:///{path}", "PRAGMA user_version = 0")

    store = open_store(f"sqlite:///{path}")
    try:
        assert store.schema_version() == SCHEMA_VERSION
        assert [(s.name, s.spec_json, s.created_at) for s in store.studies()] == [("pole", SPEC_JSON, 5.0)]
        assert [record_fields(t) for t in store.trials("pole")] == [record_fields(done)]
        assert_same_trajectory(store.trajectory("pole", 0), trajectory)
        store.insert_trial(make_trial("pole", 1))  # and it goes on
    finally:
        store.close()
    assert query(f"sqlite:///{path}", "PRAGMA user_version") == [(SCHEMA_VERSION,)]


def test_servers_opening_an_empty_postgresql_database_at_once_upgrade_it_one_after_the_other(tmp_path):
    with store_url("postgresql", tmp_path) as url:
        opened, failures = [], []

        def open_one() -> None:
            try:
                opened.append(open_store(url))
            except Exception as error:  # reported below
                failures.append(error)

        threads = [threading.Thread(target=open_one) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for store in opened:
            store.close()
        assert failures == []
        assert len(opened) == 4
        assert query(url, "SELECT version FROM schema_version") == [(SCHEMA_VERSION,)]
        tables = query(url, "SELECT tablename FROM pg_tables WHERE schemaname = 'public' ORDER BY tablename")
        assert tables == [
            ("schema_version",),
            ("studies",),
            ("study_holders",),
            ("trajectories",),
            ("trials",),
        ]


def test_serve_refuses_a_store_of_a_newer_schema_with_a_message_and_no_traceback(tmp_path):
    path = tmp_path / "newer.db"
    with sqlite3.connect(path) as db:
        db.execute("PRAGMA user_version = 99")
    result = subprocess.run(
        [sys.executable, "-m", "mboa", "serve", "--storage", f"sqlite:///{path}", "--no-zenoh"]
        + ["--http", "127.0.0.1:1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert "schema version 99" in result.stderr and "upgrade mboa" in result.stderr
    assert "Traceback" not in result.stderr
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA user_version").fetchone()[0] == 99, "a refused store is left as it was"

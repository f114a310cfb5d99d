"""SQLite storage (the default): WAL journal, ``synchronous=FULL``, one transaction per acknowledged write.

The schema version is the file's ``PRAGMA user_version`` (0 in files of before versions, which have the
tables of version 1). A study's claim is an exclusive ``flock`` on a file of its own in the directory
``<database>.claims/`` beside the database, which holds the holder's host, pid and start time as JSON: the
kernel releases it when the process ends, however it ends, and it conflicts between two stores of one process
as between two processes. The claim files are never deleted (deleting a lock file races with its next
locker); they are a few bytes each. A ``:memory:`` database is private to its store, which holds every claim.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import sqlite3
import threading
from pathlib import Path

from mboa.service.store.base import (
    SCHEMA_VERSION,
    TRAJECTORY_COLUMNS,
    TRIAL_COLUMNS,
    SchemaTooNew,
    Store,
    StoredStudy,
    StoredTrajectory,
    StudyExists,
    StudyHeld,
    StudyHolder,
    StudyRecords,
    TrialRecord,
    trajectory_from_row,
    trajectory_insert_sql,
    trajectory_row,
    trial_from_row,
    trial_insert_sql,
    trial_row,
    trial_update_row,
    trial_update_sql,
)

SCHEMA_V1 = [
    """
CREATE TABLE IF NOT EXISTS studies (
    name TEXT PRIMARY KEY,
    spec_json TEXT NOT NULL,
    created_at REAL NOT NULL
)""",
    """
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
)""",
    """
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
)""",
]

MIGRATIONS: dict[int, list[str]] = {1: SCHEMA_V1}
"""The statements that take a store from version ``v - 1`` to ``v``, by ``v``."""

_INSERT_TRIAL = trial_insert_sql("?")
_UPDATE_TRIAL = trial_update_sql("?")
_INSERT_TRAJECTORY = trajectory_insert_sql("?")


def path_from_url(url: str) -> str:
    """``sqlite:///relative.db``, ``sqlite:////absolute.db`` or ``sqlite:///:memory:`` to a path."""
    prefix = "sqlite:///"
    if not url.startswith(prefix):
        raise ValueError(f"not a SQLite URL: {url!r} (expected sqlite:///path/to/file.db)")
    return url[len(prefix) :] or ":memory:"


class SQLiteStore(Store):
    """A store in one SQLite file; one connection, behind a lock, serves every thread.

    Parameters
    ----------
    path
        The database file (its directories are created) or ``:memory:``.

    Raises
    ------
    SchemaTooNew
        The file was written by a newer mboa. An older file is upgraded in place.
    """

    def __init__(self, path: str):
        if path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._path = path
        self._lock = threading.Lock()
        self.holder = StudyHolder.this_process()
        self._claims: dict[str, int] = {}  # study -> the descriptor of its locked claim file (-1 in memory)
        self._db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        try:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            with self._lock:
                self._migrate()
        except BaseException:
            self._db.close()
            raise

    def _migrate(self) -> None:
        self._db.execute("BEGIN IMMEDIATE")  # two processes opening one file upgrade it one after the other
        try:
            version = self._db.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise SchemaTooNew(f"sqlite:///{self._path}", version)
            for target in range(version + 1, SCHEMA_VERSION + 1):
                for statement in MIGRATIONS[target]:
                    self._db.execute(statement)
            if version != SCHEMA_VERSION:
                self._db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        self._db.execute("COMMIT")

    def schema_version(self) -> int:
        with self._lock:
            return self._db.execute("PRAGMA user_version").fetchone()[0]

    def _write(self, statements: list[tuple[str, tuple]]) -> None:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for sql, params in statements:
                    self._db.execute(sql, params)
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def create_study(self, name: str, spec_json: str, created_at: float) -> None:
        try:
            self._write([("INSERT INTO studies VALUES (?, ?, ?)", (name, spec_json, created_at))])
        except sqlite3.IntegrityError:
            raise StudyExists(name) from None

    def studies(self) -> list[StoredStudy]:
        with self._lock:
            rows = self._db.execute(
                "SELECT name, spec_json, created_at FROM studies ORDER BY created_at"
            ).fetchall()
        return [StoredStudy(*row) for row in rows]

    @staticmethod
    def _insert_statement(trial: TrialRecord) -> tuple[str, tuple]:
        return _INSERT_TRIAL, trial_row(trial, boolean=int)

    def insert_trial(self, trial: TrialRecord, requeued_parent: TrialRecord | None = None) -> None:
        statements = [self._insert_statement(trial)]
        if requeued_parent is not None:
            statements.append(self._update_statement(requeued_parent))
        self._write(statements)

    @staticmethod
    def _update_statement(trial: TrialRecord) -> tuple[str, tuple]:
        return _UPDATE_TRIAL, trial_update_row(trial, boolean=int)

    def update_trial(self, trial: TrialRecord) -> None:
        self._write([self._update_statement(trial)])

    @staticmethod
    def _trajectory_statement(study: str, trial_id: int, trajectory: StoredTrajectory) -> tuple[str, tuple]:
        return _INSERT_TRAJECTORY, trajectory_row(study, trial_id, trajectory, boolean=int)

    def complete_trial(self, trial: TrialRecord, trajectory: StoredTrajectory | None) -> None:
        statements = [self._update_statement(trial)]
        if trajectory is not None:
            statements.append(self._trajectory_statement(trial.study, trial.id, trajectory))
        self._write(statements)

    def import_study(self, records: StudyRecords) -> None:
        study = records.study
        statements = [
            ("INSERT INTO studies VALUES (?, ?, ?)", (study.name, study.spec_json, study.created_at))
        ]
        statements += [self._insert_statement(t) for t in records.trials]
        statements += [
            self._trajectory_statement(study.name, trial_id, trajectory)
            for trial_id, trajectory in sorted(records.trajectories.items())
        ]
        with self._lock:
            exists = self._db.execute("SELECT 1 FROM studies WHERE name=?", (study.name,)).fetchone()
        if exists:
            raise StudyExists(study.name)
        try:
            self._write(statements)
        except sqlite3.IntegrityError:
            with self._lock:
                if self._db.execute("SELECT 1 FROM studies WHERE name=?", (study.name,)).fetchone():
                    raise StudyExists(study.name) from None
            raise

    def delete_study(self, name: str) -> int | None:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                if self._db.execute("SELECT 1 FROM studies WHERE name=?", (name,)).fetchone() is None:
                    self._db.execute("ROLLBACK")
                    return None
                self._db.execute("DELETE FROM trajectories WHERE study=?", (name,))
                trials = self._db.execute("DELETE FROM trials WHERE study=?", (name,)).rowcount
                self._db.execute("DELETE FROM studies WHERE name=?", (name,))
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")
            return trials

    def trials(self, study: str) -> list[TrialRecord]:
        with self._lock:
            rows = self._db.execute(
                f"SELECT {TRIAL_COLUMNS} FROM trials WHERE study=? ORDER BY id", (study,)
            ).fetchall()
        return [trial_from_row(row) for row in rows]

    def trial(self, study: str, trial_id: int) -> TrialRecord | None:
        with self._lock:
            row = self._db.execute(
                f"SELECT {TRIAL_COLUMNS} FROM trials WHERE study=? AND id=?", (study, trial_id)
            ).fetchone()
        return None if row is None else trial_from_row(row)

    def trajectories(self, study: str) -> dict[int, StoredTrajectory]:
        with self._lock:
            rows = self._db.execute(
                f"SELECT trial_id, {TRAJECTORY_COLUMNS} FROM trajectories WHERE study=? ORDER BY trial_id",
                (study,),
            ).fetchall()
        return {row[0]: trajectory_from_row(row[1:]) for row in rows}

    def trajectory(self, study: str, trial_id: int) -> StoredTrajectory | None:
        with self._lock:
            row = self._db.execute(
                f"SELECT {TRAJECTORY_COLUMNS} FROM trajectories WHERE study=? AND trial_id=?",
                (study, trial_id),
            ).fetchone()
        return None if row is None else trajectory_from_row(row)

    # -- claims ----------------------------------------------------------------------------------------------
    def _claim_path(self, name: str) -> Path:
        digest = hashlib.sha256(name.encode()).hexdigest()[:32]
        return Path(f"{self._path}.claims") / f"{digest}.claim"

    def claim_study(self, name: str) -> None:
        with self._lock:
            if name in self._claims:
                return
            if self._path == ":memory:":
                self._claims[name] = -1
                return
            path = self._claim_path(name)
            path.parent.mkdir(exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                content = os.pread(fd, 4096, 0)
                os.close(fd)
                raise StudyHeld(name, _holder_from_json(content)) from None
            except BaseException:
                os.close(fd)
                raise
            record = json.dumps({"study": name, **self.holder.__dict__}).encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, record, 0)
            self._claims[name] = fd

    def _release(self, name: str) -> None:
        fd = self._claims.pop(name, None)
        if fd is not None and fd >= 0:
            os.ftruncate(fd, 0)
            os.close(fd)  # closing the only descriptor of the open file releases the flock

    def release_study(self, name: str) -> None:
        with self._lock:
            self._release(name)

    def close(self) -> None:
        with self._lock:
            for name in list(self._claims):
                self._release(name)
            self._db.close()


def _holder_from_json(content: bytes) -> StudyHolder | None:
    """The holder a claim file names, or None while its holder has not written it yet."""
    try:
        record = json.loads(content)
        return StudyHolder(str(record["host"]), int(record["pid"]), float(record["started_at"]))
    except (ValueError, KeyError, TypeError):
        return None

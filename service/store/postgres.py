"""PostgreSQL storage: the same tables, semantics and float64 blobs (``bytea``) as the SQLite store.

Selected by ``--storage postgresql://user:password@host:port/database`` (or ``postgres://``). Several servers
may share one database; each study is served by one of them at a time (:meth:`PostgresStore.claim_study`).

Driver: psycopg 3 with hand-written SQL, not SQLAlchemy Core. The store is a handful of statements (three
tables, about ten queries) whose SQL differs from SQLite's only in placeholders and column types. Both
stores make their rows and their trial and trajectory inserts and updates with the functions of ``base.py``
(:func:`trial_row`, :func:`trial_from_row`, ...); a query builder would unify nothing more. psycopg gives the
few things that matter directly: server-side transactions per ``with pool.connection()``, ``bytea`` from
``bytes``, exact float8, typed integrity errors, session advisory locks on a connection of our choosing. An
ORM would add nothing.

Threads: the server calls the store from HTTP route threads, the ask and prefetch threads and the lease
watcher. Statements run on a connection pool (psycopg_pool) rather than on one connection behind a lock:
PostgreSQL runs statements of different connections concurrently, so one study's trajectory insert does not
wait behind another study's write, and the pool checks a connection before lending it and replaces a broken
one (a restarted database server) instead of leaving the store dead. Every write method takes one pooled
connection for one transaction, committed before the method returns. The order of one study's writes is the
caller's: ``service/studies.py`` writes a study's trials under that study's lock.

Claims: a study is held by a session-level advisory lock (``pg_try_advisory_lock`` on a 64-bit key derived
from the study name) on a dedicated connection that is never returned to a pool, held until the study is
released or the store closed. The database releases it when that session ends, also when the server process
is killed (its socket closes) or its machine vanishes (TCP keepalives of 10 s + 3 x 5 s, set on that
session). The row of ``study_holders`` names the holder (host, pid, start time) for the message of
:class:`StudyHeld`; the lock, not the row, decides who holds a study, so a row left by a killed server is
overwritten by the next holder. If the claims connection itself breaks (the database restarts), its claims
are lost while the server goes on serving: restart the server then.

Schema version: one row of ``schema_version``. Version 1 is the first; an empty database is migrated from 0.
The upgrade runs in one transaction behind a transaction-level advisory lock, so two servers starting on
one database upgrade it one after the other.
"""

from __future__ import annotations

import hashlib
import threading

import psycopg
from psycopg import errors
from psycopg_pool import ConnectionPool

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
CREATE TABLE studies (
    name TEXT PRIMARY KEY,
    spec_json TEXT NOT NULL,
    created_at DOUBLE PRECISION NOT NULL
)""",
    """
CREATE TABLE trials (
    study TEXT NOT NULL REFERENCES studies(name),
    id INTEGER NOT NULL,
    theta BYTEA NOT NULL,
    n_params INTEGER NOT NULL,
    state TEXT NOT NULL,
    created_at DOUBLE PRECISION NOT NULL,
    worker_id TEXT,
    lease_deadline DOUBLE PRECISION,
    completed_at DOUBLE PRECISION,
    value DOUBLE PRECISION,
    length INTEGER,
    terminated BOOLEAN,
    content_hash TEXT,
    requeued_from INTEGER,
    requeued BOOLEAN NOT NULL DEFAULT FALSE,
    info_json TEXT NOT NULL DEFAULT '{}',
    PRIMARY KEY (study, id)
)""",
    """
CREATE TABLE trajectories (
    study TEXT NOT NULL,
    trial_id INTEGER NOT NULL,
    steps INTEGER NOT NULL,
    state_size INTEGER NOT NULL,
    action_size INTEGER NOT NULL,
    states BYTEA NOT NULL,
    actions BYTEA NOT NULL,
    rewards BYTEA NOT NULL,
    terminated BOOLEAN NOT NULL,
    PRIMARY KEY (study, trial_id),
    FOREIGN KEY (study, trial_id) REFERENCES trials(study, id)
)""",
    """
CREATE TABLE study_holders (
    study TEXT PRIMARY KEY,
    host TEXT NOT NULL,
    pid INTEGER NOT NULL,
    started_at DOUBLE PRECISION NOT NULL,
    claimed_at DOUBLE PRECISION NOT NULL
)""",
]

MIGRATIONS: dict[int, list[str]] = {1: SCHEMA_V1}
"""The statements that take a database from version ``v - 1`` to ``v``, by ``v``."""

_INSERT_TRIAL = trial_insert_sql("%s")
_UPDATE_TRIAL = trial_update_sql("%s")
_INSERT_TRAJECTORY = trajectory_insert_sql("%s")


def advisory_key(text: str) -> int:
    """A signed 64-bit advisory lock key for ``text`` (the first 8 bytes of its SHA-256)."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big", signed=True)


MIGRATION_KEY = advisory_key("mboa.schema-migration")


def study_key(name: str) -> int:
    """The advisory lock key of a study's claim."""
    return advisory_key(f"mboa.study:{name}")


def redacted(url: str) -> str:
    """The URL without its password, for messages."""
    scheme, sep, rest = url.partition("://")
    credentials, at, location = rest.rpartition("@")
    if not at or ":" not in credentials:
        return url
    return f"{scheme}{sep}{credentials.split(':', 1)[0]}:***@{location}"


class PostgresStore(Store):
    """A store in one PostgreSQL database, shared by any number of servers.

    Parameters
    ----------
    url
        ``postgresql://user:password@host:port/database`` (libpq's URI; ``postgres://`` too).
    max_connections
        The size of the pool of connections that run statements (the claims have one more of their own).
    connect_timeout
        Seconds to wait for the first connection before giving up.

    Raises
    ------
    SchemaTooNew
        The database was written by a newer mboa. An older one is upgraded in place.
    psycopg.OperationalError
        The database cannot be reached.
    """

    def __init__(self, url: str, max_connections: int = 8, connect_timeout: float = 30.0):
        self._url = url
        self.holder = StudyHolder.this_process()
        self._pool = ConnectionPool(
            url,
            min_size=1,
            max_size=max_connections,
            open=False,
            check=ConnectionPool.check_connection,
            name="mboa-store",
        )
        try:
            self._pool.open(wait=True, timeout=connect_timeout)
        except Exception as error:
            self._pool.close()
            raise psycopg.OperationalError(f"cannot connect to {redacted(url)}: {error}") from None
        self._claims_lock = threading.Lock()
        self._claims_connection: psycopg.Connection | None = None
        self._claimed: set[str] = set()
        try:
            self._migrate()
        except BaseException:
            self._pool.close()
            raise

    def _migrate(self) -> None:
        with self._pool.connection() as db:  # one transaction: the upgrade is all or nothing
            db.execute("SELECT pg_advisory_xact_lock(%s)", (MIGRATION_KEY,))
            db.execute(
                "CREATE TABLE IF NOT EXISTS schema_version ("
                "only_row BOOLEAN PRIMARY KEY DEFAULT TRUE CHECK (only_row), version INTEGER NOT NULL)"
            )
            row = db.execute("SELECT version FROM schema_version").fetchone()
            version = 0 if row is None else row[0]
            if version > SCHEMA_VERSION:
                raise SchemaTooNew(redacted(self._url), version)
            for target in range(version + 1, SCHEMA_VERSION + 1):
                for statement in MIGRATIONS[target]:
                    db.execute(statement)
            if row is None:
                db.execute("INSERT INTO schema_version (version) VALUES (%s)", (SCHEMA_VERSION,))
            elif version != SCHEMA_VERSION:
                db.execute("UPDATE schema_version SET version=%s", (SCHEMA_VERSION,))

    def schema_version(self) -> int:
        with self._pool.connection() as db:
            return db.execute("SELECT version FROM schema_version").fetchone()[0]

    # -- studies, trials, trajectories ---------------------------------------------------------------------
    def create_study(self, name: str, spec_json: str, created_at: float) -> None:
        try:
            with self._pool.connection() as db:
                db.execute("INSERT INTO studies VALUES (%s, %s, %s)", (name, spec_json, created_at))
        except errors.UniqueViolation:
            raise StudyExists(name) from None

    def studies(self) -> list[StoredStudy]:
        with self._pool.connection() as db:
            rows = db.execute(
                "SELECT name, spec_json, created_at FROM studies ORDER BY created_at"
            ).fetchall()
        return [StoredStudy(*row) for row in rows]

    def insert_trial(self, trial: TrialRecord, requeued_parent: TrialRecord | None = None) -> None:
        with self._pool.connection() as db:
            db.execute(_INSERT_TRIAL, trial_row(trial, boolean=bool))
            if requeued_parent is not None:
                db.execute(_UPDATE_TRIAL, trial_update_row(requeued_parent, boolean=bool))

    def update_trial(self, trial: TrialRecord) -> None:
        with self._pool.connection() as db:
            db.execute(_UPDATE_TRIAL, trial_update_row(trial, boolean=bool))

    def complete_trial(self, trial: TrialRecord, trajectory: StoredTrajectory | None) -> None:
        with self._pool.connection() as db:
            db.execute(_UPDATE_TRIAL, trial_update_row(trial, boolean=bool))
            if trajectory is not None:
                db.execute(
                    _INSERT_TRAJECTORY, trajectory_row(trial.study, trial.id, trajectory, boolean=bool)
                )

    def import_study(self, records: StudyRecords) -> None:
        study = records.study
        try:
            with self._pool.connection() as db, db.cursor() as cursor:
                cursor.execute(
                    "INSERT INTO studies VALUES (%s, %s, %s)", (study.name, study.spec_json, study.created_at)
                )
                if records.trials:
                    cursor.executemany(_INSERT_TRIAL, [trial_row(t, boolean=bool) for t in records.trials])
                if records.trajectories:
                    cursor.executemany(
                        _INSERT_TRAJECTORY,
                        [
                            trajectory_row(study.name, trial_id, trajectory, boolean=bool)
                            for trial_id, trajectory in sorted(records.trajectories.items())
                        ],
                    )
        except errors.UniqueViolation as error:
            if error.diag.table_name == "studies":
                raise StudyExists(study.name) from None
            raise

    def delete_study(self, name: str) -> int | None:
        with self._pool.connection() as db:  # one transaction
            # The study's row locked first: a concurrent delete of it waits, then finds nothing.
            if db.execute("SELECT 1 FROM studies WHERE name=%s FOR UPDATE", (name,)).fetchone() is None:
                return None
            db.execute("DELETE FROM trajectories WHERE study=%s", (name,))
            trials = db.execute("DELETE FROM trials WHERE study=%s", (name,)).rowcount
            db.execute("DELETE FROM studies WHERE name=%s", (name,))
            return trials

    def trials(self, study: str) -> list[TrialRecord]:
        with self._pool.connection() as db:
            rows = db.execute(
                f"SELECT {TRIAL_COLUMNS} FROM trials WHERE study=%s ORDER BY id", (study,)
            ).fetchall()
        return [trial_from_row(row) for row in rows]

    def trial(self, study: str, trial_id: int) -> TrialRecord | None:
        with self._pool.connection() as db:
            row = db.execute(
                f"SELECT {TRIAL_COLUMNS} FROM trials WHERE study=%s AND id=%s", (study, trial_id)
            ).fetchone()
        return None if row is None else trial_from_row(row)

    def trajectories(self, study: str) -> dict[int, StoredTrajectory]:
        with self._pool.connection() as db:
            rows = db.execute(
                f"SELECT trial_id, {TRAJECTORY_COLUMNS} FROM trajectories WHERE study=%s ORDER BY trial_id",
                (study,),
            ).fetchall()
        return {row[0]: trajectory_from_row(row[1:]) for row in rows}

    def trajectory(self, study: str, trial_id: int) -> StoredTrajectory | None:
        with self._pool.connection() as db:
            row = db.execute(
                f"SELECT {TRAJECTORY_COLUMNS} FROM trajectories WHERE study=%s AND trial_id=%s",
                (study, trial_id),
            ).fetchone()
        return None if row is None else trajectory_from_row(row)

    # -- claims --------------------------------------------------------------------------------------------
    def _claims_session(self) -> psycopg.Connection:
        """The dedicated connection whose session holds this store's advisory locks (opened on first use)."""
        if self._claims_connection is None:
            connection = psycopg.connect(
                self._url, autocommit=True, keepalives=1, keepalives_idle=10, keepalives_interval=5
            )
            # The database's side of the connection: a vanished holder's session ends within about 25 s.
            connection.execute("SET tcp_keepalives_idle = 10")
            connection.execute("SET tcp_keepalives_interval = 5")
            connection.execute("SET tcp_keepalives_count = 3")
            connection.execute("SET application_name = 'mboa study claims'")
            self._claims_connection = connection
        return self._claims_connection

    def claim_study(self, name: str) -> None:
        with self._claims_lock:
            if name in self._claimed:
                return
            session = self._claims_session()
            key = study_key(name)
            if not session.execute("SELECT pg_try_advisory_lock(%s)", (key,)).fetchone()[0]:
                row = session.execute(
                    "SELECT host, pid, started_at FROM study_holders WHERE study=%s", (name,)
                ).fetchone()
                raise StudyHeld(name, None if row is None else StudyHolder(*row))
            try:
                session.execute(
                    "INSERT INTO study_holders VALUES (%s, %s, %s, %s, extract(epoch FROM clock_timestamp())) "
                    "ON CONFLICT (study) DO UPDATE SET host=EXCLUDED.host, pid=EXCLUDED.pid, "
                    "started_at=EXCLUDED.started_at, claimed_at=EXCLUDED.claimed_at",
                    (name, self.holder.host, self.holder.pid, self.holder.started_at),
                )
            except BaseException:
                session.execute("SELECT pg_advisory_unlock(%s)", (key,))
                raise
            self._claimed.add(name)

    def _release(self, name: str) -> None:
        session = self._claims_connection
        if name not in self._claimed or session is None:
            return
        self._claimed.discard(name)
        session.execute(
            "DELETE FROM study_holders WHERE study=%s AND host=%s AND pid=%s AND started_at=%s",
            (name, self.holder.host, self.holder.pid, self.holder.started_at),
        )
        session.execute("SELECT pg_advisory_unlock(%s)", (study_key(name),))

    def release_study(self, name: str) -> None:
        with self._claims_lock:
            self._release(name)

    def close(self) -> None:
        with self._claims_lock:
            session, self._claims_connection = self._claims_connection, None
            if session is not None:
                try:
                    if not session.closed:
                        session.execute(
                            "DELETE FROM study_holders WHERE host=%s AND pid=%s AND started_at=%s",
                            (self.holder.host, self.holder.pid, self.holder.started_at),
                        )
                finally:
                    session.close()  # the session's end releases every advisory lock it holds
            self._claimed.clear()
        self._pool.close()

"""The persistence interface: studies, trials and trajectories, durable before anything is acknowledged.

Implementations (``sqlite.py``, ``postgres.py``) keep arrays as binary float64 blobs, not JSON text, in the
same tables; the conversions between records and rows (:func:`trial_row`, :func:`trial_from_row`, ...) are
here, shared by both. The server rebuilds every study from a store alone (docs/design.md section 7).

Every store records the version of its schema (:data:`SCHEMA_VERSION`): opening one of an older version
upgrades it in place, one of a newer version is refused (:class:`SchemaTooNew`). A server serves a study only
while it holds the study's claim (:meth:`Store.claim_study`), so that two servers on one store never serve the
same study at once.
"""

from __future__ import annotations

import os
import socket
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

SCHEMA_VERSION = 1
"""The schema this code writes. 0 is the unversioned schema of before versions (the same tables)."""


class StudyExists(Exception):
    """A study of that name is already stored."""


class SchemaTooNew(RuntimeError):
    """The store was written by a newer mboa: its schema version is above :data:`SCHEMA_VERSION`."""

    def __init__(self, where: str, version: int):
        self.version = version
        super().__init__(
            f"the store {where} has schema version {version}, newer than this mboa knows "
            f"(version {SCHEMA_VERSION}): upgrade mboa to open it"
        )


@dataclass(frozen=True)
class StudyHolder:
    """Which server process holds a study's claim: its host, process id and when its store was opened."""

    host: str
    pid: int
    started_at: float

    @classmethod
    def this_process(cls) -> StudyHolder:
        return cls(socket.gethostname(), os.getpid(), time.time())

    def __str__(self) -> str:
        since = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.started_at))
        return f"host {self.host}, pid {self.pid}, started {since}"


class StudyHeld(Exception):
    """Another server holds the study's claim (:meth:`Store.claim_study`); ``holder`` is None if unknown."""

    def __init__(self, study: str, holder: StudyHolder | None):
        self.study = study
        self.holder = holder
        who = "another server" if holder is None else f"another server ({holder})"
        super().__init__(f"study {study!r} is served by {who}; send its requests there")


@dataclass
class StoredStudy:
    name: str
    spec_json: str
    created_at: float


@dataclass
class TrialRecord:
    """One trial row. ``requeued`` is true once a failed trial's theta has been handed out again."""

    study: str
    id: int
    theta: np.ndarray
    state: str
    created_at: float
    worker_id: str | None = None
    lease_deadline: float | None = None
    completed_at: float | None = None
    value: float | None = None
    length: int | None = None
    terminated: bool | None = None
    content_hash: str | None = None
    requeued_from: int | None = None
    requeued: bool = False
    info_json: str = "{}"


@dataclass
class StoredTrajectory:
    states: np.ndarray  # (T+1, S)
    actions: np.ndarray  # (T, A)
    rewards: np.ndarray  # (T,)
    terminated: bool


def encode_array(array: np.ndarray) -> bytes:
    """float64, little-endian, C order: the blob format of every stored array."""
    return np.ascontiguousarray(array, dtype="<f8").tobytes()


def decode_array(blob: bytes, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(blob, dtype="<f8").reshape(shape).astype(float)


# -- rows: the conversions both stores share ----------------------------------------------------------------
# A row is a tuple in the column order below. SQLite stores booleans as integers 0/1, PostgreSQL as BOOLEAN:
# the functions that make rows take ``boolean``, the conversion to the store's type (``int`` or ``bool``).

TRIAL_COLUMNS = (
    "study, id, theta, n_params, state, created_at, worker_id, lease_deadline, completed_at, value, length, "
    "terminated, content_hash, requeued_from, requeued, info_json"
)
"""The columns of ``trials``, in the order of :func:`trial_row` and :func:`trial_from_row`."""

TRIAL_UPDATE_COLUMNS = (
    "state",
    "worker_id",
    "lease_deadline",
    "completed_at",
    "value",
    "length",
    "terminated",
    "content_hash",
    "requeued",
    "info_json",
)
"""The columns :meth:`Store.update_trial` writes, in the order of :func:`trial_update_row`."""

TRAJECTORY_COLUMNS = "steps, state_size, action_size, states, actions, rewards, terminated"
"""The columns of ``trajectories`` after ``study, trial_id``, in the order of :func:`trajectory_from_row`."""


def trial_insert_sql(placeholder: str) -> str:
    """``INSERT`` of one :func:`trial_row`; ``placeholder`` is the driver's (``?`` or ``%s``)."""
    return f"INSERT INTO trials ({TRIAL_COLUMNS}) VALUES ({', '.join([placeholder] * 16)})"


def trial_update_sql(placeholder: str) -> str:
    """``UPDATE`` of one trial by a :func:`trial_update_row`."""
    assignments = ", ".join(f"{column}={placeholder}" for column in TRIAL_UPDATE_COLUMNS)
    return f"UPDATE trials SET {assignments} WHERE study={placeholder} AND id={placeholder}"


def trajectory_insert_sql(placeholder: str) -> str:
    """``INSERT`` of one :func:`trajectory_row`."""
    return f"INSERT INTO trajectories VALUES ({', '.join([placeholder] * 9)})"


def _trial_values(trial: TrialRecord, boolean: Callable[[bool], object]) -> dict[str, object]:
    """The columns of a trial's row by name, all but ``theta`` and ``n_params``."""
    return {
        "study": trial.study,
        "id": trial.id,
        "state": trial.state,
        "created_at": trial.created_at,
        "worker_id": trial.worker_id,
        "lease_deadline": trial.lease_deadline,
        "completed_at": trial.completed_at,
        "value": trial.value,
        "length": trial.length,
        "terminated": None if trial.terminated is None else boolean(trial.terminated),
        "content_hash": trial.content_hash,
        "requeued_from": trial.requeued_from,
        "requeued": boolean(trial.requeued),
        "info_json": trial.info_json,
    }


def trial_row(trial: TrialRecord, *, boolean: Callable[[bool], object]) -> tuple:
    """A trial as the row :func:`trial_insert_sql` inserts (columns :data:`TRIAL_COLUMNS`)."""
    values = _trial_values(trial, boolean)
    values["theta"] = encode_array(trial.theta)
    values["n_params"] = len(trial.theta)
    return tuple(values[column] for column in TRIAL_COLUMNS.split(", "))


def trial_update_row(trial: TrialRecord, *, boolean: Callable[[bool], object]) -> tuple:
    """A trial's mutable fields then its key: the parameters of :func:`trial_update_sql`."""
    values = _trial_values(trial, boolean)
    return tuple(values[column] for column in (*TRIAL_UPDATE_COLUMNS, "study", "id"))


def trial_from_row(row) -> TrialRecord:
    """A trial from a row of :data:`TRIAL_COLUMNS` (booleans as stored by either store)."""
    return TrialRecord(
        study=row[0],
        id=row[1],
        theta=decode_array(row[2], (row[3],)),
        state=row[4],
        created_at=row[5],
        worker_id=row[6],
        lease_deadline=row[7],
        completed_at=row[8],
        value=row[9],
        length=row[10],
        terminated=None if row[11] is None else bool(row[11]),
        content_hash=row[12],
        requeued_from=row[13],
        requeued=bool(row[14]),
        info_json=row[15],
    )


def trajectory_row(
    study: str, trial_id: int, trajectory: StoredTrajectory, *, boolean: Callable[[bool], object]
) -> tuple:
    """A trial's trajectory as the row :func:`trajectory_insert_sql` inserts."""
    return (
        study,
        trial_id,
        len(trajectory.rewards),
        trajectory.states.shape[1],
        trajectory.actions.shape[1],
        encode_array(trajectory.states),
        encode_array(trajectory.actions),
        encode_array(trajectory.rewards),
        boolean(trajectory.terminated),
    )


def trajectory_from_row(row) -> StoredTrajectory:
    """A trajectory from a row of :data:`TRAJECTORY_COLUMNS`."""
    steps, S, A, states, actions, rewards, terminated = row
    return StoredTrajectory(
        decode_array(states, (steps + 1, S)),
        decode_array(actions, (steps, A)),
        decode_array(rewards, (steps,)),
        bool(terminated),
    )


@dataclass
class StudyRecords:
    """Everything stored of one study: what :meth:`Store.import_study` writes and ``mboa store copy`` copies."""

    study: StoredStudy
    trials: list[TrialRecord] = field(default_factory=list)
    trajectories: dict[int, StoredTrajectory] = field(default_factory=dict)


class Store(ABC):
    """Durable storage of studies. Every method that writes has committed when it returns.

    ``holder`` is this process as named to other servers in :class:`StudyHeld` messages.
    """

    holder: StudyHolder

    @abstractmethod
    def create_study(self, name: str, spec_json: str, created_at: float) -> None: ...

    @abstractmethod
    def studies(self) -> list[StoredStudy]: ...

    @abstractmethod
    def insert_trial(self, trial: TrialRecord, requeued_parent: TrialRecord | None = None) -> None:
        """Insert a new trial and, in the same transaction, mark the failed trial whose theta it reuses."""

    @abstractmethod
    def update_trial(self, trial: TrialRecord) -> None:
        """Write every mutable field of the trial (state, worker, lease, requeued flag, info)."""

    @abstractmethod
    def complete_trial(self, trial: TrialRecord, trajectory: StoredTrajectory | None) -> None:
        """Write the completed trial and its trajectory in one transaction."""

    @abstractmethod
    def delete_study(self, name: str) -> int | None:
        """Delete a study with all its trials and trajectories in one transaction (nothing of it is left, so
        the name can be created again). Returns how many trials it had, or None when no study of that name
        is stored (nothing is written). Its claim is kept: :meth:`release_study` lets go of it."""

    @abstractmethod
    def trials(self, study: str) -> list[TrialRecord]: ...

    @abstractmethod
    def trial(self, study: str, trial_id: int) -> TrialRecord | None:
        """One trial, or None when the study has no trial of that id."""

    @abstractmethod
    def trajectories(self, study: str) -> dict[int, StoredTrajectory]: ...

    @abstractmethod
    def trajectory(self, study: str, trial_id: int) -> StoredTrajectory | None: ...

    @abstractmethod
    def import_study(self, records: StudyRecords) -> None:
        """Write a study with all its trials and trajectories in one transaction (a copy from another store).

        Raises
        ------
        StudyExists
            A study of that name is already stored; nothing is written.
        """

    @abstractmethod
    def schema_version(self) -> int:
        """The schema version recorded in the store (:data:`SCHEMA_VERSION` once opened)."""

    @abstractmethod
    def claim_study(self, name: str) -> None:
        """Hold the study for this server until :meth:`release_study` or :meth:`close` (or the process ends).

        Claiming a study this store already holds does nothing. The study need not be stored yet: a server
        claims a name before creating the study.

        Raises
        ------
        StudyHeld
            Another server (another open store, in this process or another) holds it; the message names it.
        """

    @abstractmethod
    def release_study(self, name: str) -> None:
        """Let go of a study claimed by :meth:`claim_study`; releasing one not held does nothing."""

    @abstractmethod
    def close(self) -> None:
        """Release every claim and close the store."""

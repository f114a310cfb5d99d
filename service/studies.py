"""Study state: one optimizer per study, trial leases, batched asks and write-through to the store.

Every change is committed to the store before it is acknowledged, and the in-memory state is rebuilt from
the store alone on start (docs/design.md section 6). The transports (http.py, zenoh_bridge.py) only parse, call
this module and serialize.

Locking. One lock per study (``StudyState.lock``) guards its trials and its optimizer, and is only ever held
for bookkeeping and store writes, never for an ask's computation (Algorithm 2, steps 1-6: model fit, the
rollouts of eq. 11, the GP fit of eq. 15-16 and DIRECT over expected improvement, eq. 5-6). So summaries,
trial reads, heartbeats, fails and tells never wait behind an ask's computation.

Memory. A study's trials are a :class:`~mboa.service.trial_table.TrialTable`: the open ones (running,
failed, abandoned) in memory, the complete ones in the store, counted, with the best one kept; a request
that names a complete trial (a replayed tell, a repeated ask, a read) reads it back. What a server holds
per complete trial is then the optimizer's data and 16 bytes of request id (``RequestIndex``).

Batched asks. Asks of one study are queued; a job of the ask executor serves one *batch* of the queue (every
ask waiting when the batch starts joins it) and, if more have arrived, queues the next batch's job behind
the other studies' jobs, so that studies take turns on the ask threads. A batch is computed in three steps:

1. under the lock: expire leases, refuse the asks the ``max_trials`` budget has no room for, reserve the
   next trial ids, and take a snapshot of the optimizer (or the suggestion computed ahead after the last
   tell, if it was made for exactly this state and the first id);
2. outside the lock: ``snapshot.iter_batch(ids)`` (``Optimizer.ask_batch``), exactly the same asks one
   after another, each taking the earlier members as running trials (kriging believer), with one model
   fit, one set of common random numbers, one GP fit and a memo of m(D, theta) shared by all members,
   computed member after member, so that
3. under the lock, each member is committed as soon as it is computed, in arrival order: its trial is
   inserted into the store, then made running in the live optimizer, and its ask is answered.

A tell, fail or lease expiry that arrives while a batch computes is ordered after the batch's asks: their
thetas were computed for the state at the snapshot, which is the state a sequential server would have
asked them in had they arrived first. This is safe because such a change only completes or ends running
trials, so the batch's thetas are still distinct from every running theta and the budget still holds; a
theta requeued meanwhile is the next ask's. Only a trial added meanwhile (``add_trial``) takes an id and a
running theta the batch did not know: the members from the first one whose reserved id is no longer the
next free id are computed again on the new state. A store failure answers that member's ask with the error
and changes nothing; the members after it are computed again too, so they get what sequential asks would.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
import logging
import math
import os
import secrets
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field

import numpy as np

from mboa.client.schema import (
    MIN_LEASE_SECONDS,
    ModelDiagnostics,
    StudySpec,
    StudySummary,
    StudyView,
    Trajectory,
    Trial,
    check_episode_steps,
    check_return_matches,
    check_trajectory_fits,
)
from mboa.service.auth import Forbidden, Unauthorized
from mboa.service.compute import AheadControl, Compute
from mboa.service.optimizer import Optimizer
from mboa.service.optimizer.diagnostics import model_diagnostics
from mboa.service.optimizer.mboa import SAME_THETA_TOLERANCE, Suggestion, polish_budget
from mboa.service.optimizer.models import EpisodeData
from mboa.service.store import Store, StoredTrajectory, StudyExists, StudyHeld, TrialRecord
from mboa.service.trial_table import RequestIndex, TrialTable

log = logging.getLogger("mboa.studies")


class StudyNotFound(LookupError):
    pass


class TrialNotFound(LookupError):
    pass


class Conflict(Exception):
    """The request contradicts the stored state (HTTP 409)."""


class StudyFinished(Conflict):
    """The study has reached its max_trials."""


class InvalidRequest(ValueError):
    """The request is well formed but does not fit the study (HTTP 422)."""


class TooLarge(ValueError):
    """A request body over what the study can need (HTTP 413)."""


class Overloaded(Exception):
    """The study has as many asks queued (or trials running) as it may: ask again in ``retry_after`` seconds
    (HTTP 429 with a Retry-After header)."""

    def __init__(self, detail: str, retry_after: int):
        super().__init__(detail)
        self.retry_after = retry_after


# What every transport refuses before parsing (HTTP 413, code too_large).
MAX_REQUEST_BYTES = 64 * 1024 * 1024
# How long what was read back of a retired study (a read of its trials, a late tell) stays in memory.
READ_BACK_SECONDS = 10.0

# The errors of this module (and of mboa.service.auth) as (status, code) in every transport's reply; most
# specific first.
REQUEST_ERRORS = (
    (Unauthorized, 401, "unauthorized"),
    (Forbidden, 403, "forbidden"),
    (StudyNotFound, 404, "not_found"),
    (TrialNotFound, 404, "not_found"),
    (StudyFinished, 409, "study_finished"),
    (Conflict, 409, "conflict"),
    (TooLarge, 413, "too_large"),
    (InvalidRequest, 422, "invalid"),
    (Overloaded, 429, "too_many_requests"),
)


@dataclass(frozen=True)
class Limits:
    """What one server lets its studies use; every limit refuses with a message that names it.

    Parameters
    ----------
    max_studies
        Studies one server holds (creating another is 422).
    max_running_trials
        Running trials per study (an ask over it is 429).
    max_queued_asks
        Asks of one study waiting for their trial (one more is 429 with Retry-After).
    max_rollout_steps
        An MBOA study's rollouts x horizon x acquisition budget: the model steps one ask may simulate, which
        is what its time grows with (the presets need 0.4-2.4 million; checked at creation, 422).
    max_rollout_bytes
        The memory an MBOA ask's rollouts need at once: the common random numbers of eq. 11 (horizon x
        rollouts x actions) and the states of the largest batch of thetas (checked at creation, 422).
    """

    max_studies: int = 1000
    max_running_trials: int = 256
    max_queued_asks: int = 64
    max_rollout_steps: int = 25_000_000
    max_rollout_bytes: int = 512 * 1024 * 1024


def rollout_bytes(spec: StudySpec) -> int:
    """The bytes an ask's rollouts hold at once (see ``Limits.max_rollout_bytes``): the policy noise of every
    step and rollout, and per rollout of a batch of thetas its state, features and running return."""
    if spec.model is None:
        return 0
    S, A = spec.policy.observation_size, spec.policy.action_size
    model = spec.model
    noise = model.horizon * model.rollouts * A * 8
    width = S + A + len(model.transition_features) + len(model.reward_features) + 4
    batch = min(spec.acquisition.budget, 2 * spec.n_params + 1 + 64)  # DIRECT's largest batch, about
    return noise + batch * model.rollouts * width * 8 * 2


def check_limits(spec: StudySpec, limits: Limits) -> None:
    """Raise InvalidRequest when a study's asks would need more than ``limits`` allow."""
    if spec.model is None:
        return
    model = spec.model
    points = spec.acquisition.budget + (polish_budget(spec) if spec.acquisition.polish else 0)
    steps = model.rollouts * model.horizon * points
    if steps > limits.max_rollout_steps:
        raise InvalidRequest(
            f"model.rollouts x model.horizon x (acquisition.budget + the polish's points) = {model.rollouts} x "
            f"{model.horizon} x {points} = {steps} model steps per ask; this server allows at most "
            f"{limits.max_rollout_steps} (fewer rollouts, a shorter horizon, a smaller budget or polish_budget)"
        )
    needed = rollout_bytes(spec)
    if needed > limits.max_rollout_bytes:
        raise InvalidRequest(
            f"an ask of this study would hold {needed / 2**20:.0f} MiB of rollouts at once; this server "
            f"allows at most {limits.max_rollout_bytes / 2**20:.0f} MiB (fewer rollouts or a shorter horizon)"
        )


def max_tell_bytes(spec: StudySpec) -> int:
    """The largest JSON tell a study can need: its longest episode with every number at its longest (32 bytes
    with separators and spaces) and every row's brackets, and 64 KiB for the rest; at most
    ``MAX_REQUEST_BYTES``."""
    T, S, A = spec.episode_steps, spec.policy.observation_size, spec.policy.action_size
    numbers = (T + 1) * S + T * A + T
    rows = 2 * T + 1
    return min(MAX_REQUEST_BYTES, numbers * 32 + rows * 8 + 64 * 1024)


def request_error(error: Exception) -> tuple[int, str, str] | None:
    """(status, code, detail) of the reply to one of this module's errors, or None for any other."""
    for kind, status, code in REQUEST_ERRORS:
        if isinstance(error, kind):
            return status, code, str(error.args[0]) if error.args else code.replace("_", " ")
    return None


@dataclass
class PendingAsk:
    """An ask waiting for its trial: who asks, the lease it wants, and the future its trial is set on."""

    worker_id: str
    lease_seconds: float
    request_id: str | None = None
    future: Future = field(default_factory=Future)
    # Set (under the study's queue_lock) by the one answer its future gets: a deletion answers the asks of
    # its study at once, also those being computed, whose own answer then comes too late and is dropped.
    answered: bool = False


@dataclass
class StudyState:
    """One study in memory: its trials as a :class:`TrialTable` (the open ones whole, the complete ones in
    the store), the request ids of its asks, and its optimizer. A *retired* study (finished, no trial
    running) keeps its spec and its table: its request ids are read back from the store when a repeated ask
    needs them, and dropped again by :meth:`Studies.trim_memory`; its optimizer is gone (a finished study is
    never asked again)."""

    spec: StudySpec
    created_at: float
    optimizer: Optimizer | None
    table: TrialTable
    lock: threading.RLock = field(default_factory=threading.RLock)
    # Bumped by every change the optimizer sees; a suggestion computed ahead is valid for one version.
    version: int = 0
    # (version, trial id, future, snapshot, control): the suggestion computed ahead; ``control`` promotes it
    # once an ask waits for it, which lets it run while other studies' asks compute, or cancels it.
    prefetch: tuple[int, int, Future, Optimizer, AheadControl] | None = None
    # The name the compute processes keep this study's optimizer replica under (one per optimizer object).
    compute_key: str = field(default_factory=lambda: secrets.token_hex(8))
    # True while a batch of asks is computed: a suggestion computed ahead then would be for a state the
    # batch's commits are about to replace, so a tell meanwhile only asks for one (prefetch_wanted), which
    # is started when the batch is committed. Both guarded by ``lock``.
    computing: bool = False
    prefetch_wanted: bool = False
    # Asks waiting for the next batch, and whether a job of the ask executor is serving them; guarded by
    # queue_lock (never held while anything else is), so that queueing an ask never waits.
    pending: list[PendingAsk] = field(default_factory=list)
    serving: bool = False
    queue_lock: threading.Lock = field(default_factory=threading.Lock)
    # Request id -> trial id of every ask that carried one (rebuilt from the trials' info on start), and the
    # future of an ask with a request id that is queued or computing. Both guarded by queue_lock.
    _requests: RequestIndex | None = field(default_factory=RequestIndex)
    asking: dict[str, Future] = field(default_factory=dict)
    # Trial id -> how many tells and heartbeats of it have arrived and are not done: a lease never expires
    # under one of them. Guarded by queue_lock.
    arrivals: dict[int, int] = field(default_factory=dict)
    # The last ask's compute seconds: what Retry-After is based on.
    last_ask_seconds: float = 1.0
    # Retirement: how the request ids are read back from the store, and when they last were.
    reload: Callable[[], RequestIndex] | None = None
    retired: bool = False
    loaded_at: float = 0.0
    # Deleted (Studies.delete): set under ``lock`` and ``queue_lock`` once the store no longer has the
    # study. Every later request of it is StudyNotFound and nothing of it is written again. ``batch`` is
    # the batch of asks being computed (guarded by queue_lock), which a deletion answers at once.
    deleted: bool = False
    batch: list[PendingAsk] = field(default_factory=list)

    @property
    def requests(self) -> RequestIndex:
        if self._requests is None:
            with self.lock:
                if self._requests is None:
                    self._requests = self.reload()
                    self.loaded_at = time.monotonic()
        return self._requests

    @requests.setter
    def requests(self, requests: RequestIndex | None) -> None:
        self._requests = requests

    def requested(self, request_id: str) -> TrialRecord | None:
        """The trial an earlier ask with this request id created, or None."""
        trial_id = self.requests.candidate(request_id)
        trial = None if trial_id is None else self.table.get(trial_id)
        if trial is None or json.loads(trial.info_json).get("request_id") != request_id:
            return None  # none, or another request id of the same digest
        return trial

    def n_trials(self) -> int:
        return len(self.table)

    def count(self, state: str) -> int:
        return self.table.count(state)

    def best(self) -> TrialRecord | None:
        return self.table.best()

    def finished(self) -> bool:
        limit = self.spec.max_trials
        return limit is not None and self.count("complete") >= limit


def content_hash(value: float, arrays: tuple[np.ndarray, ...] | None, terminated: bool | None) -> str:
    """A digest of a tell's content: a retried tell with the same content has the same digest."""
    digest = hashlib.sha256(np.float64(value).tobytes())
    if arrays is not None:
        for array in arrays:
            digest.update(str(array.shape).encode())
            digest.update(np.ascontiguousarray(array, dtype="<f8").tobytes())
        digest.update(b"T" if terminated else b"F")
    return digest.hexdigest()


def check_lease(lease_seconds: float) -> None:
    """Refuse (InvalidRequest) a lease under ``MIN_LEASE_SECONDS`` (or not a number)."""
    if not lease_seconds >= MIN_LEASE_SECONDS:
        raise InvalidRequest(f"lease_seconds: at least {MIN_LEASE_SECONDS} s, got {lease_seconds}")


def new_secret() -> str:
    """A trial's secret: 32 random bytes, URL-safe base64."""
    return secrets.token_urlsafe(32)


def log_trial(event: str, trial: TrialRecord) -> None:
    """One INFO line for an ask (or add), a tell and the end of a trial: the study, the trial, its worker,
    the seconds (an ask's compute time; a tell's episode, from the ask's reply to the tell) and the beta
    (eq. 16) the theta was chosen with."""
    if not log.isEnabledFor(logging.INFO):
        return
    info = json.loads(trial.info_json)
    beta = info.get("beta")
    beta = "-" if beta is None else f"{beta:.3g}"
    if event == "tell":
        seconds = (trial.completed_at or trial.created_at) - trial.created_at
        detail = f"return={trial.value:.6g} length={trial.length}"
    elif event == "ask":
        seconds = info.get("seconds") or 0.0
        detail = f"source={info.get('source')}" + (" prefetched" if info.get("prefetched") else "")
    else:  # abandoned by its worker, or failed (lease, worker gone)
        seconds = None
        detail = f"reason={info.get('end_reason')!r}"
    took = "" if seconds is None else f" seconds={seconds:.3f}"
    log.info(
        "%s study=%s trial=%d worker=%s%s beta=%s %s",
        event if event in ("ask", "tell") else trial.state,
        trial.study,
        trial.id,
        trial.worker_id,
        took,
        beta,
        detail,
    )


def check_secret(trial: TrialRecord, secret: str | None) -> None:
    """Raise Forbidden unless ``secret`` is the trial's (compared in constant time). A trial stored before
    trials had secrets has none, and takes any."""
    expected = json.loads(trial.info_json).get("secret")
    if expected is None:
        return
    if secret is None or not hmac.compare_digest(secret.encode(), expected.encode()):
        raise Forbidden(
            f"trial {trial.id}: {'no' if secret is None else 'a wrong'} secret; tell, heartbeat and fail "
            "need the secret of the reply to the ask that created the trial"
        )


def trial_view(trial: TrialRecord, reveal_secret: bool = False) -> Trial:
    """The reply for a trial; ``reveal_secret`` only in the reply to the ask (or add) that created it."""
    info = json.loads(trial.info_json)
    return Trial(
        id=trial.id,
        study=trial.study,
        theta=[float(v) for v in trial.theta],
        state=trial.state,
        worker_id=trial.worker_id,
        lease_deadline=trial.lease_deadline if trial.state == "running" else None,
        return_=trial.value,
        length=trial.length,
        terminated=trial.terminated,
        created_at=trial.created_at,
        completed_at=trial.completed_at,
        requeued_from=trial.requeued_from,
        beta=info.get("beta"),
        model_mean=info.get("model_mean"),
        predicted_mean=info.get("predicted_mean"),
        predicted_sd=info.get("predicted_sd"),
        ask_seconds=info.get("seconds"),
        prefetched=info.get("prefetched"),
        source=info.get("source"),
        secret=info.get("secret") if reveal_secret else None,
    )


class Studies:
    """All studies of one server, backed by one store.

    Parameters
    ----------
    store
        Where every study, trial and trajectory is written before it is acknowledged.
    clock
        Seconds since the epoch; replaceable in tests.
    prefetch
        Compute the next suggestion in the background after every tell.
    ask_threads
        Threads computing asks; one study's asks are served by one of them at a time, in batches.
    compute_processes
        Worker processes the asks are computed in (:class:`~mboa.service.compute.Compute`); 0 computes them
        in the ask and prefetch threads themselves. ``mboa serve`` uses one more than there are such threads.
    limits
        What studies may use (:class:`Limits`).
    """

    def __init__(
        self,
        store: Store,
        clock: Callable[[], float] = time.time,
        prefetch: bool = True,
        ask_threads: int | None = None,
        limits: Limits | None = None,
        compute_processes: int = 0,
    ):
        self.store = store
        self.clock = clock
        self.limits = limits or Limits()
        # Where asks are computed. While an ask computes anywhere, a suggestion computed ahead (which no ask
        # waits for yet) pauses at its next checkpoint, so one study's prefetch never delays another's ask.
        self._compute = Compute(compute_processes)
        # After a tell, the next suggestion is computed in the background, so that the next ask (a robot
        # resetting, a worker starting its next episode) finds it ready. One thread: asks are CPU-bound.
        self._prefetcher = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="mboa-prefetch") if prefetch else None
        )
        self._askers = ThreadPoolExecutor(
            max_workers=ask_threads or os.cpu_count() or 2, thread_name_prefix="mboa-ask"
        )
        self._studies: dict[str, StudyState] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._watcher: threading.Thread | None = None
        self._held: dict[str, str] = {}  # study -> why another server serves it (StudyHeld's message)
        self._load()

    # -- rebuilding ----------------------------------------------------------------------------------------
    def _load(self) -> None:
        for stored in self.store.studies():
            try:  # two servers on one store never serve one study: this one serves what it can claim
                self.store.claim_study(stored.name)
            except StudyHeld as held:
                log.warning("not serving study %r: %s", stored.name, held)
                self._held[stored.name] = str(held)
                continue
            spec = StudySpec.model_validate_json(stored.spec_json)
            records = self.store.trials(spec.name)
            state = StudyState(spec, stored.created_at, None, self._table(spec.name, records))
            state.reload, state.requests = self._reader(spec.name), self._request_index(records)
            if self._retirable(state):  # finished: its trajectories are never read, it is never asked again
                self._retire(state)
            else:
                state.optimizer = self._rebuilt_optimizer(spec, records)
            self._studies[spec.name] = state

    def _rebuilt_optimizer(self, spec: StudySpec, records: list[TrialRecord]) -> Optimizer:
        """The study's optimizer as its trials left it: every completed trial observed in the order it was
        completed, the running trials running, the failed ones not yet asked again requeued."""
        optimizer = Optimizer(spec)
        trajectories = self.store.trajectories(spec.name)
        complete = sorted((t for t in records if t.state == "complete"), key=lambda t: (t.completed_at, t.id))
        for t in complete:
            stored_trajectory = trajectories.get(t.id)
            episode = None
            if stored_trajectory is not None:
                episode = EpisodeData(
                    stored_trajectory.states,
                    stored_trajectory.actions,
                    stored_trajectory.rewards,
                    stored_trajectory.terminated,
                )
            optimizer.observe(t.theta, t.value, episode)
        for t in records:
            if t.state == "running":
                optimizer.add_running(t.id, t.theta)
            elif t.state in ("failed", "abandoned") and not t.requeued:
                optimizer.add_running(t.id, t.theta)
                optimizer.abandon(t.id, requeue=True)
        return optimizer

    def _table(self, name: str, records: list[TrialRecord]) -> TrialTable:
        """The study's trial table, reading a complete trial back from this server's store."""
        return TrialTable(records, lambda trial_id: self.store.trial(name, trial_id))

    @staticmethod
    def _request_index(records: list[TrialRecord]) -> RequestIndex:
        """The trial of every request id a study's asks carried."""
        request_ids = [(json.loads(t.info_json).get("request_id"), t.id) for t in records]
        return RequestIndex(pair for pair in request_ids if pair[0] is not None)

    def _reader(self, name: str) -> Callable[[], RequestIndex]:
        return lambda: self._request_index(self.store.trials(name))

    # -- memory ----------------------------------------------------------------------------------------------
    @staticmethod
    def _retirable(state: StudyState) -> bool:
        """Finished, nothing running, no ask queued or computing, nothing computed ahead. Holds the lock."""
        with state.queue_lock:
            idle = not state.pending and not state.serving
        return (
            idle
            and not state.computing
            and state.prefetch is None
            and state.finished()
            and state.count("running") == 0
        )

    @staticmethod
    def _retire(state: StudyState) -> None:
        """Drop the request ids and the optimizer; the table stays (holds the lock)."""
        state.requests = None
        state.optimizer = None
        state.retired = True

    def trim_memory(self, read_back_seconds: float = READ_BACK_SECONDS) -> list[str]:
        """Retire the studies that are finished and idle, and drop again what was read back of retired
        ones more than ``read_back_seconds`` ago; returns the names of the studies it retired or dropped.
        A long-running server's memory then follows its active studies, not every trial it ever had."""
        trimmed = []
        for name in list(self._studies):
            state = self._studies.get(name)
            if state is None:  # deleted meanwhile
                continue
            with state.lock:
                if state.deleted:
                    continue
                read_back = state.retired and state._requests is not None
                if read_back and time.monotonic() - state.loaded_at < read_back_seconds:
                    continue
                if read_back or (not state.retired and self._retirable(state)):
                    self._retire(state)
                    trimmed.append(name)
        return trimmed

    # -- studies -------------------------------------------------------------------------------------------
    def create(self, spec: StudySpec) -> tuple[StudyState, bool]:
        """Create a study; creating the same spec again returns the existing study (created=False)."""
        with self._lock:
            existing = self._studies.get(spec.name)
            if existing is not None:
                if existing.spec == spec:
                    return existing, False
                raise Conflict(f"a study named {spec.name!r} exists with a different spec")
            if len(self._studies) >= self.limits.max_studies:
                raise InvalidRequest(
                    f"this server holds {len(self._studies)} studies, its limit (max_studies); "
                    "delete one or raise the limit"
                )
            check_limits(spec, self.limits)
            try:
                self.store.claim_study(spec.name)
            except StudyHeld as held:
                raise Conflict(str(held)) from None
            now = self.clock()
            try:
                self.store.create_study(spec.name, spec.model_dump_json(by_alias=True), now)
            except StudyExists:
                self.store.release_study(spec.name)
                raise Conflict(f"a study named {spec.name!r} exists in the store") from None
            state = StudyState(
                spec, now, Optimizer(spec), self._table(spec.name, []), reload=self._reader(spec.name)
            )
            self._studies[spec.name] = state
            log.info("create study=%s algorithm=%s params=%d", spec.name, spec.algorithm, spec.n_params)
            return state, True

    def get(self, name: str) -> StudyState:
        state = self._studies.get(name)
        if state is None:
            if name in self._held:
                raise Conflict(self._held[name])
            raise StudyNotFound(f"no study named {name!r}")
        return state

    def names(self) -> list[str]:
        studies = list(self._studies.items())  # one snapshot: a study may be deleted while this sorts
        return [name for name, _ in sorted(studies, key=lambda item: item[1].created_at)]

    def summaries(self, allowed: Callable[[str], bool] = lambda name: True) -> list[StudySummary]:
        """The summaries of the studies whose names ``allowed`` takes, oldest first (one deleted while this
        runs is left out)."""
        summaries = []
        for name in self.names():
            if allowed(name):
                with suppress(StudyNotFound):
                    summaries.append(self.summary(name))
        return summaries

    def delete(self, name: str) -> int:
        """Delete a study with all its trials and trajectories, from the store (one transaction) and from
        memory, and release its claim: the name can then be created again, with any spec. Returns how many
        trials it had.

        Its queued asks and those being computed are answered with StudyNotFound at once and its
        suggestion computed ahead is cancelled; a member of a batch that finishes computing afterwards is
        dropped, not written. Every later request of the study or of one of its trials (a tell, heartbeat
        or fail of a trial that was running) is StudyNotFound, and the lease watcher passes it by.

        Raises
        ------
        StudyNotFound
            No such study.
        Conflict
            Another server serves it: delete it there.
        """
        with self._lock:  # no create of the same name until it is gone
            state = self.get(name)
            with state.lock:  # no write of the study is under way (each is made under its lock)
                trials = self.store.delete_study(name)  # when this raises, nothing has changed
                with state.queue_lock:
                    state.deleted = True
                    waiting, state.pending = state.pending + state.batch, []
                if state.prefetch is not None:
                    self._cancel_prefetch(state)
                state.prefetch_wanted = False
                del self._studies[name]
            self.store.release_study(name)
        gone = self._deleted(state)
        self._answer([(pending, gone) for pending in waiting if not pending.future.done()], state)
        log.info("delete study=%s trials=%s", name, trials)
        return state.n_trials() if trials is None else trials

    @staticmethod
    def _deleted(state: StudyState) -> StudyNotFound:
        return StudyNotFound(f"study {state.spec.name!r} was deleted")

    def summary(self, name: str) -> StudySummary:
        state = self.get(name)
        with state.lock:
            best = state.best()
            return StudySummary(
                name=name,
                algorithm=state.spec.algorithm,
                n_params=state.spec.n_params,
                n_trials=state.n_trials(),
                n_complete=state.count("complete"),
                n_running=state.count("running"),
                best_return=None if best is None else best.value,
                created_at=state.created_at,
                finished=state.finished(),
            )

    def view(self, name: str) -> StudyView:
        return StudyView(**self.summary(name).model_dump(), spec=self.get(name).spec)

    # -- trials --------------------------------------------------------------------------------------------
    def _trial(self, state: StudyState, trial_id: int) -> TrialRecord:
        if state.deleted:
            raise self._deleted(state)
        trial = state.table.get(trial_id)
        if trial is None:
            raise TrialNotFound(f"study {state.spec.name!r} has no trial {trial_id}")
        return trial

    def ask(
        self,
        name: str,
        worker_id: str = "anonymous",
        lease_seconds: float = 60.0,
        request_id: str | None = None,
    ) -> TrialRecord:
        """Create a running trial with the optimizer's next theta, leased to ``worker_id``.

        Waits for the trial; asks arriving together are answered in one batch (see the module docstring).

        Parameters
        ----------
        name
            The study.
        worker_id
            Who runs the trial (its lease and ``fail_worker`` refer to it).
        lease_seconds
            How long the trial stays running without a heartbeat (at least ``MIN_LEASE_SECONDS``).
        request_id
            The client's id of this ask: an ask with an id already asked with in this study returns that
            trial (also while it is still being computed, and after a restart), so a lost reply can always be
            asked again and leaves no orphan trial.

        Returns
        -------
        TrialRecord
            The running trial, already in the store; its info holds the trial's secret.

        Raises
        ------
        StudyNotFound, StudyFinished, Overloaded, InvalidRequest
            No such study; its ``max_trials`` has no room for another trial; too many asks queued or trials
            running; a lease under the minimum.
        """
        return self.ask_future(name, worker_id, lease_seconds, request_id).result()

    def ask_future(
        self,
        name: str,
        worker_id: str = "anonymous",
        lease_seconds: float = 60.0,
        request_id: str | None = None,
    ) -> Future:
        """Queue an ask and return at once: the future is set to its :class:`TrialRecord` (or error).

        Never waits for a lock or a computation, so an event loop can await it (``asyncio.wrap_future``).

        Parameters
        ----------
        name, worker_id, lease_seconds, request_id
            As for :meth:`ask`.

        Returns
        -------
        concurrent.futures.Future
            Resolves to the running trial, or raises what :meth:`ask` would.
        """
        state = self.get(name)
        check_lease(lease_seconds)
        if state.deleted:
            raise self._deleted(state)
        if state.retired:  # finished for good: a repeated ask gets its trial, any other the budget's refusal
            answer: Future = Future()
            with state.lock:
                earlier = None if request_id is None else state.requested(request_id)
                if earlier is not None:
                    answer.set_result(earlier)
                else:
                    answer.set_exception(self._finished_error(state))
            return answer
        pending = PendingAsk(worker_id, lease_seconds, request_id)
        with state.queue_lock:
            if state.deleted:  # deleted since the check above: nothing would answer this ask
                raise self._deleted(state)
            if request_id is not None:
                earlier = self._earlier_ask(state, request_id)
                if earlier is not None:
                    return earlier
            if len(state.pending) >= self.limits.max_queued_asks:
                raise Overloaded(
                    f"study {name!r} has {len(state.pending)} asks queued, its limit (max_queued_asks)",
                    self._retry_after(state),
                )
            if request_id is not None:
                state.asking[request_id] = pending.future
            state.pending.append(pending)
            start, state.serving = not state.serving, True
        if start:
            try:
                self._askers.submit(self._serve_queue, state)
            except RuntimeError as error:  # closed
                self._fail_queue(state, error)
        return pending.future

    def _earlier_ask(self, state: StudyState, request_id: str) -> Future | None:
        """The answer of an ask with this request id (its future while it is queued or computing), or None.
        Holds queue_lock."""
        asking = state.asking.get(request_id)
        if asking is not None:
            return asking
        trial = state.requested(request_id)
        if trial is None:
            return None
        done: Future = Future()
        done.set_result(trial)
        return done

    @staticmethod
    def _retry_after(state: StudyState) -> int:
        """Seconds after which an ask refused for the queue's length is likely to find room."""
        return max(1, math.ceil(state.last_ask_seconds * max(len(state.pending), 1) / 4))

    def _serve_queue(self, state: StudyState) -> None:
        """Serve one batch of the study's queued asks, then, if more are queued, go to the back of the ask
        executor's queue: studies take turns, so a study whose workers keep asking never holds a thread
        while other studies' asks wait."""
        with state.queue_lock:
            batch, state.pending = state.pending, []
            if not batch:
                state.serving = False
                return
        try:
            self._serve(state, batch)
        except BaseException as error:  # every ask of the batch is answered, whatever happens
            self._answer([(p, error) for p in batch if not p.future.done()], state)
        with state.queue_lock:
            if not state.pending:
                state.serving = False
                return
        try:
            self._askers.submit(self._serve_queue, state)
        except RuntimeError as error:  # closed
            self._fail_queue(state, error)

    def _fail_queue(self, state: StudyState, error: BaseException) -> None:
        with state.queue_lock:
            batch, state.pending, state.serving = state.pending, [], False
        self._answer([(pending, error) for pending in batch if not pending.future.done()], state)

    def _serve(self, state: StudyState, batch: list[PendingAsk]) -> None:
        """One batch: reserve ids and snapshot under the lock, then compute each member outside it and commit
        it under it, so the first ask of a batch is answered as soon as its theta is known."""
        batch = [pending for pending in batch if pending.future.set_running_or_notify_cancel()]
        with state.queue_lock:
            state.batch = batch
        try:
            self._serve_batches(state, batch)
        finally:
            with state.queue_lock:
                state.batch = []
            with state.lock:
                self._batch_committed(state)

    def _serve_batches(self, state: StudyState, batch: list[PendingAsk]) -> None:
        while batch:
            if state.deleted:  # its asks were answered by the deletion
                self._answer([(pending, self._deleted(state)) for pending in batch], state)
                return
            with state.lock:
                if state.deleted:
                    continue
                state.computing = True
                self._expire(state, self.clock())
                limit, refused = state.spec.max_trials, []
                if limit is not None:
                    room = max(limit - state.count("complete") - state.count("running"), 0)
                    refused = [(pending, self._finished_error(state, room)) for pending in batch[room:]]
                    batch = batch[:room]
                room = max(self.limits.max_running_trials - state.count("running"), 0)
                refused += [(pending, self._running_error(state)) for pending in batch[room:]]
                batch = batch[:room]
                first_id = state.table.next_id
                ids = list(range(first_id, first_id + len(batch)))
                ahead = self._take_prefetch(state, first_id) if batch else None
                snapshot = state.optimizer.snapshot() if ahead is None else ahead[1]
            self._answer(refused, state)
            if batch:
                batch = self._compute_and_commit(state, batch, ids, snapshot, ahead)

    def _running_error(self, state: StudyState) -> Overloaded:
        return Overloaded(
            f"study {state.spec.name!r} has {state.count('running')} trials running, its limit "
            "(max_running_trials): tell or fail one first",
            self._retry_after(state),
        )

    def _compute_and_commit(
        self,
        state: StudyState,
        batch: list[PendingAsk],
        ids: list[int],
        snapshot: Optimizer,
        ahead: tuple[Future, Optimizer] | None,
    ) -> list[PendingAsk]:
        """Compute the batch's members one after another on ``snapshot`` and commit each; returns the asks
        that have to be computed again, on the study as it is now."""
        suggestions = self._suggestions(state, snapshot, ids, ahead)
        for position, pending in enumerate(batch):
            with self._compute.computing_ask():
                suggestion, prefetched = next(suggestions)  # no lock held
            state.last_ask_seconds = suggestion.info.seconds or state.last_ask_seconds
            with state.lock:
                answer = self._commit(state, pending, suggestion, prefetched, (position, len(batch)))
                if position == len(batch) - 1:
                    self._batch_committed(state)
            if answer is None:
                return batch[position:]  # a trial was added meanwhile
            self._answer([(pending, answer)], state)
            if isinstance(answer, BaseException):
                return batch[position + 1 :]  # the store failed: the rest as if this ask had not been
        return []

    def _suggestions(
        self, state: StudyState, snapshot: Optimizer, ids: list[int], ahead: tuple[Future, Optimizer] | None
    ) -> Iterator[tuple[Suggestion, bool]]:
        """The batch's suggestions, each computed when asked for, and whether it was computed ahead."""
        if ahead is not None:
            try:
                first = ahead[0].result()
            except Exception:  # the ask itself will raise it again, with a traceback where it belongs
                log.exception("a prefetched ask failed")
            else:
                yield first, True
                snapshot.adopt(first)  # the rest of the batch with it running (computed elsewhere, maybe)
                ids = ids[1:]
        members = self._compute.iter_batch(state.compute_key, snapshot, ids)
        try:
            for suggestion in members:
                yield suggestion, False
        finally:
            members.close()  # a batch cut short stops its computation at once

    @staticmethod
    def _answer(answers: list[tuple[PendingAsk, TrialRecord | BaseException]], state: StudyState) -> None:
        """Set the asks' futures, each once (an ask a deletion answered is passed over); a request id of an
        ask that failed may be asked with again."""
        with state.queue_lock:
            answers = [(pending, answer) for pending, answer in answers if not pending.answered]
            for pending, _ in answers:
                pending.answered = True
                if pending.request_id is not None and state.asking.get(pending.request_id) is pending.future:
                    del state.asking[pending.request_id]
        for pending, answer in answers:
            if isinstance(answer, BaseException):
                pending.future.set_exception(answer)
            else:
                log_trial("ask", answer)
                pending.future.set_result(answer)

    def _commit(
        self,
        state: StudyState,
        pending: PendingAsk,
        suggestion: Suggestion,
        prefetched: bool,
        batch: tuple[int, int],
    ) -> TrialRecord | BaseException | None:
        """Make one member of a batch a running trial, store first. Returns the trial, the store's error
        (nothing changed), or None when the study took a trial the batch did not know of. Holds the lock."""
        if state.deleted:  # computed for a study that is gone: nothing of it is written
            return self._deleted(state)
        if (
            suggestion.key != state.table.next_id
            or self._is_running(state, suggestion.theta)
            or self._finished_error(state) is not None
        ):
            return None
        trial, parent = self._trial_record(state, suggestion, pending, prefetched, batch)
        try:
            self.store.insert_trial(trial, parent)
        except BaseException as error:
            if parent is not None:
                parent.requeued = False
            return error
        state.table.put(trial)
        if pending.request_id is not None:
            with state.queue_lock:
                state.requests.add(pending.request_id, trial.id)
        state.optimizer.adopt(suggestion)
        state.version += 1
        return trial

    @staticmethod
    def _is_running(state: StudyState, theta: np.ndarray) -> bool:
        running = np.array(list(state.optimizer.running.values())).reshape(-1, len(theta))
        return bool(len(running)) and float(np.abs(running - theta).max(axis=1).min()) <= SAME_THETA_TOLERANCE

    def _trial_record(
        self,
        state: StudyState,
        suggestion: Suggestion,
        pending: PendingAsk,
        prefetched: bool,
        batch: tuple[int, int],
    ) -> tuple[TrialRecord, TrialRecord | None]:
        """The running trial of a suggestion, and the failed trial it requeues (marked requeued), if any.
        ``batch`` is (position, size) of the suggestion in the batch that computed it."""
        now = self.clock()
        info = {
            "source": suggestion.info.source,
            "prefetched": prefetched,
            "batch_position": batch[0],
            "batch_size": batch[1],
            "beta": suggestion.info.beta,
            "beta_clipped": suggestion.info.beta_clipped,
            "seconds": suggestion.info.seconds,
            "timings": suggestion.info.timings,
            "memo_hits": suggestion.info.memo_hits,
            "n_evaluations": suggestion.info.n_evaluations,
            "polish_evaluations": suggestion.info.polish_evaluations,
            "polish_improved": suggestion.info.polish_improved,
            "hyperparameters": suggestion.info.hyperparameters,
            "predicted_mean": suggestion.info.predicted_mean,
            "predicted_sd": suggestion.info.predicted_sd,
            "model_mean": suggestion.info.model_mean,
            "lease_seconds": pending.lease_seconds,
            "request_id": pending.request_id,
            "secret": new_secret(),
        }
        trial = TrialRecord(
            study=state.spec.name,
            id=suggestion.key,
            theta=suggestion.theta,
            state="running",
            created_at=now,
            worker_id=pending.worker_id,
            lease_deadline=now + pending.lease_seconds,
            requeued_from=suggestion.info.requeued_from,
            info_json=json.dumps(info),
        )
        parent = None
        if suggestion.info.requeued_from is not None:
            parent = state.table.get(suggestion.info.requeued_from)
            parent.requeued = True
        return trial, parent

    def add_trial(
        self,
        name: str,
        theta: list[float],
        worker_id: str = "anonymous",
        lease_seconds: float = 60.0,
        request_id: str | None = None,
    ) -> TrialRecord:
        """A running trial with a theta the user chose (e.g. a hand-designed controller), told like any other.
        A request id already used in this study returns that trial, as for :meth:`ask`."""
        state = self.get(name)
        check_lease(lease_seconds)
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (state.spec.n_params,):
            raise InvalidRequest(
                f"theta has {theta.size} values; study {name!r} has {state.spec.n_params} parameters"
            )
        if not np.all(np.isfinite(theta)) or np.abs(theta).max() > 1.0:
            raise InvalidRequest("theta must be finite and inside the search box [-1, 1]^d")
        with state.lock:
            if state.deleted:
                raise self._deleted(state)
            earlier = None if request_id is None else state.requested(request_id)
            if earlier is not None:
                return earlier
            self._check_budget(state)
            if state.count("running") >= self.limits.max_running_trials:
                raise self._running_error(state)
            trial_id = state.table.next_id
            now = self.clock()
            info = {"source": "user", "lease_seconds": lease_seconds, "request_id": request_id}
            trial = TrialRecord(
                study=name,
                id=trial_id,
                theta=theta,
                state="running",
                created_at=now,
                worker_id=worker_id,
                lease_deadline=now + lease_seconds,
                info_json=json.dumps({**info, "secret": new_secret()}),
            )
            self.store.insert_trial(trial)
            state.optimizer.add_running(trial_id, theta)
            state.version += 1
            state.table.put(trial)
            if request_id is not None:
                with state.queue_lock:
                    state.requests.add(request_id, trial_id)
            log_trial("ask", trial)
            return trial

    # -- requests of a trial's worker ---------------------------------------------------------------------
    @contextmanager
    def arrival(self, name: str, trial_id: int) -> Iterator[None]:
        """While a tell or heartbeat of a trial is on its way through the server (its body parsed, the lock
        waited for), the trial's lease does not expire: a transport enters this as soon as the request has
        arrived. Unknown studies and trials are left to the call itself to refuse."""
        state = self._studies.get(name)
        if state is None:
            yield
            return
        with state.queue_lock:
            state.arrivals[trial_id] = state.arrivals.get(trial_id, 0) + 1
        try:
            yield
        finally:
            with state.queue_lock:
                left = state.arrivals.pop(trial_id) - 1
                if left:
                    state.arrivals[trial_id] = left

    def max_tell_bytes(self, name: str) -> int:
        """The largest tell body this study can need (see :func:`max_tell_bytes`)."""
        return max_tell_bytes(self.get(name).spec)

    def check_tell_steps(self, name: str, steps: int) -> None:
        """Refuse (InvalidRequest) a tell of more steps than the study's episodes have, before it is read."""
        try:
            check_episode_steps(self.get(name).spec, steps)
        except ValueError as error:
            raise InvalidRequest(str(error)) from None

    def tell(
        self,
        name: str,
        trial_id: int,
        value: float,
        trajectory: Trajectory | None,
        secret: str | None = None,
        arrived: float | None = None,
    ) -> tuple[TrialRecord, bool]:
        """Complete a trial; returns (trial, replayed). A retry with the same content is a replay.

        ``secret`` is the trial's (Forbidden otherwise). A tell that arrives after its lease ran out (the
        trial failed) is still taken: the episode's data is kept.
        """
        with self.arrival(name, trial_id):
            return self._tell(name, trial_id, value, trajectory, secret)

    def _tell(
        self, name: str, trial_id: int, value: float, trajectory: Trajectory | None, secret: str | None
    ) -> tuple[TrialRecord, bool]:
        state = self.get(name)
        if not np.isfinite(value):
            raise InvalidRequest(f"return: must be a finite number, got {value}")
        arrays = None if trajectory is None else trajectory.arrays()
        terminated = None if trajectory is None else trajectory.terminated
        with state.lock:
            trial = self._trial(state, trial_id)
            check_secret(trial, secret)
            digest = content_hash(value, arrays, terminated)
            if trial.state == "complete":
                if trial.content_hash == digest:
                    return trial, True
                raise Conflict(f"trial {trial_id} is already complete with a different return or trajectory")
            if trial.state == "abandoned":
                raise Conflict(f"trial {trial_id} was abandoned by its worker and cannot be told")
            if trajectory is None and state.spec.needs_trajectories:
                needs = (
                    "an mboa study" if state.spec.algorithm == "mboa" else "a study with a behaviour kernel"
                )
                raise InvalidRequest(f"trajectory: {needs} needs the trajectory of every episode")
            if trajectory is not None:
                model = state.spec.model
                try:
                    check_trajectory_fits(state.spec, trajectory)
                    check_return_matches(
                        value, arrays[2], horizon_reward=0.0 if model is None else model.horizon_reward
                    )
                except ValueError as error:
                    raise InvalidRequest(str(error)) from None
            late = trial.state == "failed"
            completed = dataclasses.replace(
                trial,
                state="complete",
                value=float(value),
                completed_at=self.clock(),
                length=None if arrays is None else len(arrays[2]),
                terminated=terminated,
                content_hash=digest,
                lease_deadline=None,
            )
            stored = None if arrays is None else StoredTrajectory(*arrays, terminated)
            self.store.complete_trial(completed, stored)
            state.table.put(completed)
            episode = None if arrays is None else EpisodeData(*arrays, terminated)
            if state.optimizer is None:  # retired: the store has the episode, and nothing is asked again
                pass
            elif late:
                # A lease ran out but the episode finished after all: keep the data, and do not ask the
                # same theta again if it is still waiting to be.
                state.optimizer.withdraw_requeued(trial_id)
                state.optimizer.observe(completed.theta, completed.value, episode)
            else:
                state.optimizer.tell(trial_id, completed.value, episode)
            state.version += 1
            self._start_prefetch(state)
            log_trial("tell", completed)
            return completed, False

    def heartbeat(
        self,
        name: str,
        trial_id: int,
        secret: str | None = None,
        lease_seconds: float | None = None,
        arrived: float | None = None,
    ) -> TrialRecord:
        """Extend a running trial's lease to ``arrived`` (when the request arrived; default now) plus its
        lease length. ``secret`` is the trial's (Forbidden otherwise)."""
        with self.arrival(name, trial_id):
            state = self.get(name)
            with state.lock:
                trial = self._trial(state, trial_id)
                check_secret(trial, secret)
                if trial.state != "running":
                    raise Conflict(f"trial {trial_id} is {trial.state}, not running")
                if lease_seconds is None:
                    lease_seconds = json.loads(trial.info_json).get("lease_seconds", 60.0)
                deadline = (self.clock() if arrived is None else arrived) + lease_seconds
                trial.lease_deadline = max(trial.lease_deadline or deadline, deadline)
                self.store.update_trial(trial)
                return trial

    def fail(self, name: str, trial_id: int, secret: str | None = None, reason: str = "") -> TrialRecord:
        """A worker gives a running trial up: it is abandoned and its theta asked again. ``secret`` is the
        trial's (Forbidden otherwise)."""
        state = self.get(name)
        with state.lock:
            trial = self._trial(state, trial_id)
            check_secret(trial, secret)
            if trial.state == "abandoned":
                return trial
            if trial.state != "running":
                raise Conflict(f"trial {trial_id} is {trial.state}, not running")
            self._end(state, trial, "abandoned", reason)
            return trial

    def fail_worker(self, name: str, worker_id: str) -> list[TrialRecord]:
        """Fail every running trial held by a worker that is gone (e.g. its Zenoh liveliness token)."""
        state = self.get(name)
        with state.lock:
            if state.deleted:
                return []
            held = [t for t in state.table.open_trials() if t.state == "running" and t.worker_id == worker_id]
            for trial in held:
                self._end(state, trial, "failed", f"worker {worker_id} is gone")
            return held

    @classmethod
    def _check_budget(cls, state: StudyState) -> None:
        error = cls._finished_error(state)
        if error is not None:
            raise error

    @staticmethod
    def _finished_error(state: StudyState, ahead: int = 0) -> StudyFinished | None:
        """The error of an ask the ``max_trials`` budget has no room for (after ``ahead`` asks of the same
        batch), or None if there is room."""
        limit = state.spec.max_trials
        if limit is None or state.count("complete") + state.count("running") + ahead < limit:
            return None
        batch = f", {ahead} asked before this one in the same batch" if ahead else ""
        return StudyFinished(
            f"study {state.spec.name!r} has reached max_trials={limit} "
            f"({state.count('complete')} complete, {state.count('running')} running{batch})"
        )

    def _end(self, state: StudyState, trial: TrialRecord, new_state: str, reason: str) -> None:
        info = json.loads(trial.info_json)
        info["end_reason"] = reason
        trial.state, trial.lease_deadline, trial.info_json = new_state, None, json.dumps(info)
        self.store.update_trial(trial)
        state.optimizer.abandon(trial.id, requeue=True)
        state.version += 1
        log_trial("end", trial)

    # -- suggestions computed ahead ------------------------------------------------------------------------
    def _batch_committed(self, state: StudyState) -> None:
        """Under the lock, once a batch's last member is committed (or the batch ended otherwise): start the
        suggestion a tell asked for meanwhile, now that the state it is for is known."""
        state.computing = False
        if state.prefetch_wanted:
            state.prefetch_wanted = False
            self._start_prefetch(state)

    def _start_prefetch(self, state: StudyState) -> None:
        """Compute the next ask's suggestion in the background, on a snapshot of the optimizer (deferred to
        the end of a batch being computed: see ``StudyState.computing``)."""
        if self._prefetcher is None or state.deleted or state.finished():
            state.prefetch = None
            return
        if state.computing:
            if state.prefetch is not None:
                self._cancel_prefetch(state)
            state.prefetch_wanted = True
            return
        if state.prefetch is not None:
            self._cancel_prefetch(state)  # computed for a state that is gone
        trial_id = state.table.next_id
        snapshot = state.optimizer.snapshot()
        control = AheadControl()
        future = self._prefetcher.submit(
            self._compute.ask_ahead, state.compute_key, snapshot, trial_id, control
        )
        state.prefetch = (state.version, trial_id, future, snapshot, control)

    @staticmethod
    def _cancel_prefetch(state: StudyState) -> None:
        """Stop the suggestion being computed ahead: not started, it never starts; running, it stops at its
        next checkpoint."""
        _, _, future, _, control = state.prefetch
        future.cancel()
        control.cancel()
        state.prefetch = None

    @staticmethod
    def _take_prefetch(state: StudyState, trial_id: int) -> tuple[Future, Optimizer] | None:
        """The suggestion being computed ahead for exactly this state and trial id (future, snapshot), or
        None; a suggestion computed for another state is dropped, and so is one that has not started (it may
        wait behind another study's paused prefetch: the ask computes it itself). Does not wait for it."""
        prefetch, state.prefetch = state.prefetch, None
        if prefetch is None:
            return None
        version, prefetched_id, future, snapshot, control = prefetch
        if version != state.version or prefetched_id != trial_id or future.cancel():
            future.cancel()
            control.cancel()  # stale: it stops at its next checkpoint
            return None
        control.promote()  # an ask waits for it now: it no longer pauses for other asks
        return future, snapshot

    def _expire(self, state: StudyState, now: float) -> list[TrialRecord]:
        """Fail the running trials whose lease ran out, except those with a tell or heartbeat on its way."""
        with state.queue_lock:
            arriving = set(state.arrivals)
        expired = [
            t
            for t in state.table.open_trials()
            if t.state == "running"
            and t.lease_deadline is not None
            and t.lease_deadline < now
            and t.id not in arriving
        ]
        for trial in expired:
            self._end(state, trial, "failed", "lease expired")
        return expired

    def expire_leases(self) -> list[TrialRecord]:
        """Fail every running trial whose lease has run out; their thetas are asked again."""
        expired = []
        for name in list(self._studies):
            state = self._studies.get(name)
            if state is None:  # deleted meanwhile
                continue
            with state.lock:
                if not state.retired and not state.deleted:  # nothing runs in a retired study
                    expired += self._expire(state, self.clock())
        return expired

    def trials(self, name: str, state_filter: str | None = None) -> list[TrialRecord]:
        """The study's trials in id order (with ``state_filter``, those in that state): the store's rows,
        read without the study's lock, with the open trials as they are in memory afterwards."""
        state = self.get(name)
        stored = self.store.trials(state.spec.name)
        with state.lock:
            if state.deleted:
                raise self._deleted(state)
            trials = state.table.merged(stored)
        return [t for t in trials if state_filter is None or t.state == state_filter]

    def trial(self, name: str, trial_id: int) -> TrialRecord:
        state = self.get(name)
        with state.lock:
            return self._trial(state, trial_id)

    def trajectory(self, name: str, trial_id: int) -> StoredTrajectory | None:
        state = self.get(name)
        self.trial(name, trial_id)
        return self.store.trajectory(state.spec.name, trial_id)

    def best(self, name: str) -> TrialRecord | None:
        state = self.get(name)
        with state.lock:
            return state.best()

    def diagnostics(self, name: str) -> ModelDiagnostics:
        """The study's model diagnostics (``model_diagnostics``: held-out one-step errors of eq. 18, the
        correlation of m(theta) at ask time with the returns, the last betas), computed like an ask, off
        the server's threads, on its completed trials and their stored episodes."""
        state = self.get(name)
        trials = self.trials(name)
        complete = sorted((t for t in trials if t.state == "complete"), key=lambda t: (t.completed_at, t.id))
        stored = self.store.trajectories(name)
        with_episode = [t for t in complete if stored.get(t.id) is not None]
        episodes = [
            EpisodeData(s.states, s.actions, s.rewards, s.terminated)
            for s in (stored[t.id] for t in with_episode)
        ]
        thetas = [t.theta for t in with_episode]
        infos = {t.id: json.loads(t.info_json) for t in trials}
        model_returns = [(infos[t.id].get("model_mean"), t.value) for t in complete]
        betas = [infos[t.id].get("beta") for t in trials]
        fitted = [infos[t.id] for t in trials if infos[t.id].get("source") == "acquisition"]
        at_bounds = ((fitted[-1].get("hyperparameters") or {}).get("at_bounds") or []) if fitted else []
        # compute.call passes positional arguments only (they cross to a worker process)
        return self._compute.call(
            model_diagnostics, state.spec, episodes, model_returns, betas, thetas, at_bounds
        )

    # -- background ----------------------------------------------------------------------------------------
    def start_lease_watcher(self, interval: float = 1.0) -> None:
        """A daemon thread failing expired leases every ``interval`` seconds (and trimming memory)."""

        def watch() -> None:
            while not self._stop.wait(interval):
                self.expire_leases()
                self.trim_memory()

        self._watcher = threading.Thread(target=watch, name="mboa-lease-watcher", daemon=True)
        self._watcher.start()

    def close(self) -> None:
        """Finish the asks being computed, refuse queued and later ones, stop the threads, close the store."""
        self._askers.shutdown(wait=True, cancel_futures=True)
        for state in list(self._studies.values()):
            self._fail_queue(state, RuntimeError("the service is shutting down"))
        if self._prefetcher is not None:
            for state in list(self._studies.values()):
                with state.lock:
                    if state.prefetch is not None:
                        self._cancel_prefetch(state)
            self._prefetcher.shutdown(wait=True, cancel_futures=True)
        self._compute.close()
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(timeout=5)
        self.store.close()

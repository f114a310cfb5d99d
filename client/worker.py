"""Rollout workers: run a policy in a Gymnasium-style environment and report whole episodes to a study.

``run_episode`` is the one place an episode is run (used by remote workers and by the in-process demo);
``run_worker`` is the loop: ask, run, tell, with a heartbeat thread keeping the trial's lease alive.

A worker never dies of an outage of the server. Every ask carries a request id, the same in every attempt
of it, so a repeated ask gets the trial the first one created (an ask whose reply was lost leaves no orphan).
Every tell is written to the worker's spool (:mod:`mboa.client.spool`) before it is sent and deleted once
the server acknowledged it; a worker started on the spool sends what an earlier one left there. A request
the server does not answer is tried again with backoff (at most 1 s apart) until its deadline, the end of the
trial's lease; past it the worker goes on waiting (at most 3 s apart), since a late tell is kept too. It
says once that it waits, and what for, every ``REPORT_SECONDS`` while it does, and once when the server is
back.
"""

from __future__ import annotations

import logging
import random
import re
import threading
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from mboa.client.policies import Policy
from mboa.client.schema import DIAGNOSTICS_PATH, LOW_BETA, LOW_BETA_ASKS, StudySpec, Trajectory, Trial
from mboa.client.spool import Spool, SpooledTell
from mboa.client.study import ServiceError, ServiceUnavailableError, StudyFinishedError, new_request_id

log = logging.getLogger("mboa.worker")

T = TypeVar("T")

# Error replies that say the server is (re)starting, overloaded or failing for now, not that the request
# is wrong: a request refused with one of these is sent again, like one that got no reply.
TRANSIENT_STATUSES = frozenset({429, 500, 502, 503, 504})
REPORT_SECONDS = 10.0  # how often a worker that waits says so again
RETRY_BACKOFF_SECONDS = 1.0  # the longest pause between two attempts before the deadline
WAIT_BACKOFF_SECONDS = 3.0  # and past it
MAX_RETRY_AFTER_SECONDS = 60.0  # a busy server's Retry-After is followed up to this
_GAVE_UP = re.compile(r" \(gave up after [0-9.]+ s\)$")


class Env(Protocol):
    """The part of the Gymnasium ``Env`` API a worker uses."""

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]: ...

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]: ...


def episode_rng(seed: int, worker_id: str) -> np.random.Generator:
    """The random numbers of a worker's episodes (start states, policy noise): a function of its seed and id
    only, so an in-process run that draws from the same generator replays the worker's episodes exactly."""
    return np.random.default_rng([seed, zlib.crc32(worker_id.encode())])


def run_episode(
    env: Env, policy: Policy, theta: np.ndarray, rng: np.random.Generator, max_steps: int | None = None
) -> tuple[float, Trajectory]:
    """Run one episode of ``policy`` with parameters ``theta``; returns (return, trajectory).

    The episode ends when the environment says terminated or truncated, or after ``max_steps``.
    ``trajectory.terminated`` is the environment's ``terminated`` flag of the last step. The stored actions
    are those the environment applied: ``env.applied_action(action)`` when the environment has it (the
    Gymnasium adapter: the action cast to its space's dtype and clipped to its bounds), else the policy's.
    """
    applied_action = getattr(env, "applied_action", None)
    theta = policy.check_theta(theta)
    observation, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
    states = [np.asarray(observation, dtype=float).ravel()]
    actions, rewards = [], []
    terminated = False
    step = 0
    while max_steps is None or step < max_steps:
        noise = policy.draw_noise(rng, ())
        action = policy.act(theta, states[-1], noise)
        observation, reward, terminated, truncated, _ = env.step(action)
        states.append(np.asarray(observation, dtype=float).ravel())
        stored = action if applied_action is None else applied_action(action)
        actions.append(np.asarray(stored, dtype=float).ravel())
        rewards.append(float(reward))
        step += 1
        if terminated or truncated:
            break
    trajectory = Trajectory.from_arrays(
        np.array(states),
        np.array(actions).reshape(len(actions), policy.action_size),
        np.array(rewards),
        terminated,
    )
    return float(np.sum(rewards)), trajectory


class Patience:
    """Sends one request until the server answers it, through any outage, saying what it waits for.

    Parameters
    ----------
    endpoint
        Where the server is (for the log lines).
    what
        What the request does, for the log lines: "send the tell of trial 3 of study pole".
    deadline
        ``time.monotonic()`` by which it should have been answered (the end of the trial's lease): until
        then attempts are at most ``RETRY_BACKOFF_SECONDS`` apart, afterwards ``WAIT_BACKOFF_SECONDS``.
    past_deadline
        Logged once when the deadline passes with the request still unanswered.
    """

    def __init__(
        self,
        endpoint: str,
        what: str,
        deadline: float | None = None,
        past_deadline: str | None = None,
        sleep: Callable[[float], Any] = time.sleep,
    ):
        self.endpoint, self.what, self.deadline, self.past_deadline = endpoint, what, deadline, past_deadline
        self._sleep = sleep
        self.waited = 0.0  # seconds this request waited for the server (0: answered at once)

    def call(self, send: Callable[[], T]) -> T:
        """``send()``'s answer; raises what ``send`` raises for anything but the server's absence."""
        started: float | None = None
        last_report = 0.0
        reported_deadline = False
        attempt = 0
        while True:
            retry_after = None
            try:
                answer = send()
            except ServiceUnavailableError as error:
                reason = _GAVE_UP.sub("", error.reason)  # the endpoint is in the line already
            except ServiceError as error:
                if error.status not in TRANSIENT_STATUSES:
                    raise
                reason = str(error)
                retry_after = getattr(error, "retry_after", None)  # a 429's Retry-After, when given
            else:
                if started is not None:
                    self.waited = time.monotonic() - started
                    log.warning(
                        "the MBOA server at %s is back after %.1f s: done, %s",
                        self.endpoint,
                        self.waited,
                        self.what,
                    )
                return answer
            now = time.monotonic()
            if started is None:
                started = last_report = now
                log.warning("waiting for the MBOA server at %s to %s (%s)", self.endpoint, self.what, reason)
            elif now - last_report >= REPORT_SECONDS:
                last_report = now
                log.warning(
                    "still waiting for the MBOA server at %s to %s, for %.0f s now (%s)",
                    self.endpoint,
                    self.what,
                    now - started,
                    reason,
                )
            late = self.deadline is not None and now >= self.deadline
            if late and not reported_deadline and self.past_deadline:
                log.warning("%s", self.past_deadline)
            reported_deadline = reported_deadline or late
            attempt += 1
            longest = WAIT_BACKOFF_SECONDS if late else RETRY_BACKOFF_SECONDS
            pause = random.uniform(0.5, 1.0) * min(0.1 * 2 ** min(attempt, 10), longest)
            if isinstance(retry_after, int | float) and retry_after > 0:
                pause = max(pause, min(float(retry_after), MAX_RETRY_AFTER_SECONDS))
            self._sleep(pause)


class BetaWatch:
    """Says when beta has stayed below ``LOW_BETA`` for ``LOW_BETA_ASKS`` asks in a row, once per stretch.

    beta (eq. 16, clipped to [0, 1]) is the weight of the model's predicted return m(theta) (eq. 11) in the
    GP's prior mean (eq. 12); near 0 the model is not being used and MBOA searches as BOA does. ``observe``
    takes the beta of each ask (``Trial.beta``; None for an ask that fitted none: the initial design, a
    requeued theta, a BOA study, which neither extends nor ends a stretch) and returns the warning on the
    ask that completes a stretch, None otherwise; a beta of at least ``LOW_BETA`` ends the stretch, so a
    later one is reported again.
    """

    def __init__(self, study: str, threshold: float = LOW_BETA, asks: int = LOW_BETA_ASKS):
        self.study, self.threshold, self.asks = study, threshold, asks
        self._low: list[float] = []

    def observe(self, beta: float | None) -> str | None:
        if beta is None:
            return None
        if not beta < self.threshold:
            self._low = []
            return None
        self._low.append(float(beta))
        if len(self._low) != self.asks:
            return None
        betas = ", ".join(f"{b:.3g}" for b in self._low)
        return (
            f"beta has stayed below {self.threshold} for {self.asks} asks in a row on study {self.study} "
            f"({betas}): the model is not being used, so MBOA searches as BOA does; see GET "
            f"{DIAGNOSTICS_PATH.format(name=self.study)} for the model's held-out one-step errors and the "
            "correlation of its predicted returns with the realized ones"
        )


class _Heartbeat:
    """Extends a trial's lease every ``interval`` seconds until stopped (at once too, with ``at_once``);
    ``extended_at`` is the ``time.monotonic()`` of the last extension (or of the start)."""

    def __init__(self, beat: Callable[[], Any], interval: float, trial_id: int, at_once: bool = False):
        self._beat, self._interval, self._trial_id, self._at_once = beat, interval, trial_id, at_once
        self.extended_at = time.monotonic()
        self._failing = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="mboa-heartbeat")

    def _run(self) -> None:
        if self._at_once and not self._beat_once():
            return
        while not self._stop.wait(self._interval):
            if not self._beat_once():
                return

    def _beat_once(self) -> bool:
        """One beat; False when there is no point in beating again (the trial is no longer running). The
        first of a run of failed beats is logged (as a warning), the others only at debug level."""
        sent = time.monotonic()
        try:
            self._beat()
        except ServiceError as error:
            if self._stop.is_set():
                return False  # an answer that arrived after the tell: nothing to say
            if error.status == 409:
                log.warning(
                    "trial %s is no longer running (%s); the episode goes on, and its tell will be kept "
                    "as a late one",
                    self._trial_id,
                    error.detail,
                )
                return False
            self._missed(error)
        except Exception as error:  # a missed beat is not fatal; the lease may still hold
            if not self._stop.is_set():
                self._missed(error)
        else:
            self.extended_at = sent
            self._failing = False
        return True

    def _missed(self, error: Exception) -> None:
        log.log(
            logging.DEBUG if self._failing else logging.WARNING,
            "heartbeat of trial %s failed: %s",
            self._trial_id,
            error,
        )
        self._failing = True

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        # A beat may be waiting for a server that is away: it is not waited for (the thread is a daemon and
        # whatever it is told afterwards is ignored).
        self._stop.set()
        self._thread.join(timeout=0.05)


def run_worker(
    study,
    env: Env,
    *,
    episodes: int | None = None,
    worker_id: str = "worker",
    seed: int = 0,
    lease_seconds: float = 60.0,
    on_episode: Callable[[Trial, float, Trajectory], None] | None = None,
    spool: Spool | str | Path | None = None,
    on_replayed: Callable[[Trial, SpooledTell], None] | None = None,
) -> list[Trial]:
    """Ask, run, tell until the study is finished or this worker has run ``episodes`` episodes.

    Parameters
    ----------
    study
        A client ``Study`` (HTTP or Zenoh): ``ask``, ``tell``, ``heartbeat``, ``fail`` and ``spec``. Its
        client is best made with ``retries=0``: the worker does the waiting itself, and says what for.
    env
        A Gymnasium-style environment for the study's task.
    on_episode
        Called with (trial as told, return, trajectory) once the server acknowledged an episode's tell.
    spool
        Where tells wait for their acknowledgement (a directory, or a :class:`Spool`); the tells an earlier
        worker left there for this study are sent first (``on_replayed`` is called for each). None: they
        wait in memory only, and are lost with the process.

    When beta has stayed below 0.1 for five of this worker's asks in a row, it logs a warning (once per
    stretch, :class:`BetaWatch`) pointing at the study's diagnostics.

    Returns the trials this worker completed (not those sent from the spool). Raises what the server
    refuses for good (a 4xx reply: a wrong spec, token or secret); never gives up on a server that is away.
    """
    spec: StudySpec = study.spec
    endpoint = study.client.endpoint
    policy = Policy(spec.policy)
    max_steps = spec.model.horizon if spec.model is not None else None
    rng = episode_rng(seed, worker_id)
    if isinstance(spool, str | Path):
        spool = Spool(spool)
    if spool is not None:
        send_spooled(study, spool, on_replayed)
    told: list[Trial] = []
    beta_watch = BetaWatch(study.name)
    while episodes is None or len(told) < episodes:
        try:
            trial, waited = _ask(study, endpoint, worker_id, lease_seconds)
        except StudyFinishedError:
            break
        low_beta = beta_watch.observe(trial.beta)
        if low_beta is not None:
            log.warning("%s", low_beta)  # mboa worker logs warnings to stderr
        beat = _Heartbeat(lambda t=trial: study.heartbeat(t), lease_seconds / 3, trial.id, at_once=waited)
        try:
            with beat:
                ret, trajectory = run_episode(env, policy, np.asarray(trial.theta), rng, max_steps)
        except BaseException as error:
            try:
                study.fail(trial, reason=f"{type(error).__name__}: {error}")
            except Exception as failed:
                log.warning("could not fail trial %s: %s", trial.id, failed)
            raise
        told.append(
            _tell(study, endpoint, spool, worker_id, trial, ret, trajectory, beat.extended_at + lease_seconds)
        )
        if on_episode is not None:
            on_episode(told[-1], ret, trajectory)
    return told


def _ask(study, endpoint: str, worker_id: str, lease_seconds: float) -> tuple[Trial, bool]:
    """A running trial for this worker, and whether the ask had to wait for the server."""
    while True:
        request_id = new_request_id()  # one per trial wanted: its repeats get the trial it created
        patience = Patience(
            endpoint,
            f"answer an ask of worker {worker_id} on study {study.name}",
            deadline=time.monotonic() + lease_seconds,
        )
        try:
            trial = patience.call(
                lambda rid=request_id: study.ask(
                    worker_id=worker_id, lease_seconds=lease_seconds, request_id=rid
                )
            )
        except BaseException:  # stopped (Ctrl-C, SIGTERM) while the ask was in flight
            _give_back_asked(study, worker_id, lease_seconds, request_id)
            raise
        if trial.state == "running":
            return trial, patience.waited > 0
        # The ask had created this trial before the server went away, and its lease ran out meanwhile: it
        # is failed (its theta will be asked again), and this worker needs a new one.
        log.warning("trial %s of the repeated ask is %s; asking for another", trial.id, trial.state)


#: How long a stopping worker waits to give back the trial of an ask it was stopped in.
GIVE_BACK_SECONDS = 5.0


def _give_back_asked(study, worker_id: str, lease_seconds: float, request_id: str) -> None:
    """Fail the trial that the ask of ``request_id`` created, if it did: the server may create it after the
    worker stopped waiting. The ask is repeated with the same request id (a repeat returns the trial the
    request made, waiting for it if it is still being computed) and its trial failed, so that its theta is
    asked again now rather than when its lease runs out. At most GIVE_BACK_SECONDS, in a thread: a server
    that is away or slow does not hold up the stop (the lease then returns the trial)."""

    def give_back() -> None:
        try:
            trial = study.ask(worker_id=worker_id, lease_seconds=lease_seconds, request_id=request_id)
            if trial.state == "running":
                study.fail(trial, reason="the worker stopped while asking")
        except Exception as error:
            log.warning("could not give back the trial of an interrupted ask: %s", error)

    thread = threading.Thread(target=give_back, name="mboa-give-back", daemon=True)
    thread.start()
    thread.join(GIVE_BACK_SECONDS)


def _tell(
    study,
    endpoint: str,
    spool: Spool | None,
    worker_id: str,
    trial: Trial,
    ret: float,
    trajectory: Trajectory,
    lease_end: float,
) -> Trial:
    """Spool the tell, send it until the server acknowledges it, and delete it from the spool."""
    entry = (
        None if spool is None else spool.put(study.name, trial.id, trial.secret, ret, trajectory, worker_id)
    )
    kept = f"in {entry.path}" if entry is not None else "in memory (no spool)"
    patience = Patience(
        endpoint,
        f"send the tell of trial {trial.id} of study {study.name}",
        deadline=lease_end,
        past_deadline=f"the lease of trial {trial.id} of study {study.name} has run out; its tell is kept "
        f"{kept} and will be sent when the server is back (a late tell is kept)",
    )
    try:
        acknowledged = patience.call(lambda: study.tell(trial, ret, trajectory))
    except ServiceError as error:
        if entry is not None:
            where = spool.reject(entry, str(error))
            log.error("the server refused the tell of trial %s (%s); kept in %s", trial.id, error, where)
        raise
    except BaseException:
        if entry is not None:
            spool.release(entry)  # a later worker on this spool sends it
        raise
    if entry is not None:
        spool.done(entry)
    return acknowledged


def send_spooled(
    study, spool: Spool, on_replayed: Callable[[Trial, SpooledTell], None] | None = None
) -> list[Trial]:
    """Send the tells of ``study`` that an earlier worker left in ``spool`` (and no live one holds), each
    until the server acknowledges it; one the server refuses is moved to ``rejected/`` and logged. Returns
    the acknowledged trials."""
    endpoint = study.client.endpoint
    sent: list[Trial] = []
    for entry in spool.pending(study.name):
        patience = Patience(
            endpoint, f"send the spooled tell of trial {entry.trial_id} of study {study.name}"
        )
        try:
            acknowledged = patience.call(
                lambda e=entry: study.tell(e.trial_id, e.ret, e.trajectory, secret=e.secret)
            )
        except ServiceError as error:
            where = spool.reject(entry, str(error))
            log.error(
                "the server refused the spooled tell of trial %s (%s); moved to %s",
                entry.trial_id,
                error,
                where,
            )
            continue
        except BaseException:
            spool.release(entry)
            raise
        spool.done(entry)
        log.warning(
            "sent the tell of trial %s of study %s from the spool %s",
            entry.trial_id,
            study.name,
            spool.directory,
        )
        sent.append(acknowledged)
        if on_replayed is not None:
            on_replayed(acknowledged, entry)
    return sent

"""Where asks are computed: in processes of their own (the server's default), or in the calling thread.

The optimizer's numerics (Algorithm 2: the model fit, the rollouts of eq. 11, the GP fit of eq. 15-16 and
DIRECT over eq. 5-6) hold the GIL for most of an ask. Run in the server's threads, they kept the event loop
from answering ``/healthz`` and reads for up to 100-200 ms at a time and capped the server at one core.
:class:`Compute` with ``processes > 0`` runs them in worker processes instead: the server's threads only wait
on a pipe (the GIL released), and every core computes.

Replicas. A worker process keeps one replica :class:`Optimizer` per study it has served (the last
``MAX_REPLICAS``, least recently used dropped first) and is sent only what its replica lacks
(``Optimizer.state_since``: the completed trials it has not seen, the running and requeued thetas, the next
key). The replica keeps its data version (steps 1-4 and the memo of eq. 11), so a study's asks between two
tells fit the model and the GP once, as in one process. A process is chosen idle, preferring one that holds
the study's replica. Suggestions come back without their data version; the server's optimizer never
computes and holds none.

Priority. Work computed ahead (a suggestion prefetched after a tell) pauses at the optimizer's checkpoints
while any ask computes, anywhere in the server, unless an ask now waits for it (``AheadControl.promote``);
stale work stops at its next checkpoint (``AheadControl.cancel``). The count of asks computing and the flags
live in shared memory, read by the worker processes.

A worker process that dies (killed, out of memory) is replaced; the computation it was running is tried
once more on the replacement if nothing of it was handed out yet. Worker processes die with the server
(``PR_SET_PDEATHSIG`` on Linux; elsewhere when their pipe closes). Each pins BLAS to one thread: the
optimizer's matrices are small and a second BLAS thread only slows it (measured 4-16x).
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from typing import Any, TypeVar

from mboa.client.schema import StudySpec
from mboa.service.optimizer.mboa import Optimizer, OptimizerState, Suggestion

log = logging.getLogger("mboa.compute")
T = TypeVar("T")

MAX_REPLICAS = 64  # per worker process: the studies whose replicas it keeps
PAUSE_SECONDS = 0.02  # how often paused work computed ahead looks again
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
# Flags of one worker process in shared memory: stop at the next checkpoint; the work is computed ahead
# (it pauses while asks compute); an ask waits for it (it no longer pauses).
CANCEL, AHEAD, PROMOTED = 0, 1, 2


class Cancelled(Exception):
    """Work computed ahead that was cancelled (it was for a state that is gone)."""


class ComputeError(RuntimeError):
    """A worker process died while computing."""


class AheadControl:
    """Pause, promote and cancel one suggestion computed ahead, wherever it runs."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.promoted = False
        self.cancelled = False
        self._flags = None  # the flags of the worker process running it, while it runs there

    def promote(self) -> None:
        """An ask waits for it now: it no longer pauses for other asks."""
        with self._lock:
            self.promoted = True
            if self._flags is not None:
                self._flags[PROMOTED] = 1

    def cancel(self) -> None:
        """It is stale: it stops at its next checkpoint (and raises :class:`Cancelled`)."""
        with self._lock:
            self.cancelled = True
            if self._flags is not None:
                self._flags[CANCEL] = 1

    def _attach(self, flags) -> None:
        with self._lock:
            flags[CANCEL], flags[AHEAD], flags[PROMOTED] = int(self.cancelled), 1, int(self.promoted)
            self._flags = flags

    def _detach(self) -> None:
        with self._lock:
            self._flags = None


def _checkpoint(asks_computing, cancel: bool, ahead: bool, promoted: bool) -> bool:
    """Whether work with these flags should wait (raises Cancelled when it should stop)."""
    if cancel:
        raise Cancelled()
    return ahead and not promoted and asks_computing.value > 0


def _pause_while(should_wait) -> None:
    while should_wait():
        time.sleep(PAUSE_SECONDS)


class Compute:
    """Computes the suggestions of every study of one server.

    Parameters
    ----------
    processes
        Worker processes; 0 computes in the calling thread. The server uses one more than it has threads
        that compute (its ask threads and its prefetch thread), so a process is always free.
    """

    def __init__(self, processes: int = 0):
        self._asks_computing = multiprocessing.RawValue(ctypes.c_int, 0)
        self._count_lock = threading.Lock()
        self._workers: list[_Worker] = []
        self._idle: list[_Worker] = []
        self._idle_changed = threading.Condition()
        self._closed = False
        if processes > 0:
            context = multiprocessing.get_context("spawn")
            self._context = context
            for _ in range(processes):
                self._workers.append(_Worker.start(context, self._asks_computing))
            self._idle = list(self._workers)

    @property
    def processes(self) -> int:
        return len(self._workers)

    def pids(self) -> list[int]:
        return [worker.process.pid for worker in self._workers]

    @contextmanager
    def computing_ask(self) -> Iterator[None]:
        """Count an ask's computation as running: work computed ahead pauses meanwhile."""
        with self._count_lock:
            self._asks_computing.value += 1
        try:
            yield
        finally:
            with self._count_lock:
                self._asks_computing.value -= 1

    def iter_batch(
        self, study: str, snapshot: Optimizer, keys: Sequence[int], ahead: AheadControl | None = None
    ) -> Iterator[Suggestion]:
        """``snapshot.iter_batch(keys)``: each suggestion computed when the next is asked for.

        ``study`` names the study's live optimizer (one name per optimizer object: a replica is kept under
        it). ``snapshot`` is a snapshot of it, which this may change. Closing the iterator early stops the
        computation of the member being computed.
        """
        if not self._workers:
            yield from self._in_thread(snapshot, keys, ahead)
            return
        attempt = 0
        while True:
            worker = self._check_out(study)
            members, handed = worker.iter_batch(study, snapshot, keys, ahead), 0
            try:
                for suggestion in members:
                    handed += 1
                    yield suggestion
                return
            except ComputeError:
                members.close()
                self._replace(worker)
                worker = None
                attempt += 1
                if handed or attempt > 1:
                    raise
                log.warning("a compute process died; computing again on its replacement")
            finally:
                if worker is not None:
                    members.close()  # closed early: the process stops computing before it is free
                    self._check_in(worker)

    def call(self, function: Callable[..., T], *args: Any) -> T:
        """``function(*args)`` in a worker process (or this thread): other numerics of the server, such as the
        model diagnostics, kept off its threads too. ``function`` is the server's own, never a client's."""
        if not self._workers:
            return function(*args)
        for attempt in range(2):
            worker = self._check_out(None)
            try:
                return worker.call(function, args)
            except ComputeError:
                self._replace(worker)
                worker = None
                if attempt:
                    raise
                log.warning("a compute process died; computing again on its replacement")
            finally:
                if worker is not None:
                    self._check_in(worker)
        raise AssertionError("unreachable")

    def ask_ahead(self, study: str, snapshot: Optimizer, key: int, control: AheadControl) -> Suggestion:
        """One suggestion computed ahead: it pauses while asks compute until ``control`` promotes it."""
        return next(iter(self.iter_batch(study, snapshot, [key], control)))

    def _in_thread(
        self, snapshot: Optimizer, keys: Sequence[int], ahead: AheadControl | None
    ) -> Iterator[Suggestion]:
        if ahead is not None:  # (an ask's own snapshot keeps the live optimizer's checkpoint)
            snapshot.checkpoint = lambda: self._ahead_checkpoint(ahead)
        yield from snapshot.iter_batch(keys)

    def _ahead_checkpoint(self, ahead: AheadControl) -> None:
        """The checkpoint of work computed ahead in a thread: wait while any ask computes, unless promoted."""
        _pause_while(lambda: _checkpoint(self._asks_computing, ahead.cancelled, True, ahead.promoted))

    # -- worker processes ----------------------------------------------------------------------------------
    def _check_out(self, study: str | None) -> _Worker:
        with self._idle_changed:
            while not self._idle:
                if self._closed:
                    raise RuntimeError("the service is shutting down")
                self._idle_changed.wait()
            if self._closed:
                raise RuntimeError("the service is shutting down")
            holding = [worker for worker in self._idle if study in worker.held]
            worker = holding[0] if holding else min(self._idle, key=lambda w: w.last_used)
            self._idle.remove(worker)
            return worker

    def _check_in(self, worker: _Worker) -> None:
        with self._idle_changed:
            worker.last_used = time.monotonic()
            self._idle.append(worker)
            self._idle_changed.notify()

    def _replace(self, worker: _Worker) -> None:
        worker.stop()
        replacement = _Worker.start(self._context, self._asks_computing)
        with self._idle_changed:
            self._workers[self._workers.index(worker)] = replacement
            self._idle.append(replacement)
            self._idle_changed.notify()

    def close(self) -> None:
        """Stop the worker processes (after the computations running on them)."""
        with self._idle_changed:
            self._closed = True
            self._idle_changed.notify_all()
        for worker in self._workers:
            worker.stop()


@dataclasses.dataclass(eq=False)
class _Worker:
    """One worker process, seen from the server: its pipe, its flags, and which replicas it holds."""

    process: multiprocessing.process.BaseProcess
    connection: object
    flags: object
    held: dict[str, int] = dataclasses.field(default_factory=dict)  # study -> completed trials it holds
    last_used: float = 0.0

    @classmethod
    def start(cls, context, asks_computing) -> _Worker:
        flags = context.RawArray(ctypes.c_byte, 3)
        ours, theirs = context.Pipe()
        process = context.Process(
            target=_worker_main, args=(theirs, flags, asks_computing), name="mboa-compute", daemon=True
        )
        with _environment_lock:  # the spawned interpreter's BLAS reads these before numpy is imported
            saved = {name: os.environ.get(name) for name in BLAS_THREAD_VARIABLES}
            os.environ.update({name: "1" for name in BLAS_THREAD_VARIABLES})
            try:
                process.start()
            finally:
                for name, value in saved.items():
                    if value is None:
                        os.environ.pop(name, None)
                    else:
                        os.environ[name] = value
        theirs.close()
        return cls(process, ours, flags)

    def iter_batch(
        self, study: str, snapshot: Optimizer, keys: Sequence[int], ahead: AheadControl | None
    ) -> Iterator[Suggestion]:
        self.flags[CANCEL] = self.flags[AHEAD] = self.flags[PROMOTED] = 0
        if ahead is not None:
            ahead._attach(self.flags)
        finished = False
        try:
            held = self.held.get(study)
            self._send(study, snapshot, keys, held)
            while True:
                kind, payload = self._receive()
                if kind == "resync":  # the replica was dropped or is not what we thought: send it all
                    self._send(study, snapshot, keys, None)
                    continue
                if kind == "suggestion":
                    yield payload
                    continue
                finished = True
                self._finished(study, kind, payload)
                if kind == "error":
                    raise payload[0]  # the optimizer's own exception (Cancelled included)
                return
        finally:
            if ahead is not None:
                ahead._detach()
            if not finished:  # closed early, or died: stop what it computes and wait for its answer
                self.flags[CANCEL] = 1
                self._drain(study)

    def call(self, function: Callable[..., T], args: tuple) -> T:
        self.flags[CANCEL] = self.flags[AHEAD] = self.flags[PROMOTED] = 0
        try:
            self.connection.send(("call", function, args))
        except (BrokenPipeError, OSError) as error:
            raise ComputeError(f"the compute process {self.process.pid} is gone") from error
        kind, payload = self._receive()
        if kind == "error":
            raise payload[0]
        return payload

    def _send(self, study: str, snapshot: Optimizer, keys: Sequence[int], held: int | None) -> None:
        if held is not None and held > snapshot.n_complete:  # it holds a later state than this snapshot's
            held = None
        spec_json = snapshot.spec.model_dump_json() if held is None else None
        state = snapshot.state_since(0 if held is None else held)
        try:
            self.connection.send(("batch", study, spec_json, state, list(keys)))
        except (BrokenPipeError, OSError) as error:
            raise ComputeError(f"the compute process {self.process.pid} is gone") from error

    def _receive(self) -> tuple[str, object]:
        try:
            return self.connection.recv()
        except (EOFError, OSError) as error:
            self.process.join(timeout=1)
            raise ComputeError(
                f"the compute process {self.process.pid} died (exit code {self.process.exitcode})"
            ) from error

    def _drain(self, study: str) -> None:
        try:
            while True:
                kind, payload = self._receive()
                if kind in ("done", "error"):
                    self._finished(study, kind, payload)
                    return
        except ComputeError:
            pass  # the caller replaces it

    def _finished(self, study: str, kind: str, payload) -> None:
        """Note what the replica holds after a computation ended ("done": its completed trials; "error":
        (the error, its completed trials or None when it was dropped))."""
        held = payload if kind == "done" else payload[1]
        if held is None:
            self.held.pop(study, None)
        else:
            self.held[study] = held

    def stop(self) -> None:
        with suppress(OSError):
            self.connection.close()
        self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout=5)


_environment_lock = threading.Lock()


# -- inside a worker process -------------------------------------------------------------------------------
def _die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() == 1:  # the server died before the line above ran
        os._exit(0)


def _worker_main(connection, flags, asks_computing) -> None:
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the server, which stops this
    replicas: OrderedDict[str, Optimizer] = OrderedDict()

    def checkpoint() -> None:
        _pause_while(lambda: _checkpoint(asks_computing, flags[CANCEL], flags[AHEAD], flags[PROMOTED]))

    while True:
        try:
            kind, *message = connection.recv()
        except (EOFError, OSError):
            return
        if kind == "batch":
            _serve(connection, replicas, *message, checkpoint)
            continue
        function, args = message  # "call"
        try:
            result = function(*args)
        except Exception as error:
            connection.send(("error", (_picklable(error), None)))
        else:
            connection.send(("result", result))


def _serve(connection, replicas, study: str, spec_json, state: OptimizerState, keys, checkpoint) -> None:
    replica = replicas.get(study)
    if spec_json is not None:
        replica = Optimizer(StudySpec.model_validate_json(spec_json))
    if replica is None or replica.n_complete != state.first:
        replicas.pop(study, None)
        connection.send(("resync", None))
        return
    replicas[study] = replica
    replicas.move_to_end(study)
    while len(replicas) > MAX_REPLICAS:
        replicas.popitem(last=False)
    try:
        replica.load_state(state)
    except Exception as error:
        replicas.pop(study, None)
        connection.send(("error", (_picklable(error), None)))
        return
    replica.checkpoint = checkpoint
    try:
        for suggestion in replica.iter_batch(keys):
            connection.send(("suggestion", dataclasses.replace(suggestion, data_version=None)))
            checkpoint()  # closed early: stop before computing the next member
    except Exception as error:  # the optimizer's errors go back to the ask they belong to; an ask's
        # computation changes no completed trial, so the replica stays valid
        connection.send(("error", (_picklable(error), replica.n_complete)))
        return
    connection.send(("done", replica.n_complete))


def _picklable(error: Exception) -> Exception:
    try:
        pickle.loads(pickle.dumps(error))
    except Exception:
        return RuntimeError(f"{type(error).__name__}: {error}")
    return error

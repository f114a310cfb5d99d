"""A study's trials as the server holds them: the open ones whole, the complete ones in the store.

A complete trial never changes again (a replayed tell is compared with it, nothing more), and the store has
it before its tell is acknowledged. So memory keeps only what is still open (running, failed, abandoned:
what leases, heartbeats, fails and requeues act on), the number of complete trials and the best of them;
a complete trial is read back from the store when a request names it. A server's memory then follows the
trials that are running, not every trial its studies ever had: the optimizer alone holds the data it fits
(thetas and returns, and the episodes where the model needs them).

:class:`RequestIndex` maps the request ids of asks (a repeated ask returns its trial) to trial ids in 16
bytes an id, where a dict of the ids themselves took about 130.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable

import numpy as np

from mboa.service.store import TrialRecord


class TrialTable:
    """The trials of one study: the open ones by id, and for the complete ones their count, the best one and
    ``read_one`` (the store's read of one trial by id).

    Ids are 0, 1, 2, ... in the order the trials were created; every trial is :meth:`put` when it is
    created and again when its tell completes it. An open trial is changed in place (its lease, its state
    when it fails), and what counts it is that change itself.
    """

    def __init__(self, records: Iterable[TrialRecord], read_one: Callable[[int], TrialRecord | None]):
        self._open: dict[int, TrialRecord] = {}
        self._n_complete = 0
        self._best: TrialRecord | None = None
        self._next_id = 0
        self._read_one = read_one
        for trial in records:
            self.put(trial)

    @property
    def next_id(self) -> int:
        """The id the next trial gets."""
        return self._next_id

    def put(self, trial: TrialRecord) -> None:
        """A new trial, or the completed record of an open one."""
        is_new = trial.id >= self._next_id
        was_open = self._open.pop(trial.id, None) is not None
        if not (is_new or was_open):
            raise ValueError(f"trial {trial.id} is already complete")
        self._next_id = max(self._next_id, trial.id + 1)
        if trial.state != "complete":
            self._open[trial.id] = trial
            return
        self._n_complete += 1
        best = self._best
        if best is None or trial.value > best.value or (trial.value == best.value and trial.id < best.id):
            self._best = trial

    def get(self, trial_id: int) -> TrialRecord | None:
        """The trial of this id (a complete one read from the store), or None when there is none."""
        trial = self._open.get(trial_id)
        if trial is not None or not 0 <= trial_id < self._next_id:
            return trial
        return self._read_one(trial_id)

    def open_trials(self) -> list[TrialRecord]:
        return list(self._open.values())

    def count(self, state: str) -> int:
        if state == "complete":
            return self._n_complete
        return sum(1 for trial in self._open.values() if trial.state == state)

    def __len__(self) -> int:
        return self._n_complete + len(self._open)

    def best(self) -> TrialRecord | None:
        """The complete trial of the highest return (of the lowest id on a tie)."""
        return self._best

    def merged(self, stored: Iterable[TrialRecord]) -> list[TrialRecord]:
        """Every trial in id order: the store's rows ``stored`` with the open trials as they are here."""
        trials = {trial.id: trial for trial in stored}
        trials.update(self._open)
        return [trials[trial_id] for trial_id in sorted(trials)]


def request_digest(request_id: str) -> int:
    """A 64-bit digest of a request id."""
    return int.from_bytes(hashlib.blake2b(request_id.encode(), digest_size=8).digest(), "little")


class RequestIndex:
    """Request id -> trial id, for every ask that carried one.

    Each id is kept as a 64-bit digest in a sorted array, next to its trial id (16 bytes an id); the last
    ``merge_every`` are in a dict until they are merged in. A digest is not the id: :meth:`candidate` may
    answer a trial of another request id whose digest is the same (about 1 in 10^13 for a million ids), so
    the caller compares the trial's own request id; ids added while their digest was taken are kept whole.
    """

    def __init__(self, pairs: Iterable[tuple[str, int]] = (), merge_every: int = 256):
        self._digests = np.empty(0, dtype=np.uint64)
        self._trial_ids = np.empty(0, dtype=np.int64)
        self._recent: dict[int, int] = {}
        self._whole: dict[str, int] = {}  # ids whose digest an earlier id has
        self._merge_every = merge_every
        for request_id, trial_id in pairs:
            self.add(request_id, trial_id)

    def __len__(self) -> int:
        return len(self._digests) + len(self._recent) + len(self._whole)

    def _find(self, digest: int) -> int | None:
        trial_id = self._recent.get(digest)
        if trial_id is not None:
            return trial_id
        at = int(np.searchsorted(self._digests, np.uint64(digest)))
        if at < len(self._digests) and int(self._digests[at]) == digest:
            return int(self._trial_ids[at])
        return None

    def candidate(self, request_id: str) -> int | None:
        """The trial id of this request id, or of another one with the same digest, or None."""
        trial_id = self._whole.get(request_id)
        return trial_id if trial_id is not None else self._find(request_digest(request_id))

    def add(self, request_id: str, trial_id: int) -> None:
        digest = request_digest(request_id)
        if self._find(digest) is not None:
            self._whole[request_id] = trial_id
            return
        self._recent[digest] = trial_id
        if len(self._recent) >= self._merge_every:
            self._merge()

    def _merge(self) -> None:
        digests = np.concatenate([self._digests, np.fromiter(self._recent, np.uint64, len(self._recent))])
        trial_ids = np.concatenate([self._trial_ids, np.fromiter(self._recent.values(), np.int64)])
        order = np.argsort(digests, kind="stable")
        self._digests, self._trial_ids = digests[order], trial_ids[order]
        self._recent = {}

"""The completed trials an optimizer holds: the data D of eq. 12-16 (thetas and returns) and, where the
study needs them, the episodes the models of eq. 18 and the behaviour kernel are learned from.

Columns, not objects: the thetas are one (n, d) array and the returns one (n,) array, grown by doubling, so
a completed trial costs 8 (d + 1) bytes and a pointer, where an object per trial took about 230 bytes (at
d = 4), and X and y of a data version are views, not arrays built by a Python loop over the trials.

Observations are only ever appended. A :meth:`Observations.snapshot` shares the arrays: its owner writes
only rows after the ones any snapshot reads, and a snapshot that is appended to copies them first.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from mboa.service.optimizer.models import EpisodeData


@dataclass(frozen=True)
class Observation:
    """One completed trial: its theta, its return and its episode (None where the study keeps none)."""

    theta: np.ndarray
    value: float
    episode: EpisodeData | None


class Observations:
    """Completed trials of a study with ``n_params`` parameters, in the order they were completed."""

    def __init__(self, n_params: int):
        self._thetas = np.empty((0, n_params))
        self._values = np.empty(0)
        self._episodes: list[EpisodeData | None] = []
        self._n = 0
        self._shared = False  # the arrays are another's: copy them before writing

    def __len__(self) -> int:
        return self._n

    @property
    def thetas(self) -> np.ndarray:
        """(n, d), read-only."""
        return self._read_only(self._thetas[: self._n])

    @property
    def values(self) -> np.ndarray:
        """(n,), read-only."""
        return self._read_only(self._values[: self._n])

    @property
    def episodes(self) -> list[EpisodeData | None]:
        return self._episodes[: self._n]

    @staticmethod
    def _read_only(view: np.ndarray) -> np.ndarray:
        view.flags.writeable = False
        return view

    def __iter__(self) -> Iterator[Observation]:
        for k in range(self._n):
            yield Observation(self._thetas[k].copy(), float(self._values[k]), self._episodes[k])

    def append(self, theta: np.ndarray, value: float, episode: EpisodeData | None) -> None:
        self._reserve(self._n + 1)
        self._thetas[self._n] = theta
        self._values[self._n] = value
        self._episodes.append(episode)
        self._n += 1

    def extend(self, more: Observations) -> None:
        """Append every trial of ``more`` (as :meth:`since` gives them) after these."""
        n = self._n + len(more)
        self._reserve(n)
        self._thetas[self._n : n] = more.thetas
        self._values[self._n : n] = more.values
        self._episodes.extend(more.episodes)
        self._n = n

    def _reserve(self, n: int) -> None:
        """Room for ``n`` rows in arrays of this object's own."""
        if n <= len(self._values) and not self._shared:
            return
        capacity = max(n, 2 * len(self._values), 8)
        thetas, values = np.empty((capacity, self._thetas.shape[1])), np.empty(capacity)
        thetas[: self._n], values[: self._n] = self._thetas[: self._n], self._values[: self._n]
        self._thetas, self._values, self._shared = thetas, values, False

    def snapshot(self) -> Observations:
        """The same trials, sharing the arrays (see the module docstring)."""
        copy = object.__new__(Observations)
        copy.__dict__.update(self.__dict__)
        copy._episodes = self.episodes
        copy._shared = True
        return copy

    def since(self, first: int) -> Observations:
        """The trials from the ``first``-th on, in arrays of their own."""
        part = Observations(self._thetas.shape[1])
        part._thetas = self._thetas[first : self._n].copy()
        part._values = self._values[first : self._n].copy()
        part._episodes = self._episodes[first : self._n]
        part._n = self._n - first
        return part

    def __getstate__(self) -> dict:
        """Pickled (sent to a compute process) without the rows reserved and not yet written."""
        return {**self.__dict__, **self.since(0).__dict__, "_shared": False}

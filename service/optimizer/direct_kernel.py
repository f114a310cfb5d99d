"""The bookkeeping of one DIRECT iteration, compiled (numba): the selection of the potentially-optimal
rectangles and their trisection, for :func:`direct.direct_minimize`.

DIRECT's work per iteration is small (a few hundred rectangles, a few dozen size groups), so as numpy
operations it was the fixed cost of some 30 calls, 0.2-0.3 ms an iteration and 6-9 ms of a 400-point search:
more than the acquisition's own evaluations in a BOA ask. Here each of the three steps is one compiled loop:

* :func:`select`: the potentially-optimal rectangles (Jones et al. 1993; DIRECT-L of Gablonsky & Kelley
  2001 when ``locally_biased``), in order of value then age, cut to the remaining budget;
* :func:`new_points`: the ``c +- delta e_i`` of every longest side of the selected rectangles;
* :func:`trisect`: the division by those points' values (split first along the side of the best one).

They compute exactly what ``direct.py``'s docstring states, with the same floating-point operations in the
same order, so a search is bit for bit the one its numpy form made (tests/test_direct.py keeps that form as
the reference). The sizes of the size groups and the offsets ``delta`` come in as tables computed by numpy
(``3 ** -level``), so no power is evaluated differently here. Pure computation on arrays, no I/O; compiled
on first use and cached on disk (``cache=True``), like the rollout kernel.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["select", "new_points", "trisect"]


@numba.njit(cache=True, nogil=True)
def select(
    keys, values, min_level, levels, n, max_level, group_size, f_min, eps, locally_biased, remaining
):  # pragma: no cover - compiled
    """The rectangles the next iteration divides, ordered by value then index, within ``remaining`` points.

    ``keys``, ``values``, ``min_level`` and ``levels`` describe the first ``n`` rectangles (size group, finite
    search value, level of the longest side, side levels); ``group_size[key]`` is a group's size measure.
    A rectangle at ``max_level`` is not divided. A group minimum (for DIRECT-L the lowest value, then the
    oldest; for DIRECT every tie of it) is potentially optimal when no larger group has a value at or below
    it and some K >= 0 lies between the largest slope to the smaller groups and the smallest slope to the
    larger ones with ``f_j - K d_j <= f_min - eps |f_min|``. When their divisions need more than
    ``remaining`` points, they are taken in order, skipping any that no longer fits.
    """
    d = levels.shape[1]
    # The group minima: per key, the lowest value and the lowest index holding it.
    n_keys = group_size.shape[0]
    g_val = np.full(n_keys, np.inf)
    g_idx = np.full(n_keys, -1, dtype=np.int64)
    for r in range(n):
        if min_level[r] >= max_level:
            continue
        k = keys[r]
        if values[r] < g_val[k] or g_idx[k] < 0:
            g_val[k], g_idx[k] = values[r], r
    groups = np.flatnonzero(g_idx >= 0)  # ascending key: descending size
    n_groups = groups.shape[0]
    optimal = np.zeros(n_groups, dtype=np.bool_)
    threshold = f_min - eps * abs(f_min)
    for j in range(n_groups):
        vj, sj = g_val[groups[j]], group_size[groups[j]]
        dominated = False
        k_upper, k_lower = np.inf, -np.inf
        for i in range(n_groups):
            si = group_size[groups[i]]
            dsize = si - sj
            dval = g_val[groups[i]] - vj
            if dsize > 0:
                if dval <= 0:
                    dominated = True
                slope = dval / dsize
                if slope < k_upper:
                    k_upper = slope
            elif dsize < 0:
                slope = dval / dsize
                if slope > k_lower:
                    k_lower = slope
        k_lower = max(k_lower, 0.0)
        optimal[j] = (not dominated) and k_lower <= k_upper and vj - k_upper * sj <= threshold
    # The chosen rectangles: the optimal groups' minima (DIRECT-L) or all their ties (DIRECT).
    count = 0
    chosen = np.empty(n, dtype=np.int64)
    if locally_biased:
        for j in range(n_groups):
            if optimal[j]:
                chosen[count] = g_idx[groups[j]]
                count += 1
    else:
        is_optimal_key = np.zeros(n_keys, dtype=np.bool_)
        for j in range(n_groups):
            is_optimal_key[groups[j]] = optimal[j]
        for r in range(n):  # ascending index
            if min_level[r] < max_level and is_optimal_key[keys[r]] and values[r] == g_val[keys[r]]:
                chosen[count] = r
                count += 1
    chosen = np.sort(chosen[:count])
    chosen = chosen[np.argsort(values[chosen], kind="mergesort")]  # by value, then index
    # Within the budget: each division costs two points per longest side.
    costs = np.zeros(count, dtype=np.int64)
    for c in range(count):
        r = chosen[c]
        for i in range(d):
            if levels[r, i] == min_level[r]:
                costs[c] += 2
    if costs.sum() <= remaining:
        return chosen
    take = np.zeros(count, dtype=np.bool_)
    for c in range(count):
        if costs[c] <= remaining:
            take[c] = True
            remaining -= costs[c]
    return chosen[take]


@numba.njit(cache=True, nogil=True)
def new_points(selected, centres, levels, min_level, delta):  # pragma: no cover - compiled
    """The points a division of the ``selected`` rectangles samples: for each rectangle (in order) and each
    of its longest sides i (ascending), ``c + delta e_i`` then ``c - delta e_i``, with ``delta[level]`` the
    offset of a side at ``level``. Returns the points (2p, d) and, per side, its rectangle's position in
    ``selected`` and its dimension."""
    d = centres.shape[1]
    p = 0
    for s in range(selected.shape[0]):
        r = selected[s]
        for i in range(d):
            if levels[r, i] == min_level[r]:
                p += 1
    points = np.empty((2 * p, d))
    rows = np.empty(p, dtype=np.int64)
    dims = np.empty(p, dtype=np.int64)
    q = 0
    for s in range(selected.shape[0]):
        r = selected[s]
        step = delta[min_level[r]]
        for i in range(d):
            if levels[r, i] == min_level[r]:
                points[2 * q] = centres[r]
                points[2 * q + 1] = centres[r]
                points[2 * q, i] += step
                points[2 * q + 1, i] -= step
                rows[q], dims[q] = s, i
                q += 1
    return points, rows, dims


@numba.njit(cache=True, nogil=True)
def trisect(
    selected, rows, dims, values, levels, min_level, keys, first_new, locally_biased
):  # pragma: no cover - compiled
    """Divide the ``selected`` rectangles by the values of their new points (``values``, in the order of
    :func:`new_points`), whose rectangles start at index ``first_new``.

    For each rectangle, w_i = min(f(c + delta e_i), f(c - delta e_i)) over its longest sides; the sides are
    ranked by w (ties: lowest dimension first) and the two children along the side of rank q get one level
    more on every longest side of rank <= q; the parent, one more on all of them. ``levels``, ``min_level``
    and ``keys`` (the size group: the longest side's level for DIRECT-L, ``level * d + n_short`` for DIRECT)
    are updated in place.
    """
    d = levels.shape[1]
    p = rows.shape[0]
    q = 0
    while q < p:
        s = rows[q]
        r = selected[s]
        m = min_level[r]
        end = q
        while end < p and rows[end] == s:
            end += 1
        # Rank of each longest side by (w, dimension): a stable insertion sort of at most d sides.
        count = end - q
        order = np.empty(count, dtype=np.int64)
        w = np.empty(count)
        for a in range(count):
            w[a] = min(values[2 * (q + a)], values[2 * (q + a) + 1])
            b = a
            while b > 0 and w[order[b - 1]] > w[a]:
                order[b] = order[b - 1]
                b -= 1
            order[b] = a
        rank = np.empty(count, dtype=np.int64)
        for position in range(count):
            rank[order[position]] = position
        for a in range(count):
            for child in range(2):
                c = first_new + 2 * (q + a) + child
                for i in range(d):
                    levels[c, i] = levels[r, i]
                for b in range(count):
                    if rank[b] <= rank[a]:
                        levels[c, dims[q + b]] += 1
                _set_group(levels, min_level, keys, c, d, locally_biased)
        for b in range(count):
            levels[r, dims[q + b]] = m + 1
        _set_group(levels, min_level, keys, r, d, locally_biased)
        q = end


@numba.njit(cache=True, nogil=True, inline="always")
def _set_group(levels, min_level, keys, r, d, locally_biased):  # pragma: no cover - compiled
    """min_level[r] and keys[r] from levels[r]."""
    lowest = levels[r, 0]
    for i in range(1, d):
        lowest = min(lowest, levels[r, i])
    min_level[r] = lowest
    if locally_biased:
        keys[r] = lowest
    else:
        finer = 0
        for i in range(d):
            if levels[r, i] > lowest:
                finer += 1
        keys[r] = lowest * d + finer


def warm_up() -> None:
    """Compile the three steps (or load them from numba's cache) now rather than in the first ask: the
    Dockerfile and the test suite call it."""
    from mboa.service.optimizer.direct import direct_minimize

    direct_minimize(lambda x: np.sum(x * x, axis=1), [[-1.0, 1.0]], 20)

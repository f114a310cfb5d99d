"""DIRECT global optimization with one batched objective call per iteration.

This module holds :func:`direct_minimize`, an implementation of the DIRECT ("DIviding RECTangles")
algorithm of Jones, Perttunen & Stuckman [1]_ and of its locally-biased variant DIRECT-L of Gablonsky &
Kelley [2]_, together with the :class:`DirectResult` it returns.

The algorithm is exactly DIRECT; only the order of the work inside an iteration is arranged for a
*batch* objective. Every iteration first selects all potentially-optimal hyper-rectangles, then builds
all of their new sample points (``c +- delta * e_i`` along each longest side), evaluates them with a
single call of the batch objective, and only then trisects the rectangles. The selection of one
iteration never depends on values sampled in the same iteration, so this grouping changes nothing but
the number of Python calls. MBOA needs this because its acquisition function (expected improvement, eq. 6
of the paper, over a GP whose prior mean is a Monte-Carlo rollout of a learned model, eq. 11; maximized
with DIRECT on [-1, 1]^d as in paper section 4.1 and docs/design.md section 5, step 5) is cheap per point only
when many points are evaluated together. :func:`scipy.optimize.direct` calls its objective once per point.

A search can also be warm-started from the rectangles of an earlier one (``start``, from
``DirectResult.partition``): their centres are evaluated anew under the new objective in one batch and the
division goes on from there. MBOA uses this so that the asks of one data version share one base search.

Conventions, following the DIRECT 2.0.4 code of Gablonsky on which :func:`scipy.optimize.direct` is
built:

* The search runs on the unit cube; a rectangle is stored as its centre and one integer "level" per
  dimension (its side along dimension ``i`` is ``3 ** -level[i]``).
* Rectangle size: original DIRECT (``locally_biased=False``) measures a rectangle by half its diagonal
  and selects every rectangle of a size group whose value ties the group's minimum. DIRECT-L
  (``locally_biased=True``) measures it by its longest side, so rectangles are grouped by their longest
  side only, and selects at most one rectangle (the lowest value, then the oldest) per group. Ties in
  the original variant are exact equality (DIRECT 2.0.4 uses an absolute 1e-13).
* A group minimum ``j`` is potentially optimal when no larger group has a value ``<= f_j`` and some
  rate of change ``K >= 0`` satisfies ``max_{smaller i} (f_j - f_i) / (d_j - d_i) <= K <=
  min_{larger i} (f_i - f_j) / (d_i - d_j)`` and ``f_j - K d_j <= f_min - eps |f_min|``.
* When a rectangle is divided, ``w_i = min(f(c + delta e_i), f(c - delta e_i))`` is computed for its
  longest dimensions; it is split first along the dimension with the smallest ``w_i`` (ties: lowest
  dimension index), so the two children of the best dimension keep the largest boxes.

:func:`scipy.optimize.direct` (1.9 to at least 1.17) departs from this rule. In its ``DIRChoose``, the
rejection of a group minimum that fails the convex-hull test sits behind ``if (logfile)``, so with logging
off such rectangles are divided anyway, and the epsilon test is skipped for them. SciPy's own DIRECT PR
#14300 noted the symptom ("logging changes the algorithm output"). As a result scipy divides somewhat more
rectangles per iteration than the published algorithm, and its sample points drift away from ours after
a few iterations. This module follows the published rule. scipy also overruns ``maxfun`` by up to one
iteration, while this module never exceeds its budget.

References
----------
.. [1] D. R. Jones, C. D. Perttunen and B. E. Stuckman, "Lipschitzian optimization without the Lipschitz
   constant", Journal of Optimization Theory and Applications 79(1), 157-181, 1993.
.. [2] J. M. Gablonsky and C. T. Kelley, "A locally-biased form of the DIRECT algorithm", Journal of
   Global Optimization 21(1), 27-37, 2001.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["DirectResult", "direct_minimize"]

# A rectangle whose longest side is at this level (side 3**-30 ~ 4.9e-15 of the range) is not divided
# any further: its children's centres would no longer be distinguishable in double precision.
_MAX_LEVEL = 30


@dataclass(frozen=True)
class DirectResult:
    """Outcome of :func:`direct_minimize`.

    Attributes
    ----------
    x : numpy.ndarray
        Best point found, shape ``(d,)``, in the original bounds.
    fun : float
        Objective value at `x` as returned by the objective.
    n_evaluations : int
        Number of points evaluated (never more than ``max_evaluations``).
    n_iterations : int
        Number of iterations, which is also the number of calls of the batch objective. The first
        iteration evaluates the centre of the search box together with the first division.
    points : numpy.ndarray
        Every evaluated point, shape ``(n_evaluations, d)``, in evaluation order, in the original bounds.
    values : numpy.ndarray
        Their objective values, shape ``(n_evaluations,)``, exactly as returned (non-finite values are
        kept here; only the search replaces them internally).
    partition : tuple of numpy.ndarray
        The final rectangles: centres in the unit cube ``(n_evaluations, d)`` and side levels (side
        ``3 ** -level``), to warm-start another search (``start`` of :func:`direct_minimize`).
    """

    x: np.ndarray
    fun: float
    n_evaluations: int
    n_iterations: int
    points: np.ndarray
    values: np.ndarray
    partition: tuple[np.ndarray, np.ndarray] | None = None


def _validate(bounds, max_evaluations, eps, max_iterations) -> np.ndarray:
    """Check the arguments of :func:`direct_minimize` and return the bounds as a float array."""
    try:
        b = np.asarray(bounds, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"bounds must be a (d, 2) array of numbers, got {bounds!r}") from exc
    if b.ndim != 2 or b.shape[1] != 2 or b.shape[0] < 1:
        raise ValueError(f"bounds must have shape (d, 2) with d >= 1, got shape {b.shape}")
    if not np.all(np.isfinite(b)):
        raise ValueError("bounds must be finite")
    if not np.all(b[:, 0] < b[:, 1]):
        bad = np.flatnonzero(~(b[:, 0] < b[:, 1])).tolist()
        raise ValueError(f"bounds need low < high in every dimension; violated in dimensions {bad}")
    if isinstance(max_evaluations, bool) or not isinstance(max_evaluations, numbers.Integral):
        raise ValueError(f"max_evaluations must be an integer, got {max_evaluations!r}")
    if max_evaluations < 1:
        raise ValueError(f"max_evaluations must be >= 1, got {max_evaluations}")
    if isinstance(eps, bool) or not isinstance(eps, numbers.Real) or not np.isfinite(eps) or eps < 0:
        raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
    if max_iterations is not None:
        if isinstance(max_iterations, bool) or not isinstance(max_iterations, numbers.Integral):
            raise ValueError(f"max_iterations must be an integer or None, got {max_iterations!r}")
        if max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")
    return b


def _group_sizes(keys: np.ndarray, d: int, locally_biased: bool) -> np.ndarray:
    """Size measure of the rectangles of each size group.

    Parameters
    ----------
    keys : numpy.ndarray
        Integer group keys: the level of the longest side for DIRECT-L, ``level * d + n_short`` for
        original DIRECT (``n_short`` sides are one level finer than the ``d - n_short`` longest ones).
    d : int
        Dimension.
    locally_biased : bool
        Which size measure: longest side (True) or half the diagonal (False).

    Returns
    -------
    numpy.ndarray
        Sizes, strictly decreasing in the key.
    """
    if locally_biased:
        return 3.0 ** (-keys.astype(float))
    level, n_short = np.divmod(keys, d)
    sq = 9.0 ** (-level.astype(float))
    return 0.5 * np.sqrt((d - n_short) * sq + n_short * sq / 9.0)


def _potentially_optimal(
    keys: np.ndarray,
    values: np.ndarray,
    candidates: np.ndarray,
    f_min: float,
    eps: float,
    locally_biased: bool,
    group_size: np.ndarray,
) -> np.ndarray:
    """Indices of the potentially-optimal rectangles among `candidates`.

    Parameters
    ----------
    keys, values : numpy.ndarray
        Size-group key and (finite) value of every rectangle.
    candidates : numpy.ndarray
        Indices of the rectangles that may still be divided, ascending.
    f_min : float
        Lowest value found so far (over all rectangles).
    eps : float
        Relative improvement demanded by the ``K`` / epsilon condition.
    locally_biased : bool
        DIRECT-L (one rectangle per group) or original DIRECT (all ties of the group minimum).
    group_size : numpy.ndarray
        The size measure of every group key (:func:`_group_sizes`).

    Returns
    -------
    numpy.ndarray
        Selected rectangle indices, ordered by value, then index.
    """
    k = keys[candidates]
    v = values[candidates]
    order = np.lexsort((candidates, v, k))  # by group, then value, then age
    idx_s, k_s, v_s = candidates[order], k[order], v[order]
    first = np.empty(idx_s.size, dtype=bool)
    first[0] = True
    np.not_equal(k_s[1:], k_s[:-1], out=first[1:])
    g_val = v_s[first]
    g_size = group_size[k_s[first]]

    # Row j, column i: how group i compares with group j.
    dsize = g_size[None, :] - g_size[:, None]
    dval = g_val[None, :] - g_val[:, None]
    larger = dsize > 0
    smaller = dsize < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = dval / dsize
    dominated = np.any(larger & (dval <= 0), axis=1)
    k_upper = np.min(np.where(larger, slope, np.inf), axis=1)
    k_lower = np.maximum(np.max(np.where(smaller, slope, -np.inf), axis=1), 0.0)
    with np.errstate(invalid="ignore"):
        enough = g_val - k_upper * g_size <= f_min - eps * abs(f_min)
    po = ~dominated & (k_lower <= k_upper) & enough

    if locally_biased:
        chosen = idx_s[first][po]
        chosen_val = g_val[po]
    else:
        group_of = np.cumsum(first) - 1
        tie = po[group_of] & (v_s == g_val[group_of])
        chosen = idx_s[tie]
        chosen_val = v_s[tie]
    return chosen[np.lexsort((chosen, chosen_val))]


def _fit_budget(costs: np.ndarray, remaining: int) -> np.ndarray:
    """Mask of the rectangles (given in order of preference) that are divided within the budget.

    Every rectangle is taken if the whole iteration fits; otherwise they are taken greedily in order of
    preference (lowest centre value first), skipping those that no longer fit.
    """
    if costs.sum() <= remaining:
        return np.ones(costs.size, dtype=bool)
    take = np.zeros(costs.size, dtype=bool)
    for j, cost in enumerate(costs.tolist()):  # only in the last, truncated iterations
        if cost <= remaining:
            take[j] = True
            remaining -= cost
    return take


def _select_numpy(
    keys, values, min_level, levels, n, max_level, group_size, f_min, eps, locally_biased, remaining
) -> np.ndarray:
    """The numpy form of :func:`direct_kernel.select` (the reference it is tested against)."""
    divisible = np.flatnonzero(min_level[:n] < max_level)
    if divisible.size == 0:
        return divisible
    chosen = _potentially_optimal(keys, values, divisible, f_min, eps, locally_biased, group_size)
    costs = 2 * np.count_nonzero(levels[chosen] == min_level[chosen][:, None], axis=1)
    return chosen[_fit_budget(costs, remaining)]


def _new_points_numpy(selected, centres, levels, min_level, delta):
    """The numpy form of :func:`direct_kernel.new_points`."""
    lev = levels[selected]  # (k, d)
    m = min_level[selected]
    rows, dims = np.nonzero(lev == m[:, None])  # one pair per candidate dimension, grouped by rectangle
    p = rows.size
    step = delta[m[rows]]
    new = np.repeat(centres[selected[rows]], 2, axis=0)  # (2p, d): c + delta e_i, c - delta e_i, ...
    ar = np.arange(p)
    new[2 * ar, dims] += step
    new[2 * ar + 1, dims] -= step
    return new, rows, dims


def _trisect_numpy(selected, rows, dims, values, levels, min_level, keys, first_new, locally_biased):
    """The numpy form of :func:`direct_kernel.trisect`."""
    d = levels.shape[1]
    lev = levels[selected]
    m = min_level[selected]
    longest = lev == m[:, None]
    p = rows.size
    w = np.minimum(values[0::2], values[1::2])  # (p,)
    w_all = np.full(lev.shape, np.inf)  # +inf on the sides that are not split
    w_all[rows, dims] = w
    order = np.argsort(w_all, axis=1, kind="stable")  # ties: lowest dimension first
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.arange(d)[None, :], axis=1)
    # Child along the dimension of rank q: +1 on every longest dimension of rank <= q.
    inc = longest[rows] & (rank[rows] <= rank[rows, dims][:, None])
    child_levels = np.repeat(lev[rows] + inc, 2, axis=0)
    ch = slice(first_new, first_new + 2 * p)
    levels[ch] = child_levels
    min_level[ch], keys[ch] = _group_keys(child_levels, locally_biased)
    parent_levels = lev + longest
    levels[selected] = parent_levels
    min_level[selected], keys[selected] = _group_keys(parent_levels, locally_biased)


def _group_keys(lev: np.ndarray, locally_biased: bool) -> tuple[np.ndarray, np.ndarray]:
    """The level of the longest side and the size group of rectangles with side levels ``lev``."""
    mlev = lev.min(axis=1)
    if locally_biased:
        return mlev, mlev
    return mlev, mlev * lev.shape[1] + np.count_nonzero(lev > mlev[:, None], axis=1)


def direct_minimize(
    objective_batch: Callable[[np.ndarray], np.ndarray],
    bounds,
    max_evaluations: int,
    *,
    locally_biased: bool = True,
    eps: float = 1e-4,
    max_iterations: int | None = None,
    start: tuple[np.ndarray, np.ndarray] | None = None,
    compiled: bool = True,
) -> DirectResult:
    """Minimize a batch objective over a box with DIRECT / DIRECT-L, one objective call per iteration.

    Parameters
    ----------
    objective_batch : callable
        Maps a ``(k, d)`` array of points (always 2-D, inside `bounds`) to a ``(k,)`` array of values to
        be minimized. It is called once per iteration. Non-finite values (NaN, +inf, -inf) are accepted
        and treated as the worst values: during the search each of them is replaced by the largest
        finite value found so far plus one (re-evaluated after every iteration, so they stay worst; if
        no finite value has been seen, by 1.0). They are never returned as the optimum unless no finite
        value was found at all.
    bounds : array_like
        Shape ``(d, 2)``: ``[low, high]`` per dimension, finite, ``low < high``.
    max_evaluations : int
        Budget of points, ``>= 1``; never exceeded. When the rectangles selected in an iteration need
        more points than remain, only as many of them are divided as fit, preferring those with the
        lowest centre value; the search stops when not even one fits.
    locally_biased : bool, optional
        True (default, as in :func:`scipy.optimize.direct`): DIRECT-L of Gablonsky & Kelley (2001), size
        measured by the longest side, at most one rectangle selected per size. False: original DIRECT of
        Jones et al. (1993), size measured by half the diagonal, all ties selected.
    eps : float, optional
        The epsilon of the potential-optimality test, ``f_j - K d_j <= f_min - eps |f_min|``
        (default 1e-4, as in scipy).
    max_iterations : int or None, optional
        Upper bound on the number of iterations (= objective calls), ``>= 1``; None for no bound.
    start : (centres, levels) or None, optional
        Warm start from the ``partition`` of an earlier search over the same bounds (another objective):
        its k rectangles are taken as they are, their centres evaluated with one objective call (the first
        iteration, counted in the budget), and the search goes on dividing from there. None (default):
        start from the whole box.
    compiled : bool, optional
        True (default): each iteration's selection and division run in the compiled kernel
        (``direct_kernel.py``); False: as numpy operations, the reference the kernel is tested against.
        Both give the same search, bit for bit.

    Returns
    -------
    DirectResult
        Best point and value, counts, and every evaluated point with its value.

    Raises
    ------
    ValueError
        On malformed bounds, budget, eps or max_iterations, or when the objective does not return one
        value per point.

    Notes
    -----
    The first iteration evaluates the centre of the box together with the ``2 d`` points of its first
    trisection (that division does not depend on the centre's value), so ``n_iterations`` equals the
    number of objective calls. If ``max_evaluations < 1 + 2 d`` only the centre is evaluated. The search
    also stops after `max_iterations` iterations or when no rectangle can be divided any further.
    """
    b = _validate(bounds, max_evaluations, eps, max_iterations)
    d = b.shape[0]
    low, width = b[:, 0], b[:, 1] - b[:, 0]
    budget = int(max_evaluations)
    max_iter = np.inf if max_iterations is None else int(max_iterations)
    eps = float(eps)

    # One rectangle per evaluated point, in evaluation order: rectangle r has centre centres[r] (unit
    # cube), side levels levels[r] and search value clean[r].
    centres = np.empty((budget, d))
    levels = np.zeros((budget, d), dtype=np.int64)
    min_level = np.zeros(budget, dtype=np.int64)  # level of the longest side(s)
    keys = np.zeros(budget, dtype=np.int64)  # size group
    raw = np.empty(budget)  # values as returned
    clean = np.empty(budget)  # finite values used by the search
    bad = np.zeros(budget, dtype=bool)
    n = 0
    n_iter = 0

    if compiled:
        from mboa.service.optimizer import direct_kernel  # numba is imported on first use only

        select_step, new_points, trisect = (
            direct_kernel.select,
            direct_kernel.new_points,
            direct_kernel.trisect,
        )
    else:
        select_step, new_points, trisect = _select_numpy, _new_points_numpy, _trisect_numpy
    # Tables computed once by numpy, so that both forms use the same numbers: the size measure of every
    # size group and the offset delta = 3^-(level + 1) of the new points of a side at each level.
    group_size = _group_sizes(np.arange((_MAX_LEVEL + 1) * d + d), d, locally_biased)
    delta = 3.0 ** (-(np.arange(_MAX_LEVEL + 1) + 1).astype(float))

    def evaluate(unit_points: np.ndarray) -> np.ndarray:
        """Evaluate new points (unit cube), store them, return their finite search values."""
        nonlocal n, n_iter
        k = unit_points.shape[0]
        x = low + unit_points * width
        f = np.asarray(objective_batch(x), dtype=float)
        if f.size != k or (f.ndim > 1 and f.shape[0] != k):
            raise ValueError(f"objective_batch returned shape {f.shape} for {k} points; expected ({k},)")
        f = f.reshape(k)
        sl = slice(n, n + k)
        centres[sl] = unit_points
        raw[sl] = f
        bad[sl] = ~np.isfinite(f)
        clean[sl] = f
        n += k
        n_iter += 1
        if bad[:n].any():
            good = ~bad[:n]
            worst = clean[:n][good].max() + 1.0 if good.any() else 1.0
            clean[:n][bad[:n]] = worst
        return clean[sl]

    def select() -> np.ndarray:
        """The rectangles divided by the next iteration (none: the search stops)."""
        if n_iter >= max_iter:
            return np.zeros(0, dtype=np.int64)
        f_min = float(clean[:n].min())
        return select_step(
            keys, clean, min_level, levels, n, _MAX_LEVEL, group_size, f_min, eps, locally_biased, budget - n
        )

    prepend = False
    if start is not None:
        # Warm start: the rectangles of an earlier search, their centres evaluated anew in one batch.
        start_centres, start_levels = (np.asarray(a) for a in start)
        n_start = len(start_centres)
        if start_centres.shape != (n_start, d) or start_levels.shape != (n_start, d) or n_start > budget:
            raise ValueError(f"start must be (centres, levels) of shape (k, {d}) with k <= max_evaluations")
        levels[:n_start] = start_levels
        min_level[:n_start], keys[:n_start] = _group_keys(levels[:n_start], locally_biased)
        evaluate(np.array(start_centres, dtype=float))
        selected = select()
    else:
        # Iteration 1 divides rectangle 0 (the whole box) along every dimension and evaluates its centre
        # in the same batch; if that does not fit into the budget, the centre alone is evaluated.
        centres[0] = 0.5
        selected = np.zeros(1, dtype=np.int64)
        prepend = 1 + 2 * d <= budget  # the centre still has to be evaluated with the first batch
        if not prepend:
            evaluate(centres[:1].copy())
            selected = selected[:0]

    while selected.size:
        # The new points of the selected rectangles, one batch, then their trisection by its values.
        new, rows, dims = new_points(selected, centres, levels, min_level, delta)
        first_new = n + (1 if prepend else 0)
        f_new = evaluate(np.vstack([centres[:1], new]) if prepend else new)
        if prepend:
            f_new = f_new[1:]
            prepend = False
        trisect(selected, rows, dims, f_new, levels, min_level, keys, first_new, locally_biased)
        selected = select()

    best = int(np.argmin(clean[:n]))
    points = low + centres[:n] * width
    return DirectResult(
        x=points[best].copy(),
        fun=float(raw[best]),
        n_evaluations=n,
        n_iterations=n_iter,
        points=points,
        values=raw[:n].copy(),
        partition=(centres[:n].copy(), levels[:n].copy()),
    )

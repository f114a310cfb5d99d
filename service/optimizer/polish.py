"""A local polish of DIRECT's best points by L-BFGS-B, with finite differences evaluated as one batch.

MBOA maximizes expected improvement (Wilson, Fern & Tadepalli, ECML 2010, eq. 5-6, in the log form of
acquisition.py) over [-1, 1]^d with DIRECT (paper section 4.1; direct.py). Every point DIRECT evaluates is
the centre of a rectangle of its ternary grid, so without a local step every proposal is such a centre:
close to the acquisition's maximum only to the side of the smallest rectangle there, and bit-identical to
an earlier proposal whenever the grid gives the same centre again. :func:`polish_minimize` goes on from the
best few *distinct* DIRECT points, and from any further starts the caller gives (the optimizer gives the
incumbent, its best completed theta), with L-BFGS-B (:func:`scipy.optimize.minimize`, box bounds) on the
same batch objective (minus the acquisition), and returns the best point it saw that is not within
``avoid_distance`` of an avoided point (the completed thetas), or DIRECT's own best when it saw nothing
strictly better, so it is never worse than DIRECT alone.

The gradient is a finite difference: the centre and its d perturbed points (one per coordinate, forward,
backward at an upper bound, so every point stays inside the box) are evaluated in *one* call of the batch
objective, which is what MBOA needs: its objective runs the model rollouts of eq. 11 once per call for a
whole batch of thetas. The objective may be piecewise (MBOA's m(D, theta) jumps where a simulated episode's
termination step changes), so the polish guards against garbage: it is capped in points (never more than
``max_evaluations`` are evaluated, shared among the starts), a start ends at its first non-finite value,
and the result is the best value seen at *any* evaluated point, compared with DIRECT's best. Pure
numpy/scipy, no I/O; deterministic (no random numbers).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

__all__ = ["PolishResult", "polish_minimize", "polish_starts"]

#: The finite-difference step on [-1, 1]^d: the truncation error of a forward difference is ~ step * f'' / 2
#: and its round-off ~ 1e-16 |f| / step; 1e-7 keeps both below 1e-7 for the O(1) curvature and values of
#: minus log EI (eq. 5-6 in log form).
FD_STEP = 1e-7
#: Two starts closer than this in max-norm, as a share of the box's width, are the same start: DIRECT's
#: best points cluster in the rectangles around one optimum, and polishing three of them would climb the same
#: hill three times.
START_SEPARATION = 0.05


@dataclass(frozen=True)
class PolishResult:
    """Outcome of :func:`polish_minimize`.

    Attributes
    ----------
    x : numpy.ndarray
        The best point, shape ``(d,)``: the best the polish evaluated if it is strictly better than DIRECT's
        best, else DIRECT's best itself (the very same values).
    fun : float
        Its objective value.
    improved : bool
        Whether ``x`` came from the polish (strictly better than DIRECT's best).
    n_evaluations : int
        Points the polish evaluated (never more than ``max_evaluations``).
    n_calls : int
        Calls of the batch objective (one per L-BFGS-B function-and-gradient evaluation).
    n_starts : int
        Starts polished (the distinct DIRECT points and the extra starts it went on from).
    """

    x: np.ndarray
    fun: float
    improved: bool
    n_evaluations: int
    n_calls: int
    n_starts: int


class _OutOfBudget(Exception):
    """Raised inside the L-BFGS-B objective to end a start (budget spent or a non-finite value)."""


def polish_starts(
    points: np.ndarray, values: np.ndarray, n_starts: int, separation: float, width: np.ndarray
) -> np.ndarray:
    """Indices of the best ``n_starts`` finite-valued points, each farther than ``separation * width``
    (max-norm, per coordinate) from every better start chosen; best first, ties in the order given.

    Parameters
    ----------
    points, values : numpy.ndarray
        ``(M, d)`` and ``(M,)``: DIRECT's evaluated points and their values (minimized).
    n_starts : int
        How many starts at most.
    separation : float
        The least distance between two starts, as a share of the box's width (0: any two distinct points).
    width : numpy.ndarray
        ``(d,)`` widths of the box.
    """
    order = np.argsort(np.where(np.isfinite(values), values, np.inf), kind="stable")
    order = order[np.isfinite(values[order])]  # best first, ties in the order given
    scaled = points[order] / width
    free = np.ones(len(order), dtype=bool)
    chosen: list[int] = []
    for _ in range(n_starts):  # a loop over the starts, never over the candidates
        left = np.flatnonzero(free)
        if not len(left):
            break
        first = int(left[0])
        chosen.append(int(order[first]))
        gap = np.abs(scaled - scaled[first]).max(axis=1)
        free &= (gap > separation) & (gap > 0.0)
    return np.array(chosen, dtype=np.int64)


def polish_minimize(
    objective_batch: Callable[[np.ndarray], np.ndarray],
    bounds,
    points: np.ndarray,
    values: np.ndarray,
    max_evaluations: int,
    *,
    n_starts: int = 3,
    separation: float = START_SEPARATION,
    step: float = FD_STEP,
    extra_starts: np.ndarray | None = None,
    avoid: np.ndarray | None = None,
    avoid_distance: float = 0.0,
) -> PolishResult:
    """Polish the best few of DIRECT's points with L-BFGS-B inside the box; never worse than DIRECT's best.

    Parameters
    ----------
    objective_batch : callable
        ``(k, d)`` points inside ``bounds`` -> ``(k,)`` values to minimize (for MBOA: minus (log) expected
        improvement, eq. 5-6, the same closure DIRECT used). Called once per function-and-gradient
        evaluation of L-BFGS-B with ``d + 1`` points: the centre, then one perturbed point per coordinate.
    bounds : array_like
        ``(d, 2)``: ``[low, high]`` per dimension.
    points, values : numpy.ndarray
        DIRECT's evaluated points ``(M, d)`` and their values ``(M,)`` (``DirectResult.points``,
        ``DirectResult.values``); non-finite values are never a start nor a best.
    max_evaluations : int
        The most points the polish evaluates, over all starts (``>= 0``; 0: no polish). Each start may use
        the unspent budget divided by the starts still to come, so a start that converges early leaves
        its share to the next ones.
    n_starts : int, optional
        How many distinct DIRECT points to polish from (default 3), best first.
    separation : float, optional
        Least max-norm distance between two starts as a share of the box's width
        (default :data:`START_SEPARATION`).
    step : float, optional
        Finite-difference step (default :data:`FD_STEP`), forward, backward where the forward point would
        leave the box.
    extra_starts : numpy.ndarray, optional
        ``(k, d)`` further starting points (clipped into the box), polished after DIRECT's. The optimizer
        gives the incumbent, the completed theta of the highest posterior mean: from there the polish climbs
        the acquisition's hill next to the study's best policy, where DIRECT's grid has only coarse centres.
    avoid, avoid_distance : numpy.ndarray and float, optional
        ``(q, d)`` points (the completed thetas) near which no polished point is the result: a point within
        ``avoid_distance`` (max-norm) of one of them is evaluated but never returned (0: none avoided).

    Returns
    -------
    PolishResult
        The best point (the polish's if strictly better than DIRECT's best, else DIRECT's best) and counts.
    """
    b = np.asarray(bounds, dtype=float)
    low, high = b[:, 0], b[:, 1]
    d = len(low)
    points = np.asarray(points, dtype=float).reshape(-1, d)
    values = np.asarray(values, dtype=float).reshape(-1)
    budget = int(max_evaluations)
    if not np.isfinite(values).any():  # nothing to compare with: DIRECT's first point as DIRECT returns it
        return PolishResult(points[0].copy(), float(values[0]), False, 0, 0, 0)
    direct_best = int(np.argmin(np.where(np.isfinite(values), values, np.inf)))  # the first best, as DIRECT's
    starts = polish_starts(points, values, n_starts, separation, high - low)
    start_points = [points[i] for i in starts.tolist()]
    if extra_starts is not None:
        start_points += list(np.clip(np.asarray(extra_starts, dtype=float).reshape(-1, d), low, high))
    avoided = np.empty((0, d)) if avoid is None or avoid_distance <= 0 else np.asarray(avoid).reshape(-1, d)
    best = {"x": points[direct_best].copy(), "f": float(values[direct_best])}
    used = {"points": 0, "calls": 0}
    eye = np.eye(d)

    def value_and_gradient(x: np.ndarray, allowance: int) -> tuple[float, np.ndarray]:
        if used["points"] + d + 1 > allowance:
            raise _OutOfBudget
        x = np.clip(x, low, high)
        h = np.where(x + step <= high, step, -step)  # one-sided, inside the box
        batch = np.vstack([x, x + eye * h])  # (d + 1, d): the centre, then one step along each coordinate
        f = np.asarray(objective_batch(batch), dtype=float).reshape(d + 1)
        used["points"] += d + 1
        used["calls"] += 1
        finite = np.isfinite(f)
        candidate = np.where(finite, f, np.inf)
        while candidate.min() < best["f"]:  # the batch's best points, best first, until one may be the result
            at = int(np.argmin(candidate))
            if not len(avoided) or np.abs(avoided - batch[at]).max(axis=1).min() > avoid_distance:
                best["x"], best["f"] = batch[at].copy(), float(f[at])
                break
            candidate[at] = np.inf  # this near a completed theta: that policy again, never the result
        if not finite.all():
            raise _OutOfBudget  # garbage: this start ends here
        return float(f[0]), (f[1:] - f[0]) / (np.diagonal(batch[1:]) - x)  # the steps as rounded

    n_done = 0
    for j, start in enumerate(start_points):
        share = (budget - used["points"]) // (len(start_points) - j)
        if share < d + 1:
            continue
        allowance = used["points"] + share
        n_done += 1
        with contextlib.suppress(_OutOfBudget):  # the start ends there; its best point is kept
            minimize(
                value_and_gradient,
                start,
                args=(allowance,),
                jac=True,
                method="L-BFGS-B",
                bounds=b,
                options={"maxfun": share // (d + 1), "maxiter": share},
            )
    improved = best["f"] < float(values[direct_best])
    return PolishResult(best["x"], best["f"], bool(improved), used["points"], used["calls"], n_done)

"""A local polish of DIRECT's best points by a projected quasi-Newton method, with finite differences
evaluated as one batch.

MBOA maximizes expected improvement (Wilson, Fern & Tadepalli, ECML 2010, eq. 5-6, in the log form of
acquisition.py) over [-1, 1]^d with DIRECT (paper section 4.1; direct.py). Every point DIRECT evaluates is
the centre of a rectangle of its ternary grid, so without a local step every proposal is such a centre:
close to the acquisition's maximum only to the side of the smallest rectangle there, and bit-identical to
an earlier proposal whenever the grid gives the same centre again. :func:`polish_minimize` goes on from the
best few *distinct* DIRECT points, and from any further starts the caller gives (the optimizer gives the
incumbent, its best completed theta), with the projected quasi-Newton method of quasi_newton.py (BFGS
inside the box, the stops of scipy's L-BFGS-B) on the same batch objective (minus the acquisition), and
returns the best point it saw that is not within
``avoid_distance`` of an avoided point (the completed thetas), or DIRECT's own best when it saw nothing
strictly better, so it is never worse than DIRECT alone.

The gradient is a finite difference: the centre and its d perturbed points (one per coordinate, forward,
backward at an upper bound, so every point stays inside the box) are evaluated in *one* call of the batch
objective, which is what MBOA needs: its objective runs the model rollouts of eq. 11 once per call for a
whole batch of thetas. The objective may be piecewise (MBOA's m(D, theta) jumps where a simulated episode's
termination step changes), so the polish guards against garbage: it is capped in points (never more than
``max_evaluations`` are evaluated, shared among the starts), a start ends at its first non-finite value,
and the result is the best value seen at *any* evaluated point, compared with DIRECT's best.

The steps are compiled (polish_kernel.py). Any batch objective drives them from Python, one call per
gradient; minus (log) EI under a GP posterior without a prior mean
(``acquisition_kernel.PosteriorAcquisition``, BOA's) is evaluated inside them, the whole polish in one
compiled call, with the same result. No I/O; deterministic (no random numbers).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["PolishResult", "polish_minimize", "polish_starts"]

#: The finite-difference step on [-1, 1]^d: the truncation error of a forward difference is ~ step * f'' / 2
#: and its round-off ~ 1e-16 |f| / step; 1e-7 keeps both below 1e-7 for the O(1) curvature and values of
#: minus log EI (eq. 5-6 in log form).
FD_STEP = 1e-7
#: Two starts closer than this in max-norm, as a share of the box's width, are the same start: DIRECT's
#: best points cluster in the rectangles around one optimum, and polishing three of them would climb the same
#: hill three times.
START_SEPARATION = 0.05
#: The quasi-Newton method's stops (quasi_newton.py): a relative decrease below FTOL, a projected gradient
#: below GTOL; scipy's L-BFGS-B defaults (factr 1e7 times the machine epsilon, pgtol 1e-5), which the polish
#: used when it ran scipy's L-BFGS-B.
FTOL = 1e7 * np.finfo(float).eps
GTOL = 1e-5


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
        Calls of the batch objective (one per function-and-gradient evaluation).
    n_starts : int
        Starts polished (the distinct DIRECT points and the extra starts it went on from).
    """

    x: np.ndarray
    fun: float
    improved: bool
    n_evaluations: int
    n_calls: int
    n_starts: int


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
    """Polish the best few of DIRECT's points inside the box (quasi_newton.py); never worse than DIRECT's best.

    Parameters
    ----------
    objective_batch : callable
        ``(k, d)`` points inside ``bounds`` -> ``(k,)`` values to minimize (for MBOA: minus (log) expected
        improvement, eq. 5-6, the same closure DIRECT used). Called once per function-and-gradient
        evaluation with ``d + 1`` points: the centre, then one perturbed point per coordinate. An
        ``acquisition_kernel.PosteriorAcquisition`` is evaluated inside the compiled polish instead.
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
    from mboa.service.optimizer import polish_kernel  # numba is imported on first use only
    from mboa.service.optimizer.acquisition_kernel import PosteriorAcquisition

    b = np.asarray(bounds, dtype=float)
    low, high = np.ascontiguousarray(b[:, 0]), np.ascontiguousarray(b[:, 1])
    d = len(low)
    points = np.asarray(points, dtype=float).reshape(-1, d)
    values = np.asarray(values, dtype=float).reshape(-1)
    if not np.isfinite(values).any():  # nothing to compare with: DIRECT's first point as DIRECT returns it
        return PolishResult(points[0].copy(), float(values[0]), False, 0, 0, 0)
    direct_best = int(np.argmin(np.where(np.isfinite(values), values, np.inf)))  # the first best, as DIRECT's
    starts = points[polish_starts(points, values, n_starts, separation, high - low)]
    if extra_starts is not None:
        starts = np.vstack([starts, np.clip(np.asarray(extra_starts, dtype=float).reshape(-1, d), low, high)])
    avoided = np.empty((0, d)) if avoid is None or avoid_distance <= 0 else np.asarray(avoid).reshape(-1, d)
    best_x, best_f = points[direct_best].copy(), np.array([values[direct_best]])
    counts = np.zeros(3, dtype=np.int64)
    common = (
        np.ascontiguousarray(starts),
        low,
        high,
        int(max_evaluations),
        float(step),
        FTOL,
        GTOL,
        np.ascontiguousarray(avoided, dtype=float),
        float(avoid_distance),
        best_x,
        best_f,
    )
    if isinstance(objective_batch, PosteriorAcquisition):  # the whole polish in one compiled call
        polish_kernel.polish_posterior(*common, counts, *objective_batch.kernel_arguments)
    else:
        batch, f = np.empty((d + 1, d)), np.empty(d + 1)
        for _ in polish_kernel.polish_batches_from_python(*common, batch, f, counts):
            f[:] = np.asarray(objective_batch(batch.copy()), dtype=float).reshape(d + 1)
    improved = best_f[0] < float(values[direct_best])
    return PolishResult(
        best_x,
        float(best_f[0]),
        bool(improved),
        int(counts[polish_kernel.POINTS]),
        int(counts[polish_kernel.CALLS]),
        int(counts[polish_kernel.STARTS]),
    )

"""The local polish of polish.py as compiled steps (numba): its starts, budget, finite differences and best
point written once, as a generator of the batches to evaluate, and that generator driven by the compiled
acquisition of a ``gp.GPPosterior`` in one call.

:func:`polish_batches` runs quasi_newton.py's projected quasi-Newton method from each start and yields each
time it needs the objective at ``batch``: a centre and its d finite-difference points, ``(d + 1, d)``; the
caller writes their values into ``f``. A Python caller (through :func:`polish_batches_from_python`)
evaluates any batch objective that way (MBOA's, whose prior mean m(theta) of eq. 11 runs model rollouts);
:func:`polish_posterior` evaluates minus (log) EI under a GP posterior (eq. 5-6, 12-13,
acquisition_kernel.py) inside the compiled loop, so that BOA's polish, some 40 evaluations per ask, costs no
Python call per step (with scipy's L-BFGS-B around a Python objective it was 4.5-7.5 ms of a 10-30 ms ask).
Both give the same points and values. Pure computation; compiled on first use and cached on disk.
"""

from __future__ import annotations

import numba
import numpy as np

from mboa.service.optimizer.acquisition_kernel import _minus_acquisition
from mboa.service.optimizer.quasi_newton import projected_quasi_newton

__all__ = ["polish_batches", "polish_batches_from_python", "polish_posterior"]

#: ``counts`` of :func:`polish_batches`: points evaluated, batches evaluated, starts polished.
POINTS, CALLS, STARTS = 0, 1, 2


@numba.njit(cache=True, nogil=True)
def _finite_difference_batch(x, lo, hi, step, batch):  # pragma: no cover - compiled
    """The centre (x clipped into the box) and one point a step along each coordinate: forward, backward
    where the forward point would leave the box, so every point stays inside it."""
    d = x.shape[0]
    for i in range(d):
        centre = min(max(x[i], lo[i]), hi[i])
        for row in range(d + 1):
            batch[row, i] = centre
        batch[i + 1, i] = centre + (step if centre + step <= hi[i] else -step)


@numba.njit(cache=True, nogil=True)
def _keep_best(batch, f, avoided, avoid_distance, best_x, best_f):  # pragma: no cover - compiled
    """Make the batch's best point the best so far when it beats it and lies farther than ``avoid_distance``
    (max-norm) from every avoided point (a completed theta: that policy again, never the result); the next
    best otherwise, and so on. Returns whether every value is finite."""
    rows = batch.shape[0]
    finite = True
    skipped = np.zeros(rows, dtype=np.bool_)
    for row in range(rows):
        if not np.isfinite(f[row]):
            finite = False
            skipped[row] = True
    while True:  # the batch's points better than the best so far, best first (the first of ties)
        at = -1
        for row in range(rows):
            if not skipped[row] and f[row] < best_f[0] and (at < 0 or f[row] < f[at]):
                at = row
        if at < 0:
            return finite
        near = False
        for a in range(avoided.shape[0]):
            gap = 0.0
            for i in range(batch.shape[1]):
                gap = max(gap, abs(avoided[a, i] - batch[at, i]))
            near = near or not gap > avoid_distance
        if not near:
            best_x[:] = batch[at]
            best_f[0] = f[at]
            return finite
        skipped[at] = True


# Not cached by itself (as quasi_newton.projected_quasi_newton): polish_posterior compiles it in, and Python
# callers iterate polish_batches_from_python.
@numba.njit(nogil=True)
def polish_batches(
    starts, lo, hi, budget, step, ftol, gtol, avoided, avoid_distance, best_x, best_f, batch, f, counts
):  # pragma: no cover - compiled
    """The polish from each row of ``starts`` in turn, yielding each ``batch`` (``(d + 1, d)``: the centre,
    then one finite-difference point per coordinate) whose values the caller writes into ``f``.

    Start j may use the unspent ``budget`` (points) divided by the starts still to come, and is skipped when
    that is less than one batch; it ends when the next batch would exceed its share, at its first non-finite
    value, or where the quasi-Newton method stops. ``best_x`` and ``best_f[0]`` (DIRECT's best on entry) are
    updated by :func:`_keep_best`; ``counts`` (:data:`POINTS`, :data:`CALLS`, :data:`STARTS`) accumulate.
    """
    n_starts, d = starts.shape
    x_eval = np.empty(d)
    value = np.empty(1)
    gradient = np.empty(d)
    x_out = np.empty(d)
    status = np.empty(2)
    for j in range(n_starts):
        share = (budget - counts[POINTS]) // (n_starts - j)
        if share < d + 1:
            continue
        allowance = counts[POINTS] + share
        counts[STARTS] += 1
        for _ in projected_quasi_newton(
            starts[j], lo, hi, ftol, gtol, share, x_eval, value, gradient, x_out, status
        ):
            if counts[POINTS] + d + 1 > allowance:
                break
            _finite_difference_batch(x_eval, lo, hi, step, batch)
            yield 0
            counts[POINTS] += d + 1
            counts[CALLS] += 1
            if not _keep_best(batch, f, avoided, avoid_distance, best_x, best_f):
                break  # garbage: this start ends here
            value[0] = f[0]
            for i in range(d):  # the steps as rounded
                gradient[i] = (f[i + 1] - f[0]) / (batch[i + 1, i] - batch[0, i])


@numba.njit(cache=True, nogil=True)
def polish_batches_from_python(
    starts, lo, hi, budget, step, ftol, gtol, avoided, avoid_distance, best_x, best_f, batch, f, counts
):  # pragma: no cover - compiled
    """:func:`polish_batches` for a Python caller (a cached generator of its own)."""
    for _ in polish_batches(
        starts, lo, hi, budget, step, ftol, gtol, avoided, avoid_distance, best_x, best_f, batch, f, counts
    ):
        yield 0


@numba.njit(cache=True, nogil=True)
def polish_posterior(
    starts,
    lo,
    hi,
    budget,
    step,
    ftol,
    gtol,
    avoided,
    avoid_distance,
    best_x,
    best_f,
    counts,
    X_scaled,
    inv_length,
    sf2,
    L,
    alpha,
    constant,
    beta,
    best,
    log_form,
):  # pragma: no cover - compiled
    """:func:`polish_batches` on minus (log) EI under a GP posterior without a prior mean
    (acquisition_kernel._minus_acquisition's arguments), in one call."""
    d = starts.shape[1]
    batch = np.empty((d + 1, d))
    f = np.empty(d + 1)
    no_prior_mean = np.zeros(d + 1)
    for _ in polish_batches(
        starts, lo, hi, budget, step, ftol, gtol, avoided, avoid_distance, best_x, best_f, batch, f, counts
    ):
        f[:] = _minus_acquisition(
            batch, X_scaled, inv_length, sf2, L, alpha, constant, beta, no_prior_mean, best, log_form
        )


def warm_up() -> None:
    """Compile both polishes (or load them from numba's cache) now rather than in the first ask."""
    from mboa.service.optimizer.acquisition_kernel import PosteriorAcquisition
    from mboa.service.optimizer.gp import GPPosterior, Hyperparameters
    from mboa.service.optimizer.polish import polish_minimize

    posterior = GPPosterior(
        np.array([[0.0], [0.5]]), np.array([0.0, 1.0]), None, Hyperparameters(1.0, [1.0], 0.1), 0.0
    )
    acquisition = PosteriorAcquisition(posterior, 1.0, True)
    points, values = np.array([[0.2], [0.8]]), acquisition(np.array([[0.2], [0.8]]))
    for objective in (acquisition, lambda P: acquisition(P)):
        polish_minimize(objective, [[-1.0, 1.0]], points, values, 8)

"""A projected quasi-Newton minimization inside a box, as a compiled generator that asks its caller for each
value and gradient (reverse communication).

Two parts of an ask minimize a smooth function of a few variables inside a box: the GP fit (minus eq. 15 in
the log hyperparameters, gp_fit_kernel.py) and the local polish of the acquisition (minus log EI of eq. 5-6
in theta, polish.py). Their objectives are compiled (but MBOA's polish objective, which runs model
rollouts), and a compiled function cannot be handed to another one as an argument without losing numba's
on-disk cache; so the method is written once here as a generator, and each objective drives it:

.. code-block:: python

    for _ in projected_quasi_newton(x0, lo, hi, ftol, gtol, max_iterations, x_eval, value, gradient, x_out, status):
        value[0] = f(x_eval)  # inf where f failed
        gradient[:] = grad f(x_eval)

The generator yields whenever it needs the objective at ``x_eval`` (always inside ``[lo, hi]``); the caller
writes the value into ``value[0]`` (``inf`` where the objective failed: such a point is never accepted) and
its gradient into ``gradient``, and may stop early (a budget, a non-finite value) by leaving the loop. At
the end ``x_out`` holds the last accepted point and ``status`` its value and whether the start was finite
(``[f, 1.0]``, or ``[inf, 0.0]`` when the objective failed at ``x0``).

The method: BFGS on the variables off their bounds (those the projected gradient does not push against), a
projected line search for the weak Wolfe conditions (bisection between a step too long, where the Armijo
condition fails, and one too short, where the slope is still steep; doubling while none is too long),
steepest descent where the quasi-Newton direction is not one of descent, the first curvature scaling the
identity (Nocedal and Wright, eq. 6.20), and a stop at a projected gradient below ``gtol`` or a relative
decrease below ``ftol`` (L-BFGS-B's ``pgtol`` and ``factr * eps``). Called from a compiled function it is
compiled into it (each caller is cached); called from Python it is an ordinary generator, compiled in that
process (polish_kernel.polish_batches_from_python is the cached one Python callers use).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["projected_quasi_newton"]

_ARMIJO, _WOLFE = 1e-4, 0.9  # the sufficient decrease and curvature constants of the line search
_LINE_SEARCH_STEPS = 30


# Not cached by itself: numba loads a generator from its cache without registering it for the compiled
# functions that call it (a KeyError when one of them compiles later); each caller, cached, compiles it in.
@numba.njit(nogil=True)
def projected_quasi_newton(
    x0, lo, hi, ftol, gtol, max_iterations, x_eval, value, gradient, x_out, status
):  # pragma: no cover - compiled
    """Minimize inside [lo, hi] from x0 (clipped into the box), yielding for each evaluation at ``x_eval``
    (the module's docstring: the protocol); ``x_out`` and ``status`` receive the result."""
    P = x0.shape[0]
    x = np.minimum(np.maximum(x0, lo), hi)
    x_out[:] = x
    status[0], status[1] = np.inf, 0.0
    x_eval[:] = x
    yield 0
    f = value[0]
    if not math.isfinite(f):
        return
    g = gradient.copy()
    status[0], status[1] = f, 1.0
    H = np.eye(P)
    fresh = True  # H is the identity: no curvature measured yet
    x_new = np.empty(P)
    g_new = np.empty(P)
    x_trial = np.empty(P)
    d = np.empty(P)
    for _ in range(max_iterations):
        # Free variables: not on a bound that the gradient pushes against (the projected gradient).
        free = np.empty(P, dtype=np.bool_)
        largest = 0.0
        for i in range(P):
            free[i] = not ((x[i] <= lo[i] and g[i] > 0.0) or (x[i] >= hi[i] and g[i] < 0.0))
            if free[i]:
                largest = max(largest, abs(g[i]))
        if largest <= gtol:
            break
        accepted = False
        f_new = np.inf
        for _attempt in range(2):
            slope = 0.0
            for i in range(P):
                d[i] = 0.0
                if free[i]:
                    for j in range(P):
                        if free[j]:
                            d[i] -= H[i, j] * g[j]
                    slope += d[i] * g[i]
            if not slope < 0.0:  # not a descent direction: steepest descent
                H = np.eye(P)
                fresh = True
                slope = 0.0
                for i in range(P):
                    d[i] = -g[i] if free[i] else 0.0
                    slope += d[i] * g[i]
            step = 1.0
            if fresh:  # no curvature yet: a first step of unit length (as L-BFGS-B takes)
                norm = 0.0
                for i in range(P):
                    norm += d[i] * d[i]
                step = min(1.0, 1.0 / math.sqrt(norm))
            # Weak Wolfe line search on the projected path; the best point that meets the Armijo condition
            # is kept.
            short, long_ = 0.0, np.inf
            best_f = np.inf
            x_trial[:] = x
            for _ in range(_LINE_SEARCH_STEPS):
                decrease, curvature = 0.0, 0.0
                moved = False
                for i in range(P):
                    projected = min(max(x[i] + step * d[i], lo[i]), hi[i])
                    moved = moved or projected != x_trial[i]
                    x_trial[i] = projected
                    decrease += g[i] * (x_trial[i] - x[i])
                if not moved:  # the projection holds the point where the last step put it
                    break
                x_eval[:] = x_trial
                yield 0
                f_trial = value[0]
                if not (math.isfinite(f_trial) and f_trial <= f + _ARMIJO * decrease):
                    long_ = step
                else:
                    if f_trial < best_f:
                        best_f = f_trial
                        x_new[:] = x_trial
                        g_new[:] = gradient
                        accepted = True
                    for i in range(P):
                        curvature += gradient[i] * (x_trial[i] - x[i])
                    if curvature >= _WOLFE * decrease:  # the slope has flattened enough: done
                        break
                    short = step
                step = 0.5 * (short + long_) if long_ < np.inf else 2.0 * step
                if long_ < np.inf and long_ - short <= 1e-12 * long_:
                    break
            f_new = best_f
            if accepted or fresh:
                break
            H = np.eye(P)  # the line search failed along the quasi-Newton direction: once more, steepest
            fresh = True
        if not accepted:
            break
        s = x_new - x
        yk = g_new - g
        sy = 0.0
        yy = 0.0
        for i in range(P):
            sy += s[i] * yk[i]
            yy += yk[i] * yk[i]
        if sy > 1e-10 * math.sqrt(yy) * math.sqrt(np.sum(s * s)):
            if fresh:  # the first curvature: H scaled to it (Nocedal and Wright, eq. 6.20)
                H = np.eye(P) * (sy / yy)
                fresh = False
            # BFGS: H = (I - rho s y^T) H (I - rho y s^T) + rho s s^T
            rho = 1.0 / sy
            Hy = H @ yk
            yHy = yk @ Hy
            for i in range(P):
                for j in range(P):
                    H[i, j] += rho * ((1.0 + rho * yHy) * s[i] * s[j] - Hy[i] * s[j] - s[i] * Hy[j])
        change = (f - f_new) / max(abs(f), abs(f_new), 1.0)
        x[:] = x_new
        g[:] = g_new
        f = f_new
        x_out[:] = x
        status[0] = f
        if change <= ftol:
            break

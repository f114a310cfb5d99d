"""Minus the acquisition of a batch of points under a ``gp.GPPosterior``, as one compiled call (numba): the
posterior of eq. 12-13 and (log) expected improvement of eq. 5-6 at each point.

An ask evaluates its acquisition some 40 times (DIRECT's iterations, then the polish's gradients), each time
at a few to a few dozen points. As numpy calls (``GPPosterior.predict``, then
``acquisition.log_expected_improvement``) one evaluation was 80-100 us of fixed cost, more than its
arithmetic: about a third of a BOA ask at 25 trials. Here it is one loop per point: the kernel row k(x, X) of
eq. 17 (or of the Matern 5/2 kernel, gp.profile), the mean ``c + beta m(x) + k(x, X) alpha``, the variance
``sf2 - |L^-1 k(X, x)|^2`` (clipped at 0), and the value of :mod:`acquisition`'s stable log EI (the same three
regimes of z; the normal cdf and the scaled complementary error function written here on libm's erf and erfc,
as cephes writes them, since a compiled function that called scipy's could not be cached), or EI itself.

``acquisition.log_expected_improvement`` and ``GPPosterior.predict`` stay the reference:
tests/test_acquisition_kernel.py checks this against them. Pure computation; compiled on first use and
cached on disk.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["minus_acquisition"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)  # as in acquisition.py
_LOG_SQRT_HALF_PI = 0.5 * math.log(0.5 * math.pi)
_SQRT_HALF = math.sqrt(0.5)
_SQRT_2PI = math.sqrt(2.0 * math.pi)
_LOG_2 = math.log(2.0)
_SQRT5 = math.sqrt(5.0)
_INV_SQRT_PI = 1.0 / math.sqrt(math.pi)
#: erfcx(x) = exp(x^2) erfc(x) below this x; above it erfc underflows and the asymptotic series is used.
_ERFCX_SERIES = 26.0


@numba.njit(cache=True, nogil=True)
def _ndtr(z):  # pragma: no cover - compiled
    """The standard normal cdf, as cephes (scipy.special.ndtr) computes it: from erf near 0, erfc in the
    tails (no cancellation)."""
    x = z * _SQRT_HALF
    if abs(x) < _SQRT_HALF:
        return 0.5 + 0.5 * math.erf(x)
    y = 0.5 * math.erfc(abs(x))
    return 1.0 - y if x > 0 else y


@numba.njit(cache=True, nogil=True)
def _erfcx(x):  # pragma: no cover - compiled
    """exp(x^2) erfc(x) for x >= 0 (scipy.special.erfcx), to a few units in the last place.

    Below _ERFCX_SERIES, exp(x^2) is formed without the rounding of x^2: x^2 = h^2 + (x - h)(x + h) with h
    the value of x to 1/1024, whose square is exact (cephes' expx2). Above it, the asymptotic series
    erfcx(x) = 1 / (x sqrt(pi)) sum_k (-1)^k (2k - 1)!! / (2 x^2)^k, ten terms (the first omitted one is below
    1e-30 there)."""
    if x < _ERFCX_SERIES:
        h = math.floor(x * 1024.0 + 0.5) / 1024.0
        return math.exp(h * h) * math.exp((x - h) * (x + h)) * math.erfc(x)
    u = 1.0 / (2.0 * x * x)
    term, total = 1.0, 1.0
    for k in range(1, 10):
        term *= -(2.0 * k - 1.0) * u
        total += term
    return total * _INV_SQRT_PI / x


@numba.njit(cache=True, nogil=True)
def _log1mexp(x):  # pragma: no cover - compiled
    """log(1 - exp(x)) for x < 0 (acquisition._log1mexp)."""
    if x > -_LOG_2:
        return math.log(-math.expm1(x))
    return math.log1p(-math.exp(x))


@numba.njit(cache=True, nogil=True)
def _log_h(z):  # pragma: no cover - compiled
    """log(phi(z) + z Phi(z)) (acquisition._log_h): directly above z = -1, through erfcx down to -100, by
    its asymptotic series below."""
    if z > -1.0:
        return math.log(math.exp(-0.5 * z * z) / _SQRT_2PI + z * _ndtr(z))
    if z > -100.0:
        return (
            -0.5 * z * z
            - _LOG_SQRT_2PI
            + _log1mexp(math.log(_erfcx(-z * _SQRT_HALF) * -z) + _LOG_SQRT_HALF_PI)
        )
    u = 1.0 / (z * z)
    series = u * (-3.0 + u * (15.0 + u * (-105.0 + u * 945.0)))
    return -0.5 * z * z - _LOG_SQRT_2PI - 2.0 * math.log(-z) + math.log1p(series)


@numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})  # sums vectorize; NaN and inf kept
def _posterior(
    points, X_scaled, inv_length, sf2, L, alpha, constant, beta, m_points, matern
):  # pragma: no cover
    """Mean (eq. 12) and latent variance (eq. 13, clipped at 0) at each row of ``points``, with training
    inputs ``X_scaled = X / length_scales``, L the factor of K + noise I, alpha = (K + noise I)^-1 (y - c - beta m);
    the kernel eq. 17's, or Matern 5/2's where ``matern``."""
    q, d = points.shape
    n = X_scaled.shape[0]
    mean = np.empty(q)
    var = np.empty(q)
    k = np.empty(n)
    v = np.empty(n)
    scaled = np.empty(d)
    for j in range(q):
        for a in range(d):
            scaled[a] = points[j, a] * inv_length[a]
        total = constant + beta * m_points[j]
        for i in range(n):
            sq = 0.0
            for a in range(d):
                diff = scaled[a] - X_scaled[i, a]
                sq += diff * diff
            if matern:  # gp.profile, Matern 5/2
                s = _SQRT5 * math.sqrt(sq)
                k[i] = sf2 * (1.0 + s + s * s / 3.0) * math.exp(-s)
            else:
                k[i] = sf2 * math.exp(-0.5 * sq)  # eq. 17
            total += k[i] * alpha[i]  # eq. 12
        tail = 0.0
        for i in range(n):  # v = L^-1 k(X, x)
            t = k[i]
            for b in range(i):
                t -= L[i, b] * v[b]
            v[i] = t / L[i, i]
            tail += v[i] * v[i]
        mean[j] = total
        var[j] = max(sf2 - tail, 0.0)  # eq. 13
    return mean, var


@numba.njit(cache=True, nogil=True)
def _minus_acquisition(
    points, X_scaled, inv_length, sf2, L, alpha, constant, beta, m_points, best, log_form, matern
):  # pragma: no cover - compiled
    """Minus (log) EI (eq. 5-6) at each row of ``points`` under the posterior of :func:`_posterior`."""
    mean, var = _posterior(points, X_scaled, inv_length, sf2, L, alpha, constant, beta, m_points, matern)
    out = np.empty(len(mean))
    for j in range(len(mean)):
        diff = mean[j] - best
        if var[j] > 0.0:
            sd = math.sqrt(var[j])
            log_h = _log_h(diff / sd)
            out[j] = -(math.log(sd) + log_h) if log_form else -(sd * math.exp(log_h))
        elif log_form:
            out[j] = -math.log(diff) if diff > 0.0 else np.inf
        else:
            out[j] = -max(diff, 0.0)
    return out


def minus_acquisition(
    posterior, points: np.ndarray, m_points: np.ndarray | None, best: float, log_form: bool
):
    """Minus log EI (``log_form``) or minus EI at ``points`` (q, d) under ``posterior`` (a gp.GPPosterior),
    with ``m_points`` the prior mean m at them (None: no prior mean): ``-acquisition(*posterior.predict(points,
    m_points), best)``, in one compiled call."""
    X_scaled, inv_length, L = posterior.kernel_inputs
    points = np.ascontiguousarray(points, dtype=float)
    m = (
        np.zeros(len(points))
        if m_points is None or not posterior.has_prior_mean
        else np.asarray(m_points, float)
    )
    return _minus_acquisition(
        points,
        X_scaled,
        inv_length,
        posterior.hp.signal_variance,
        L,
        posterior.alpha,
        posterior.constant,
        posterior.beta,
        m,
        float(best),
        bool(log_form),
        posterior.hp.family == "matern52",
    )


def warm_up() -> None:
    """Compile the kernel (or load it from numba's cache) now rather than in the first ask."""
    from mboa.service.optimizer.gp import GPPosterior, Hyperparameters

    posterior = GPPosterior(np.zeros((1, 1)), np.zeros(1), None, Hyperparameters(1.0, [1.0], 0.1), 0.0)
    minus_acquisition(posterior, np.ones((1, 1)), None, 0.0, True)

"""Expected improvement (Wilson, Fern & Tadepalli, ECML 2010, eq. 5-6) and a numerically stable log form.

For a Gaussian posterior ``f(x) ~ N(mean, var)`` (eq. 12-13) and the best return so far ``best`` (f_max),
the improvement is ``I = max(0, f - best)`` (eq. 5) and its expectation, maximized by the next query
(eq. 6), is

    EI = sd * h(z),   z = (mean - best) / sd,   h(z) = phi(z) + z Phi(z),

with phi, Phi the standard normal pdf and cdf. ``h(z)`` underflows to 0 in float64 for z below about -38
and loses all relative precision to cancellation well before that, which makes EI flat (zero) over most
of the search space late in an optimization. :func:`log_expected_improvement` evaluates
``log EI = log(sd) + log h(z)`` accurately for every z (the LogEI of Ament et al., 2023, "Unexpected
improvements to expected improvement for Bayesian optimization"). Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

import numpy as np
from scipy.special import erfcx, ndtr

__all__ = ["expected_improvement", "log_expected_improvement"]

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)  # c1 in Ament et al.
_LOG_SQRT_HALF_PI = 0.5 * np.log(0.5 * np.pi)  # c2 in Ament et al.
_SQRT_HALF = np.sqrt(0.5)
#: Below this z the asymptotic series is used; the erfcx form loses ~eps * z^2 relative accuracy to
#: cancellation (2e-12 at z = -100), the 5-term series has error ~10395 / z^10 (1e-16 at z = -100).
_Z_ASYMPTOTIC = -100.0
#: Above this z, log h(z) is computed directly from phi and Phi (no cancellation: z Phi(z) > -phi(z) / 2).
_Z_DIRECT = -1.0


def _log1mexp(x: np.ndarray) -> np.ndarray:
    """``log(1 - exp(x))`` for ``x < 0``, accurate everywhere (Maechler 2012)."""
    x = np.asarray(x, dtype=float)
    out = np.empty_like(x)
    near = x > -np.log(2.0)
    out[near] = np.log(-np.expm1(x[near]))
    out[~near] = np.log1p(-np.exp(x[~near]))
    return out


def _log_h(z: np.ndarray) -> np.ndarray:
    """``log(phi(z) + z Phi(z))`` for all finite z, vectorized."""
    z = np.asarray(z, dtype=float)
    out = np.empty_like(z)
    direct = z > _Z_DIRECT
    asym = z <= _Z_ASYMPTOTIC
    mid = ~direct & ~asym

    zd = z[direct]
    out[direct] = np.log(np.exp(-0.5 * zd * zd) / np.sqrt(2.0 * np.pi) + zd * ndtr(zd))

    # h(z) = phi(z) (1 - |z| sqrt(pi/2) erfcx(|z| / sqrt 2)) for z < 0, with Phi(z) = erfcx(-z/sqrt2) phi(z)
    # sqrt(pi/2): no exp(-z^2/2) is ever formed, so nothing underflows.
    zm = z[mid]
    out[mid] = (
        -0.5 * zm * zm - _LOG_SQRT_2PI + _log1mexp(np.log(erfcx(-zm * _SQRT_HALF) * -zm) + _LOG_SQRT_HALF_PI)
    )

    # Asymptotic series (from Phi(z) ~ phi(z)/|z| (1 - 1/z^2 + 3/z^4 - ...)):
    # h(z) = phi(z) / z^2 * (1 - 3/z^2 + 15/z^4 - 105/z^6 + 945/z^8 - ...)
    za = z[asym]
    u = 1.0 / (za * za)
    series = u * (-3.0 + u * (15.0 + u * (-105.0 + u * 945.0)))
    out[asym] = -0.5 * za * za - _LOG_SQRT_2PI - 2.0 * np.log(-za) + np.log1p(series)
    return out


def _prepare(
    mean: np.ndarray, var: np.ndarray, best: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Broadcast inputs; return (mean - best, sd, var > 0)."""
    mean, var, best = np.broadcast_arrays(
        np.asarray(mean, dtype=float), np.asarray(var, dtype=float), np.asarray(best, dtype=float)
    )
    var = np.maximum(var, 0.0)  # tiny negative variances from round-off count as 0
    positive = var > 0.0
    sd = np.sqrt(var)
    diff = mean - best
    return diff, sd, positive


def log_expected_improvement(mean: np.ndarray, var: np.ndarray, best: float | np.ndarray) -> np.ndarray:
    """Numerically stable ``log E[max(0, f - best)]`` for ``f ~ N(mean, var)`` (log of eq. 5-6).

    ``log EI = log(sd) + log h(z)``, ``z = (mean - best) / sd``, with ``log h`` evaluated directly for
    ``z > -1``, through ``erfcx`` (scaled complementary error function) for ``-100 < z <= -1`` and by its
    asymptotic series below, so the result is finite, accurate and strictly increasing in ``mean`` also
    where EI itself underflows to 0 (e.g. z = -40). Where ``var == 0``, ``log(max(0, mean - best))``
    (``-inf`` if ``mean <= best``).

    Parameters
    ----------
    mean, var : numpy.ndarray
        Posterior mean and (latent) variance, broadcastable; negative variances are treated as 0.
    best : float or numpy.ndarray
        Incumbent value f_max (maximization).

    Returns
    -------
    numpy.ndarray
        Broadcast shape of the inputs.
    """
    diff, sd, positive = _prepare(mean, var, best)
    out = np.empty(diff.shape)
    with np.errstate(divide="ignore"):
        out[~positive] = np.log(np.maximum(diff[~positive], 0.0))
    s = sd[positive]
    out[positive] = np.log(s) + _log_h(diff[positive] / s)
    return out


def expected_improvement(mean: np.ndarray, var: np.ndarray, best: float | np.ndarray) -> np.ndarray:
    """Expected improvement ``E[max(0, f - best)]`` for ``f ~ N(mean, var)`` (eq. 5-6, maximization).

    ``EI = sd * h(z)``, ``h(z) = phi(z) + z Phi(z)``, evaluated as ``sd * exp(log h(z))`` so it keeps full
    relative precision until it underflows. Where ``var == 0``, ``max(0, mean - best)``.

    Parameters
    ----------
    mean, var : numpy.ndarray
        Posterior mean and (latent) variance, broadcastable; negative variances are treated as 0.
    best : float or numpy.ndarray
        Incumbent value f_max.

    Returns
    -------
    numpy.ndarray
        Broadcast shape of the inputs, >= 0.
    """
    diff, sd, positive = _prepare(mean, var, best)
    out = np.array(np.maximum(diff, 0.0), dtype=float)
    s = sd[positive]
    out[positive] = s * np.exp(_log_h(diff[positive] / s))
    return out

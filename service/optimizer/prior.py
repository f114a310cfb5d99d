"""Priors on the GP's hyperparameters, for a maximum a posteriori fit of eq. 15 (gp.py).

The paper fits nothing by a prior: its rho of eq. 17 was tuned by hand per task (section 4.1). With
hyperparameters fitted by the marginal likelihood alone (eq. 15), a few trials can put the fit at a bound:
on Levy-8 the ``se`` fit sat at its shortest length scale with the noise explaining the data, the GP was
nearly constant and 13 of 20 seeds never improved on their first random trial. A prior keeps the fit where
the data do not pull it away, and leaves it where they do.

Both priors here are written on the *standardized* scale (the returns' mean taken out and divided by
their standard deviation, as mboa.py fits them by default) and on inputs scaled to the unit box, as their
sources write them; our inputs live in [-1, 1]^d (paper, 4.1), so a length scale ``l`` of ours is ``l / 2``
of the unit box. Each is a sum of independent terms, one per hyperparameter, of the raw parameter's log
density (as Optuna and GPyTorch add them, without the Jacobian of the log transform the fit searches in):

- ``"gamma"``: Optuna's ``GPSampler`` default (``optuna/_gp/prior.py``, Optuna 4): on each inverse squared
  length scale ``x = 1 / l_unit^2`` the heuristic log density ``-(0.1 / x + 0.1 x)`` (its mode at
  ``l_unit = 1``), Gamma(2, 1) on the signal variance and Gamma(1.1, 30) on the noise variance.
- ``"lognormal"``: the dimension-scaled prior of Hvarfner, Hellsten and Nardi, "Vanilla Bayesian
  Optimization Performs Great in High Dimensions" (ICML 2024), BoTorch's default since 0.12:
  ``log l_unit ~ N(sqrt(2) + log(d) / 2, 3)``, so the prior length scale grows as sqrt(d) with the typical
  distance between points; BoTorch's LogNormal(-4, 1) on the noise variance; and, since BoTorch fixes the
  signal variance at 1 where we fit it, Optuna's Gamma(2, 1) on it.

Every function takes ``theta = [log sf2, log l_1..l_p, log noise]`` (gp.py's parametrization) and returns
the log prior and its gradient in theta. Pure numpy, no I/O.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PRIORS", "log_prior"]

PRIORS: tuple[str, ...] = ("gamma", "lognormal", "none")

#: Our inputs span [-1, 1]: a length scale of ours is this many times the unit box's (the priors' scale).
BOX_WIDTH = 2.0
_LOG_BOX_WIDTH = float(np.log(BOX_WIDTH))


def _gamma(t: float, concentration: float, rate: float) -> tuple[float, float]:
    """Log Gamma(concentration, rate) density of ``x = exp(t)`` (without its constant) and its derivative in
    t: ``(k - 1) log x - r x``."""
    x = np.exp(t)
    return (concentration - 1.0) * t - rate * x, (concentration - 1.0) - rate * x


def _lognormal(t: float, loc: float, scale: float) -> tuple[float, float]:
    """Log LogNormal(loc, scale^2) density of ``x = exp(t)`` (without its constant) and its derivative in t:
    ``-log x - (log x - loc)^2 / (2 scale^2)``."""
    z = (t - loc) / scale
    return -t - 0.5 * z * z, -1.0 - z / scale


def _optuna_inverse_squared_length(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Optuna's ``-(0.1 / x + 0.1 x)`` on ``x = 1 / l_unit^2`` for each ``t = log l`` (ours), and the
    derivative in t (``dx / dt = -2 x``)."""
    x = np.exp(-2.0 * (t - _LOG_BOX_WIDTH))
    return -(0.1 / x + 0.1 * x), (0.1 / x**2 - 0.1) * (-2.0 * x)


def log_prior(theta: np.ndarray, kind: str, dimension: int) -> tuple[float, np.ndarray]:
    """The log prior of ``theta = [log sf2, log l_1..l_p, log noise]`` and its gradient.

    Parameters
    ----------
    theta : numpy.ndarray, shape (p + 2,)
        gp.py's parametrization; p = 1 (``se``) or d (``se_ard``).
    kind : {"gamma", "lognormal", "none"}
        The prior (see the module docstring); ``"none"`` is the paper's maximum likelihood (0 and zeros).
    dimension : int
        d, the number of policy parameters: the dimension-scaled prior's centre grows with it (for ``se``
        as for ``se_ard``: the distances between points grow as sqrt(d) either way).

    Returns
    -------
    value : float
    gradient : numpy.ndarray, shape (p + 2,)
    """
    theta = np.asarray(theta, dtype=float)
    gradient = np.zeros_like(theta)
    if kind == "none":
        return 0.0, gradient
    if kind not in PRIORS:
        raise ValueError(f"unknown prior {kind!r}; expected one of {PRIORS}")
    signal, gradient[0] = _gamma(theta[0], 2.0, 1.0)
    lengths = theta[1:-1]
    if kind == "gamma":
        length_terms, gradient[1:-1] = _optuna_inverse_squared_length(lengths)
        noise, gradient[-1] = _gamma(theta[-1], 1.1, 30.0)
    else:
        loc = np.sqrt(2.0) + 0.5 * np.log(dimension) + _LOG_BOX_WIDTH
        z = (lengths - loc) / np.sqrt(3.0)
        length_terms = -lengths - 0.5 * z * z
        gradient[1:-1] = -1.0 - z / np.sqrt(3.0)
        noise, gradient[-1] = _lognormal(theta[-1], -4.0, 1.0)
    return float(signal + np.sum(length_terms) + noise), gradient

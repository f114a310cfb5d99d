"""The hyperparameter priors (service/optimizer/prior.py) and the maximum a posteriori fit of gp.fit_gp.

The log densities are checked against scipy.stats, their gradients against finite differences, and the
fit's optimum against an independent optimizer (Nelder-Mead) of an independently written objective
(scipy.stats.multivariate_normal's log density plus scipy.stats' priors)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.optimize import minimize

from mboa.client.schema import StudySpec
from mboa.service.optimizer.gp import (
    LENGTH_SCALE_BOUNDS,
    NOISE_VARIANCE_BOUNDS,
    SIGNAL_VARIANCE_BOUNDS,
    fit_gp,
)
from mboa.service.optimizer.prior import BOX_WIDTH, PRIORS, log_prior


def _theta(sf2: float, lengths, sn2: float) -> np.ndarray:
    return np.log(np.concatenate([[sf2], np.atleast_1d(lengths), [sn2]]))


def _scipy_log_prior(theta: np.ndarray, kind: str, d: int) -> float:
    """The same priors from scipy.stats' densities of the raw parameters (normalizing constants included,
    which the module leaves out), for inputs in [-1, 1]^d (unit-box length = ours / 2)."""
    sf2, lengths, sn2 = np.exp(theta[0]), np.exp(theta[1:-1]), np.exp(theta[-1])
    unit = lengths / BOX_WIDTH
    value = stats.gamma(a=2.0, scale=1.0).logpdf(sf2)
    if kind == "gamma":
        x = 1.0 / unit**2
        value += np.sum(-(0.1 / x + 0.1 * x)) + stats.gamma(a=1.1, scale=1 / 30).logpdf(sn2)
    else:
        loc = np.sqrt(2.0) + 0.5 * np.log(d)
        value += np.sum(stats.lognorm(s=np.sqrt(3.0), scale=np.exp(loc)).logpdf(unit))
        value += stats.lognorm(s=1.0, scale=np.exp(-4.0)).logpdf(sn2)
    return float(value)


@pytest.mark.parametrize("kind", ["gamma", "lognormal"])
@pytest.mark.parametrize("d, n_lengths", [(1, 1), (6, 1), (6, 6)])
def test_the_priors_are_scipy_densities_up_to_a_constant(kind: str, d: int, n_lengths: int) -> None:
    rng = np.random.default_rng([d, n_lengths, len(kind)])
    thetas = [
        _theta(10 ** rng.uniform(-2, 2), 10 ** rng.uniform(-1.5, 1.5, n_lengths), 10 ** rng.uniform(-5, 0))
        for _ in range(6)
    ]
    ours = np.array([log_prior(t, kind, d)[0] for t in thetas])
    reference = np.array([_scipy_log_prior(t, kind, d) for t in thetas])
    # The same function up to the normalizing constants: the differences between points agree.
    np.testing.assert_allclose(ours - ours[0], reference - reference[0], rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("kind", ["gamma", "lognormal"])
@pytest.mark.parametrize("n_lengths", [1, 4])
def test_the_prior_gradient_matches_finite_differences(kind: str, n_lengths: int) -> None:
    rng = np.random.default_rng(n_lengths)
    theta = _theta(0.7, rng.uniform(0.2, 5.0, n_lengths), 3e-3)
    _, grad = log_prior(theta, kind, 4)
    h = 1e-6
    fd = np.array(
        [
            (log_prior(theta + h * e, kind, 4)[0] - log_prior(theta - h * e, kind, 4)[0]) / (2 * h)
            for e in np.eye(len(theta))
        ]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7)


def test_no_prior_is_zero_and_an_unknown_one_is_refused() -> None:
    value, grad = log_prior(_theta(1.0, [1.0], 0.1), "none", 3)
    assert value == 0.0 and not grad.any()
    assert set(PRIORS) == {"gamma", "lognormal", "none"}
    with pytest.raises(ValueError, match="unknown prior"):
        log_prior(_theta(1.0, [1.0], 0.1), "uniform", 3)


def _independent_log_posterior(theta: np.ndarray, X: np.ndarray, y: np.ndarray, kind: str) -> float:
    """log N(y; 0, K + noise I) by scipy.stats with K built from scratch, plus scipy.stats' priors."""
    sf2, lengths, sn2 = np.exp(theta[0]), np.exp(theta[1:-1]), np.exp(theta[-1])
    diff = (X[:, None, :] - X[None, :, :]) / lengths
    K = sf2 * np.exp(-0.5 * np.sum(diff**2, axis=-1)) + sn2 * np.eye(len(X))
    return float(stats.multivariate_normal(np.zeros(len(X)), K).logpdf(y)) + _scipy_log_prior(
        theta, kind, X.shape[1]
    )


@pytest.mark.parametrize("kind", ["gamma", "lognormal"])
@pytest.mark.parametrize("kernel", ["se", "se_ard"])
def test_the_map_fit_is_the_maximum_an_independent_optimizer_finds(kind: str, kernel: str) -> None:
    rng = np.random.default_rng([3, len(kernel), len(kind)])
    X = rng.uniform(-1, 1, (18, 3))
    y = np.sin(2.5 * X[:, 0]) + 0.5 * X[:, 1] ** 2 + 0.05 * rng.normal(size=18)
    y = (y - y.mean()) / y.std()
    fit = fit_gp(X, y, kernel=kernel, restarts=5, rng=1, prior=kind)
    hp = fit.hyperparameters
    ours = _theta(hp.signal_variance, hp.length_scales, hp.noise_variance)
    best_ours = _independent_log_posterior(ours, X, y, kind)
    lows = np.log([SIGNAL_VARIANCE_BOUNDS[0]] + [LENGTH_SCALE_BOUNDS[0]] * (len(ours) - 2))
    highs = np.log([SIGNAL_VARIANCE_BOUNDS[1]] + [LENGTH_SCALE_BOUNDS[1]] * (len(ours) - 2))
    lows = np.append(lows, np.log(NOISE_VARIANCE_BOUNDS[0]))
    highs = np.append(highs, np.log(NOISE_VARIANCE_BOUNDS[1]))
    starts = [ours] + [rng.uniform(lows, highs) for _ in range(3)]
    for start in starts:
        res = minimize(
            lambda t: -_independent_log_posterior(np.clip(t, lows, highs), X, y, kind),
            start,
            method="Nelder-Mead",
            options={"xatol": 1e-7, "fatol": 1e-9, "maxiter": 4000, "maxfev": 4000},
        )
        assert -res.fun <= best_ours + 1e-6 * max(1.0, abs(best_ours)), (
            f"Nelder-Mead from {start} found {-res.fun} above the fit's {best_ours}"
        )
    assert fit.log_prior == pytest.approx(log_prior(ours, kind, 3)[0], rel=1e-12)


def test_the_prior_keeps_a_fit_off_the_bound_the_likelihood_alone_puts_it_on() -> None:
    """Two trials far apart with very different returns: the likelihood alone explains them by a length scale
    at its lower bound or by noise; the prior keeps the length scale and the noise inside the box, and the
    fit reports where it sits."""
    X = np.array([[-0.9, 0.8, -0.7], [0.6, -0.5, 0.9], [0.1, 0.2, -0.1]])
    y = np.array([-1.2, 1.3, -0.1])
    plain = fit_gp(X, y, kernel="se", restarts=5, rng=0)
    assert plain.at_bounds, "expected the maximum-likelihood fit of three points on a bound"
    for kind in ("gamma", "lognormal"):
        fit = fit_gp(X, y, kernel="se", restarts=5, rng=0, prior=kind)
        assert fit.at_bounds == (), (kind, fit.at_bounds, fit.hyperparameters)


def test_an_ask_reports_the_hyperparameters_its_fit_left_on_a_bound() -> None:
    """Three returns that the maximum-likelihood fit explains with the least noise the box allows: the ask's
    hyperparameters name that bound; under the default prior nothing is on a bound and nothing is named."""
    from mboa.bench.peers import boa_spec
    from mboa.service.optimizer import Optimizer

    X = np.array([[-0.9, 0.8, -0.7], [0.6, -0.5, 0.9], [0.1, 0.2, -0.1]])
    reported = {}
    for prior in ("none", "lognormal"):
        spec = boa_spec(3, 0, "se", prior=prior)
        optimizer = Optimizer(
            StudySpec.model_validate({**spec.model_dump(), "initial_design": {"n_random": 1}})
        )
        for theta, value in zip(X, [-1.2, 1.3, -0.1], strict=True):
            optimizer.observe(theta, value)
        reported[prior] = optimizer.ask().info.hyperparameters
    assert reported["none"]["at_bounds"] == ["noise_variance_low"]
    assert "at_bounds" not in reported["lognormal"]
    assert reported["lognormal"]["noise_variance"] > 10 * NOISE_VARIANCE_BOUNDS[0]


def test_the_diagnostics_name_a_fit_on_a_bound() -> None:
    from mboa.service.optimizer.diagnostics import model_diagnostics
    from mboa.sims.cartpole import preset

    spec = preset("bounds", "boa", 0)
    plain = model_diagnostics(spec, [], [], [])
    on_bound = model_diagnostics(spec, [], [], [], gp_at_bounds=["length_scale_low"])
    assert plain.gp_at_bounds == [] and not any("bound" in w for w in plain.warnings)
    assert on_bound.gp_at_bounds == ["length_scale_low"]
    assert any("length_scale_low" in w and "gp.prior" in w for w in on_bound.warnings)

"""Tests for mboa.service.optimizer.gp: kernel (eq. 17), likelihood (eq. 15), beta (eq. 16), posterior (eq. 12-13)
and maximum-likelihood fitting."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.linalg import cho_factor
from scipy.optimize import minimize
from scipy.stats import multivariate_normal
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, Matern, WhiteKernel
from sklearn.gaussian_process.kernels import ConstantKernel as C

from mboa.service.optimizer.gp import (
    LENGTH_SCALE_BOUNDS,
    NOISE_VARIANCE_BOUNDS,
    SIGNAL_VARIANCE_BOUNDS,
    GPFit,
    GPPosterior,
    Hyperparameters,
    _default_theta,
    _hp_to_theta,
    _log_bounds,
    _negative_log_posterior_and_grad,
    _objective,
    _PairTerms,
    fit_gp,
    fixed_gp_fit,
    kernel_matrix,
    log_marginal_likelihood,
    profiled_beta,
)
from mboa.service.optimizer.prior import log_prior


def _data(n: int, d: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, d))
    y = np.sin(3 * X[:, 0]) + 0.5 * X[:, -1] ** 2 + 0.05 * rng.normal(size=n)
    return X, y


def _model_mean(X: np.ndarray) -> np.ndarray:
    """A smooth stand-in for the model-based mean m(D, theta) of eq. 11."""
    return 2.0 + np.cos(2 * X[:, 0]) + X[:, -1]


def _ky(X: np.ndarray, hp: Hyperparameters) -> np.ndarray:
    return kernel_matrix(X, X, hp) + hp.noise_variance * np.eye(len(X))


def _sample_gp(X: np.ndarray, hp: Hyperparameters, rng: np.random.Generator) -> np.ndarray:
    """One draw of y = f(X) + noise with f ~ GP(0, k)."""
    L = np.linalg.cholesky(_ky(X, hp))
    return L @ rng.normal(size=len(X))


def _sklearn_fixed(hp: Hyperparameters, X: np.ndarray, y: np.ndarray) -> GaussianProcessRegressor:
    ls = float(hp.length_scales[0]) if hp.length_scales.size == 1 else hp.length_scales.copy()
    shape = RBF(ls, "fixed") if hp.family == "se" else Matern(ls, "fixed", nu=2.5)
    kernel = C(hp.signal_variance, "fixed") * shape
    return GaussianProcessRegressor(
        kernel=kernel, alpha=hp.noise_variance, optimizer=None, normalize_y=False
    ).fit(X, y)


HP_SE = Hyperparameters(1.7, np.array([0.45]), 0.02)
HP_ARD = Hyperparameters(0.8, np.array([0.3, 0.9, 1.6]), 0.005)
HP_M52 = Hyperparameters(1.3, np.array([0.6]), 0.01, "matern52")
HP_M52_ARD = Hyperparameters(0.9, np.array([0.4, 1.1, 2.0]), 0.003, "matern52")
ALL_HP = [HP_SE, HP_ARD, HP_M52, HP_M52_ARD]
ALL_IDS = ["se", "se_ard", "matern52", "matern52_ard"]
HP_OF = dict(zip(ALL_IDS, ALL_HP, strict=True))


# --- kernel ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("hp", [HP_SE, HP_ARD], ids=["se", "se_ard"])
def test_kernel_matrix_matches_eq17_and_sklearn(hp: Hyperparameters) -> None:
    rng = np.random.default_rng(1)
    XA, XB = rng.uniform(-1, 1, (7, 3)), rng.uniform(-1, 1, (5, 3))
    K = kernel_matrix(XA, XB, hp)
    diff = (XA[:, None, :] - XB[None, :, :]) / hp.length_scales
    expected = hp.signal_variance * np.exp(-0.5 * np.sum(diff**2, axis=-1))
    np.testing.assert_allclose(K, expected, rtol=1e-13, err_msg="kernel_matrix differs from eq. 17 times sf2")
    ls = float(hp.length_scales[0]) if hp.length_scales.size == 1 else hp.length_scales
    np.testing.assert_allclose(
        K, (C(hp.signal_variance) * RBF(ls))(XA, XB), rtol=1e-12, err_msg="kernel_matrix differs from sklearn"
    )
    if hp.length_scales.size == 1:
        rho = hp.rho[0]
        sq = np.sum((XA[:, None, :] - XB[None, :, :]) ** 2, axis=-1)
        np.testing.assert_allclose(K, hp.signal_variance * np.exp(-0.5 * rho * sq), rtol=1e-13)


@pytest.mark.parametrize("hp", [HP_M52, HP_M52_ARD], ids=["matern52", "matern52_ard"])
def test_matern52_kernel_matches_its_closed_form_and_sklearn(hp: Hyperparameters) -> None:
    """k = sf2 (1 + s + s^2 / 3) exp(-s), s = sqrt(5) |a - b| / l (Rasmussen & Williams eq. 4.17), and
    scikit-learn's Matern(nu=2.5) times sf2; k(x, x) = sf2 exactly."""
    rng = np.random.default_rng(2)
    XA, XB = rng.uniform(-1, 1, (7, 3)), rng.uniform(-1, 1, (5, 3))
    K = kernel_matrix(XA, XB, hp)
    s = np.sqrt(5.0) * np.sqrt(np.sum(((XA[:, None, :] - XB[None, :, :]) / hp.length_scales) ** 2, axis=-1))
    np.testing.assert_allclose(K, hp.signal_variance * (1 + s + s**2 / 3) * np.exp(-s), rtol=1e-13)
    ls = float(hp.length_scales[0]) if hp.length_scales.size == 1 else hp.length_scales
    np.testing.assert_allclose(K, (C(hp.signal_variance) * Matern(ls, nu=2.5))(XA, XB), rtol=1e-12)
    assert np.all(np.diag(kernel_matrix(XA, XA, hp)) == hp.signal_variance)
    assert hp.kernel == ("matern52" if hp.length_scales.size == 1 else "matern52_ard")


def test_hyperparameters_validate_and_freeze_length_scales() -> None:
    hp = Hyperparameters(1.0, [0.5, 0.7], 0.1)
    assert isinstance(hp.length_scales, np.ndarray) and hp.kernel == "se_ard"
    with pytest.raises(ValueError):
        hp.length_scales[0] = 3.0
    with pytest.raises(ValueError, match="length_scales"):
        Hyperparameters(1.0, np.array([-1.0]), 0.1)
    with pytest.raises(ValueError, match="signal_variance"):
        Hyperparameters(0.0, np.array([1.0]), 0.1)
    with pytest.raises(ValueError, match="kernel family"):
        Hyperparameters(1.0, np.array([1.0]), 0.1, "matern32")
    assert Hyperparameters(1.0, [1.0], 0.1, "matern52") != Hyperparameters(1.0, [1.0], 0.1)


# --- posterior (eq. 12-13) ---------------------------------------------------------------------------------
@pytest.mark.parametrize("hp", ALL_HP, ids=ALL_IDS)
def test_posterior_matches_sklearn_with_fixed_kernel(hp: Hyperparameters) -> None:
    X, y = _data(30, 3, seed=2)
    X_new = np.random.default_rng(3).uniform(-1, 1, (40, 3))
    mean, var = GPPosterior(X, y, None, hp, beta=0.0).predict(X_new)
    sk_mean, sk_std = _sklearn_fixed(hp, X, y).predict(X_new, return_std=True)
    np.testing.assert_allclose(
        mean, sk_mean, rtol=1e-8, err_msg="posterior mean (eq. 8/12) differs from sklearn"
    )
    np.testing.assert_allclose(
        var, sk_std**2, rtol=1e-8, err_msg="posterior variance (eq. 13) differs from sklearn"
    )


@pytest.mark.parametrize("hp", ALL_HP, ids=ALL_IDS)
def test_posterior_with_prior_mean_matches_sklearn_on_residuals(hp: Hyperparameters) -> None:
    X, y = _data(30, 3, seed=4)
    X_new = np.random.default_rng(5).uniform(-1, 1, (40, 3))
    m, m_new, beta = _model_mean(X), _model_mean(X_new), 0.37
    mean, var = GPPosterior(X, y, m, hp, beta).predict(X_new, m_new)
    sk = _sklearn_fixed(hp, X, y - beta * m)
    sk_mean, sk_std = sk.predict(X_new, return_std=True)
    np.testing.assert_allclose(
        mean,
        sk_mean + beta * m_new,
        rtol=1e-8,
        err_msg="eq. 12 mean with beta differs from sklearn on residuals",
    )
    np.testing.assert_allclose(var, sk_std**2, rtol=1e-8, err_msg="eq. 13 variance changed by the prior mean")


def test_posterior_variance_is_latent_and_nonnegative() -> None:
    X, y = _data(20, 2, seed=6)
    hp = Hyperparameters(1.0, np.array([0.5]), 1e-6)
    post = GPPosterior(X, y, None, hp, 0.0)
    mean, var = post.predict(X)
    assert np.all(var >= 0), "posterior variance is negative"
    assert np.all(var < 1e-5), "variance at training points should be ~noise-free latent variance (tiny)"
    _, var_far = post.predict(np.full((1, 2), 50.0))
    assert var_far[0] == pytest.approx(hp.signal_variance), "far from data the variance is not k(x, x)"


def test_posterior_requires_prior_mean_at_new_points_when_beta_nonzero() -> None:
    X, y = _data(10, 2, seed=7)
    post = GPPosterior(X, y, _model_mean(X), HP_SE, 0.5)
    with pytest.raises(ValueError, match="prior_mean_new"):
        post.predict(X[:3])


# --- likelihood (eq. 15) -----------------------------------------------------------------------------------
@pytest.mark.parametrize("hp", ALL_HP, ids=ALL_IDS)
@pytest.mark.parametrize("beta", [0.0, 0.6])
def test_log_marginal_likelihood_equals_multivariate_normal_logpdf(hp: Hyperparameters, beta: float) -> None:
    X, y = _data(25, 3, seed=8)
    m = _model_mean(X)
    got = log_marginal_likelihood(X, y, m, hp, beta)
    ref = multivariate_normal(beta * m, _ky(X, hp)).logpdf(y)
    assert got == pytest.approx(ref, rel=1e-10), f"eq. 15 = {got}, N(beta m, K + noise I).logpdf = {ref}"


@pytest.mark.parametrize("hp", ALL_HP, ids=ALL_IDS)
def test_log_marginal_likelihood_equals_sklearn_for_zero_mean(hp: Hyperparameters) -> None:
    X, y = _data(25, 3, seed=9)
    got = log_marginal_likelihood(X, y, None, hp, 0.0)
    ref = _sklearn_fixed(hp, X, y).log_marginal_likelihood_value_
    assert got == pytest.approx(ref, rel=1e-10), f"eq. 15 (beta = 0) = {got}, sklearn = {ref}"


# --- analytic gradient -------------------------------------------------------------------------------------
def _fd_grad(theta: np.ndarray, *args, h: float = 1e-6) -> np.ndarray:
    grad = np.empty_like(theta)
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = h
        grad[i] = (
            _negative_log_posterior_and_grad(theta + e, *args)[0]
            - _negative_log_posterior_and_grad(theta - e, *args)[0]
        ) / (2 * h)
    return grad


@pytest.mark.parametrize("prior", ["none", "gamma", "lognormal"])
@pytest.mark.parametrize("kernel", ALL_IDS)
@pytest.mark.parametrize("mean_case", ["boa", "interior_beta", "clipped_beta"])
def test_analytic_gradient_matches_finite_differences(kernel: str, mean_case: str, prior: str) -> None:
    X, y = _data(20, 3, seed=10)
    m = {"boa": None, "interior_beta": 0.5 * _model_mean(X), "clipped_beta": -_model_mean(X)}[mean_case]
    if mean_case == "interior_beta":
        y = y + 0.4 * m
    hp = HP_OF[kernel]
    theta = _hp_to_theta(hp)
    terms = _PairTerms(X, kernel)
    args = (terms, y, m, False, prior, X.shape[1])
    value, grad = _negative_log_posterior_and_grad(theta, *args)
    beta = 0.0 if m is None else profiled_beta(cho_factor(_ky(X, hp)), y, m)[0]
    expected = -log_marginal_likelihood(X, y, m, hp, beta) - log_prior(theta, prior, X.shape[1])[0]
    assert value == pytest.approx(expected, rel=1e-10), "objective is not -(eq. 15 + log prior) at the beta"
    fd = _fd_grad(theta, *args)
    np.testing.assert_allclose(
        grad, fd, rtol=1e-5, atol=1e-6, err_msg=f"gradient wrong ({kernel}, {mean_case}, {prior})"
    )


def _reference_objective(
    theta: np.ndarray, X: np.ndarray, y: np.ndarray, m: np.ndarray | None
) -> tuple[float, np.ndarray, float]:
    """The straightforward formulas, with an explicit inverse: -eq. 15 at beta of eq. 16 (clipped), and its
    gradient 1/2 tr((alpha alpha^T - Ky^-1) dKy/dtheta_j) with every dKy/dtheta_j formed as a matrix."""
    n, d = X.shape
    sf2, lengths, sn2 = np.exp(theta[0]), np.exp(theta[1:-1]), np.exp(theta[-1])
    diff2 = (X[:, None, :] - X[None, :, :]) ** 2  # (n, n, d)
    if lengths.size == 1:
        diff2 = diff2.sum(axis=-1, keepdims=True)
    Kf = sf2 * np.exp(-0.5 * np.sum(diff2 / lengths**2, axis=-1))  # eq. 17 times sf2
    Ky = Kf + sn2 * np.eye(n)
    Kinv = np.linalg.inv(Ky)
    beta = 0.0 if m is None else float(np.clip((y @ Kinv @ m) / (m @ Kinv @ m), 0.0, 1.0))  # eq. 16
    r = y if m is None else y - beta * m
    alpha = Kinv @ r
    lml = -0.5 * r @ alpha - 0.5 * np.linalg.slogdet(Ky)[1] - 0.5 * n * np.log(2 * np.pi)  # eq. 15
    dK = [Kf] + [Kf * diff2[:, :, k] / lengths[k] ** 2 for k in range(lengths.size)] + [sn2 * np.eye(n)]
    W = np.outer(alpha, alpha) - Kinv
    grad = np.array([0.5 * np.trace(W @ dKj) for dKj in dK])
    return -lml, -grad, beta


def _problems() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]]:
    """Test problems: BOA (no prior mean) and MBOA (interior and clipped beta), d = 2 and 4."""
    out = []
    for d, seed in ((2, 30), (4, 31)):
        X, y = _data(45, d, seed)
        m = _model_mean(X)
        out += [(f"d{d}-boa", X, y, None), (f"d{d}-mboa", X, y + 0.6 * m, m), (f"d{d}-clipped", X, y, -m)]
    return out


@pytest.mark.parametrize("kernel", ["se", "se_ard"])
@pytest.mark.parametrize("n", [1, 7, 60])
@pytest.mark.parametrize("mean_case", ["boa", "interior_beta", "clipped_beta"])
def test_objective_equals_the_explicit_inverse_formulas(kernel: str, n: int, mean_case: str) -> None:
    X, y = _data(n, 3, seed=21)
    m = {"boa": None, "interior_beta": _model_mean(X), "clipped_beta": -_model_mean(X)}[mean_case]
    if mean_case == "interior_beta":
        y = y + 0.5 * m
    terms = _PairTerms(X, kernel)
    rng = np.random.default_rng(22)
    bounds = _log_bounds(1 if kernel == "se" else 3)
    for theta in [_hp_to_theta(HP_SE if kernel == "se" else HP_ARD)] + list(
        rng.uniform(np.maximum(bounds[:, 0], -4), np.minimum(bounds[:, 1], 2), size=(4, bounds.shape[0]))
    ):
        value, grad, beta, *_ = _objective(theta, terms, y, m)
        ref_value, ref_grad, ref_beta = _reference_objective(theta, X, y, m)
        assert value == pytest.approx(ref_value, rel=1e-9), f"-eq. 15 {value} != reference {ref_value}"
        np.testing.assert_allclose(grad, ref_grad, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref_grad)))
        assert beta == pytest.approx(ref_beta, rel=1e-9, abs=1e-12), "beta differs from eq. 16"


def test_objective_reuses_its_buffers_without_carrying_state() -> None:
    X, y = _data(30, 3, seed=23)
    m = _model_mean(X)
    terms = _PairTerms(X, "se_ard")
    a, b = _hp_to_theta(HP_ARD), _hp_to_theta(HP_ARD) + 0.3
    first = _objective(a, terms, y, m)
    _objective(b, terms, y, m)
    again = _objective(a, terms, y, m)
    assert first[0] == again[0] and np.array_equal(first[1], again[1]), (
        "an evaluation depends on the previous"
    )


def test_objective_falls_back_to_jitter_like_the_posterior() -> None:
    X, y = _data(8, 2, seed=24)
    X, y = np.vstack([X, X]), np.concatenate([y, y])  # duplicates with ~zero noise: Ky is singular
    theta = np.array([0.0, np.log(0.5), -700.0])
    value, grad, *_ = _objective(theta, _PairTerms(X, "se"), y, None)
    hp = Hyperparameters(1.0, np.array([0.5]), float(np.exp(-700.0)))
    assert np.all(np.isfinite(grad)), "gradient not finite on the jitter path"
    assert value == pytest.approx(-log_marginal_likelihood(X, y, None, hp, 0.0), rel=1e-9), (
        "jittered objective differs from eq. 15 with the same jitter"
    )


@pytest.mark.parametrize("kernel", ["se", "se_ard"])
@pytest.mark.parametrize("problem", _problems(), ids=lambda p: p[0])
def test_fit_gp_is_at_least_as_good_as_a_reference_fit(kernel: str, problem) -> None:
    """fit_gp against L-BFGS-B on the explicit-inverse formulas from the same starting points."""
    _, X, y, m = problem
    fit = fit_gp(X, y, m, kernel=kernel, restarts=3, rng=5)
    n_length = 1 if kernel == "se" else X.shape[1]
    bounds = _log_bounds(n_length)
    starts = [np.clip(_default_theta(X, y, m, n_length), bounds[:, 0], bounds[:, 1])]
    starts += list(np.random.default_rng(5).uniform(bounds[:, 0], bounds[:, 1], size=(2, bounds.shape[0])))
    best = min(
        (
            minimize(
                lambda t: _reference_objective(t, X, y, m)[:2],
                t0,
                jac=True,
                method="L-BFGS-B",
                bounds=bounds,
                options={"maxiter": 500, "ftol": 1e-12, "gtol": 1e-7},
            )
            for t0 in starts
        ),
        key=lambda res: res.fun,
    )
    assert fit.log_marginal_likelihood >= -best.fun - 1e-8 * abs(best.fun), (
        f"fit_gp LML {fit.log_marginal_likelihood} worse than the reference fit's {-best.fun}"
    )
    assert fit.log_marginal_likelihood == pytest.approx(
        log_marginal_likelihood(X, y, m, fit.hyperparameters, fit.beta), rel=1e-12
    ), "GPFit.log_marginal_likelihood is not eq. 15 at the fitted hyperparameters and beta"


def test_fit_gp_is_a_function_of_its_inputs() -> None:
    X, y = _data(40, 3, seed=25)
    m = _model_mean(X)
    for kernel in ("se", "se_ard"):
        a = fit_gp(X, y, m, kernel=kernel, restarts=3, rng=np.random.default_rng(7))
        b = fit_gp(X.copy(), y.copy(), m.copy(), kernel=kernel, restarts=3, rng=np.random.default_rng(7))
        assert a == b, f"two fits of the same inputs differ ({kernel})"


# --- beta (eq. 16) -----------------------------------------------------------------------------------------
def test_profiled_beta_equals_eq16_with_numpy_solve() -> None:
    X, y = _data(25, 3, seed=11)
    m = _model_mean(X)
    y = y + 0.5 * m
    Ky = _ky(X, HP_SE)
    expected = (y @ np.linalg.solve(Ky, m)) / (m @ np.linalg.solve(Ky, m))
    assert 0 < expected < 1, "test set-up: eq. 16 should be interior here"
    beta, clipped = profiled_beta(cho_factor(Ky), y, m)
    assert beta == pytest.approx(expected, rel=1e-10), f"beta = {beta}, eq. 16 = {expected}"
    assert not clipped, "interior beta reported as clipped"


def test_profiled_beta_clips_to_unit_interval_and_handles_zero_mean() -> None:
    X, _ = _data(15, 2, seed=12)
    m = _model_mean(X)
    factor = cho_factor(_ky(X, HP_SE))
    assert profiled_beta(factor, -m, m) == (0.0, True), "y = -m should give beta = 0, clipped"
    assert profiled_beta(factor, 3 * m, m) == (1.0, True), "y = 3m should give beta = 1, clipped"
    assert profiled_beta(factor, m, np.zeros(15)) == (0.0, True), "m = 0 should give (0.0, True)"
    beta, clipped = profiled_beta(factor, 0.25 * m * 1e-200, m * 1e-200)
    assert beta == pytest.approx(0.25) and not clipped, "eq. 16 is not scale invariant for a tiny m"


def test_fit_gp_recovers_known_beta() -> None:
    rng = np.random.default_rng(13)
    X = rng.uniform(-1, 1, (60, 2))
    m = _model_mean(X)
    y = 0.6 * m + _sample_gp(X, Hyperparameters(0.01, np.array([0.4]), 1e-4), rng)
    fit = fit_gp(X, y, m, restarts=3, rng=0)
    assert abs(fit.beta - 0.6) < 0.05, f"fitted beta {fit.beta}, true 0.6"
    assert not fit.beta_clipped


def test_fit_gp_clips_beta() -> None:
    X, y = _data(20, 2, seed=14)
    m = _model_mean(X)
    low = fit_gp(X, -m, m, restarts=2, rng=0)
    high = fit_gp(X, 3 * m, m, restarts=2, rng=0)
    assert (low.beta, low.beta_clipped) == (0.0, True), f"y = -m: beta {low.beta}, clipped {low.beta_clipped}"
    assert (high.beta, high.beta_clipped) == (1.0, True), (
        f"y = 3m: beta {high.beta}, clipped {high.beta_clipped}"
    )


# --- fitting (max of eq. 15) -------------------------------------------------------------------------------
@pytest.mark.parametrize("kernel", ALL_IDS)
def test_fit_gp_is_at_least_as_good_as_sklearn(kernel: str) -> None:
    rng = np.random.default_rng(15)
    d = 3
    X = rng.uniform(-1, 1, (40, d))
    y = _sample_gp(X, Hyperparameters(1.5, np.array([0.5, 0.8, 1.2]), 0.01), rng)
    fit = fit_gp(X, y, kernel=kernel, restarts=5, rng=1)

    ls0 = np.ones(d) if kernel.endswith("_ard") else 1.0
    shape = (
        RBF(ls0, LENGTH_SCALE_BOUNDS) if kernel.startswith("se") else Matern(ls0, LENGTH_SCALE_BOUNDS, nu=2.5)
    )
    sk_kernel = C(1.0, SIGNAL_VARIANCE_BOUNDS) * shape + WhiteKernel(0.1, NOISE_VARIANCE_BOUNDS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        sk = GaussianProcessRegressor(
            kernel=sk_kernel, alpha=0.0, n_restarts_optimizer=4, normalize_y=False, random_state=0
        ).fit(X, y)
    k = sk.kernel_
    sk_hp = Hyperparameters(
        k.k1.k1.constant_value,
        np.atleast_1d(k.k1.k2.length_scale),
        k.k2.noise_level,
        "se" if kernel.startswith("se") else "matern52",
    )
    sk_lml = log_marginal_likelihood(X, y, None, sk_hp, 0.0)
    assert sk_lml == pytest.approx(sk.log_marginal_likelihood_value_, rel=1e-8), "LML conventions differ"
    assert fit.log_marginal_likelihood >= sk_lml - 1e-6, (
        f"fit_gp LML {fit.log_marginal_likelihood} worse than sklearn's {sk_lml}"
    )
    assert fit.log_marginal_likelihood == pytest.approx(
        log_marginal_likelihood(X, y, None, fit.hyperparameters, 0.0), rel=1e-12
    ), "GPFit.log_marginal_likelihood is not eq. 15 at the fitted hyperparameters"
    assert fit.beta == 0.0 and not fit.beta_clipped, "BOA fit must have beta = 0"
    assert fit.hyperparameters.kernel == kernel


def test_fit_gp_recovers_known_length_scale() -> None:
    rng = np.random.default_rng(16)
    true = Hyperparameters(1.0, np.array([0.4]), 0.01)
    X = rng.uniform(-1, 1, (150, 2))
    y = _sample_gp(X, true, rng)
    fit = fit_gp(X, y, restarts=3, rng=0)
    ratio = fit.hyperparameters.length_scales[0] / 0.4
    assert 1 / 1.5 < ratio < 1.5, f"fitted length scale {fit.hyperparameters.length_scales[0]}, true 0.4"
    assert fit.hyperparameters.noise_variance == pytest.approx(0.01, rel=0.6), "noise variance far off"


def test_fit_gp_with_a_single_observation() -> None:
    for prior_mean in (None, np.array([0.7])):
        fit = fit_gp(np.array([[0.2, -0.3]]), np.array([1.3]), prior_mean, restarts=3, rng=0)
        hp = fit.hyperparameters
        assert np.isfinite(fit.log_marginal_likelihood), "n = 1 fit has a non-finite likelihood"
        assert np.all(np.isfinite(hp.length_scales)) and hp.signal_variance > 0 and hp.noise_variance > 0
        post = GPPosterior(np.array([[0.2, -0.3]]), np.array([1.3]), prior_mean, hp, fit.beta)
        mean, var = post.predict(np.zeros((2, 2)), None if prior_mean is None else np.zeros(2))
        assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var)), "n = 1 posterior not finite"


def test_fit_gp_warm_start_and_bounds() -> None:
    X, y = _data(25, 3, seed=17)
    first = fit_gp(X, y, restarts=3, rng=0)
    warm = fit_gp(X, y, restarts=1, initial=first)
    assert isinstance(warm, GPFit)
    assert warm.log_marginal_likelihood >= first.log_marginal_likelihood - 1e-6, "warm start lost the optimum"
    ard = fit_gp(X, y, kernel="se_ard", restarts=1, initial=first)  # kernel switched: scale repeated
    assert ard.hyperparameters.length_scales.shape == (3,)
    hp = ard.hyperparameters
    assert (
        LENGTH_SCALE_BOUNDS[0] <= hp.length_scales.min() and hp.length_scales.max() <= LENGTH_SCALE_BOUNDS[1]
    )
    assert NOISE_VARIANCE_BOUNDS[0] <= hp.noise_variance <= NOISE_VARIANCE_BOUNDS[1]


def test_fit_gp_survives_duplicate_points() -> None:
    X, y = _data(10, 2, seed=18)
    X = np.vstack([X, X, X])
    y = np.concatenate([y, y, y])  # identical repeats: the likelihood pushes noise to its lower bound
    fit = fit_gp(X, y, restarts=3, rng=0)
    assert np.isfinite(fit.log_marginal_likelihood)
    mean, var = GPPosterior(X, y, None, fit.hyperparameters, 0.0).predict(X[:10])
    np.testing.assert_allclose(mean, y[:10], atol=1e-2, err_msg="posterior mean does not interpolate repeats")
    assert np.all(var >= 0)


def test_fit_gp_rejects_bad_input() -> None:
    X, y = _data(5, 2, seed=19)
    with pytest.raises(ValueError, match="kernel"):
        fit_gp(X, y, kernel="matern")
    with pytest.raises(ValueError, match="y must have shape"):
        fit_gp(X, y[:3])
    with pytest.raises(ValueError, match="NaN"):
        fit_gp(X, np.full(5, np.nan))


def test_hyperparameters_and_fits_compare_by_value() -> None:
    a = Hyperparameters(1.0, np.array([0.5, 0.7]), 0.1)
    b = Hyperparameters(1.0, [0.5, 0.7], 0.1)
    assert a == b and hash(a) == hash(b), "equal hyperparameters do not compare equal"
    assert a != Hyperparameters(1.0, np.array([0.5]), 0.1)
    assert GPFit(a, 0.0, False, -1.0) == GPFit(b, 0.0, False, -1.0)


def test_fixed_gp_fit_profiles_beta_at_given_hyperparameters() -> None:
    X, y = _data(20, 2, seed=20)
    m = _model_mean(X)
    y = y + 0.5 * m
    fit = fixed_gp_fit(X, y, m, HP_SE)
    Ky = _ky(X, HP_SE)
    expected = (y @ np.linalg.solve(Ky, m)) / (m @ np.linalg.solve(Ky, m))
    assert fit.hyperparameters == HP_SE, "fixed_gp_fit changed the hyperparameters"
    assert fit.beta == pytest.approx(expected, rel=1e-10) and not fit.beta_clipped, "beta is not eq. 16"
    assert fit.log_marginal_likelihood == pytest.approx(log_marginal_likelihood(X, y, m, HP_SE, fit.beta))
    boa = fixed_gp_fit(X, y, None, HP_SE)
    assert (boa.beta, boa.beta_clipped) == (0.0, False), "BOA fixed fit must have beta = 0"


def test_fit_gp_on_a_subset_fits_the_subset_and_reports_every_observation() -> None:
    """subset: the hyperparameters maximize eq. 15 on the drawn points (no worse there than the full fit's),
    beta and the reported likelihood are eq. 16 and eq. 15 on all n, the draw is the rng's, and with no more
    observations than the subset the fit is the full one."""
    X, y = _data(120, 3, seed=31)
    m = 0.5 * _model_mean(X)
    y = y + 0.4 * m
    full = fit_gp(X, y, m, kernel="se_ard", restarts=1, rng=7)
    part = fit_gp(X, y, m, kernel="se_ard", restarts=1, rng=7, subset=60)
    assert part == fit_gp(X, y, m, kernel="se_ard", restarts=1, rng=7, subset=60)
    assert fit_gp(X, y, m, kernel="se_ard", restarts=1, rng=7, subset=120) == full
    drawn = np.sort(np.random.default_rng(7).choice(120, size=60, replace=False))
    terms = _PairTerms(X[drawn], "se_ard")
    args = (terms, y[drawn], m[drawn], False, "none", 3)
    at_part = _negative_log_posterior_and_grad(_hp_to_theta(part.hyperparameters), *args)[0]
    at_full = _negative_log_posterior_and_grad(_hp_to_theta(full.hyperparameters), *args)[0]
    assert at_part <= at_full + 1e-6 * abs(at_full)
    assert part.log_marginal_likelihood == pytest.approx(
        log_marginal_likelihood(X, y, m, part.hyperparameters, part.beta), rel=1e-12
    )
    hp = part.hyperparameters
    expected_beta = profiled_beta(cho_factor(_ky(X, hp)), y, m)[0]
    assert part.beta == pytest.approx(expected_beta, rel=1e-9)

"""gp.mean: the GP's prior mean before the model, zero (the paper's) or a constant c fitted by eq. 15.

The constant and beta are checked against scipy (the maximum of scipy.stats.multivariate_normal's log density
over c and beta in [0, 1]), the gradient of the profiled likelihood against finite differences, the zero
mean's prediction against scikit-learn's GaussianProcessRegressor and the constant mean's (BOA and MBOA)
against eq. 12-16 written out with numpy. Through a real server, a study with the constant mean asks what
the in-process optimizer asks, with the same prediction."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.stats import multivariate_normal
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from mboa.client.http import Client
from mboa.client.policies import Policy
from mboa.client.schema import StudySpec
from mboa.client.worker import run_episode
from mboa.service.optimizer import Optimizer
from mboa.service.optimizer.gp import (
    Hyperparameters,
    _hp_to_theta,
    _objective,
    _PairTerms,
    kernel_matrix,
    profiled_mean,
)
from mboa.sims.cartpole import CartPoleEnv, preset

SIGNAL_VARIANCE, LENGTH_SCALE, NOISE_VARIANCE = 400.0, 0.7, 4.0  # return units
FIXED = {
    "kernel": "se",
    "fit": "fixed",
    "signal_variance": SIGNAL_VARIANCE,
    "length_scale": LENGTH_SCALE,
    "noise_variance": NOISE_VARIANCE,
}


def gram(X: np.ndarray, hp: Hyperparameters) -> np.ndarray:
    return kernel_matrix(X, X, hp) + hp.noise_variance * np.eye(len(X))


def scipy_mean(y: np.ndarray, m: np.ndarray | None, Ky: np.ndarray) -> tuple[float, float]:
    """(c, beta) maximizing log N(y; c + beta m, Ky) with beta in [0, 1], by scipy from several starts."""

    def minus_log_density(p: np.ndarray) -> float:
        mean = np.full(len(y), p[0]) + (0.0 if m is None else p[1] * m)
        return -multivariate_normal.logpdf(y, mean=mean, cov=Ky)

    starts = [(float(np.mean(y)), b) for b in (0.0, 0.5, 1.0)]
    bounds = [(None, None), (0.0, 1.0) if m is not None else (0.0, 0.0)]
    options = {"ftol": 1e-15, "gtol": 1e-10, "maxiter": 2000}
    best = min(
        (
            minimize(minus_log_density, start, method="L-BFGS-B", bounds=bounds, options=options)
            for start in starts
        ),
        key=lambda res: res.fun,
    )
    return float(best.x[0]), float(best.x[1])


@pytest.mark.parametrize("case", ["boa", "interior_beta", "beta_above_1", "beta_below_0"])
def test_the_profiled_constant_and_beta_maximize_the_likelihood(case):
    """gp.profiled_mean(constant=True) is the maximum of eq. 15 over (c, beta in [0, 1]) that scipy finds on
    scipy.stats' Gaussian log density; clipped exactly where beta falls outside [0, 1]."""
    rng = np.random.default_rng(11)
    X = rng.uniform(-1, 1, size=(25, 3))
    hp = Hyperparameters(1.3, 0.6, 0.05)
    Ky = gram(X, hp)
    f = rng.multivariate_normal(np.zeros(len(X)), kernel_matrix(X, X, hp)) + rng.normal(0, 0.2, len(X))
    m = np.sin(2 * X[:, 0]) + X[:, 1] ** 2  # a "model-based mean" that is not constant
    weight = {"boa": None, "interior_beta": 0.6, "beta_above_1": 1.8, "beta_below_0": -0.9}[case]
    y = -4.0 + f + (0.0 if weight is None else weight * m)
    c, beta, clipped = profiled_mean((np.linalg.cholesky(Ky), True), y, None if weight is None else m, True)
    expected_c, expected_beta = scipy_mean(y, None if weight is None else m, Ky)
    assert c == pytest.approx(expected_c, abs=1e-5)
    assert beta == pytest.approx(expected_beta, abs=1e-5)
    assert clipped == (case in ("beta_above_1", "beta_below_0"))
    assert beta == {"beta_above_1": 1.0, "beta_below_0": 0.0}.get(case, beta)


def test_a_model_mean_that_is_constant_leaves_beta_0_and_c_its_level():
    """Where m is the same at every completed theta, c and beta cannot be told apart: beta is 0 (reported
    clipped) and c the constant mean of y alone."""
    rng = np.random.default_rng(12)
    X = rng.uniform(-1, 1, size=(10, 2))
    factor = (np.linalg.cholesky(gram(X, Hyperparameters(1.0, 0.5, 0.1))), True)
    y = rng.normal(3.0, 1.0, len(X))
    alone = profiled_mean(factor, y, None, True)
    assert profiled_mean(factor, y, np.full(len(X), 2.5), True) == (
        pytest.approx(alone[0], rel=1e-12),
        0.0,
        True,
    )
    assert profiled_mean(factor, y, None, False) == (0.0, 0.0, False)


@pytest.mark.parametrize("with_model_mean", [False, True])
def test_the_gradient_of_the_profiled_likelihood_is_its_finite_difference(with_model_mean):
    """eq. 15 maximized over c (and beta) has the gradient of eq. 15 at the maximizer (the envelope theorem):
    _objective's analytic gradient against central differences, and its value against scipy's density."""
    rng = np.random.default_rng(13)
    X = rng.uniform(-1, 1, size=(30, 2))
    y = 5.0 + np.cos(3 * X[:, 0]) + 0.1 * rng.normal(size=len(X))
    m = (X[:, 1] + 2.0) if with_model_mean else None
    terms = _PairTerms(X, "se")
    theta = _hp_to_theta(Hyperparameters(0.8, 0.4, 0.02))
    value, grad, beta, _, c = _objective(theta, terms, y, m, True)
    hp = Hyperparameters(0.8, 0.4, 0.02)
    mean = np.full(len(y), c) + (0.0 if m is None else beta * m)
    assert -value == pytest.approx(multivariate_normal.logpdf(y, mean=mean, cov=gram(X, hp)), rel=1e-10)
    step = 1e-6
    numeric = [
        (
            _objective(theta + step * e, terms, y, m, True)[0]
            - _objective(theta - step * e, terms, y, m, True)[0]
        )
        / (2 * step)
        for e in np.eye(len(theta))
    ]
    np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-6)


def costs(thetas: np.ndarray) -> np.ndarray:
    """Returns that are all far below zero (a cost), as on mountain car or acrobot."""
    return -300.0 - 40.0 * np.sum((thetas - 0.3) ** 2, axis=1) + 5.0 * np.sin(7.0 * thetas[:, 0])


def observed_boa(mean: str, n: int = 9, seed: int = 0) -> tuple[Optimizer, np.ndarray, np.ndarray]:
    optimizer = Optimizer(
        preset(
            name="c",
            algorithm="boa",
            seed=seed,
            gp={**FIXED, "mean": mean},
            acquisition={"budget": 80},
            initial_design={"n_random": 1},
        )
    )
    X = np.random.default_rng(seed).uniform(-1, 1, size=(n, optimizer.d))
    y = costs(X)
    for theta, value in zip(X, y, strict=True):
        optimizer.observe(theta, float(value))
    return optimizer, X, y


def written_out(X: np.ndarray, y: np.ndarray, points: np.ndarray, m=None, m_points=None):
    """eq. 12-13 with the constant mean, in return units: (c, beta) the GLS fit of y on [1, m] under Ky with
    beta clipped to [0, 1] (c alone without m), then mean c + beta m + k Ky^-1 (y - c - beta m), var eq. 13."""
    hp = Hyperparameters(SIGNAL_VARIANCE, LENGTH_SCALE, NOISE_VARIANCE)
    Ky = gram(X, hp)
    H = np.ones((len(X), 1)) if m is None else np.column_stack([np.ones(len(X)), m])
    c, beta = (
        np.linalg.solve(H.T @ np.linalg.solve(Ky, H), H.T @ np.linalg.solve(Ky, y)).tolist()
        + [0.0][: 2 - H.shape[1]]
    )
    if not 0.0 <= beta <= 1.0:  # the clipped beta, and the best c at it
        beta = float(np.clip(beta, 0.0, 1.0))
        ones = np.ones(len(X))
        c = ones @ np.linalg.solve(Ky, y - beta * m) / (ones @ np.linalg.solve(Ky, ones))
    prior = c + (0.0 if m is None else beta * m)
    prior_points = c + (0.0 if m_points is None else beta * m_points)
    k = kernel_matrix(points, X, hp)
    mean = prior_points + k @ np.linalg.solve(Ky, y - prior)
    var = SIGNAL_VARIANCE - np.sum(k * np.linalg.solve(Ky, k.T).T, axis=1)
    return mean, np.sqrt(var), c, beta


def test_the_boa_prediction_with_the_zero_mean_is_scikit_learns():
    """The ask's predicted mean and sd at its theta, and the posterior anywhere: scikit-learn's GP of the
    same kernel and noise (no normalize_y: a zero mean)."""
    optimizer, X, y = observed_boa("zero")
    suggestion = optimizer.ask()
    kernel = ConstantKernel(SIGNAL_VARIANCE, "fixed") * RBF(LENGTH_SCALE, "fixed")
    reference = GaussianProcessRegressor(kernel, alpha=NOISE_VARIANCE, optimizer=None).fit(X, y)
    expected_mean, expected_sd = reference.predict(suggestion.theta[None], return_std=True)
    assert suggestion.info.source == "acquisition"
    assert suggestion.info.predicted_mean == pytest.approx(expected_mean[0], rel=1e-9)
    assert suggestion.info.predicted_sd == pytest.approx(expected_sd[0], rel=1e-7)
    assert "constant_mean" not in suggestion.info.hyperparameters
    data = optimizer.data_version()
    points = np.random.default_rng(1).uniform(-1, 1, size=(50, optimizer.d))
    ours, _ = data.posterior.predict(points)
    np.testing.assert_allclose(ours * data.scale, reference.predict(points), rtol=1e-9)


def test_the_boa_prediction_with_the_constant_mean_is_eq_12_with_the_gls_constant():
    optimizer, X, y = observed_boa("constant")
    suggestion = optimizer.ask()
    points = np.vstack([suggestion.theta, np.random.default_rng(1).uniform(-1, 1, size=(50, optimizer.d))])
    mean, sd, c, _ = written_out(X, y, points)
    assert suggestion.info.predicted_mean == pytest.approx(mean[0], rel=1e-9)
    assert suggestion.info.predicted_sd == pytest.approx(sd[0], rel=1e-7)
    assert suggestion.info.hyperparameters["constant_mean"] == pytest.approx(c, rel=1e-9)
    data = optimizer.data_version()
    ours, var = data.posterior.predict(points[1:])
    np.testing.assert_allclose(ours * data.scale, mean[1:], rtol=1e-9)
    np.testing.assert_allclose(np.sqrt(var) * data.scale, sd[1:], rtol=1e-7)


def test_far_from_every_trial_the_prediction_is_the_prior_mean():
    """Where the kernel has forgotten the data, the posterior mean is the prior's: 0 with the zero mean (far
    above every one of these returns, so expected improvement is largest there), c with the constant one,
    which lies among the returns."""
    far = np.full((1, 4), 50.0)  # far outside the box, where k(x, X) = 0 to round-off
    zero, _, y = observed_boa("zero")
    data = zero.data_version()
    assert data.posterior.predict(far)[0][0] * data.scale == pytest.approx(0.0, abs=1e-9)
    constant, X, _ = observed_boa("constant")
    data = constant.data_version()
    c = written_out(X, y, far)[2]
    assert data.posterior.predict(far)[0][0] * data.scale == pytest.approx(c, rel=1e-9)
    assert y.min() < c < y.max()


def play_mboa(mean: str, episodes: int = 4) -> Optimizer:
    spec = preset(name="c", algorithm="mboa", seed=2, gp={**FIXED, "mean": mean}, acquisition={"budget": 60})
    spec = spec.model_copy(update={"model": spec.model.model_copy(update={"rollouts": 3})})
    optimizer = Optimizer(spec)
    env, policy, rng = CartPoleEnv(), Policy(spec.policy), np.random.default_rng(0)
    for _ in range(episodes):
        suggestion = optimizer.ask()
        ret, trajectory = run_episode(env, policy, suggestion.theta, rng, 1000)
        optimizer.tell(suggestion.key, ret, trajectory)
    return optimizer


def test_mboa_with_the_constant_mean_is_eq_12_to_16_with_c_and_beta_fitted_together():
    """eq. 14 with f a GP of constant mean: the prior mean c + beta m. beta is the GLS fit of the returns on
    [1, m(D, theta_i | s_0,i)] (the episodes start from different states: Optimizer._fit_gp) clipped to
    [0, 1]; c is then the GLS constant of y - beta m(D, theta_i), the residual eq. 12 uses. The ask's beta,
    constant and prediction as written out here."""
    optimizer = play_mboa("constant")
    suggestion = optimizer.ask()
    data = optimizer.data_version()
    returns = data.y * data.scale
    m, own = data.m_observed * data.scale, data.m_own_start * data.scale  # eq. 11, and from each own start
    beta = written_out(data.X, returns, data.X[:1], own, own[:1])[3]
    theta = suggestion.theta[None]
    m_theta = suggestion.info.model_mean
    mean, sd, c, _ = written_out(data.X, returns - beta * m, theta)  # c and eq. 12 for y - beta m
    assert suggestion.info.beta == pytest.approx(beta, rel=1e-9, abs=1e-12)
    assert suggestion.info.hyperparameters["constant_mean"] == pytest.approx(c, rel=1e-9, abs=1e-9)
    assert suggestion.info.predicted_mean == pytest.approx(mean[0] + beta * m_theta, rel=1e-9)
    assert suggestion.info.predicted_sd == pytest.approx(sd[0], rel=1e-7)


def test_the_algorithms_defaults_are_filled_in_and_change_nothing():
    """gp.mean defaults to worst; gp.kernel, gp.prior and initial_design.n_random to their algorithm's
    (ALGORITHM_DEFAULTS: MBOA the paper's se kernel by maximum likelihood from one random theta, BOA
    matern52_ard under the gamma prior from 10), what the spec leaves out and no more; a study that says the
    defaults asks exactly what one that does not say them asks; the paper's zero mean is asked for by
    name."""
    assert (preset().gp.mean, preset().gp.kernel, preset().gp.prior) == ("worst", "se", "none")
    boa = preset(algorithm="boa").gp
    assert (boa.mean, boa.kernel, boa.prior) == ("worst", "matern52_ard", "gamma")
    assert preset(algorithm="boa", gp={"kernel": "se"}).gp.prior == "gamma"
    assert preset(algorithm="boa", gp={"prior": "none"}).gp.kernel == "matern52_ard"
    assert (preset().initial_design.n_random, preset(algorithm="boa").initial_design.n_random) == (1, 10)
    assert preset(algorithm="boa", initial_design={"n_random": 2}).initial_design.n_random == 2
    assert StudySpec.model_validate(preset(algorithm="boa").model_dump(mode="json")) == preset(
        algorithm="boa"
    )
    assert preset(gp={"mean": "zero"}).gp.mean == "zero"
    said = Optimizer(
        preset(
            name="c",
            algorithm="boa",
            gp={"mean": "worst", "prior": "gamma", "kernel": "matern52_ard"},
            acquisition={"budget": 60},
        )
    )
    unsaid = Optimizer(preset(name="c", algorithm="boa", acquisition={"budget": 60}))
    for optimizer in (said, unsaid):
        for theta in np.random.default_rng(3).uniform(-1, 1, size=(5, optimizer.d)):
            optimizer.observe(theta, float(costs(theta[None])[0]))
    np.testing.assert_array_equal(said.ask().theta, unsaid.ask().theta)


def test_a_constant_mean_study_through_the_server_asks_as_in_process(server):
    """A BOA cart-pole study with gp.mean constant, created over HTTP: its spec says so, and after four
    episodes of the real simulator its ask is the in-process optimizer's, with the same predicted mean; a
    mean it does not know is 422 naming gp.mean, and creates nothing."""
    spec = preset(
        name="level",
        algorithm="boa",
        seed=1,
        gp={"mean": "constant"},
        acquisition={"budget": 60},
        initial_design={"n_random": 1},
    )
    reference = Optimizer(spec)
    env, policy = CartPoleEnv(), Policy(spec.policy)
    with Client(server.url) as client:
        study = client.create_study(spec)
        assert study.spec.gp.mean == "constant"
        for k in range(4):
            trial, expected = study.ask(), reference.ask()
            np.testing.assert_array_equal(trial.theta, expected.theta)
            ret, trajectory = run_episode(
                env, policy, np.asarray(trial.theta), np.random.default_rng(k), 1000
            )
            study.tell(trial, ret, trajectory)
            reference.tell(expected.key, ret, trajectory)
        trial, expected = study.ask(), reference.ask()
        np.testing.assert_array_equal(trial.theta, expected.theta)
        assert trial.predicted_mean == pytest.approx(expected.info.predicted_mean, rel=1e-12)
        bad = spec.model_dump(mode="json")
        bad.update(name="unknown-mean", gp={"mean": "median"})
    reply = httpx.post(f"{server.url}/v1/studies", json=bad)
    assert reply.status_code == 422 and reply.json()["code"] == "invalid", reply.text
    assert [problem["loc"][-2:] for problem in reply.json()["detail"]] == [["gp", "mean"]], reply.json()
    assert [s["name"] for s in httpx.get(f"{server.url}/v1/studies").json()] == ["level"]

"""Beta fitted against each episode's own first state (``Optimizer._fit_gp``), on real Pendulum-v1 episodes
(docs/specs/pendulum-v1.json, whose start states are spread over the whole circle): the model's return of a
tried theta from its episode's first state, beta of eq. 16 against it, the GP of eq. 15 fitted at that
beta around beta * m(D, theta), and the paper's fit unchanged where every episode starts from one state."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mboa.client.gym import PENDULUM_ANGLE_ID, make_gym_env
from mboa.client.policies import Policy
from mboa.client.schema import StudySpec
from mboa.client.worker import run_episode
from mboa.service.optimizer import Optimizer
from mboa.service.optimizer.gp import fit_gp, log_marginal_likelihood
from tests.conftest import ROOT

PENDULUM_SPEC = ROOT / "docs" / "specs" / "pendulum-v1.json"
SEEDS = range(300, 310)  # not benchmark seeds (docs/results/pendulum.md reports 0-9)


PAPER_FIT = {"mean": "zero", "prior": "none"}  # the paper's zero mean and maximum likelihood


def told(seed: int, n: int = 3, same_start: bool = False, gp: dict | None = None) -> Optimizer:
    """An MBOA optimizer told ``n`` Pendulum-v1 episodes of random thetas (its initial design, so that the
    episodes do not depend on the GP: the same for every ``gp`` section)."""
    spec = StudySpec.model_validate(
        {
            **json.loads(PENDULUM_SPEC.read_text()),
            "name": f"own-start-{seed}",
            "seed": seed,
            "gp": PAPER_FIT if gp is None else gp,
            "initial_design": {"n_random": n},
        }
    )
    optimizer, policy = Optimizer(spec), Policy(spec.policy)
    env, rng = make_gym_env(PENDULUM_ANGLE_ID, spec), np.random.default_rng([seed, 7])
    for _ in range(n):
        suggestion = optimizer.ask()
        episode_rng = np.random.default_rng([seed, 8]) if same_start else rng
        ret, trajectory = run_episode(env, policy, suggestion.theta, episode_rng, spec.model.horizon)
        optimizer.tell(suggestion.key, ret, trajectory)
    return optimizer


def paper_beta(data) -> float:
    """Eq. 16 against m(D, theta_i), the average over the observed first states, as the paper fits it."""
    return fit_gp(data.X, data.y, data.m_observed, restarts=5, rng=np.random.default_rng(0)).beta


@pytest.fixture(scope="module")
def data_versions():
    return {seed: told(seed).data_version() for seed in SEEDS}


def test_each_trials_own_start_prediction_is_its_episodes_return(data_versions) -> None:
    # Pendulum's model is exact in its features (eq. 18) and the policy is deterministic, so the model's
    # return from the episode's own first state is the return the episode had, up to what 200 steps make of
    # the angle's one-step error (about 1e-3: the steps at the speed limit are left out of the fit); the
    # average over the observed first states is far from it.
    own_error, average_error = 0.0, 0.0
    for data in data_versions.values():
        np.testing.assert_allclose(data.m_own_start * data.scale, data.y * data.scale, rtol=0.05, atol=2.0)
        own_error += np.abs(data.m_own_start - data.y).sum() * data.scale
        average_error += np.abs(data.m_observed - data.y).sum() * data.scale
    assert own_error < 0.1 * average_error, (own_error, average_error)


def test_beta_after_three_episodes_says_the_model_is_right(data_versions) -> None:
    betas = {seed: data.fit.beta for seed, data in data_versions.items()}
    assert all(beta > 0.9 for beta in betas.values()), betas
    # Against the average over first states (the paper's eq. 16), the spread of Pendulum's returns over
    # where it starts pulls beta down in some of these same data sets.
    assert min(paper_beta(data) for data in data_versions.values()) < 0.9


def test_the_gp_is_fitted_at_that_beta_to_the_residuals_around_beta_m(data_versions) -> None:
    for data in data_versions.values():
        fit = data.fit
        # beta is eq. 16 against the own-start predictions: the likelihood there is maximal in beta.
        beta_fit = fit_gp(data.X, data.y, data.m_own_start, restarts=8, rng=np.random.default_rng(1))
        assert fit.beta == pytest.approx(beta_fit.beta, abs=1e-3)
        # The hyperparameters maximize eq. 15 at that beta for y - beta * m (an independent fit with other
        # restarts finds no higher likelihood), and the posterior uses that mean.
        residuals = data.y - fit.beta * data.m_observed
        independent = fit_gp(data.X, residuals, None, restarts=8, rng=np.random.default_rng(2))
        # With 3 or 4 trials eq. 15 can have two maxima within a hundredth of a nat of each other (a wiggly
        # signal, and a flat one: the longest length scale with the variance as noise), and the optimizer's
        # 5 restarts may find either. A fit to anything else (y itself, another beta) is worse by far more.
        assert fit.log_marginal_likelihood >= independent.log_marginal_likelihood - 1e-2
        assert fit.log_marginal_likelihood == pytest.approx(
            log_marginal_likelihood(data.X, data.y, data.m_observed, fit.hyperparameters, fit.beta)
        )
        mean, _ = data.posterior.predict(data.X[:1], data.m_observed[:1])
        assert data.posterior.beta == fit.beta and np.isfinite(mean).all()


def test_episodes_from_one_start_state_get_the_papers_fit() -> None:
    data = told(310, n=4, same_start=True).data_version()
    assert np.array_equal(data.m_own_start, data.m_observed)
    # The profiled fit of eq. 15-16: beta is the likelihood's maximum in beta at the fitted hyperparameters.
    hp, beta = data.fit.hyperparameters, data.fit.beta
    at = log_marginal_likelihood(data.X, data.y, data.m_observed, hp, beta)
    for other in (max(beta - 0.01, 0.0), min(beta + 0.01, 1.0)):
        assert at >= log_marginal_likelihood(data.X, data.y, data.m_observed, hp, other) - 1e-9


@pytest.mark.parametrize(
    "gp, offset",
    [({"prior": "gamma"}, np.min), ({"mean": "standardized", "prior": "lognormal"}, np.mean)],
    ids=["worst-gamma", "standardized-lognormal"],
)
def test_the_standardized_means_fit_beta_as_the_paper_and_the_gp_to_the_standardized_residual(
    gp, offset
) -> None:
    """gp.mean worst (the default) and standardized: beta is the paper's fit's (the same episodes, eq. 16
    against the own first states), the prior mean's constant is the residual's worst value (its mean), and the
    kernel maximizes eq. 15 plus the log prior for the residual standardized (no start of an independent fit
    finds more)."""
    from mboa.service.optimizer.gp import _hp_to_theta
    from mboa.service.optimizer.prior import log_prior

    for seed in SEEDS[:4]:
        paper = told(seed).data_version()
        data = told(seed, gp=gp).data_version()
        prior = StudySpec.model_validate({**json.loads(PENDULUM_SPEC.read_text()), "gp": gp}).gp.prior
        np.testing.assert_array_equal(data.y, paper.y)
        assert data.fit.beta == pytest.approx(paper.fit.beta, abs=1e-9)
        residual = data.y - data.fit.beta * data.m_observed
        c = offset(residual)
        assert data.fit.constant == pytest.approx(c, abs=1e-12)
        s = np.std(residual)
        standardized = (residual - c) / s
        hp = data.fit.hyperparameters
        ours = log_marginal_likelihood(
            data.X,
            standardized,
            None,
            type(hp)(hp.signal_variance / s**2, hp.length_scales, hp.noise_variance / s**2),
            0.0,
        )
        theta = np.log([hp.signal_variance / s**2, *hp.length_scales, hp.noise_variance / s**2])
        ours += log_prior(theta, prior, data.X.shape[1])[0]
        independent = fit_gp(
            data.X, standardized, None, restarts=8, rng=np.random.default_rng(2), prior=prior
        )
        theirs = independent.log_marginal_likelihood + independent.log_prior
        assert ours >= theirs - 1e-2, (seed, ours, theirs)
        assert _hp_to_theta(independent.hyperparameters).shape == theta.shape
        # the posterior's mean at a completed theta uses c + beta * m
        assert data.posterior.constant == data.fit.constant

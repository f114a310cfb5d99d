"""Model diagnostics: how well the learned model of eq. 18 predicts, and whether the GP uses it (beta).

Three questions a user of MBOA asks when beta stays near 0 (the GP's prior mean beta * m(theta), eq. 12 with
beta of eq. 16, then carries nothing and the search is BOA's at many times its cost):

1. Does the transition model predict the next state? ``one_step_errors``: the held-out one-step error per
   state dimension, next to that of predicting no change (s' = s), and the reward model's held-out error.
   Held out by K-fold cross-validation over *episodes* (not steps: the steps of one episode are strongly
   correlated, so a step-wise split would measure interpolation along the training trajectories), with
   K = min(number of episodes, ``DEFAULT_FOLDS``): up to 5 episodes it is leave-one-episode-out, beyond
   that K fits of ``learn_model`` instead of one per episode keep it cheap. Episode k (in the order
   given, the order of completion) is in fold k mod K, so the early and late episodes of a study, which
   come from different policies, are spread over the folds. Each fold is one ``learn_model`` call (with
   the spec's features, ridge, horizon reward and state space, exactly as the optimizer fits it) and one
   vectorized prediction of all its held-out steps; the squared errors of all folds are pooled before the
   root (one RMSE over every transition, each predicted by a model that did not see its episode).
2. Does the model predict returns? ``model_return_correlation``: the Pearson correlation of m(theta)
   (eq. 11), recorded when each trial was asked (by the model of that ask's data), with the trial's
   realized return.
3. ``model_diagnostics`` puts both, the recent betas and plain-sentence warnings into a
   :class:`~mboa.client.schema.ModelDiagnostics`.

Pure numpy, no I/O: the service hands in the stored episodes, the (m, return) pairs of the complete trials
and the betas of the last asks.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from mboa.client.policies import Policy
from mboa.client.schema import (
    LOW_BETA,
    LOW_BETA_ASKS,
    ModelDiagnostics,
    StudySpec,
)
from mboa.service.optimizer.models import (
    EpisodeData,
    LinearModel,
    StateSpace,
    stack_transitions,
)
from mboa.service.optimizer.rollouts import draw_common_random_numbers, model_mean
from mboa.service.optimizer.study_model import StudyModel

DEFAULT_FOLDS = 5  # K of the cross-validation over episodes (fewer episodes: leave one episode out)
BETA_RECENT = 10  # how many of the last asks' betas a diagnostics reply shows
WEAK_CORRELATION = 0.5  # a correlation of m(theta) with the returns below this ranks policies poorly
HELD_OUT_STREAM = 3  # the held-out returns' policy noise: default_rng([seed, 3]), apart from the optimizer's


@dataclass(frozen=True)
class OneStepErrors:
    """Held-out one-step errors of the models of eq. 18 (see the module's docstring for the folds).

    ``state_rmse`` and ``no_change_rmse`` are (S,): per state dimension, the root mean squared difference
    between the predicted and the observed next state, for the model (its prediction put into the declared
    state space as a rollout's is) and for s' = s. For a periodic dimension the difference is wrapped into
    [-period/2, period/2). ``reward_rmse`` is over the steps the reward model is fitted on (None when there
    is none: every held-out episode is one step that a termination rule ended).
    """

    n_episodes: int
    n_transitions: int
    folds: int
    state_rmse: np.ndarray
    no_change_rmse: np.ndarray
    reward_rmse: float | None
    n_reward_steps: int


def episode_folds(n_episodes: int, folds: int = DEFAULT_FOLDS) -> np.ndarray:
    """The fold of each episode: k mod K with K = min(n_episodes, folds)."""
    return np.arange(n_episodes) % min(n_episodes, folds)


def one_step_errors(
    spec: StudySpec, episodes: Sequence[EpisodeData], *, folds: int = DEFAULT_FOLDS
) -> OneStepErrors | None:
    """The held-out one-step errors of the study's models on ``episodes``; None with fewer than 2 episodes
    that have a step, or without a model section.

    Parameters
    ----------
    spec
        The study: its model section gives the features, the ridge, the horizon (reward) and the state space.
    episodes
        The stored episodes, in the order of completion (which decides the folds).
    folds
        At most this many folds (at least 2).
    """
    if spec.model is None:
        return None
    if folds < 2:
        raise ValueError(f"folds: at least 2, got {folds}")
    episodes = [e for e in episodes if len(e.rewards) > 0]
    if len(episodes) < 2:
        return None
    model_spec = spec.model
    state_space = StateSpace.from_model_spec(model_spec, spec.policy.observation_size)
    fold = episode_folds(len(episodes), folds)
    n_folds = int(fold.max()) + 1
    S = episodes[0].states.shape[1]
    model_sse, no_change_sse = np.zeros(S), np.zeros(S)
    reward_sse, n_transitions, n_reward_steps = 0.0, 0, 0
    with np.errstate(over="ignore", invalid="ignore"):
        for k, model in _fold_models(spec, episodes, fold):
            held_out = [e for e, f in zip(episodes, fold, strict=True) if f == k]
            s, a, s_next, r, reward_mask = stack_transitions(
                held_out, model_spec.horizon, model_spec.horizon_reward
            )
            predicted = model.next_state(s, a)  # s + w . f(s, a), eq. 18
            if state_space is not None:
                predicted = state_space.project(predicted)  # wrapped, clipped, stopped as in a rollout
            model_error, no_change_error = predicted - s_next, s - s_next
            if state_space is not None:
                model_error = state_space.wrap_change(model_error)
                no_change_error = state_space.wrap_change(no_change_error)
            model_sse += np.sum(model_error**2, axis=0)
            no_change_sse += np.sum(no_change_error**2, axis=0)
            n_transitions += len(s)
            if reward_mask.any():
                m = reward_mask
                reward_error = model.reward(s[m], a[m], s_next[m]) - r[m]  # w_r . g(s, a, s'), eq. 18
                reward_sse += float(np.sum(reward_error**2))
                n_reward_steps += int(m.sum())
        state_rmse = np.sqrt(model_sse / n_transitions)
    return OneStepErrors(
        n_episodes=len(episodes),
        n_transitions=n_transitions,
        folds=n_folds,
        state_rmse=state_rmse,
        no_change_rmse=np.sqrt(no_change_sse / n_transitions),
        reward_rmse=float(np.sqrt(reward_sse / n_reward_steps)) if n_reward_steps else None,
        n_reward_steps=n_reward_steps,
    )


def _fold_models(
    spec: StudySpec, episodes: Sequence[EpisodeData], fold: np.ndarray
) -> Iterator[tuple[int, LinearModel]]:
    """(k, the models of eq. 18 fitted on every episode outside fold k), for each fold, as the optimizer fits
    them (the spec's features, ridge, horizon reward and state space)."""
    study_model = StudyModel.of(spec)
    for k in range(int(fold.max()) + 1):
        yield k, study_model.learn([e for e, f in zip(episodes, fold, strict=True) if f != k])


def held_out_returns(
    spec: StudySpec,
    episodes: Sequence[EpisodeData],
    thetas: Sequence[np.ndarray],
    *,
    folds: int = DEFAULT_FOLDS,
) -> tuple[np.ndarray, np.ndarray] | None:
    """(predicted, realized) return of every episode with a step: predicted for its theta from its own first
    state by the models fitted without its fold, rolled out as eq. 11 does (the spec's number of rollouts of
    the policy's noise); realized, the sum of its rewards (the horizon reward included). None with fewer than
    2 such episodes, or without a model section.

    Where episodes start from different states, m(theta) at ask time (the average over the observed first
    states) correlates with single episodes only as far as the start matters less than the policy; this
    asks the model about the episode that happened.
    """
    if spec.model is None:
        return None
    pairs = [(e, np.asarray(t, dtype=float)) for e, t in zip(episodes, thetas, strict=True) if len(e.rewards)]
    if len(pairs) < 2:
        return None
    episodes = [e for e, _ in pairs]
    tried = np.array([t for _, t in pairs])
    first_states = np.array([e.states[0] for e in episodes])
    model_spec = spec.model
    policy = Policy(spec.policy)
    termination = StudyModel.of(spec).termination
    rng = np.random.default_rng([spec.seed, HELD_OUT_STREAM])
    draws = draw_common_random_numbers(rng, first_states, policy, model_spec.rollouts, model_spec.horizon)
    fold = episode_folds(len(episodes), folds)
    predicted = np.empty(len(episodes))
    for k, model in _fold_models(spec, episodes, fold):  # one batch of rollouts per fold
        rows = np.flatnonzero(fold == k)
        predicted[rows] = model_mean(
            tried[rows],
            model,
            policy,
            termination,
            draws,
            model_spec.horizon_reward,
            starts=first_states[rows],
        )
    realized = np.array([float(np.sum(e.rewards)) for e in episodes])
    return predicted, realized


def _finite_pairs(
    model_means: Sequence[float | None], returns: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    x = np.array([np.nan if m is None else m for m in model_means], dtype=float)
    y = np.asarray(returns, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(
            f"model_means has {x.shape} values and returns {y.shape}; give one of each per trial"
        )
    keep = np.isfinite(x) & np.isfinite(y)
    return x[keep], y[keep]


def model_return_correlation(model_means: Sequence[float | None], returns: Sequence[float]) -> float | None:
    """Pearson's correlation of m(theta) (eq. 11, recorded at each trial's ask) with the realized returns.

    Pairs whose m is None (a trial of the initial design, a requeued theta, BOA) or not finite are left out.
    None with fewer than 3 pairs left, or when either side is constant (the correlation is undefined).
    """
    x, y = _finite_pairs(model_means, returns)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    dx, dy = x - x.mean(), y - y.mean()
    denominator = np.sqrt(np.dot(dx, dx)) * np.sqrt(np.dot(dy, dy))
    if not np.isfinite(denominator) or denominator == 0:
        return None
    return float(np.clip(np.dot(dx, dy) / denominator, -1.0, 1.0))


def low_beta_stretch(betas: Sequence[float | None]) -> int:
    """How many of the last asks in a row had beta below ``LOW_BETA`` (asks without a beta skipped)."""
    count = 0
    for beta in reversed([b for b in betas if b is not None]):
        if not beta < LOW_BETA:
            break
        count += 1
    return count


def model_diagnostics(
    spec: StudySpec,
    episodes: Sequence[EpisodeData],
    model_returns: Sequence[tuple[float | None, float]],
    recent_betas: Sequence[float | None],
    thetas: Sequence[np.ndarray] | None = None,
    gp_at_bounds: Sequence[str] = (),
    *,
    folds: int = DEFAULT_FOLDS,
) -> ModelDiagnostics:
    """The diagnostics of a study's model: one-step errors, the correlation of m with the returns, beta.

    Parameters
    ----------
    spec
        The study.
    episodes
        Its stored episodes, in the order of completion.
    model_returns
        (m(theta) recorded at the trial's ask, or None; its return) for every complete trial.
    recent_betas
        beta of the study's asks, oldest first (None for asks that fitted none); the last ``BETA_RECENT``
        are reported, and the warning about a low beta looks at the whole stretch at the end.
    thetas
        The theta of each of ``episodes`` (same order), for :func:`held_out_returns`; None leaves it out.
    gp_at_bounds
        The hyperparameters the last acquisition ask's GP fit left on a bound (``GPFit.at_bounds``).
    """
    errors = one_step_errors(spec, episodes, folds=folds)
    held_out = None if thetas is None else held_out_returns(spec, episodes, thetas, folds=folds)
    held_out_correlation = None if held_out is None else model_return_correlation(*held_out)
    lengths = [len(e.rewards) for e in episodes if len(e.rewards) > 0]
    means = [m for m, _ in model_returns]
    values = [v for _, v in model_returns]
    correlation = model_return_correlation(means, values)
    x, y = _finite_pairs(means, values)
    betas = [float(b) for b in recent_betas if b is not None]
    warnings: list[str] = []
    if spec.model is None:
        warnings.append("the study has no model section: there is no learned model to diagnose")
    stretch = low_beta_stretch(betas)
    if stretch >= LOW_BETA_ASKS:
        warnings.append(
            f"beta has stayed below {LOW_BETA} for the last {stretch} asks (the latest {betas[-1]:.3g}): the "
            "model is not being used; the GP's prior mean beta * m(theta) (eq. 12, 16) is near zero and the "
            "search is BOA's, at the cost of the model's rollouts"
        )
    state_rmse = no_change_rmse = None
    if errors is not None:
        state_rmse = [float(v) if np.isfinite(v) else None for v in errors.state_rmse]
        no_change_rmse = [float(v) if np.isfinite(v) else None for v in errors.no_change_rmse]
        for i, (error, naive) in enumerate(zip(errors.state_rmse, errors.no_change_rmse, strict=True)):
            if not np.isfinite(error):
                warnings.append(
                    f"state dimension {i}: the transition model's held-out prediction is not finite (the fit "
                    "diverges on an episode it did not see); check the features' scale and the ridge"
                )
            elif error > 0 and error >= naive:
                warnings.append(
                    f"state dimension {i}: the transition model's held-out one-step error ({error:.3g}) is not "
                    f"below that of predicting no change ({naive:.3g}): its features do not express this "
                    "dimension's dynamics (declare it in model.periodic if it is an angle, model.bounds if the "
                    "environment clips it, or add features)"
                )
        if errors.reward_rmse is not None and not np.isfinite(errors.reward_rmse):
            warnings.append("the reward model's held-out prediction is not finite (the fit diverges)")
    predicts_episodes = held_out_correlation is not None and held_out_correlation >= WEAK_CORRELATION
    if held_out_correlation is not None and not predicts_episodes:
        warnings.append(
            f"the model fitted without an episode predicts that episode's return from its first state with a "
            f"correlation of {held_out_correlation:.2f} over {len(held_out[0])} episodes: its rollouts (eq. 11) "
            "do not follow the task"
        )
    # A weak m(theta) at ask time is a warning only when the model does not predict the episodes either:
    # where it does, the returns vary with where an episode starts (m averages over the first states).
    if correlation is not None and correlation < WEAK_CORRELATION and not predicts_episodes:
        warnings.append(
            f"m(theta) at ask time correlates {'negatively' if correlation < 0 else 'weakly'} with the realized "
            f"returns (r = {correlation:.2f} over {len(x)} trials): the model's rollouts (eq. 11) do not rank "
            "the policies as the task does"
        )
    if len(x) >= 3 and np.ptp(y) > 0:
        low, high, middle = float(y.min()), float(y.max()), float(np.median(x))
        if not low - np.ptp(y) <= middle <= high + np.ptp(y):
            warnings.append(
                f"the model's predicted returns (median {middle:.4g}) lie far outside the realized returns "
                f"(from {low:.4g} to {high:.4g}): its rollouts leave the states it was fitted on"
            )
    if gp_at_bounds:
        warnings.append(
            "the GP fit of the last ask (eq. 15) sits on a bound of its box ("
            + ", ".join(gp_at_bounds)
            + "): the box limits the fit there, not the returns; a gp.prior (gamma, BOA's default) keeps a fit "
            "inside unless the returns pull it out (none, MBOA's default, is the paper's maximum likelihood)"
        )
    reward_rmse = None
    if errors is not None and errors.reward_rmse is not None and np.isfinite(errors.reward_rmse):
        reward_rmse = errors.reward_rmse
    return ModelDiagnostics(
        study=spec.name,
        n_episodes=len(lengths),
        n_transitions=sum(lengths),
        folds=None if errors is None else errors.folds,
        state_rmse=state_rmse,
        no_change_rmse=no_change_rmse,
        reward_rmse=reward_rmse,
        model_return_correlation=correlation,
        n_model_returns=len(x),
        held_out_return_correlation=held_out_correlation,
        n_held_out_returns=0 if held_out is None else len(held_out[0]),
        beta_recent=betas[-BETA_RECENT:],
        gp_at_bounds=list(gp_at_bounds),
        warnings=warnings,
    )

"""The wire contract (docs/design.md section 3): study specifications, trials, trajectories, requests.

Shared by the server, the workers and the in-process optimizer, like OSS Vizier's ``pyvizier``. A study is
created from a :class:`StudySpec`, validated here, and never changes afterwards. Every number that comes
over the wire must be finite; validation errors name the field and the reason.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from mboa.client.features import FeatureError, FeatureSet, validate_features

STUDY_NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,63}$"
WORKER_ID_PATTERN = r"^[A-Za-z0-9_.:-]{1,128}$"
# A client's id for one ask: random (uuid4().hex), since a repeated ask with it returns the trial's secret.
REQUEST_ID_PATTERN = r"^[A-Za-z0-9_.:-]{16,128}$"
# The shortest lease a trial may have: the server checks leases every second, and a worker heartbeats every
# third of its lease, so a lease under 2 s would leave a live worker one second of slack or less.
MIN_LEASE_SECONDS = 2.0
# The most steps an episode of a study without a model section may have, unless its spec says otherwise.
DEFAULT_MAX_EPISODE_STEPS = 10_000

POLICY_SOURCES = ("s",)
TRANSITION_SOURCES = ("s", "a")
REWARD_SOURCES = ("s", "a", "s'", "ds")
TERMINATION_SOURCES = ("s",)

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class PolicySpec(_Strict):
    """A parametric policy family; theta holds one block of ``len(features)`` parameters per action dimension.

    ``linear_gaussian``: a_k = clip(gain * theta_k . phi(s) + noise_std * eps, action_low_k, action_high_k),
    eps ~ N(0, 1) (paper eq. 19).
    ``logistic``: a_k = action_values_k[1] with probability sigmoid(gain * theta_k . phi(s)), else
    action_values_k[0] (paper sections 4.3-4.5).
    phi is evaluated on the scaled observation s / observation_scale; features may use ``s`` terms only.
    """

    family: Literal["linear_gaussian", "logistic"] = Field(
        description="linear_gaussian: a_k = clip(gain * theta_k . phi(s) + noise_std * eps, action_low_k, "
        "action_high_k), eps ~ N(0, 1) (eq. 19), a continuous action; logistic: a_k = action_values_k[1] "
        "with probability sigmoid(gain * theta_k . phi(s)), else action_values_k[0], one of two actions per "
        "dimension. theta_k is the k-th block of len(features) parameters of theta"
    )
    observation_size: int = Field(
        ge=1,
        le=1024,
        description="S, the number of values in one observation (one row of a trajectory's states), 1 to 1024",
    )
    observation_scale: tuple[PositiveFloat, ...] | None = Field(
        default=None,
        description="S positive divisors: the features phi are evaluated on s / observation_scale, so each "
        "parameter matters about as much (scale each value by its typical range); only the policy scales, "
        "the trajectories hold the raw observations. Default: 1 for every value",
    )
    features: tuple[str, ...] = Field(
        min_length=1,
        max_length=256,
        description="phi(s), 1 to 256 strings of the feature vocabulary on s terms only (e.g. '1', 's[0]', "
        "'s[0]*s[1]', 'sin(s[2])', '|s[1]|'); theta holds one block of len(features) parameters per action "
        "dimension, so d = action dimensions x len(features)",
    )
    gain: PositiveFloat = Field(
        default=1.0,
        description="a positive multiplier of theta_k . phi(s): the mean action (linear_gaussian, in action "
        "units) or the logit (logistic) where theta_k . phi(s) = 1. theta lies in [-1, 1]^d, so the gain "
        "sets how decisive the policies of the search box can be. Default 1",
    )
    action_low: tuple[FiniteFloat, ...] | None = Field(
        default=None,
        description="linear_gaussian only, and required there: the lowest value of each of the A action "
        "dimensions; an action is clipped into [action_low, action_high] (the clip of eq. 19)",
    )
    action_high: tuple[FiniteFloat, ...] | None = Field(
        default=None,
        description="linear_gaussian only, and required there: the highest value of each action dimension, "
        "each above its action_low; as many entries as action_low",
    )
    noise_std: Annotated[float, Field(ge=0, allow_inf_nan=False)] = Field(
        default=0.0,
        description="linear_gaussian: the standard deviation of the Gaussian exploration noise eps of eq. 19, "
        "in action units, added before the clip; the model rollouts (eq. 11) act with the same noise, so a "
        "worker should too. 0 (default): a deterministic policy. The logistic family ignores it",
    )
    action_values: tuple[tuple[FiniteFloat, FiniteFloat], ...] | None = Field(
        default=None,
        description="logistic only, and required there: per action dimension the pair [low, high] of its two "
        "actions; high is taken with probability sigmoid(gain * theta_k . phi(s)), else low (e.g. [[0, 1]] "
        "for Gymnasium's Discrete(2))",
    )

    @model_validator(mode="after")
    def _check(self) -> PolicySpec:
        if self.observation_scale is not None and len(self.observation_scale) != self.observation_size:
            raise ValueError(
                f"policy.observation_scale has {len(self.observation_scale)} entries, "
                f"observation_size is {self.observation_size}"
            )
        if self.family == "linear_gaussian":
            if self.action_low is None or self.action_high is None:
                raise ValueError("policy: linear_gaussian needs action_low and action_high")
            if len(self.action_low) != len(self.action_high) or not self.action_low:
                raise ValueError(
                    "policy.action_low and policy.action_high must be non-empty and of equal length"
                )
            if any(lo >= hi for lo, hi in zip(self.action_low, self.action_high, strict=True)):
                raise ValueError("policy: every action_low must be below its action_high")
            if self.action_values is not None:
                raise ValueError(
                    "policy.action_values is for the logistic family; use action_low/action_high"
                )
        else:
            if not self.action_values:
                raise ValueError(
                    "policy: logistic needs action_values, one [low, high] pair per action dimension"
                )
            if self.action_low is not None or self.action_high is not None:
                raise ValueError("policy.action_low/action_high are for linear_gaussian; use action_values")
        try:
            validate_features(self.features, self.observation_size, self.action_size, POLICY_SOURCES)
        except FeatureError as error:
            raise ValueError(f"policy.features{error}") from None
        return self

    @property
    def action_size(self) -> int:
        if self.family == "linear_gaussian":
            return len(self.action_low or [])
        return len(self.action_values or [])

    @property
    def n_params(self) -> int:
        """d, the number of policy parameters; the search space is [-1, 1]^d (paper section 4.1)."""
        return self.action_size * len(self.features)


class TerminationRule(_Strict):
    """An episode ends on the step whose reached state has ``value > above`` or ``value < below``; the reward
    of that step is ``reward`` plus, when given, a weighted sum of features of the reached state (in place of
    the reward model's prediction).

    The value is one feature (``feature: "|s[2]|"``) or a weighted sum of features (``feature: ["s[0]",
    "s[0]*s[2]"], weights: [-1, -1]``), e.g. the acrobot's foot height in Gymnasium's cos/sin observation.
    The reward of the ending step is ``reward + sum_k reward_weights[k] * reward_features[k](s')``, with the
    features written on ``s`` as the rule's are (``s`` is the reached state here); without
    ``reward_features`` it is the constant ``reward``.
    """

    feature: str | tuple[str, ...] = Field(
        description="the value tested on the reached state of each step: one feature written on s (which "
        "here is the reached state), e.g. '|s[2]|', or a list of features summed with weights"
    )
    weights: tuple[FiniteFloat, ...] | None = Field(
        default=None,
        description="one weight per feature of a list (required there); a single feature takes at most one, "
        "default 1",
    )
    above: FiniteFloat | None = Field(
        default=None,
        description="the episode ends on the step whose reached state has value > above; give exactly one "
        "of above and below",
    )
    below: FiniteFloat | None = Field(
        default=None,
        description="the episode ends on the step whose reached state has value < below; give exactly one "
        "of above and below",
    )
    reward: FiniteFloat = Field(
        default=0.0,
        description="the reward of the step this rule ends (its constant part), in place of the reward "
        "model's prediction; the environment must give the same. Default 0",
    )
    reward_features: tuple[str, ...] = Field(
        default=(),
        max_length=64,
        description="features of the reached state (written on s) whose weighted sum is added to reward on "
        "the ending step; at most 64, default none (the constant reward)",
    )
    reward_weights: tuple[FiniteFloat, ...] = Field(
        default=(), max_length=64, description="one weight per entry of reward_features"
    )

    @model_validator(mode="after")
    def _one_bound(self) -> TerminationRule:
        if (self.above is None) == (self.below is None):
            raise ValueError(f"termination rule {self.feature!r}: give exactly one of 'above' and 'below'")
        if isinstance(self.feature, tuple):
            if not self.feature or self.weights is None or len(self.weights) != len(self.feature):
                raise ValueError(
                    f"termination rule {list(self.feature)!r}: a list of features needs one weight per feature"
                )
        elif self.weights is not None and len(self.weights) != 1:
            raise ValueError(f"termination rule {self.feature!r}: one feature takes at most one weight")
        if len(self.reward_weights) != len(self.reward_features):
            raise ValueError(
                f"termination rule {self.feature!r}: reward_features has {len(self.reward_features)} "
                f"features and reward_weights {len(self.reward_weights)} weights; give one weight per feature"
            )
        return self

    @property
    def features(self) -> tuple[str, ...]:
        return self.feature if isinstance(self.feature, tuple) else (self.feature,)

    @property
    def feature_weights(self) -> tuple[float, ...]:
        return self.weights if self.weights is not None else (1.0,) * len(self.features)


class PeriodicDimension(_Strict):
    """A state dimension that is an angle: its values are the same modulo ``period``.

    The model of eq. 18 is fitted on the change of this dimension wrapped into [-period/2, period/2) (so a
    step across the wrap is the small step it is), and a model rollout (eq. 11) wraps the dimension after
    each step into [low, low + period); ``low`` defaults to -period/2, so the range is [-period/2,
    period/2), the range of Gymnasium's ``angle_normalize`` (Pendulum). Termination rules, rewards and
    features see the wrapped value.
    """

    dimension: int = Field(
        ge=0,
        le=1023,
        description="the state dimension that is an angle: an index into the observation, from 0",
    )
    period: PositiveFloat = Field(
        description="its period, positive and finite, in the state's units (6.283185307179586 for radians)"
    )
    low: FiniteFloat | None = Field(
        default=None,
        description="where its range starts: a rollout wraps it into [low, low + period) after each step. "
        "Default -period/2, so [-period/2, period/2); 0 for an angle reported in [0, 2 pi)",
    )

    @property
    def range_low(self) -> float:
        return -0.5 * self.period if self.low is None else self.low


class StateBound(_Strict):
    """Limits of one state dimension, clipped after each step of a model rollout as the environment clips.

    ``low`` and ``high`` may each be absent (no limit on that side). ``stop_at_low`` lists the dimensions set to
    0 on a step that takes this dimension below ``low`` (the step is clipped at the bound), ``stop_at_high``
    the same at ``high``: mountain car's inelastic left wall is ``{"dimension": 0, "low": -1.2, "high": 0.6,
    "stop_at_low": [1]}``. They are declared, never executed.
    """

    dimension: int = Field(
        ge=0, le=1023, description="the state dimension the environment clips: an index into the observation"
    )
    low: FiniteFloat | None = Field(
        default=None,
        description="its lower limit, in the state's units; absent or null: unbounded below. A rollout clips "
        "the dimension into [low, high] after each step, and the transition fit leaves out the steps that "
        "ended on a bound",
    )
    high: FiniteFloat | None = Field(
        default=None, description="its upper limit, above low; absent or null: unbounded above"
    )
    stop_at_low: tuple[Annotated[int, Field(ge=0, le=1023)], ...] = Field(
        default=(),
        max_length=1024,
        description="the dimensions set to 0 on a step that takes this dimension below low (it is clipped "
        "there), e.g. [1] for the velocity at mountain car's wall; each one's range must hold 0",
    )
    stop_at_high: tuple[Annotated[int, Field(ge=0, le=1023)], ...] = Field(
        default=(),
        max_length=1024,
        description="the dimensions set to 0 on a step that takes this dimension above high",
    )

    @model_validator(mode="after")
    def _check(self) -> StateBound:
        name = f"bound of dimension {self.dimension}"
        if self.low is None and self.high is None:
            raise ValueError(f"{name}: give low, high or both")
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise ValueError(f"{name}: low ({self.low}) must be below high ({self.high})")
        for side, stops, limit in (
            ("low", self.stop_at_low, self.low),
            ("high", self.stop_at_high, self.high),
        ):
            if stops and limit is None:
                raise ValueError(f"{name}: stop_at_{side} needs a {side} bound")
            if self.dimension in stops:
                raise ValueError(f"{name}: stop_at_{side} lists the bounded dimension itself")
            if len(set(stops)) != len(stops):
                raise ValueError(f"{name}: stop_at_{side} lists a dimension twice")
        return self


class ModelSpec(_Strict):
    """The learned models of MBOA (eq. 18) and how a model rollout (eq. 11) runs.

    The transition model predicts the change of state: s'_i = s_i + w_i . f(s, a); the reward model is
    r = w_r . g(s, a, s'), fitted on the steps that did not end the episode (their reward is the rule's).
    ``periodic`` declares the angles among the state dimensions and ``bounds`` the limits the environment
    clips the state to; a rollout applies both after each model step (wrap, then clip, then stops), so it
    never leaves the declared box.
    """

    transition_features: tuple[str, ...] = Field(
        min_length=1,
        max_length=256,
        description="f(s, a) of eq. 18, 1 to 256 features of s and a terms: s'_i = s_i + w_i . f(s, a), one "
        "linear model per state dimension, fitted on every stored step",
    )
    reward_features: tuple[str, ...] = Field(
        min_length=1,
        max_length=256,
        description="g(s, a, s') of eq. 18, 1 to 256 features of s, a, s' and ds terms: r = w_r . g(s, a, "
        "s'), fitted on the stored steps that did not end the episode by a termination rule",
    )
    termination: tuple[TerminationRule, ...] = Field(
        default=(),
        max_length=64,
        description="how an episode ends before the horizon: a model rollout ends on the step whose reached "
        "state fires a rule, with the first such rule's reward; at most 64, default none (episodes end at "
        "the horizon)",
    )
    horizon: int = Field(
        ge=1,
        le=100_000,
        description="T, the most steps of an episode, 1 to 100 000: a model rollout (eq. 11) runs at most "
        "this many steps, and a told trajectory may have no more",
    )
    horizon_reward: FiniteFloat = Field(
        default=0.0,
        description="the reward added at the horizon: on an episode that reaches the horizon without a "
        "termination rule ending it, the worker adds it to the last step's reward (and so to the return); "
        "the fit takes it off that step before fitting the reward model (eq. 18), and a rollout that reaches "
        "the horizon adds it. Default 0",
    )
    rollouts: int = Field(
        default=10,
        ge=1,
        le=10_000,
        description="N, the number of Monte-Carlo model rollouts per theta for m(theta) of eq. 11, each "
        "starting from an observed first state drawn at random, with the same start states and policy noise "
        "for every theta of an ask (common random numbers); an ask's cost grows with it. Default 10",
    )
    ridge: Annotated[float, Field(ge=0, allow_inf_nan=False)] = Field(
        default=1e-6,
        description="the ridge of the least-squares model fit (eq. 18), argmin_w |F w - y|^2 + ridge |w|^2, "
        "for the transition and the reward models: it keeps the first episodes' fits, with fewer steps than "
        "features, well posed. 0 is ordinary least squares. Default 1e-6",
    )
    periodic: tuple[PeriodicDimension, ...] = Field(
        default=(),
        max_length=1024,
        description="the state dimensions that are angles: their change is fitted wrapped into [-period/2, "
        "period/2) and a rollout wraps them after each step. Default none",
    )
    bounds: tuple[StateBound, ...] = Field(
        default=(),
        max_length=1024,
        description="the limits the environment clips the state to: a rollout clips (and stops) after each "
        "step, after the wrap of periodic dimensions. Default none",
    )

    @model_validator(mode="after")
    def _state_space(self) -> ModelSpec:
        periodic = [p.dimension for p in self.periodic]
        bounded = [b.dimension for b in self.bounds]
        for field, dimensions in (("periodic", periodic), ("bounds", bounded)):
            repeated = sorted({d for d in dimensions if dimensions.count(d) > 1})
            if repeated:
                raise ValueError(f"model.{field}: dimension {repeated[0]} is declared twice")
        both = sorted(set(periodic) & set(bounded))
        if both:
            raise ValueError(
                f"model.bounds: dimension {both[0]} is periodic; an angle has no bounds (its range is its period)"
            )
        ranges = {p.dimension: (p.range_low, p.range_low + p.period) for p in self.periodic}
        ranges.update({b.dimension: (b.low, b.high) for b in self.bounds})
        for k, bound in enumerate(self.bounds):
            for stopped in bound.stop_at_low + bound.stop_at_high:
                low, high = ranges.get(stopped, (None, None))
                if stopped in periodic:  # the range [low, low + period)
                    inside = low <= 0.0 < high
                else:
                    inside = (low is None or low <= 0.0) and (high is None or high >= 0.0)
                if not inside:
                    raise ValueError(
                        f"model.bounds[{k}]: a stop sets dimension {stopped} to 0, which is outside its "
                        f"declared range [{low}, {high}]"
                    )
        return self

    def check_state_size(self, state_size: int) -> None:
        """Raise ValueError naming the first periodic or bounded dimension (or stop) beyond the state."""
        for k, periodic in enumerate(self.periodic):
            if periodic.dimension >= state_size:
                raise ValueError(
                    f"model.periodic[{k}].dimension: {periodic.dimension} is out of range for a state of "
                    f"size {state_size}"
                )
        for k, bound in enumerate(self.bounds):
            if bound.dimension >= state_size:
                raise ValueError(
                    f"model.bounds[{k}].dimension: {bound.dimension} is out of range for a state of size "
                    f"{state_size}"
                )
            for side in ("stop_at_low", "stop_at_high"):
                for stopped in getattr(bound, side):
                    if stopped >= state_size:
                        raise ValueError(
                            f"model.bounds[{k}].{side}: {stopped} is out of range for a state of size "
                            f"{state_size}"
                        )


class GPSpec(_Strict):
    """The Gaussian process over returns: the ``se`` kernel of eq. 17 (one length scale) or ``se_ard``, the
    Matern 5/2 kernel (``matern52``, ``matern52_ard``), or the behaviour kernel, alone or times an se one.

    ``fit="marginal_likelihood"`` (default) fits signal variance, length scale(s) and noise by eq. 15 with
    ``restarts`` starting points (by default fewer as the trials grow: mboa.gp_restarts); ``fit="fixed"``
    uses the values given here (variances in return units squared).
    """

    kernel: Literal[
        "se", "se_ard", "matern52", "matern52_ard", "behaviour", "se*behaviour", "se_ard*behaviour"
    ] = Field(
        default="se",
        description="default: se for mboa, matern52_ard for boa (ALGORITHM_DEFAULTS). se: the squared-exponential "
        "kernel of eq. 17 with one length scale l, k(a, b) "
        "= signal_variance * exp(-|a - b|^2 / (2 l^2)); se_ard: one length scale per parameter; matern52: the "
        "Matern kernel of smoothness 5/2, k(a, b) = signal_variance * (1 + s + s^2 / 3) exp(-s) with s = "
        "sqrt(5) |a - b| / l (not in the paper; Optuna's GPSampler's kernel); matern52_ard: one l per parameter; "
        "behaviour: "
        "the behaviour-based kernel of Wilson, Fern & Tadepalli (JMLR 2014), k(a, b) = signal_variance * "
        "exp(-behaviour_scale * D(a, b) / D0), D the symmetrized Kullback-Leibler divergence of the two "
        "policies' trajectory distributions estimated from every stored trajectory by importance sampling (D0: "
        "the median divergence between the completed policies); se*behaviour and se_ard*behaviour: the product "
        "of the two. A behaviour kernel needs the trajectory of every episode and a stochastic policy "
        "(logistic, or linear_gaussian with noise_std > 0)",
    )
    mean: Literal["standardized", "worst", "zero", "constant"] = Field(
        default="worst",
        description="the GP's prior mean before the model. worst (default): the GP is fitted to the returns "
        "less their worst (lowest) value, divided by their standard deviation, so that BOA's prior mean is the "
        "worst return seen (a pessimistic mean: far from the data the GP expects no better, De Ath et al., "
        "GECCO 2020) and its kernel is scaled by their spread, and BOA asks the same thetas when every return "
        "is shifted by a constant or multiplied by a positive one; for MBOA beta of eq. 16 is fitted as in the "
        "paper (against the zero mean) and the GP then fitted to the residuals y - beta * m so standardized, "
        "so beta = 0 is this BOA. standardized: the same with the returns' (residuals') mean in place of the "
        "worst, as Optuna's GPSampler and scikit-optimize standardize theirs. zero: the paper's raw zero "
        "mean, BOA's 0 and MBOA's "
        "beta * m of eq. 14. constant: a constant c fitted with the other hyperparameters by the marginal "
        "likelihood of eq. 15 (its generalized least-squares value), so that BOA's prior mean is c and MBOA's "
        "c + beta * m",
    )
    prior: Literal["gamma", "lognormal", "none"] = Field(
        default="none",
        description="the prior on the hyperparameters whose log density is added to eq. 15 (a maximum a "
        "posteriori fit, on the standardized scale); default: none for mboa, gamma for boa (ALGORITHM_DEFAULTS). "
        "gamma: Optuna GPSampler's priors (a gamma-like "
        "density on each inverse squared length scale, Gamma(2, 1) on the signal variance, Gamma(1.1, 30) on "
        "the noise variance); lognormal: the dimension-scaled log-normal length-scale prior of Hvarfner et al. "
        "(ICML 2024, BoTorch's default) with BoTorch's LogNormal(-4, 1) on the noise variance and Gamma(2, 1) "
        "on the signal variance; none: maximum likelihood, the paper's",
    )
    fit: Literal["marginal_likelihood", "fixed"] = Field(
        default="marginal_likelihood",
        description="marginal_likelihood (default): signal variance, length scale(s) and noise variance "
        "maximize the log marginal likelihood of eq. 15 (for MBOA at beta of eq. 16), from restarts starting "
        "points; fixed: the values signal_variance, length_scale and noise_variance given here, all three "
        "required",
    )
    restarts: int | None = Field(
        default=None,
        ge=1,
        le=100,
        description="starting points of the marginal-likelihood fit; default: 5 below 50 completed trials, "
        "2 below 100, 1 from 100 on",
    )
    signal_variance: PositiveFloat | None = Field(
        default=None,
        description="fit='fixed' only: the kernel's signal variance, in return units squared",
    )
    length_scale: PositiveFloat | tuple[PositiveFloat, ...] | None = Field(
        default=None,
        description="fit='fixed' only: the length scale in units of theta (the search box is 2 wide per "
        "parameter); se and matern52 take one, se_ard and matern52_ard one per parameter or one for all",
    )
    noise_variance: PositiveFloat | None = Field(
        default=None,
        description="fit='fixed' only: the variance of a return around eta(theta), in return units squared",
    )
    behaviour_scale: PositiveFloat | None = Field(
        default=None,
        description="fit='fixed' with a behaviour kernel only: alpha of k = signal_variance * exp(-alpha * D / "
        "D0), dimensionless (D0 is the median divergence between the completed policies)",
    )

    @property
    def uses_behaviour(self) -> bool:
        """Whether the kernel has the behaviour-based part (it needs every episode's trajectory)."""
        return self.kernel.endswith("behaviour")

    @property
    def parameter_kernel(self) -> str | None:
        """The kernel over theta: se, se_ard, or None for the behaviour kernel alone."""
        return None if self.kernel == "behaviour" else self.kernel.split("*")[0]

    @model_validator(mode="after")
    def _fixed_values(self) -> GPSpec:
        if self.fit == "fixed":
            needed = {"signal_variance": self.signal_variance}
            if self.parameter_kernel is not None:
                needed["length_scale"] = self.length_scale
            needed["noise_variance"] = self.noise_variance
            if self.uses_behaviour:
                needed["behaviour_scale"] = self.behaviour_scale
            missing = [name for name, value in needed.items() if value is None]
            if missing:
                raise ValueError(
                    f"gp: fit='fixed' with kernel {self.kernel} needs {', '.join(needed)}; missing: "
                    f"{', '.join(missing)}"
                )
        if self.behaviour_scale is not None and not self.uses_behaviour:
            raise ValueError("gp.behaviour_scale: only a behaviour kernel has one")
        if self.length_scale is not None and self.parameter_kernel is None:
            raise ValueError("gp.length_scale: the behaviour kernel alone has no length scale")
        return self


class AcquisitionSpec(_Strict):
    """Expected improvement (eq. 5-6), in log form by default, maximized by DIRECT over [-1, 1]^d, then
    polished locally by L-BFGS-B (service/optimizer/polish.py) unless ``polish`` is false."""

    kind: Literal["log_ei", "ei"] = Field(
        default="log_ei",
        description="log_ei (default): the logarithm of expected improvement (eq. 5-6), which stays "
        "informative where expected improvement underflows to 0; ei: expected improvement itself",
    )
    optimizer: Literal["direct"] = Field(
        default="direct",
        description="how the acquisition is maximized over [-1, 1]^d: DIRECT (paper section 4.1), the only "
        "choice",
    )
    budget: int = Field(
        default=400,
        ge=1,
        le=100_000,
        description="DIRECT's evaluation budget, in points of the acquisition (for MBOA each point costs the "
        "N model rollouts of eq. 11): 90% in a search shared by the asks between two tells, the rest in each "
        "ask's own (all of it in each ask where the budget is too small to split). Default 400",
    )
    locally_biased: bool = Field(
        default=False,
        description="true: DIRECT-L (Gablonsky and Kelley), which divides the best rectangles more eagerly; "
        "false (default): the original DIRECT of Jones, Perttunen and Stuckman",
    )
    polish: bool = Field(
        default=True,
        description="after DIRECT, polish the acquisition by L-BFGS-B from DIRECT's best 3 distinct points "
        "and from the completed theta of the highest posterior mean, inside [-1, 1]^d; the proposal is the "
        "polished point only where it is strictly better, and never within 1e-3 (max-norm) of a completed "
        "theta",
    )
    polish_budget: int | None = Field(
        default=None,
        ge=1,
        le=100_000,
        description="the most points the polish evaluates over all its starts (each gradient is d + 1 "
        "points in one batch); default: twice budget for BOA, a quarter of budget for MBOA (where each point "
        "costs the model rollouts of eq. 11)",
    )


class InitialDesign(_Strict):
    """How many uniformly random thetas start a study, before expected improvement takes over."""

    n_random: int = Field(
        default=1,
        ge=1,
        le=1000,
        description="the number of thetas drawn uniformly from [-1, 1]^d (from the study's seed): an ask is "
        "random while fewer than n_random trials are complete or running (and while none is complete). "
        "Default 1 for mboa (the model is of use from the first trajectory), 10 for boa (ALGORITHM_DEFAULTS)",
    )


#: The fields whose default depends on the algorithm, by section, each chosen on its own benchmarks
#: (docs/design.md, step 3): BOA's on the development half of the regret suite (bench/peers.py), MBOA's on
#: the paper's tasks (bench/paired_tasks.py). A spec that leaves a field out gets its algorithm's value
#: here; the sections' own field defaults are MBOA's, the default algorithm's.
ALGORITHM_DEFAULTS: dict[str, dict[str, dict[str, Any]]] = {
    "boa": {"gp": {"kernel": "matern52_ard", "prior": "gamma"}, "initial_design": {"n_random": 10}},
    "mboa": {"gp": {"kernel": "se", "prior": "none"}, "initial_design": {"n_random": 1}},
}


class StudySpec(_Strict):
    """Everything a study is: created once, validated, never changed."""

    name: str = Field(
        pattern=STUDY_NAME_PATTERN,
        description="the study's name, its key in every path (/v1/studies/{name}): 1 to 64 lowercase letters, "
        "digits, '_' and '-', starting with a letter or a digit",
    )
    algorithm: Literal["mboa", "boa"] = Field(
        default="mboa",
        description="mboa (default, Algorithm 2): the GP's prior mean is beta * m(theta), the return of theta "
        "under the learned models (eq. 11, 14-16), which needs the model section; boa (Algorithm 1): a zero "
        "prior mean, no model",
    )
    seed: int = Field(
        default=0,
        ge=0,
        le=2**63 - 1,
        description="the seed of the optimizer's random numbers: the initial design's random thetas and, "
        "for each number of completed trials, the model rollouts' start states and policy noise (eq. 11) and "
        "the GP fit's starting points. Not the episodes': each worker draws its own. 0 to 2^63 - 1, default 0",
    )
    policy: PolicySpec = Field(
        description="the parametric policy family; the study searches its parameters theta in [-1, 1]^d"
    )
    model: ModelSpec | None = Field(
        default=None,
        description="the learned models (eq. 18) and the model rollouts (eq. 11) of MBOA: required for "
        "mboa; boa does not search with it. With one, model.horizon bounds the episodes",
    )
    gp: GPSpec = Field(
        default=GPSpec(),
        description="the Gaussian process over the returns (eq. 12-17); the fields it leaves out take their "
        "algorithm's defaults (ALGORITHM_DEFAULTS: for boa the matern52_ard kernel and the gamma prior)",
    )
    acquisition: AcquisitionSpec = Field(
        default=AcquisitionSpec(),
        description="expected improvement (eq. 5-6) and how it is maximized over [-1, 1]^d",
    )
    initial_design: InitialDesign = Field(
        default=InitialDesign(),
        description="the uniformly random thetas that start the study (n_random: by default its algorithm's, "
        "ALGORITHM_DEFAULTS)",
    )
    max_trials: int | None = Field(
        default=None,
        ge=1,
        le=1_000_000,
        description="the most trials: once this many are complete or running, an ask is refused (409 "
        "study_finished), and the study is finished once this many are complete. Default none: no limit",
    )
    max_episode_steps: int | None = Field(
        default=None,
        ge=1,
        le=100_000,
        description="the most steps a told trajectory of a study without a model section may have (default "
        "10 000); a study with a model section leaves it out, since model.horizon bounds its episodes",
    )
    description: str = Field(
        default="",
        max_length=4096,
        description="free text for people, up to 4096 characters; never interpreted",
    )

    @model_validator(mode="before")
    @classmethod
    def _algorithm_defaults(cls, data: Any) -> Any:
        """Fill the fields a spec leaves out of its gp and initial_design sections with its algorithm's
        defaults (:data:`ALGORITHM_DEFAULTS`); the stored spec says the values filled in."""
        algorithm = data.get("algorithm", "mboa") if isinstance(data, dict) else None
        if not isinstance(algorithm, str) or algorithm not in ALGORITHM_DEFAULTS:
            return data  # not a mapping, or an unknown algorithm: the field validation says what is wrong
        filled = dict(data)
        for section, defaults in ALGORITHM_DEFAULTS[algorithm].items():
            value = data.get(section, {})
            if isinstance(value, BaseModel):
                given = {name: getattr(value, name) for name in value.model_fields_set}
            elif isinstance(value, dict):
                given = value
            else:
                continue  # not a section: its field validation says what is wrong
            filled[section] = {**defaults, **given}
        return filled

    @model_validator(mode="after")
    def _check(self) -> StudySpec:
        if self.algorithm == "mboa" and self.model is None:
            raise ValueError("model: an mboa study needs a model section (features, termination, horizon)")
        if self.model is not None and self.max_episode_steps is not None:
            raise ValueError("max_episode_steps: a study with a model section is bounded by model.horizon")
        if (
            self.gp.parameter_kernel in ("se", "matern52")
            and isinstance(self.gp.length_scale, tuple)
            and len(self.gp.length_scale) != 1
        ):
            raise ValueError(f"gp.length_scale: the {self.gp.parameter_kernel} kernel has one length scale")
        if self.gp.uses_behaviour and self.policy.family == "linear_gaussian" and self.policy.noise_std == 0:
            raise ValueError(
                "gp.kernel: the behaviour kernel compares policies by their action probabilities and needs a "
                "stochastic policy: set policy.noise_std > 0 or use the se kernel"
            )
        if (
            self.gp.parameter_kernel in ("se_ard", "matern52_ard")
            and isinstance(self.gp.length_scale, tuple)
            and len(self.gp.length_scale) != self.policy.n_params
        ):
            raise ValueError(
                f"gp.length_scale: {self.gp.parameter_kernel} needs one length scale per parameter "
                f"({self.policy.n_params})"
            )
        if self.model is not None:
            state_size, action_size = self.policy.observation_size, self.policy.action_size
            for field, texts, sources in (
                ("transition_features", self.model.transition_features, TRANSITION_SOURCES),
                ("reward_features", self.model.reward_features, REWARD_SOURCES),
                ("termination", [f for r in self.model.termination for f in r.features], TERMINATION_SOURCES),
            ):
                try:
                    validate_features(texts, state_size, action_size, sources)
                except FeatureError as error:
                    raise ValueError(f"model.{field}{error}") from None
            for k, rule in enumerate(self.model.termination):
                try:
                    validate_features(rule.reward_features, state_size, action_size, TERMINATION_SOURCES)
                except FeatureError as error:
                    raise ValueError(f"model.termination[{k}].reward_features{error}") from None
            self.model.check_state_size(state_size)
        return self

    @property
    def n_params(self) -> int:
        return self.policy.n_params

    @property
    def needs_trajectories(self) -> bool:
        """Whether every tell must carry its trajectory: MBOA learns its models from them, and a behaviour
        kernel compares policies by them."""
        return self.algorithm == "mboa" or self.gp.uses_behaviour

    @property
    def episode_steps(self) -> int:
        """The most steps a trajectory of this study may have: the model's horizon, or max_episode_steps."""
        if self.model is not None:
            return self.model.horizon
        return self.max_episode_steps or DEFAULT_MAX_EPISODE_STEPS


class Trajectory(_Strict):
    """One episode: states (T+1) x S, actions T x A, rewards T, and how it ended.

    ``terminated`` is true when a termination rule ended the episode, false when it ran to the horizon
    (or was cut short, e.g. by a robot's operator).
    """

    states: list[list[FiniteFloat]] = Field(
        description="T + 1 rows of S values: the raw observations (not scaled by observation_scale, not "
        "wrapped, not clipped), the one the episode started from, then the one each step reached, the state "
        "that ended the episode included as the last row"
    )
    actions: list[list[FiniteFloat]] = Field(
        description="T rows of A values: the action applied at each step, as the environment took it (e.g. "
        "cast and clipped to its action space)"
    )
    rewards: list[FiniteFloat] = Field(
        description="T rewards, one per step; the last holds everything the last step earned, the horizon "
        "reward included on an episode that reached the horizon. The told return is their undiscounted sum"
    )
    terminated: bool = Field(
        description="true when the episode ended by a termination rule on its last step (Gymnasium's "
        "terminated): that step is left out of the reward model's fit. False when it reached the horizon "
        "(its horizon reward is taken off the last reward before the fit) or was cut short"
    )

    @model_validator(mode="after")
    def _shapes(self) -> Trajectory:
        T = len(self.rewards)
        if T == 0:
            raise ValueError("trajectory: an episode has at least one step (one action and one reward)")
        if len(self.states) != T + 1:
            raise ValueError(
                f"trajectory.states has {len(self.states)} rows; with {T} rewards it needs {T + 1}"
            )
        if len(self.actions) != T:
            raise ValueError(
                f"trajectory.actions has {len(self.actions)} rows; with {T} rewards it needs {T}"
            )
        for field, rows in (("states", self.states), ("actions", self.actions)):
            widths = {len(row) for row in rows}
            if len(widths) > 1:
                raise ValueError(f"trajectory.{field}: rows have different lengths {sorted(widths)}")
        return self

    def __eq__(self, other: object) -> bool:  # by value, whether it holds lists or checked arrays
        if not isinstance(other, Trajectory):
            return NotImplemented
        return self.terminated == other.terminated and all(
            a.shape == b.shape and np.array_equal(a, b)
            for a, b in zip(self.arrays(), other.arrays(), strict=True)
        )

    __hash__ = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(states, actions, rewards) as float64 arrays of shapes (T+1, S), (T, A), (T,)."""
        states = np.asarray(self.states, dtype=float)
        actions = np.asarray(self.actions, dtype=float).reshape(len(self.rewards), -1)
        return states, actions, np.asarray(self.rewards, dtype=float)

    @classmethod
    def from_checked_arrays(
        cls, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminated: bool
    ) -> Trajectory:
        """A trajectory holding float64 arrays as they are, without validation: only for a decoder that has
        checked everything ``_shapes`` and the finite-number rule check (``mboa.client.wire.decode_tell``).
        ``arrays()`` returns them without a copy; it is never serialized."""
        return cls.model_construct(
            states=states, actions=actions, rewards=rewards, terminated=bool(terminated)
        )

    @classmethod
    def from_arrays(cls, states, actions, rewards, terminated: bool) -> Trajectory:
        actions = np.asarray(actions, dtype=float)
        return cls(
            states=np.asarray(states, dtype=float).tolist(),
            actions=actions.reshape(len(actions), -1).tolist(),
            rewards=np.asarray(rewards, dtype=float).tolist(),
            terminated=bool(terminated),
        )


def check_trajectory_fits(spec: StudySpec, trajectory: Trajectory) -> None:
    """Raise ValueError when a trajectory's shapes do not match the study (S, A, horizon)."""
    S, A = spec.policy.observation_size, spec.policy.action_size
    if len(trajectory.states) and len(trajectory.states[0]) != S:
        raise ValueError(
            f"trajectory.states rows have {len(trajectory.states[0])} values; the study's states have {S}"
        )
    if len(trajectory.actions) and len(trajectory.actions[0]) != A:
        raise ValueError(
            f"trajectory.actions rows have {len(trajectory.actions[0])} values; the study's actions have {A}"
        )
    check_episode_steps(spec, len(trajectory.rewards))


def check_episode_steps(spec: StudySpec, steps: int) -> None:
    """Raise ValueError when an episode of ``steps`` steps is longer than the study's episodes may be."""
    if steps > spec.episode_steps:
        bound = "model.horizon" if spec.model is not None else "max_episode_steps"
        raise ValueError(f"trajectory has {steps} steps; the study's {bound} is {spec.episode_steps}")


# The unit roundoff of float32 (half its machine epsilon): the tolerance of a told return is counted in it.
FLOAT32_UNIT_ROUNDOFF = 2.0**-24
RETURN_ABSOLUTE_TOLERANCE = 1e-9


def return_tolerance(rewards: np.ndarray) -> float:
    """How far a told return may be from the float64 sum of its ``rewards`` (see ``check_return_matches``)."""
    rewards = np.asarray(rewards, dtype=float).ravel()
    operations = (len(rewards) + 1) * FLOAT32_UNIT_ROUNDOFF
    gamma = operations / (1.0 - operations)  # gamma_{T+1}; T <= 100 000 steps keeps it below 0.006
    return gamma * max(1.0, float(np.sum(np.abs(rewards)))) + RETURN_ABSOLUTE_TOLERANCE


def check_return_matches(value: float, rewards: np.ndarray, *, horizon_reward: float = 0.0) -> None:
    """Raise ValueError unless the told return ``value`` is the sum of the trajectory's ``rewards``.

    The return is the undiscounted sum of the rewards, the last reward holding everything the last step
    earned (the horizon reward included, on an episode that reached the horizon): the GP is fitted on the
    return and the reward model of eq. 18 on the rewards, so the two must describe the same episode.

    They agree when ``|value - sum(rewards)| <= gamma_{T+1} * max(1, sum|r|) + 1e-9``, with T the number of
    rewards, u = 2^-24 the unit roundoff of float32 and gamma_k = k u / (1 - k u). Why that much: a worker
    in another language may hold float32 rewards and add them up in a float32 accumulator, in any order;
    recursive summation of T numbers errs by at most gamma_{T-1} * sum|r| (Higham, *Accuracy and Stability
    of Numerical Algorithms*, 2nd ed., 2002, eq. 4.4), and rounding the rewards and the return to float32
    adds u * sum|r| each, so every float32 sum passes. A fixed relative tolerance would not: a float32
    accumulator adding the constant 0.01 1000 times is 1.3e-5 off relative to the sum, since each addition
    rounds the same way (the bound above allows 6e-5 there). The max(1, .) keeps the bound
    meaningful when the rewards are all near 0, and the 1e-9 lets an all-zero episode pass a return of
    -0.0 or 1e-12. Anything a float64 sum would give is far inside. A missing horizon reward, a discounted
    sum, a mean instead of a sum or a reward left out of a 1000-step episode is far outside (for 1000 steps
    of cart-pole's rewards of about 30, the tolerance is about 1.8).

    Raises ValueError naming both numbers, their difference and the tolerance; also when ``value`` or a
    reward is not a finite number, or when the rewards' sum overflows.
    """
    rewards = np.asarray(rewards, dtype=float).ravel()
    if not np.isfinite(value):
        raise ValueError(f"return: must be a finite number, got {value}")
    if not np.all(np.isfinite(rewards)):
        first = int(np.flatnonzero(~np.isfinite(rewards))[0])
        raise ValueError(f"trajectory.rewards[{first}]: must be a finite number, got {rewards[first]}")
    with np.errstate(over="ignore", invalid="ignore"):
        total = float(np.sum(rewards))
        tolerance = return_tolerance(rewards)
    if not np.isfinite(total) or not np.isfinite(tolerance):
        raise ValueError("trajectory.rewards: their sum is not a finite number (it overflows float64)")
    difference = float(value) - total
    if abs(difference) <= tolerance:
        return
    hint = ""
    if horizon_reward and abs(difference + horizon_reward) <= tolerance:
        hint = (
            f" The difference is minus the horizon reward ({horizon_reward:.17g}): the rewards hold it, "
            "so the return must include it too."
        )
    elif horizon_reward and abs(difference - horizon_reward) <= tolerance:
        hint = (
            f" The difference is the horizon reward ({horizon_reward:.17g}): add it to the last reward, "
            "not only to the return."
        )
    raise ValueError(
        f"return: {float(value):.17g} does not match the sum of the trajectory's {len(rewards)} rewards, "
        f"{total:.17g} (difference {difference:.6g}, tolerance {tolerance:.3g}). The return must be the "
        "undiscounted sum of the rewards, and the last reward holds everything the last step earned, the "
        f"horizon reward included (on an episode that reached the horizon).{hint}"
    )


def compile_model_features(spec: StudySpec) -> tuple[FeatureSet, FeatureSet, FeatureSet]:
    """The transition, reward and termination feature sets of an MBOA study."""
    assert spec.model is not None
    S, A = spec.policy.observation_size, spec.policy.action_size
    return (
        FeatureSet(spec.model.transition_features, S, A, TRANSITION_SOURCES),
        FeatureSet(spec.model.reward_features, S, A, REWARD_SOURCES),
        FeatureSet([f for r in spec.model.termination for f in r.features], S, A, TERMINATION_SOURCES),
    )


def compile_termination_reward_features(spec: StudySpec) -> FeatureSet:
    """Every termination rule's reward features, rule after rule, on the reached state (``s``)."""
    assert spec.model is not None
    S, A = spec.policy.observation_size, spec.policy.action_size
    texts = [f for r in spec.model.termination for f in r.reward_features]
    return FeatureSet(texts, S, A, TERMINATION_SOURCES)


# ---------------------------------------------------------------------------------------------------------
# Requests and replies of the service.

TrialState = Literal["running", "complete", "failed", "abandoned"]
SECRET_DESCRIPTION = "the trial's secret, from the reply to the ask that created it"


class AskRequest(_Strict):
    worker_id: str = Field(
        default="anonymous", pattern=WORKER_ID_PATTERN, description="who runs the trial (its lease holder)"
    )
    lease_seconds: Annotated[float, Field(ge=MIN_LEASE_SECONDS, le=86_400, allow_inf_nan=False)] = Field(
        default=60.0,
        description="seconds the trial stays running without a heartbeat or a tell, 2 to 86 400, default 60: "
        "a heartbeat extends it by as much from when it arrives; once it runs out the trial is failed and "
        "its theta asked again (a late tell is still kept)",
    )
    request_id: str | None = Field(
        default=None,
        pattern=REQUEST_ID_PATTERN,
        description="a random id of this ask (e.g. a uuid4 in hex): the same id again returns the same trial, "
        "so a lost reply can be asked again; keep it as secret as the trial's secret",
    )


class AddTrialRequest(AskRequest):
    """A trial with a theta of the user's choosing."""

    theta: list[FiniteFloat] = Field(
        min_length=1,
        max_length=65_536,
        description="the policy parameters to run: d values (the study's n_params), each in [-1, 1]",
    )


class TellRequest(_Strict):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, populate_by_name=True)

    return_: FiniteFloat = Field(
        alias="return",
        description="the episode's return: the undiscounted sum of the trajectory's rewards (checked, to "
        "float32 rounding; otherwise 422 and nothing is stored)",
    )
    trajectory: Trajectory | None = Field(
        default=None,
        description="the whole episode: required by an mboa study (its models are fitted on it) and by a "
        "study with a behaviour kernel (it compares policies by their trajectories), optional for boa with "
        "an se kernel",
    )
    secret: str | None = Field(default=None, max_length=256, description=SECRET_DESCRIPTION)


class HeartbeatRequest(_Strict):
    secret: str | None = Field(default=None, max_length=256, description=SECRET_DESCRIPTION)


class FailRequest(_Strict):
    reason: str = Field(
        default="",
        max_length=4096,
        description="why the worker gives the trial up, stored with it (up to 4096 characters)",
    )
    secret: str | None = Field(default=None, max_length=256, description=SECRET_DESCRIPTION)


class Trial(_Strict):
    """A trial as the service reports it."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    id: int = Field(description="the trial's number in its study, from 0")
    study: str = Field(description="the study's name")
    theta: list[float] = Field(description="the policy parameters to run: d values in [-1, 1]")
    state: TrialState = Field(
        description="running: handed out, its lease running; complete: told; failed: its lease ran out or "
        "its worker is gone (its theta is asked again; a late tell is still kept); abandoned: its worker "
        "gave it up (fail)"
    )
    worker_id: str | None = Field(default=None, description="the worker_id of the ask that created it")
    lease_deadline: float | None = Field(
        default=None,
        description="while running: when its lease runs out, in seconds since the Unix epoch by the server's "
        "clock; a heartbeat or the tell must arrive before. Null otherwise",
    )
    return_: float | None = Field(
        default=None, alias="return", description="the told return; null until complete"
    )
    length: int | None = Field(
        default=None, description="the told trajectory's number of steps T; null without one"
    )
    terminated: bool | None = Field(
        default=None, description="the told trajectory's terminated flag; null without one"
    )
    created_at: float = Field(description="when the ask created it, in seconds since the Unix epoch")
    completed_at: float | None = Field(
        default=None, description="when its tell was stored, in seconds since the Unix epoch; null until then"
    )
    requeued_from: int | None = Field(
        default=None, description="the id of the failed or abandoned trial whose theta this one runs again"
    )
    beta: float | None = Field(
        default=None,
        description="beta of eq. 16 at this trial's ask: the weight of m(theta) in the GP's prior mean, "
        "clipped to [0, 1]; null where the ask fitted none (the initial design, a requeued theta, BOA)",
    )
    model_mean: float | None = Field(
        default=None,
        description="m(theta) of eq. 11 at ask time, the models' expected return of theta (MBOA acquisitions "
        "only), in return units",
    )
    predicted_mean: float | None = Field(
        default=None,
        description="the GP's posterior mean of the return at theta at ask time (eq. 12), in return units; "
        "acquisitions only",
    )
    predicted_sd: float | None = Field(
        default=None,
        description="the GP's posterior standard deviation at theta at ask time (eq. 13), in return units; "
        "acquisitions only",
    )
    ask_seconds: float | None = Field(
        default=None, description="the optimizer's compute time for this theta, in seconds"
    )
    prefetched: bool | None = Field(
        default=None,
        description="true when this theta was computed in the background after the last tell, before the "
        "ask arrived",
    )
    source: str | None = Field(
        default=None,
        description="where theta came from: initial (the initial design), random (no trial complete yet), "
        "requeued (a failed or abandoned trial's), acquisition (expected improvement) or user (added)",
    )
    secret: str | None = Field(
        default=None,
        description="only in the reply to the ask (or add) that created the trial: what its tell, heartbeat "
        "and fail must carry",
    )

    @field_validator("theta")
    @classmethod
    def _finite(cls, theta: list[float]) -> list[float]:
        if not np.all(np.isfinite(theta)):
            raise ValueError("theta must be finite")
        return theta


class ErrorBody(BaseModel):
    """Every error reply: ``detail`` says what was wrong (for 422, a list of {loc, msg, type}); ``code`` is
    one of bad_request, unauthorized, forbidden, not_found, conflict, study_finished, too_large,
    unsupported_media_type, invalid, too_many_requests, internal."""

    detail: str | list[dict] = Field(
        description="what was wrong, in a sentence; for 422, a list of {loc, msg, type}"
    )
    code: str = Field(description="the kind of error, one of the codes above")


class StudySummary(_Strict):
    name: str = Field(description="the study's name")
    algorithm: str = Field(description="mboa or boa")
    n_params: int = Field(description="d, the number of policy parameters: the search box is [-1, 1]^d")
    n_trials: int = Field(description="every trial of the study (asked or added), in any state")
    n_complete: int = Field(description="the trials told")
    n_running: int = Field(description="the trials handed out and neither told nor failed")
    best_return: float | None = Field(
        description="the highest return of a complete trial; null while none is complete"
    )
    created_at: float = Field(description="when the study was created, in seconds since the Unix epoch")
    finished: bool = Field(description="true once max_trials trials are complete")


class StudyView(StudySummary):
    spec: StudySpec = Field(description="the study's specification, as created")


# beta (eq. 16) below LOW_BETA for LOW_BETA_ASKS asks in a row: the model is not being used (the diagnostics'
# warning and the worker's, ``mboa.client.worker.BetaWatch``).
LOW_BETA = 0.1
LOW_BETA_ASKS = 5
DIAGNOSTICS_PATH = "/v1/studies/{name}/diagnostics"


class ModelDiagnostics(_Strict):
    """How well a study's learned model (eq. 18) fits and predicts, and how much the GP uses it (beta):
    the reply of GET /v1/studies/{name}/diagnostics (``DIAGNOSTICS_PATH``). ``None`` where there is not yet
    enough to compute (fewer than 2 episodes, fewer than 3 trials with a recorded m, no model section)."""

    study: str = Field(description="the study's name")
    n_episodes: int = Field(description="stored episodes with at least one step (the model's data)")
    n_transitions: int = Field(description="their steps: the transitions the one-step errors are measured on")
    folds: int | None = Field(
        default=None,
        description="K of the K-fold cross-validation over episodes (K = n_episodes up to 5: leave one "
        "episode out); None with fewer than 2 episodes",
    )
    state_rmse: list[float | None] | None = Field(
        default=None,
        description="per state dimension, the root mean squared held-out one-step error of the transition "
        "model (eq. 18): the model fitted without an episode predicts its next states (wrapped and clipped "
        "as a rollout does; a periodic dimension's error is the wrapped difference); null where it is not "
        "finite (a diverging fit)",
    )
    no_change_rmse: list[float | None] | None = Field(
        default=None,
        description="per state dimension, the same error of the naive prediction s' = s, for scale: a model "
        "error near it means the features do not capture that dimension's dynamics",
    )
    reward_rmse: float | None = Field(
        default=None,
        description="the reward model's (eq. 18) held-out root mean squared error on the observed steps it "
        "is fitted on (not those a termination rule ended; the horizon reward taken off the last step)",
    )
    model_return_correlation: float | None = Field(
        default=None,
        description="Pearson correlation of the model's predicted return m(theta) (eq. 11), recorded when "
        "each trial was asked, with the trial's realized return; None with fewer than 3 such trials or "
        "constant values",
    )
    n_model_returns: int = Field(
        default=0, description="the complete trials with a recorded m(theta): the correlation's sample size"
    )
    held_out_return_correlation: float | None = Field(
        default=None,
        description="Pearson correlation of each stored episode's return with the model's prediction of it: "
        "for the episode's theta, from its own first state, by the models (eq. 18) fitted without its fold, "
        "rolled out as eq. 11 does. Where episodes start from different states this is the test of the "
        "model; m(theta) at ask time averages over the first states. None with fewer than 3 episodes or "
        "constant values",
    )
    n_held_out_returns: int = Field(
        default=0, description="the episodes predicted for held_out_return_correlation"
    )
    beta_recent: list[float] = Field(
        default_factory=list,
        description="beta of eq. 16 (the weight of m in the GP's prior mean, clipped to [0, 1]) at the "
        "study's last asks that fitted it, oldest first",
    )
    gp_at_bounds: list[str] = Field(
        default_factory=list,
        description="the GP hyperparameters that the fit of the study's last acquisition ask (eq. 15, with "
        "the prior of gp.prior) left on a bound of its search box, e.g. length_scale_low or "
        "noise_variance_high; empty when none: a fit on a bound is limited by the box, not by the data",
    )
    warnings: list[str] = Field(
        default_factory=list, description="what the numbers above say, in plain sentences"
    )

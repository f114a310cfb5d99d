"""MBOA (Algorithm 2) and BOA (Algorithm 1) as one ask/tell optimizer, with no I/O.

Each ask runs the steps of Algorithm 2, each a function of its own module:

1. ``StudyModel.learn`` (study_model.py, models.py): the linear transition and reward models of eq. 18 from
   every trajectory.
2. ``model_mean`` (rollouts.py): m(D, theta) of eq. 11 by Monte-Carlo rollouts, with common random numbers.
3. ``fit_gp`` (gp.py): GP hyperparameters by maximum marginal likelihood (eq. 15) with beta of eq. 16 profiled
   out and clipped to [0, 1]. Where the episodes start from different states, beta is eq. 16 against each
   trial's model return from its own first state, and the hyperparameters are fitted at that beta
   (``Optimizer._fit_gp`` says why).
4. ``GPPosterior`` (gp.py): the posterior mean beta*m + k K^-1 (y - beta*m) (eq. 12 with beta) and variance (eq. 13);
   with ``gp.mean`` constant, a constant c fitted with beta (``gp.profiled_mean``) joins the prior mean.
   With a behaviour kernel (``gp.kernel`` behaviour, se*behaviour, se_ard*behaviour: Wilson, Fern & Tadepalli,
   JMLR 2014) steps 3-4 use ``BehaviourKernel``, ``fit_behaviour_gp`` and ``BehaviourPosterior``
   (behaviour_kernel.py) on the policy log-likelihoods of every stored trajectory (trajectory_likelihood.py):
   the kernel changes, the model-based mean and beta do not.
5. ``direct_minimize`` (direct.py) of minus (log) expected improvement (eq. 5-6, acquisition.py) over [-1, 1]^d,
   each DIRECT iteration's new points evaluated as one batch of model rollouts. The search is made in two
   parts: a *base search* of 90% of the budget on the completed trials' posterior (once per data version),
   then each ask's own search, which values the base search's rectangles under its own acquisition (with
   its running trials, step 6) and divides them further for the remaining 10% (DIRECT warm-started).
   Then a local polish (``polish_minimize``, polish.py): L-BFGS-B from DIRECT's best 3 distinct points that
   are not running thetas and from the incumbent (the completed theta of the highest posterior mean), on the
   same acquisition, each gradient a forward difference evaluated as one batch, never returning a point
   within POLISH_AVOID_DISTANCE of a completed theta; the polished point is the proposal where it is better
   than every such DIRECT point by more than POLISH_MARGIN and not within RUNNING_SEPARATION of a running
   theta (``acquisition.polish``, on by default).
6. Running trials: every theta handed out and not yet told is conditioned on as a "kriging believer"
   pseudo-observation (its value set to the posterior mean), which shrinks the variance there, so parallel
   workers get different thetas; a suggestion is never equal to a running theta.

Steps 1-4 depend on the completed trials alone, so they are computed once per *data version* (the number
of completed trials) and kept in a :class:`DataVersion`: the learned model, the common random numbers of
eq. 11 (drawn from a generator seeded by the spec's seed and the data version, never by the trial key), the
GP hyperparameters (eq. 15-16, fitted from the same generator, without a warm start from an earlier data
version) and the posterior of the completed trials. Within one data version m(D, theta) is a deterministic
function of theta, so it is memoized by the exact bytes of theta (:class:`ModelMeanMemo`): successive asks
(the members of one :meth:`Optimizer.ask_batch`, or sequential asks with no tell in between) share the
centres of DIRECT's early iterations and the model rollouts of eq. 11 are run once for each of them.
Why the two-part search: rollouts cost per call (one numpy step per simulated time step, whatever the
number of thetas), so a from-scratch DIRECT per ask, memoized, still pays one call per iteration in which its
search leaves the points earlier asks evaluated; on cart-pole at 20 trials the 8th of 8 such asks took up
to 0.56 s after a 0.7 s cold ask. Going on from the base search costs each later ask a few iterations.

``ask_batch(keys)`` is exactly ``[ask(key) for key in keys]``: every member is step 6 with the earlier
members running, so a batch hands out the same thetas as the same asks made one after another.

BOA is the same optimizer with a zero prior mean (no model, no beta).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from mboa.client.policies import Policy
from mboa.client.schema import StudySpec, Trajectory
from mboa.service.optimizer.acquisition import expected_improvement, log_expected_improvement
from mboa.service.optimizer.behaviour_kernel import (
    BehaviourHyperparameters,
    BehaviourKernel,
    BehaviourPosterior,
    PolicyBehaviour,
    fit_behaviour_gp,
    fixed_behaviour_fit,
)
from mboa.service.optimizer.blas import one_blas_thread
from mboa.service.optimizer.direct import direct_minimize
from mboa.service.optimizer.gp import (
    GPFit,
    GPPosterior,
    Hyperparameters,
    fit_gp,
    fixed_gp_fit,
    kernel_family,
)
from mboa.service.optimizer.models import EpisodeData
from mboa.service.optimizer.observations import Observations
from mboa.service.optimizer.polish import polish_minimize
from mboa.service.optimizer.rollouts import draw_common_random_numbers, model_mean
from mboa.service.optimizer.study_model import StudyModel
from mboa.service.optimizer.trajectory_likelihood import TrajectoryLikelihood, episode_terms

# A model-based mean more than this many times the scale of the observed returns carries no information
# (a linear model rolled out far outside its data); it is clipped so the GP algebra stays well conditioned.
MODEL_MEAN_CLIP = 1e3
# Two thetas closer than this (max-norm) are the same policy.
SAME_THETA_TOLERANCE = 1e-9
# A point this close (max-norm) to a running theta is not proposed: it is that policy again (a polish's
# finite-difference step, 1e-7, or two DIRECT centres 13 trisections deep).
RUNNING_SEPARATION = 1e-6
# The polished point replaces DIRECT's only when better by more than this (relative, at least absolute):
# an acquisition flat to rounding (log EI of -1.8e-4 both, early in a study) is no reason to leave the grid.
POLISH_MARGIN = 1e-9
# The polish also starts from the incumbent, the completed theta of the highest posterior mean (eq. 12), as
# well as from DIRECT's best points: next to the incumbent the acquisition's hill is where a study refines its
# best policy, and DIRECT's grid has only coarse centres there. BOA's median simple regret after 60 trials
# over 20 seeds went from 4.7e-3 to 1.2e-3 on Hartmann-6 and from 4.9e-4 to 3.1e-4 on Branin, after 80
# trials from 1.26 to 1.10 on Levy-8 (docs/results/polish_incumbent.md; the zero mean and no prior of then).
POLISH_FROM_INCUMBENT = True
# No polished point within this distance (max-norm) of a completed theta is proposed: it is that policy
# again. Without it the start from the incumbent climbs to points 1e-7-1e-4 from it, and each such trial
# tells the GP little: BOA's median regret on Branin after 60 trials was 1.1e-2 with no distance, 2.9e-3 at
# 1e-4 and 3.1e-4 at 1e-3 (20 seeds). 1e-3 of [-1, 1] is below the refinement those regrets need.
POLISH_AVOID_DISTANCE = 1e-3
# The GP's data (the returns in the GP's units, and m(D, theta) in them) are rounded to multiples of this
# (in_units): 2^-30, about 1e-9 of the returns' spread, far below any noise the GP resolves (its noise
# variance is at least 1e-6 of it, NOISE_VARIANCE_BOUNDS in gp.py).
UNITS_GRID = 2.0**-30
# Entropy tag of the generator of one data version (model rollouts' random numbers, GP restarts): a seed
# sequence of another length than the per-key one [seed, key] of the initial design, so the two never meet.
DATA_VERSION_STREAM = 1
# The share of the DIRECT budget each ask spends on its own search, going on from the rectangles of the
# data version's base search (which spends the rest, once per data version). 0: no base search, every ask
# searches from the whole box with the whole budget (bench/ask_burst.py compares the two).
ACQUISITION_REFINE_FRACTION = 0.1
# The local polish's default budget in points, as a multiple of DIRECT's (acquisition.polish_budget overrides
# it). BOA on Hartmann-6 (se_ard, 60 trials, budget 400, 3 starts, 5 seeds) used a median of ~600 points per
# ask without a cap; a cap of 400 left the median regret at 3.3e-3, 800 gave 6.0e-4, as good as no cap
# (docs/results/polish_regret.md).
POLISH_BUDGET_FACTOR = 2
# For MBOA each polish point costs N model rollouts of eq. 11, and the polish's points are near the
# acquisition's maximum, the longest simulated episodes: at twice the budget the polish tripled a cart-pole
# ask. A quarter of DIRECT's budget (100 points at 400) reached the same log EI as 800 points in asks at
# 10, 20, 35 and 50 trials of a cart-pole study, for 0.02-0.03 s more per ask (docs/results/ask_latency.md).
MODEL_POLISH_BUDGET_FRACTION = 0.25


def gp_restarts(restarts: int | None, n: int) -> int:
    """The starting points of the GP fit of eq. 15 at n completed trials: the spec's ``gp.restarts``, or by
    default 5 below 50 trials, 2 below 100 and 1 from 100 on. With few trials the likelihood can have
    several maxima; with many, one start from the default point found the same maximum as 5 and the same
    next theta (to 3e-6) in asks at 100, 200 and 400 trials of Branin, Hartmann-6 and a cart-pole MBOA study,
    and each further start cost more than the rest of the ask (a Branin BOA ask at 400 trials: 3.06 s with
    5, 0.52 s with 1)."""
    if restarts is not None:
        return restarts
    return 5 if n < 50 else 2 if n < 100 else 1


#: Above this many completed trials the GP's hyperparameters are fitted to this many of them, drawn from
#: the data version's generator (gp.fit_gp's subset: the subset-of-data estimate), and the posterior is
#: conditioned on all. Each likelihood evaluation is a Cholesky factor of the fitted points, so the fit at 400
#: trials costs about 1/64 of the full one, and the subset is drawn anew for each data version. Why: with
#: the full fit, BOA's ask with the matern52_ard kernel at 200-400 trials of Levy-8 and Hartmann-6 was only
#: 2.7-3.5 times as fast as a fresh Optuna GPSampler's, the fit most of it (docs/design.md, step 3;
#: docs/results/peers_latency.md has the ask times with the subset).
GP_FIT_SUBSET = 100


def polish_budget(spec: StudySpec) -> int:
    """The most points an ask's local polish evaluates: ``acquisition.polish_budget``, by default twice
    DIRECT's budget for BOA (POLISH_BUDGET_FACTOR) and a quarter of it for MBOA (MODEL_POLISH_BUDGET_FRACTION),
    and never fewer than one gradient (d + 1)."""
    acquisition = spec.acquisition
    if acquisition.polish_budget is not None:
        budget = acquisition.polish_budget
    elif spec.algorithm == "mboa":
        budget = int(MODEL_POLISH_BUDGET_FRACTION * acquisition.budget)
    else:
        budget = POLISH_BUDGET_FACTOR * acquisition.budget
    return max(budget, spec.n_params + 1)


#: The gp.mean values that standardize the returns (or MBOA's residuals): divided by their spread, with
#: their worst value ("worst", the default) or their mean ("standardized") taken out as the GP's prior mean.
#: Why the worst by default: on the development half of the regret suite (bench/functions.py) the worst
#: return as BOA's prior mean (De Ath, Fieldsend & Everson, "What do you mean? The role of the mean function
#: in Bayesian optimisation", GECCO 2020: a pessimistic mean keeps EI near the data, which pays in higher
#: dimensions) beat the returns' mean on Hartmann-6, Styblinski-Tang-4 and Rosenbrock-4 and lost on Branin
#: and Levy-8 (6 seeds, the se kernel: docs/design.md, step 3).
STANDARDIZED_MEANS = ("standardized", "worst")


def standardized_offset(values: np.ndarray, mean: str) -> float:
    """The prior mean of a standardized gp.mean: the values' mean, or their minimum for "worst"."""
    return float(np.min(values) if mean == "worst" else np.mean(values))


def return_units(returns: np.ndarray, mean: str, model_based: bool) -> tuple[float, float]:
    """``(offset, scale)``: the GP sees (return - offset) / scale.

    BOA with gp.mean "worst" or "standardized": the returns' worst value or mean, and their standard
    deviation (1 where they are all equal), so that the GP's data are the standardized returns, the same
    numbers (up to rounding) whatever constant is added to every return or positive constant multiplies them.
    Otherwise offset 0 and one positive scale
    that puts the returns on an O(1) scale and changes no posterior: their root mean square, or with gp.mean
    "constant" (whose c takes their level) the root mean square about their mean. MBOA keeps offset 0
    whatever the mean, because beta of eq. 16 is fitted against the zero mean (``_standardized_fit``), and
    m(D, theta) is divided by the same scale.
    """
    y = np.asarray(returns, dtype=float)
    if mean in STANDARDIZED_MEANS and not model_based:
        offset, spread = standardized_offset(y, mean), float(np.std(y))
        return offset, spread if spread > 1e-12 * float(np.max(np.abs(y))) else 1.0
    spread = y - np.mean(y) if mean == "constant" else y
    return 0.0, float(np.sqrt(np.mean(spread**2))) or float(np.sqrt(np.mean(y**2))) or 1.0


def in_units(values: np.ndarray, offset: float, scale: float) -> np.ndarray:
    """(values - offset) / scale, rounded to a multiple of UNITS_GRID.

    Why the rounding: in other units (every return shifted, or multiplied by a positive constant) the same
    returns give numbers that differ here by a few units in the last place, and the fit's L-BFGS-B and
    DIRECT's comparisons amplify any difference: without it, BOA on Hartmann-6 shifted by 3.32 asked thetas
    1e-4 apart from the third ask on and different policies from the 17th. Rounded, they are the same numbers
    (unless one lies within rounding of a multiple's midpoint), so the same thetas are asked.
    """
    return np.round((np.asarray(values, dtype=float) - offset) / scale / UNITS_GRID) * UNITS_GRID


@dataclass(frozen=True)
class AskInfo:
    """What one ask computed: where the theta came from, beta, the GP's view of it, and the time split."""

    source: str  # "initial", "requeued", "random" (no completed trial yet) or "acquisition"
    beta: float | None = None
    beta_clipped: bool | None = None
    hyperparameters: dict | None = None
    predicted_mean: float | None = None
    predicted_sd: float | None = None
    model_mean: float | None = None
    acquisition: float | None = None
    n_evaluations: int = 0
    memo_hits: int = (
        0  # DIRECT points whose m(D, theta) (eq. 11) an earlier ask of this data version computed
    )
    polish_evaluations: int = 0  # points the local polish of the acquisition evaluated (polish.py)
    polish_improved: bool | None = None  # the polish found a better value than DIRECT (None: no polish)
    timings: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    requeued_from: int | None = None


@dataclass(frozen=True)
class Suggestion:
    """The next policy to run: ``key`` identifies the running trial to ``tell`` or ``abandon``.

    ``data_version`` is the asking optimizer's data version (with its memo) right after this suggestion, so
    that an optimizer adopting it ends in exactly the state it would have reached by asking itself.
    """

    key: int
    theta: np.ndarray
    info: AskInfo
    data_version: DataVersion | None = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class OptimizerState:
    """An optimizer's state from its completed trial ``first`` on: the completed trials after it, the running
    and requeued thetas and the next free key (:meth:`Optimizer.state_since`)."""

    first: int
    observations: Observations
    running: dict[int, np.ndarray]
    requeued: list[tuple[int, np.ndarray]]
    next_key: int


def _no_pause() -> None:
    pass


def episode_from(trajectory: Trajectory | EpisodeData | None) -> EpisodeData | None:
    if trajectory is None or isinstance(trajectory, EpisodeData):
        return trajectory
    states, actions, rewards = trajectory.arrays()
    return EpisodeData(states, actions, rewards, trajectory.terminated)


def _row_hashes(bits: np.ndarray) -> np.ndarray:
    """A 64-bit hash of every row of a (M, d) uint64 array (the bits of thetas), vectorized over rows."""
    h = np.full(bits.shape[0], 0xCBF29CE484222325, dtype=np.uint64)
    for column in bits.T:  # d columns, never the candidates
        h = (h ^ column) * np.uint64(0x100000001B3)
        h ^= h >> np.uint64(29)
    return h


class ModelMeanMemo:
    """m(D, theta) / scale of eq. 11 for one data version, memoized by the exact bytes of theta.

    With the common random numbers of one data version fixed, m is a deterministic function of theta, so
    a value computed once is reused for that exact theta (same 8-byte floats). Lookup is vectorized: a
    64-bit hash of each theta's bits is searched in a sorted array, and a hit is confirmed on the bits
    themselves (a hash collision is a miss, never a wrong value). The arrays are replaced, never modified in
    place, so a :meth:`copy` is independent of the original.

    Parameters
    ----------
    evaluate
        thetas (M, d) -> m(D, theta) / scale (M,): the model rollouts of eq. 11.
    d
        Number of policy parameters.
    """

    def __init__(self, evaluate: Callable[[np.ndarray], np.ndarray], d: int):
        self._evaluate = evaluate
        self._hashes = np.empty(0, dtype=np.uint64)  # sorted
        self._bits = np.empty((0, d), dtype=np.uint64)
        self._values = np.empty(0)
        self.seconds = 0.0  # time spent in model rollouts, summed over every evaluation

    def __len__(self) -> int:
        return len(self._values)

    def copy(self) -> ModelMeanMemo:
        """An independent memo holding the same values."""
        return copy.copy(self)

    def __call__(self, thetas: np.ndarray) -> tuple[np.ndarray, int]:
        """m / scale at every row of ``thetas`` (M, d), and how many of them were already known.

        Parameters
        ----------
        thetas
            Policy parameters, one per row.

        Returns
        -------
        values, n_hits
            ``values`` (M,) and the number of rows found in the memo.
        """
        thetas = np.ascontiguousarray(np.atleast_2d(thetas), dtype=np.float64)
        bits = thetas.view(np.uint64)
        hashes = _row_hashes(bits)
        values = np.empty(len(thetas))
        known = np.zeros(len(thetas), dtype=bool)
        if len(self._hashes):
            at = np.minimum(np.searchsorted(self._hashes, hashes), len(self._hashes) - 1)
            known = (self._hashes[at] == hashes) & np.all(self._bits[at] == bits, axis=1)
            values[known] = self._values[at[known]]
        missing = np.flatnonzero(~known)
        if len(missing):
            new_bits, first, inverse = np.unique(
                bits[missing], axis=0, return_index=True, return_inverse=True
            )
            started = time.perf_counter()
            new_values = np.asarray(self._evaluate(thetas[missing[first]]), dtype=float)
            self.seconds += time.perf_counter() - started
            values[missing] = new_values[inverse.reshape(-1)]
            hashes_all = np.concatenate([self._hashes, hashes[missing[first]]])
            order = np.argsort(hashes_all, kind="stable")
            self._hashes = hashes_all[order]
            self._bits = np.concatenate([self._bits, new_bits])[order]
            self._values = np.concatenate([self._values, new_values])[order]
        return values, int(known.sum())


@dataclass
class DataVersion:
    """Steps 1-4 for one set of completed trials: what every ask at this data version shares.

    ``X`` and ``y`` are the completed thetas and returns, ``y`` as (return - ``offset``) / ``scale``
    (:func:`return_units`: for BOA with gp.mean "worst" or "standardized" the returns standardized, else divided by
    one positive constant that puts them on an O(1) scale and changes no posterior). ``model_mean`` is the
    memoized m(D, theta) / scale of eq. 11 (None for BOA or with no trajectory), ``m_observed`` its values at
    ``X``, ``fit`` the GP of eq. 15-16 and ``posterior`` eq. 12-13 on the completed trials only. ``timings``
    holds the time it took to build (model fit, model rollouts at ``X``, GP fit).
    """

    n_complete: int
    X: np.ndarray
    y: np.ndarray
    scale: float
    model_mean: ModelMeanMemo | None
    m_observed: np.ndarray | None
    fit: GPFit
    posterior: GPPosterior
    timings: dict[str, float]
    partition: tuple[np.ndarray, np.ndarray] | None = None  # the base search's rectangles, once made
    # Each completed trial's model return from its own episode's first state, / scale (beta is fitted
    # against it; Optimizer._fit_gp). None for BOA.
    m_own_start: np.ndarray | None = None
    # The behaviour kernel's divergence estimator on this data version's trajectories (behaviour_kernel.py),
    # and the study's kernel name; None with the se kernels.
    behaviour: BehaviourKernel | None = None
    kernel: str = "se"
    # The returns' offset: y = (return - offset) / scale (return_units).
    offset: float = 0.0

    def posterior_on(
        self, X: np.ndarray, y: np.ndarray, m: np.ndarray | None
    ) -> GPPosterior | BehaviourPosterior:
        """The posterior of eq. 12-13 at this data version's hyperparameters and beta, conditioned on
        (X, y, m); X starts with the completed thetas (their behaviour is reused)."""
        return condition(self.fit, self.behaviour, self.kernel, X, y, m)

    @cached_property
    def incumbent(self) -> np.ndarray:
        """``(1, d)``: the completed theta of the highest posterior mean (eq. 12) on the completed trials, the
        polish's extra start; once per data version."""
        mean, _ = self.posterior.predict(self.X, self.m_observed)
        return self.X[int(np.argmax(mean))][None]

    def copy(self) -> DataVersion:
        """The same data version with an independent memo (the rest is never modified)."""
        memo = None if self.model_mean is None else self.model_mean.copy()
        return replace(self, model_mean=memo)


def condition(
    fit: GPFit,
    behaviour: BehaviourKernel | None,
    kernel: str,
    X: np.ndarray,
    y: np.ndarray,
    m: np.ndarray | None,
) -> GPPosterior | BehaviourPosterior:
    """Step 4: the posterior (eq. 12-13) with ``fit``'s hyperparameters and beta on (X, y, m): gp.py's for the
    se kernels, behaviour_kernel.py's with a behaviour kernel (X's first rows, the completed policies, reuse
    their behaviour; the rest, running thetas, are one pass over the stored steps)."""
    if behaviour is None:
        return GPPosterior(X, y, m, fit.hyperparameters, fit.beta, fit.constant)
    known = behaviour.generating
    n = len(known.own)
    if len(X) > n:
        extra = behaviour.behaviour(X[n:])
        known = PolicyBehaviour(
            np.vstack([known.centred, extra.centred]),
            np.vstack([known.weights, extra.weights]),
            np.concatenate([known.own, extra.own]),
        )
    return BehaviourPosterior(behaviour, kernel, X, y, m, fit.hyperparameters, fit.beta, known, fit.constant)


class Optimizer:
    """Ask/tell model-based Bayesian optimization of policy parameters over [-1, 1]^d.

    ``ask()`` returns a :class:`Suggestion`; the theta stays *running* inside the optimizer until it is
    told (``tell``) or abandoned (``abandon``). Running thetas are part of the state: the next ask takes
    them into account (kriging believer) and never returns one of them again. Results are reproducible:
    the same spec and the same sequence of calls give the same thetas. The model, the rollouts' random
    numbers and the GP hyperparameters are functions of the completed trials and the seed alone (one
    :class:`DataVersion` per number of completed trials), so ``ask_batch(keys)`` equals the same asks made one
    after another, and a snapshot that computes a suggestion ahead gives what this optimizer would.

    Parameters
    ----------
    spec
        The study: policy family, algorithm (``mboa`` or ``boa``), model features, GP and acquisition settings.

    Examples
    --------
    >>> opt = Optimizer(spec)
    >>> suggestion = opt.ask()
    >>> ret, trajectory = run_episode(suggestion.theta)
    >>> opt.tell(suggestion.key, ret, trajectory)
    """

    def __init__(self, spec: StudySpec):
        self.spec = spec
        self.d = spec.n_params
        self.policy = Policy(spec.policy)
        self.model_based = spec.algorithm == "mboa"
        # A behaviour kernel (behaviour_kernel.py) compares policies by the stored trajectories: BOA keeps them.
        self.uses_behaviour = spec.gp.uses_behaviour
        self._episode_terms: list = []  # the behaviour kernel's per-episode terms, of the first observations
        if self.model_based:
            # The features, termination rules and declared angles and limits of the model section.
            self._model = StudyModel.of(spec)
        self._observations = Observations(self.d)
        self._running: dict[int, np.ndarray] = {}
        self._requeued: list[tuple[int, np.ndarray]] = []
        self._next_key = 0
        self._data: DataVersion | None = None  # steps 1-4 of the current data version, once computed
        # Called between the steps of an ask (before the model rollouts, before the GP fit and before each
        # batch of DIRECT evaluations), where a caller may block to let more urgent work run first: the
        # service pauses a suggestion computed ahead while another study's ask computes. No I/O here.
        self.checkpoint: Callable[[], None] = _no_pause

    # -- state -------------------------------------------------------------------------------------------
    @property
    def n_complete(self) -> int:
        """The number of completed trials, which is also the data version."""
        return len(self._observations)

    @property
    def running(self) -> dict[int, np.ndarray]:
        return dict(self._running)

    @property
    def requeued(self) -> list[tuple[int, np.ndarray]]:
        """(key of the abandoned trial, theta) waiting to be asked again, first first."""
        return list(self._requeued)

    def best(self) -> tuple[np.ndarray, float] | None:
        """The theta with the highest observed return, and that return."""
        if not self._observations:
            return None
        best = int(np.argmax(self._observations.values))  # the first of the highest
        return self._observations.thetas[best].copy(), float(self._observations.values[best])

    def add_running(self, key: int, theta: np.ndarray) -> None:
        """Declare a running trial that this optimizer did not hand out (e.g. restored from a store)."""
        self._running[key] = self.policy.check_theta(theta).copy()
        self._next_key = max(self._next_key, key + 1)

    def observe(
        self, theta: np.ndarray, value: float, trajectory: Trajectory | EpisodeData | None = None
    ) -> None:
        """Add a completed trial that was not running here (e.g. restored from a store)."""
        if not np.isfinite(value):
            raise ValueError(f"the return must be finite, got {value}")
        episode = episode_from(trajectory)
        if self.spec.needs_trajectories and episode is None:
            raise ValueError(
                "an mboa study, or one with a behaviour kernel, needs the trajectory of every episode"
            )
        # BOA with an se kernel uses returns only: its trajectories stay in the store, not here.
        kept = episode if self.spec.needs_trajectories else None
        self._observations.append(self.policy.check_theta(theta), float(value), kept)

    def tell(self, key: int, value: float, trajectory: Trajectory | EpisodeData | None = None) -> None:
        """Complete the running trial ``key`` with its return and trajectory."""
        if key not in self._running:
            raise KeyError(f"trial {key} is not running")
        self.observe(self._running[key], value, trajectory)
        del self._running[key]

    def abandon(self, key: int, requeue: bool = True) -> None:
        """Forget the running trial ``key``; with ``requeue`` its theta is the next one asked."""
        theta = self._running.pop(key)
        if requeue:
            self._requeued.append((key, theta))

    def snapshot(self) -> Optimizer:
        """An independent copy of the state, to compute suggestions in another thread.

        The observations' arrays are shared (they are only appended to: observations.py); the containers
        that change are copied, and so is the memo of the current data version.
        """
        copy = object.__new__(Optimizer)
        copy.__dict__.update(self.__dict__)
        copy._observations = self._observations.snapshot()
        copy._running = dict(self._running)
        copy._requeued = list(self._requeued)
        copy._data = None if self._data is None else self._data.copy()
        return copy

    def state_since(self, first: int) -> OptimizerState:
        """What a replica of this optimizer that holds the first ``first`` completed trials lacks (the
        service's compute processes keep one replica per study and are sent only this)."""
        if not 0 <= first <= self.n_complete:
            raise ValueError(f"a replica cannot hold {first} of {self.n_complete} completed trials")
        return OptimizerState(
            first,
            self._observations.since(first),
            dict(self._running),
            list(self._requeued),
            self._next_key,
        )

    def load_state(self, state: OptimizerState) -> None:
        """Reach the state ``state`` describes (see :meth:`state_since`); the data version computed here is
        kept while the completed trials stay the same, so a replica reuses its steps 1-4 and its memo."""
        if state.first != self.n_complete:
            raise ValueError(
                f"the state continues from {state.first} completed trials; this holds {self.n_complete}"
            )
        self._observations.extend(state.observations)
        self._running = dict(state.running)
        self._requeued = list(state.requeued)
        self._next_key = state.next_key

    def adopt(self, suggestions: Suggestion | Sequence[Suggestion]) -> None:
        """Take suggestions that a snapshot of this state computed, in the order it computed them.

        Each becomes running here under its key, exactly as if this optimizer had been asked itself: a
        requeued theta leaves the requeue, and the data version as it was right after the suggestion (with
        its memo of eq. 11) is kept when it is still this optimizer's, so the next ask reuses it.

        Parameters
        ----------
        suggestions
            One suggestion or several, as returned by ``snapshot.ask`` / ``snapshot.ask_batch``.
        """
        if isinstance(suggestions, Suggestion):
            suggestions = [suggestions]
        for suggestion in suggestions:
            if suggestion.info.source == "requeued":
                self.withdraw_requeued(suggestion.info.requeued_from)
            self.add_running(suggestion.key, suggestion.theta)
            data = suggestion.data_version
            if data is not None and data.n_complete == self.n_complete:
                self._data = data.copy()

    def withdraw_requeued(self, key: int) -> None:
        """Stop the theta of trial ``key`` from being asked again (its result arrived after all)."""
        self._requeued = [(k, theta) for k, theta in self._requeued if k != key]

    # -- ask -----------------------------------------------------------------------------------------------
    def ask(self, key: int | None = None) -> Suggestion:
        """The next theta to run, marked running under ``key`` (default: the next free key).

        Parameters
        ----------
        key
            The running trial's key; it must not be running already.

        Returns
        -------
        Suggestion
        """
        return self.ask_batch([key])[0]

    def ask_batch(self, keys: Sequence[int | None]) -> list[Suggestion]:
        """One suggestion per key, each marked running before the next is computed.

        Exactly ``[self.ask(key) for key in keys]``: requeued thetas first, then the initial design, then
        expected improvement with every earlier member of the batch running (step 6, kriging believer). The
        members share one data version: one model fit, one set of common random numbers, one GP fit and
        the memo of m(D, theta) (eq. 11), so the 2nd..Kth cost only the rollouts at new DIRECT points.

        Parameters
        ----------
        keys
            The keys of the new running trials, in order; None for the next free key.

        Returns
        -------
        list of Suggestion
            In the order of ``keys``; all thetas differ from one another and from every running theta.
        """
        return list(self.iter_batch(keys))

    def iter_batch(self, keys: Sequence[int | None]) -> Iterator[Suggestion]:
        """:meth:`ask_batch` one member at a time: each suggestion is computed when the next is asked for,
        so a caller can hand it out before the following ones are computed.

        Parameters
        ----------
        keys
            As for :meth:`ask_batch`.

        Yields
        ------
        Suggestion
        """
        for key in keys:
            yield self._ask_one(key)

    def _ask_one(self, key: int | None) -> Suggestion:
        with one_blas_thread():  # blas.py: small matrices, where more BLAS threads only slow an ask down
            return self._ask_one_pinned(key)

    def _ask_one_pinned(self, key: int | None) -> Suggestion:
        started = time.perf_counter()
        key = self._next_key if key is None else key
        if key in self._running:
            raise KeyError(f"trial {key} is already running")
        rng = np.random.default_rng([self.spec.seed, key])  # the initial design's, per key
        in_design = self.n_complete + len(self._running) < self.spec.initial_design.n_random
        if self._requeued:
            old_key, theta = self._requeued.pop(0)
            info = AskInfo(source="requeued", requeued_from=old_key)
        elif in_design or not self._observations:
            theta = rng.uniform(-1.0, 1.0, self.d)
            info = AskInfo(source="initial" if in_design else "random")
        else:
            theta, info = self._acquire(rng)
        info = replace(info, seconds=time.perf_counter() - started)
        self._running[key] = theta
        self._next_key = max(self._next_key, key + 1)
        data = None if self._data is None else self._data.copy()
        return Suggestion(key, theta.copy(), info, data)

    def data_version(self) -> DataVersion:
        """Steps 1-4 on the completed trials, computed once per data version and kept.

        The generator of the rollouts' common random numbers (eq. 11) and of the GP's restarts (eq. 15) is
        seeded by (seed, number of completed trials), so the result depends on the completed data alone.
        """
        if self._data is not None and self._data.n_complete == self.n_complete:
            return self._data
        with one_blas_thread():
            return self._data_version_pinned()

    def _data_version_pinned(self) -> DataVersion:
        timings = {"model_fit": 0.0, "model_rollouts": 0.0, "gp_fit": 0.0}
        rng = np.random.default_rng([self.spec.seed, DATA_VERSION_STREAM, self.n_complete])
        X, y = self._observations.thetas, self._observations.values
        offset, scale = return_units(y, self.spec.gp.mean, self.model_based)
        models = self._model_means(rng, scale, timings)
        memo, m_observed, m_own_start = None, None, None
        if models is not None:
            memo, from_own_starts = models
            self.checkpoint()
            started = time.perf_counter()
            m_observed, _ = memo(X)
            m_own_start = from_own_starts(X)
            timings["model_rollouts"] = time.perf_counter() - started
        self.checkpoint()
        behaviour, divergences = None, None
        if self.uses_behaviour:
            started = time.perf_counter()
            # Each episode's terms are computed once and kept (the observations are only ever appended).
            episodes = self._observations.episodes
            new = episodes[len(self._episode_terms) :]
            self._episode_terms = self._episode_terms + [
                episode_terms(self.policy, episode) for episode in new
            ]
            behaviour = BehaviourKernel(TrajectoryLikelihood(self.policy, episodes, self._episode_terms), X)
            divergences = behaviour.divergence(behaviour.generating, behaviour.generating) / behaviour.unit
            timings["divergence"] = time.perf_counter() - started
        started = time.perf_counter()
        y_units = in_units(y, offset, scale)  # the returns in the GP's units
        fit = self._fit_gp(X, y_units, m_observed, m_own_start, scale, rng, divergences)
        posterior = condition(fit, behaviour, self.spec.gp.kernel, X, y_units, m_observed)
        timings["gp_fit"] = time.perf_counter() - started
        self._data = DataVersion(
            self.n_complete,
            X,
            y_units,
            scale,
            memo,
            m_observed,
            fit,
            posterior,
            timings,
            m_own_start=m_own_start,
            behaviour=behaviour,
            kernel=self.spec.gp.kernel,
            offset=offset,
        )
        return self._data

    def _acquire(self, rng: np.random.Generator) -> tuple[np.ndarray, AskInfo]:
        timings = {"model_fit": 0.0, "model_rollouts": 0.0, "gp_fit": 0.0, "acquisition": 0.0}
        fresh = self._data is None or self._data.n_complete != self.n_complete
        data = self.data_version()
        if fresh:  # this ask built the data version: it carries its cost
            timings.update(data.timings)
        memo = data.model_mean
        rollout_seconds = 0.0 if memo is None else memo.seconds
        running = np.array(list(self._running.values())).reshape(-1, self.d)
        posterior, m_known = data.posterior, data.m_observed
        if len(running):
            # Step 6, kriging believer: a running theta is believed to return the posterior mean there.
            m_running = None if memo is None else memo(running)[0]
            believed, _ = data.posterior.predict(running, m_running)
            if memo is not None:
                m_known = np.concatenate([data.m_observed, m_running])
            posterior = data.posterior_on(
                np.vstack([data.X, running]), np.concatenate([data.y, believed]), m_known
            )
        best = float(np.max(data.y))
        from mboa.service.optimizer import acquisition_kernel  # numba is imported on first use only

        log_form = self.spec.acquisition.kind == "log_ei"
        acquisition = log_expected_improvement if log_form else expected_improvement
        counts = {"hits": 0, "points": 0}

        def minus_acquisition(
            on: GPPosterior | BehaviourPosterior, counted: bool = True
        ) -> Callable[[np.ndarray], np.ndarray]:
            def evaluate(points: np.ndarray) -> np.ndarray:  # minus eq. 5-6
                self.checkpoint()
                m_points = None
                if memo is not None:
                    m_points, n_hits = memo(points)
                    counts["hits"] += n_hits if counted else 0
                counts["points"] += len(points) if counted else 0
                if isinstance(on, GPPosterior):  # eq. 12-13 and 5-6 in one compiled call
                    return acquisition_kernel.minus_acquisition(on, points, m_points, best, log_form)
                mean, var = on.predict(points, m_points)
                return -acquisition(mean, var, best)

            return evaluate

        started = time.perf_counter()
        bounds = np.tile([-1.0, 1.0], (self.d, 1))
        acquisition_spec = self.spec.acquisition
        base_budget, refine_budget = self._budget_split()
        if refine_budget and data.partition is None:
            # The data version's base search: DIRECT on the acquisition of the completed trials alone.
            base = direct_minimize(
                minus_acquisition(data.posterior),
                bounds,
                base_budget,
                locally_biased=acquisition_spec.locally_biased,
            )
            data.partition = base.partition
        if refine_budget:
            # This ask's search: the base rectangles valued under its own acquisition (with the running
            # trials, step 6; their model means are memoized), then divided further for refine_budget points.
            counted = {"first": True}

            def warm(points: np.ndarray) -> np.ndarray:
                first, counted["first"] = counted["first"], False
                return minus_acquisition(posterior, counted=not first)(points)

            result = direct_minimize(
                warm,
                bounds,
                len(data.partition[0]) + refine_budget,
                locally_biased=acquisition_spec.locally_biased,
                start=data.partition,
            )
        else:
            result = direct_minimize(
                minus_acquisition(posterior),
                bounds,
                acquisition_spec.budget,
                locally_biased=acquisition_spec.locally_biased,
            )
        candidates, values = result.points, result.values
        polished = None
        free = self._away_from(result.points, running, SAME_THETA_TOLERANCE)
        if acquisition_spec.polish and free.any():
            # The local polish (polish.py): L-BFGS-B from DIRECT's best distinct points that are not running
            # thetas, on the same acquisition (its model means memoized). Its best point joins DIRECT's after
            # them, so it is the proposal only where it is strictly better than every DIRECT point that may
            # be proposed, and never within RUNNING_SEPARATION of a running theta (its finite differences
            # would otherwise hand out a running policy again, a step of 1e-7 away).
            polished = polish_minimize(
                minus_acquisition(posterior, counted=False),
                bounds,
                result.points[free],
                result.values[free],
                polish_budget(self.spec),
                extra_starts=data.incumbent if POLISH_FROM_INCUMBENT else None,
                avoid=data.X,
                avoid_distance=POLISH_AVOID_DISTANCE,
            )
            best_free = float(np.min(result.values[free]))
            better = polished.improved and polished.fun < best_free - POLISH_MARGIN * max(1.0, abs(best_free))
            if better and self._away_from(polished.x[None], running, RUNNING_SEPARATION)[0]:
                candidates = np.vstack([result.points, polished.x[None]])
                values = np.append(result.values, polished.fun)
        theta, value = self._best_not_running(candidates, values, running, rng)
        m_theta = None if memo is None else memo(theta[None])[0]
        if memo is not None:
            timings["model_rollouts"] += memo.seconds - rollout_seconds
        timings["acquisition"] = (
            time.perf_counter() - started - (0.0 if memo is None else memo.seconds - rollout_seconds)
        )
        mean, var = posterior.predict(theta[None], m_theta)
        fit, scale = data.fit, data.scale
        info = AskInfo(
            source="acquisition",
            beta=fit.beta if self.model_based else None,
            beta_clipped=fit.beta_clipped if self.model_based else None,
            hyperparameters=self._reported_hyperparameters(data),
            predicted_mean=float(mean[0] * scale + data.offset),
            predicted_sd=float(np.sqrt(max(var[0], 0.0)) * scale),
            model_mean=None if m_theta is None else float(m_theta[0] * scale),
            acquisition=float(-value),
            n_evaluations=counts["points"],
            memo_hits=counts["hits"],
            polish_evaluations=0 if polished is None else polished.n_evaluations,
            polish_improved=None if polished is None else polished.improved,
            timings=timings,
        )
        return theta, info

    def _reported_hyperparameters(self, data: DataVersion) -> dict:
        """The fitted hyperparameters in return units: signal and noise variance, length scales (none for
        the behaviour kernel alone), the constant c of gp.mean "constant", and a behaviour kernel's alpha and
        divergence unit D0."""
        hp, scale = data.fit.hyperparameters, data.scale
        lengths = [] if hp.length_scales is None else [float(v) for v in np.atleast_1d(hp.length_scales)]
        reported = {
            "signal_variance": hp.signal_variance * scale**2,
            "length_scales": lengths,
            "noise_variance": hp.noise_variance * scale**2,
        }
        if self.spec.gp.mean != "zero":
            # c of the prior mean c + beta * m (the fitted constant, or the standardized mean's)
            reported["constant_mean"] = data.fit.constant * scale + data.offset
        if data.fit.at_bounds:
            reported["at_bounds"] = list(data.fit.at_bounds)
        if data.behaviour is not None:
            reported["behaviour_scale"] = hp.behaviour_scale
            reported["divergence_unit"] = data.behaviour.unit
        return reported

    def _budget_split(self) -> tuple[int, int]:
        """(base, refine): DIRECT points of a data version's base search and of each ask's own search.

        The base search (on the completed trials alone) is made once per data version; each ask goes on from
        its rectangles for ``refine`` points under its own acquisition. (budget, 0) when the budget is too
        small to split: then every ask makes one search of ``budget`` points from the whole box.
        """
        budget = self.spec.acquisition.budget
        refine = max(int(budget * ACQUISITION_REFINE_FRACTION), 1)
        if ACQUISITION_REFINE_FRACTION <= 0 or budget - refine < 1 + 2 * self.d:
            return budget, 0
        return budget - refine, refine

    def _model_means(
        self, rng: np.random.Generator, scale: float, timings: dict[str, float]
    ) -> tuple[ModelMeanMemo, Callable[[np.ndarray], np.ndarray]] | None:
        """Steps 1-2: learn the models (eq. 18); return the memo of theta -> m(D, theta) / scale (eq. 11) and
        the function X -> m(D, theta_i | s_0,i) / scale: each completed trial's model return from its own
        episode's first state (with the same common policy noise), which beta is fitted against
        (:meth:`_fit_gp`). None for BOA."""
        if not self.model_based:
            return None
        kept = [episode for episode in self._observations.episodes if episode is not None]
        episodes = [episode for episode in kept if len(episode.rewards)]
        if not episodes:
            return None
        model_spec = self.spec.model
        started = time.perf_counter()
        model = self._model.learn(episodes)
        initial_states = np.array([episode.states[0] for episode in kept])
        draws = draw_common_random_numbers(
            rng, initial_states, self.policy, model_spec.rollouts, model_spec.horizon
        )
        timings["model_fit"] = time.perf_counter() - started

        def prior_mean(thetas: np.ndarray, starts: np.ndarray | None = None) -> np.ndarray:
            m = model_mean(
                thetas, model, self.policy, self._model.termination, draws, model_spec.horizon_reward, starts
            )
            return np.clip(in_units(m, 0.0, scale), -MODEL_MEAN_CLIP, MODEL_MEAN_CLIP)

        memo = ModelMeanMemo(prior_mean, self.d)
        one_start = bool(np.all(initial_states == initial_states[0]))

        def from_own_starts(X: np.ndarray) -> np.ndarray:
            # Every episode from one state: the own-start returns are m(D, theta_i) itself, already memoized.
            return memo(X)[0] if one_start else prior_mean(X, initial_states)

        return memo, from_own_starts

    def _fit_gp(
        self,
        X: np.ndarray,
        y: np.ndarray,
        m: np.ndarray | None,
        m_own_start: np.ndarray | None,
        scale: float,
        rng: np.random.Generator,
        divergences: np.ndarray | None = None,
    ) -> GPFit:
        """Step 3: the GP of eq. 15 with the prior mean beta * m, beta of eq. 16.

        ``m`` is m(D, theta_i) of eq. 11 at the completed thetas (the average over the observed first states,
        as the prior mean anywhere else), ``m_own_start`` each trial's model return from its own episode's
        first state. Where they are equal (every episode starts from the same state) this is the paper's fit:
        the hyperparameters maximize eq. 15 with beta profiled out by eq. 16.

        Where they differ, beta is eq. 16 (profiled, clipped to [0, 1]) against ``m_own_start``, and then
        the hyperparameters maximize eq. 15 at that beta for the residuals y - beta * m. Why (a departure
        from the paper): beta measures whether the model predicts the returns, and a return y_i is the
        outcome of one episode from one first state. Against the average m(D, theta_i), the residual also
        holds the spread of the returns over first states, which on a task that starts anywhere
        (Pendulum-v1) is most of it: with three or four episodes eq. 16 then fell to 0.34-0.41 for a model
        whose one-step error was 1e-9. The GP itself is still fitted to y - beta * m, as eq. 12 uses it,
        so its noise variance keeps that spread (fitting it to y - beta * m_own_start instead, the GP
        believed m alone and the policies it chose were worse; docs/gymnasium.md, Pendulum-v1).
        """
        gp = self.spec.gp
        constant = gp.mean == "constant"  # the prior mean c + beta * m with c profiled too (gp.profiled_mean)
        if gp.fit == "fixed":
            lengths = None
            if gp.parameter_kernel is not None:
                lengths = np.atleast_1d(np.asarray(gp.length_scale, dtype=float))
                if gp.parameter_kernel.endswith("_ard") and len(lengths) == 1:
                    lengths = np.repeat(lengths, self.d)
            sf2, sn2 = gp.signal_variance / scale**2, gp.noise_variance / scale**2
            if gp.uses_behaviour:
                behaviour_hp = BehaviourHyperparameters(sf2, gp.behaviour_scale, lengths, sn2)

                def fit(prior_mean: np.ndarray | None, residual: np.ndarray, prior: str = "none") -> GPFit:
                    return fixed_behaviour_fit(
                        divergences, X, residual, prior_mean, behaviour_hp, gp.kernel, constant
                    )
            else:
                hp = Hyperparameters(sf2, lengths, sn2, kernel_family(gp.parameter_kernel))

                def fit(prior_mean: np.ndarray | None, residual: np.ndarray, prior: str = "none") -> GPFit:
                    return fixed_gp_fit(X, residual, prior_mean, hp, constant)
        else:
            # No warm start from an earlier data version: the fit is a function of this data version alone.
            restarts = gp_restarts(gp.restarts, len(X))

            def fit(prior_mean: np.ndarray | None, residual: np.ndarray, prior: str = "none") -> GPFit:
                common = dict(kernel=gp.kernel, restarts=restarts, rng=rng, constant_mean=constant)
                if gp.uses_behaviour:  # the behaviour kernel's fit is maximum likelihood (no prior)
                    return fit_behaviour_gp(divergences, X, residual, prior_mean, **common)
                return fit_gp(X, residual, prior_mean, prior=prior, subset=GP_FIT_SUBSET, **common)

        if gp.mean in STANDARDIZED_MEANS:
            return self._standardized_fit(fit, y, m, m_own_start, gp.prior, gp.fit == "fixed", gp.mean)
        if m is None or m_own_start is None or np.array_equal(m, m_own_start):
            return fit(m, y, gp.prior)
        beta_fit = fit(m_own_start, y, gp.prior)  # eq. 16 against each episode's own first state
        around = fit(None, y - beta_fit.beta * m, gp.prior)  # eq. 15 at that beta
        return replace(around, beta=beta_fit.beta, beta_clipped=beta_fit.beta_clipped)

    @staticmethod
    def _standardized_fit(
        fit: Callable[..., GPFit],
        y: np.ndarray,
        m: np.ndarray | None,
        m_own_start: np.ndarray | None,
        prior: str,
        fixed: bool,
        mean: str = "standardized",
    ) -> GPFit:
        """Step 3 with gp.mean "worst" or "standardized": beta of eq. 16 as in the paper, then the GP of the
        residual standardized.

        MBOA: beta is eq. 16 (profiled, clipped to [0, 1]) in the paper's fit, the hyperparameters maximizing
        eq. 15 under the zero mean (against ``m_own_start`` where the episodes start from different states,
        :meth:`_fit_gp`). Against the zero mean, beta is identified even where every trial returned alike
        (mountain car's timeouts); with a free constant it is not (docs/results/constant_mean.md). Then the
        residual r = y - beta * m is standardized, c taken out (its minimum for "worst", its mean for
        "standardized", :func:`standardized_offset`) and divided by its standard deviation s, and the
        hyperparameters fitted to it under ``prior`` (prior.py, written for that scale) with the
        zero mean; mapped back, the prior mean is c + beta * m and the kernel's variances are times s^2. With
        beta = 0 (a model that predicts nothing, or BOA, whose returns the data version has standardized
        already, so that c = 0 and s = 1 up to rounding) this is BOA on standardized returns.
        Fixed hyperparameters (``fixed``) stay as given, in return
        units, and only c is taken out.
        """
        beta, clipped = 0.0, False
        if m is not None:
            reference = m if m_own_start is None else m_own_start
            beta_fit = fit(reference, y)  # eq. 15-16, the paper's zero mean and maximum likelihood
            beta, clipped = beta_fit.beta, beta_fit.beta_clipped
        residual = y if m is None else y - beta * m
        c = standardized_offset(residual, mean)
        spread = float(np.std(residual))
        s = spread if spread > 1e-12 * float(np.max(np.abs(residual))) else 1.0
        if fixed:
            around = fit(None, residual - c)
            return replace(around, beta=beta, beta_clipped=clipped, constant=c + around.constant)
        around = fit(None, (residual - c) / s, prior)
        hp = around.hyperparameters
        return replace(
            around,
            hyperparameters=replace(
                hp, signal_variance=hp.signal_variance * s**2, noise_variance=hp.noise_variance * s**2
            ),
            beta=beta,
            beta_clipped=clipped,
            constant=c + s * around.constant,
            log_marginal_likelihood=around.log_marginal_likelihood - len(y) * np.log(s),
        )

    @staticmethod
    def _away_from(points: np.ndarray, running: np.ndarray, tolerance: float) -> np.ndarray:
        """Whether each point is farther than ``tolerance`` (max-norm) from every running theta."""
        if not len(running):
            return np.ones(len(points), dtype=bool)
        return np.abs(points[:, None, :] - running[None, :, :]).max(axis=2).min(axis=1) > tolerance

    def _best_not_running(
        self, points: np.ndarray, values: np.ndarray, running: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, float]:
        """The best evaluated point not within RUNNING_SEPARATION of a running theta (so parallel workers never
        share a policy).

        ``points`` are DIRECT's, then the polished point when the polish improved on DIRECT: ties go to the
        earlier point (a stable sort), so a theta DIRECT evaluated, a completed one included, is proposed
        only where no polished point is strictly better.
        """
        order = np.argsort(values, kind="stable")
        free = np.flatnonzero(self._away_from(points[order], running, RUNNING_SEPARATION))
        if len(free):
            return points[order[free[0]]].copy(), float(values[order[free[0]]])
        return rng.uniform(-1.0, 1.0, self.d), float("nan")

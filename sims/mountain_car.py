"""Mountain car, the task of section 4.4 of Wilson, Fern & Tadepalli (ECML 2010).

An underpowered car in a valley between two hills must reach the apex of the right hill; its engine alone
cannot drive it up, so it has to swing back and forth and use gravity to build up momentum.

The dynamics are Sutton & Barto's (Reinforcement Learning: An Introduction, 1998, section 8.2, after Moore
1990), with the constants and the order of the updates of Gymnasium's ``MountainCarEnv``
(``gymnasium/envs/classic_control/mountain_car.py``). With ``x`` the position, ``v`` the velocity and
``a`` in {-1, +1} the acceleration (Gymnasium's discrete actions 0 and 2)::

    v' = clip(v + FORCE a - GRAVITY cos(3 x), -MAX_SPEED, MAX_SPEED)
    x' = clip(x + v', MIN_POSITION, MAX_POSITION)
    v' = 0   if x' == MIN_POSITION and v' < 0                   # the left wall is inelastic

The height of the track is ``sin(3 x)``, so ``-GRAVITY cos(3 x)`` is the pull of the slope; the valley's
bottom is at ``x = -pi/6`` (about -0.524). Full throttle (FORCE = 0.001) is less than the steepest pull of
the slope (GRAVITY = 0.0025), so the car cannot drive straight up either hill (paper: "It is important that
the accelerations are not sufficient to simply force the car up one side of the hill").

The paper fixes the reward (-1 per step, 100 at the apex), the two accelerations -1 and +1 and the policy
(logistic, 8 parameters); every other constant is chosen here, named once below with its unit and reason,
and listed in docs/tasks.md.

The dynamics are written once, vectorized over a leading batch axis (``dynamics``, ``reached_goal``,
``initial_states``); ``MountainCarBatch`` runs a batch of independent episodes with them and
``MountainCarEnv`` is the Gymnasium ``Env`` for one episode, a ``MountainCarBatch`` of one.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

# --- Dynamics: Sutton & Barto (1998), Gymnasium's MountainCarEnv. Time is counted in steps, distance in
#     the track's position units (the track runs from -1.2 to 0.6). ---
FORCE = 0.001  # position units / step^2, change of velocity per step at full throttle (a = +-1)
GRAVITY = 0.0025  # position units / step^2, the slope's pull is -GRAVITY cos(3 x)
MAX_SPEED = 0.07  # position units / step, the velocity is clipped to [-MAX_SPEED, MAX_SPEED]
MIN_POSITION = -1.2  # position units, the left wall: the car stops there (velocity set to 0)
MAX_POSITION = 0.6  # position units, the right end of the track (never reached: the goal is before it)
GOAL_POSITION = 0.5  # position units, the apex of the right hill; reaching x >= 0.5 ends the episode

# --- Action: the paper's accelerations -1 and +1. ---
ACCELERATIONS = (-1.0, 1.0)  # the two actions; any other action value is mapped by its sign (0 counts as +1)

# --- Reward (section 4.4): -1 per step, and 100 for reaching the apex. The step that reaches the apex
#     costs its -1 like any other and earns the 100 on top, so a successful episode of T steps returns
#     100 - T and a failed one -HORIZON. ---
STEP_REWARD = -1.0  # per step, the paper's "At each step the agent receives a reward of -1"
GOAL_REWARD = 100.0  # once, added on the step that reaches the apex: "it receives 100 reward"

# --- Episode length: chosen (the paper does not say). ---
# steps. Gymnasium's TimeLimit is 200; the classic "push in the direction of the velocity" reaches the apex
# in 80-125 steps from every start, so 200 is already enough for good policies, but 400 gives mediocre
# policies (a weak or partly wrong push) room to succeed too. That makes the return a graded, not an
# all-or-nothing, signal over the policy space, which both BOA and the model's rollouts need.
HORIZON = 400

# --- Start state: Gymnasium's. The paper starts "from a fixed position at the base of a hill"; the valley
#     floor is at -pi/6 = -0.524 and Gymnasium draws the position around it. A spread of starts makes a
#     policy prove itself from more than one state, and lets the model rollouts start from the observed
#     starts (eq. 11, step 1). ``reset(options={"state": ...})`` gives the paper's fixed start. ---
START_POSITION_LOW = -0.6  # position units, the start position is uniform in [LOW, HIGH]
START_POSITION_HIGH = -0.4  # position units
# the start velocity is 0

STATE_SIZE = 2  # (x, v)


def _check_states(states: np.ndarray, name: str = "states") -> np.ndarray:
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != STATE_SIZE:
        raise ValueError(
            f"{name} must have shape (batch, 2) holding (position, velocity); "
            f"got shape {states.shape}. For a single state use states[None, :]."
        )
    return states


def _check_actions(actions: np.ndarray, batch: int) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.float64)
    if actions.shape == (batch, 1):
        actions = actions[:, 0]
    if actions.shape != (batch,):
        raise ValueError(
            f"actions must have shape ({batch},) or ({batch}, 1), one acceleration per episode; "
            f"got {actions.shape}"
        )
    if not np.all(np.isfinite(actions)):
        raise ValueError(f"actions must be finite numbers (accelerations -1 or +1); got {actions}")
    return actions


def accelerations(actions: np.ndarray) -> np.ndarray:
    """The accelerations -1 / +1 that ``actions`` stand for: -1 where the action is negative, else +1.

    -1 and +1 are themselves; any other finite value is mapped by its sign, and 0 counts as +1 (there is
    no coasting action in the paper's task).
    """
    return np.where(np.asarray(actions, dtype=np.float64) < 0.0, ACCELERATIONS[0], ACCELERATIONS[1])


def dynamics(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """One step of the mountain-car dynamics for a batch of states.

    Parameters
    ----------
    states : (B, 2) array
        (position, velocity), in position units and position units per step.
    actions : (B,) or (B, 1) array
        Accelerations, -1 (push left) or +1 (push right); other values count by their sign, 0 as +1.

    Returns
    -------
    (B, 2) array
        The states one step later, with the velocity clip and the left wall applied. Dynamics only: no
        goal, no reward.
    """
    states = _check_states(states)
    push = accelerations(_check_actions(actions, states.shape[0]))
    position, velocity = states[:, 0], states[:, 1]
    # The same floating-point operations in the same order as Gymnasium's MountainCarEnv.step.
    velocity = velocity + push * FORCE + np.cos(3 * position) * (-GRAVITY)
    velocity = np.clip(velocity, -MAX_SPEED, MAX_SPEED)
    position = np.clip(position + velocity, MIN_POSITION, MAX_POSITION)
    velocity = np.where((position == MIN_POSITION) & (velocity < 0), 0.0, velocity)
    return np.stack((position, velocity), axis=1)


def reached_goal(states: np.ndarray) -> np.ndarray:
    """(B,) bool: the car is at or past the apex, position >= GOAL_POSITION."""
    states = _check_states(states)
    return states[:, 0] >= GOAL_POSITION


def initial_states(rng: np.random.Generator, batch: int) -> np.ndarray:
    """(B, 2) start states: position uniform in [START_POSITION_LOW, START_POSITION_HIGH], velocity 0.

    Draws ``rng.uniform(low, high, size=batch)``: a batch of one from a generator seeded like Gymnasium's
    ``np_random`` starts where Gymnasium's ``MountainCarEnv`` starts.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(
            f"rng must be a numpy.random.Generator (np.random.default_rng(seed)); got {type(rng)}"
        )
    position = rng.uniform(START_POSITION_LOW, START_POSITION_HIGH, size=batch)
    return np.stack((position, np.zeros(batch)), axis=1)


class MountainCarBatch:
    """A batch of independent mountain-car episodes: the one mountain-car simulator.

    ## Description

    The mountain car of Sutton & Barto as the MBOA paper poses it (section 4.4): a car starts near the
    bottom of a valley and must reach the apex of the right hill (position 0.5). Its engine is weaker than
    the slope, so it has to rock back and forth to gain momentum. The equations are in the module
    docstring; all episodes of the batch are stepped at once.

    ## Action Space

    One acceleration per episode, an array of shape ``(B,)`` or ``(B, 1)``: -1 pushes left, +1 pushes
    right. Any other finite value counts as the acceleration of its sign, and 0 as +1.

    ## Observation Space

    The full state, an array of shape ``(B, 2)`` (float64), as in Gymnasium:

    | Num | Observation | Unit                     | Min   | Max  |
    |-----|-------------|--------------------------|-------|------|
    | 0   | Position x  | position units           | -1.2  | 0.6  |
    | 1   | Velocity v  | position units per step  | -0.07 | 0.07 |

    ## Rewards

    -1 per step (``STEP_REWARD``); the step that reaches the apex earns ``GOAL_REWARD`` = 100 on top, so
    its reward is 99. A successful episode of T steps returns 100 - T; one that never reaches the apex
    returns -``horizon``.

    ## Starting State

    Position uniform in [-0.6, -0.4], velocity 0 (``initial_states``, Gymnasium's), or given to ``reset``.

    ## Episode End

    1. Termination: the position reached is at or past the apex, x' >= 0.5 (``reached_goal``).
    2. Truncation: the episode reaches ``horizon`` steps (400) without reaching the apex. Reaching it on
       that last step counts as termination, not truncation.

    Episodes of a batch end independently. An episode that has ended stays ended: later steps leave its
    state frozen at the state where it ended, give it reward 0, and keep reporting its flags. So after
    ``horizon`` steps every episode has ended, and summing the rewards over all steps gives the returns.

    ## Arguments

    | Parameter | Type    | Default | Description                                     |
    |-----------|---------|---------|-------------------------------------------------|
    | `batch`   | **int** | -       | number of independent episodes stepped together |
    | `horizon` | **int** | `400`   | steps after which an episode is truncated       |

    Examples
    --------
    >>> sim = MountainCarBatch(batch=3)
    >>> states = sim.reset(np.random.default_rng(0))
    >>> states, rewards, terminated, truncated = sim.step(np.ones(3))
    >>> rewards.tolist(), terminated.tolist(), truncated.tolist()
    ([-1.0, -1.0, -1.0], [False, False, False], [False, False, False])
    """

    def __init__(self, batch: int, horizon: int = HORIZON) -> None:
        if int(batch) != batch or batch < 1:
            raise ValueError(f"batch must be a positive integer (number of episodes); got {batch!r}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer (steps per episode); got {horizon!r}")
        self.batch = int(batch)
        self.horizon = int(horizon)
        self._states: np.ndarray | None = None
        self._terminated = np.zeros(self.batch, dtype=bool)
        self._truncated = np.zeros(self.batch, dtype=bool)
        self._elapsed_steps = 0

    @property
    def states(self) -> np.ndarray:
        """(B, 2) current states (a copy); frozen for episodes that have ended."""
        if self._states is None:
            raise RuntimeError("MountainCarBatch has no state yet: call reset(rng) first.")
        return self._states.copy()

    @property
    def ended(self) -> np.ndarray:
        """(B,) bool: the episode has terminated or been truncated."""
        return self._terminated | self._truncated

    @property
    def elapsed_steps(self) -> int:
        """Steps taken since the last reset (the same for all episodes of the batch)."""
        return self._elapsed_steps

    def reset(self, rng: np.random.Generator | None = None, states: np.ndarray | None = None) -> np.ndarray:
        """Start a new episode in every slot of the batch and return the (B, 2) start states.

        Parameters
        ----------
        rng : numpy.random.Generator
            Draws the start states with ``initial_states``; not used when ``states`` is given.
        states : (B, 2) array, optional
            Start the episodes from these states instead (e.g. the paper's fixed start at the valley floor).
        """
        if states is None:
            if rng is None:
                raise ValueError("reset needs an rng (np.random.default_rng(seed)) or explicit start states")
            start = initial_states(rng, self.batch)
        else:
            start = _check_states(states).copy()
            if start.shape[0] != self.batch:
                raise ValueError(
                    f"states must hold one start state per episode ({self.batch}); got {start.shape}"
                )
        self._states = start
        self._terminated = np.zeros(self.batch, dtype=bool)
        self._truncated = np.zeros(self.batch, dtype=bool)
        self._elapsed_steps = 0
        return self._states.copy()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Apply one acceleration to each episode for one step.

        Parameters
        ----------
        actions : (B,) or (B, 1) array
            Accelerations -1 or +1 (others by their sign, 0 as +1). Ignored for episodes that have ended.

        Returns
        -------
        next_states : (B, 2) array
        rewards : (B,) array
            -1, or 99 on the step that reaches the apex; 0 for episodes that had already ended.
        terminated : (B,) bool
            The episode has reached the apex, on this step or before.
        truncated : (B,) bool
            The episode has reached the horizon without reaching the apex, on this step or before.
        """
        if self._states is None:
            raise RuntimeError("MountainCarBatch.step called before reset: call reset(rng) first.")
        actions = _check_actions(actions, self.batch)
        running = ~(self._terminated | self._truncated)
        proposed = dynamics(self._states, actions)
        self._elapsed_steps += 1
        goal = reached_goal(proposed)
        reaches_horizon = ~goal & (self._elapsed_steps >= self.horizon)
        rewards = np.where(running, STEP_REWARD + np.where(goal, GOAL_REWARD, 0.0), 0.0)
        self._states = np.where(running[:, None], proposed, self._states)
        self._terminated = self._terminated | (running & goal)
        self._truncated = self._truncated | (running & reaches_horizon)
        return self._states.copy(), rewards, self._terminated.copy(), self._truncated.copy()


class MountainCarEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """The mountain-car task for one episode with Gymnasium's ``Env`` API: a ``MountainCarBatch`` of one.

    The task (dynamics, reward, start state, episode end) is the one specified in ``MountainCarBatch``;
    only the shapes and the Gymnasium conventions differ.

    ## Action Space

    ``Box(-1, 1, shape=(1,), dtype=float64)``: the acceleration, -1 (push left) or +1 (push right), what
    the paper's logistic policy outputs. Values in between are accepted and count by their sign (0 as
    +1), so the whole Box is a valid action space; Gymnasium's discrete actions 0 and 2 are -1 and +1 here,
    and its coasting action 1 does not exist in the paper's task.

    ## Observation Space

    ``Box([-1.2, -0.07], [0.6, 0.07], shape=(2,), dtype=float64)``: position and velocity, as in
    ``MountainCarBatch``.

    ## Rewards, Starting State, Episode End

    As in ``MountainCarBatch``. The horizon is part of the task (an unsuccessful episode returns
    -horizon), so the Env truncates by itself; do not wrap it in ``TimeLimit``. Stepping after the episode
    has ended returns the frozen state, reward 0 and the same flags.

    ## Arguments

    | Parameter     | Type     | Default | Description                                |
    |---------------|----------|---------|--------------------------------------------|
    | `horizon`     | **int**  | `400`   | steps after which the episode is truncated |
    | `render_mode` | **None** | `None`  | no rendering is provided                   |

    ``reset(seed=None, options=None)``: ``options={"state": (position, velocity)}`` starts from that state
    instead of a random one (e.g. ``(-pi/6, 0)``, the paper's fixed start at the valley floor). A reset
    with seed s starts where Gymnasium's ``MountainCarEnv`` with seed s starts.
    """

    metadata = {"render_modes": [], "render_fps": 30}

    def __init__(self, horizon: int = HORIZON, render_mode: str | None = None) -> None:
        if render_mode is not None:
            raise ValueError(
                f"MountainCarEnv has no rendering; render_mode must be None, got {render_mode!r}"
            )
        self.render_mode = render_mode
        self._episode = MountainCarBatch(batch=1, horizon=horizon)
        low = np.array([MIN_POSITION, -MAX_SPEED], dtype=np.float64)
        high = np.array([MAX_POSITION, MAX_SPEED], dtype=np.float64)
        self.observation_space = spaces.Box(low, high, dtype=np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = {} if options is None else options
        unknown = set(options) - {"state"}
        if unknown:
            raise ValueError(
                f"MountainCarEnv.reset understands only the option 'state'; got {sorted(unknown)}"
            )
        if "state" in options:
            state = np.asarray(options["state"], dtype=np.float64)
            if state.shape != (STATE_SIZE,):
                raise ValueError(f"options['state'] must be (position, velocity); got shape {state.shape}")
            states = self._episode.reset(states=state[None, :])
        else:
            states = self._episode.reset(self.np_random)
        return states[0], {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        acceleration = np.asarray(action, dtype=np.float64)
        if acceleration.size != 1:
            raise ValueError(
                f"the action is one acceleration (-1 or +1), shape (1,); got shape {acceleration.shape}"
            )
        states, rewards, terminated, truncated = self._episode.step(acceleration.reshape(1))
        return states[0], float(rewards[0]), bool(terminated[0]), bool(truncated[0]), {}


# ---------------------------------------------------------------------------------------------------------
# The study preset: the paper's logistic policy (8 parameters) and linear models (eq. 18).

POLICY_SCALE = (1.2, MAX_SPEED)
"""Observation scaling of the policy: the largest |position| and the largest speed, so both scaled state
components lie in [-1, 1] and every feature below in [-1, 1] too."""
POLICY_FEATURES = ["1", "s[0]", "s[1]", "s[0]*s[1]", "s[0]*s[0]", "s[1]*s[1]", "|s[0]|", "|s[1]|"]
POLICY_GAIN = 20.0
TRANSITION_FEATURES = ["1", "s[1]", "a[0]", "s[0]*s[0]", "cos(s[0])", "cos(s[0])*cos(s[0])", "s[0]*sin(s[0])"]
MODEL_ROLLOUTS = 10


def preset(name: str = "mountain_car", algorithm: str = "mboa", seed: int = 0, **overrides):
    """The mountain-car StudySpec."""
    from client.schema import StudySpec

    spec = {
        "name": name,
        "algorithm": algorithm,
        "seed": seed,
        "description": "Mountain car, the paper's variant (section 4.4)",
        "policy": {
            "family": "logistic",
            "observation_size": STATE_SIZE,
            "observation_scale": list(POLICY_SCALE),
            "features": list(POLICY_FEATURES),
            "gain": POLICY_GAIN,
            "action_values": [list(ACCELERATIONS)],
        },
        "model": {
            "transition_features": list(TRANSITION_FEATURES),
            "reward_features": ["1"],
            "termination": [{"feature": "s[0]", "above": GOAL_POSITION, "reward": STEP_REWARD + GOAL_REWARD}],
            "horizon": HORIZON,
            "horizon_reward": 0.0,
            "rollouts": MODEL_ROLLOUTS,
        },
    }
    spec.update(overrides)
    return StudySpec.model_validate(spec)

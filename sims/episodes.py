"""What every task's simulator shares: a batch of independent episodes stepped at once, and its Env.

A task defines its physics once, vectorized over the batch, as a subclass of :class:`EpisodeBatch`
(``_advance``: the next states, the step's rewards and which episodes the step ends), and its Gymnasium
``Env`` as a subclass of :class:`BatchEnv`, a batch of one. The bookkeeping lives here only: episodes end
independently; an episode that has ended stays ended, its state frozen, its reward 0 and its flags kept,
so summing the rewards of ``horizon`` steps gives every episode's return; reaching the horizon without a
termination is a truncation and earns the task's ``horizon_reward``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import numpy as np


def check_states(states: np.ndarray, size: int, names: str, name: str = "states") -> np.ndarray:
    """``states`` as a (B, size) float64 array, or a ValueError naming what the columns hold."""
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != size:
        raise ValueError(
            f"{name} must have shape (batch, {size}) holding {names}; "
            f"got shape {states.shape}. For a single state use states[None, :]."
        )
    return states


def check_actions(actions: np.ndarray, batch: int, size: int, what: str, name: str = "actions") -> np.ndarray:
    """``actions`` as finite float64, shape (B,) when ``size`` is 1 (from (B,) or (B, 1)), else (B, size)."""
    actions = np.asarray(actions, dtype=np.float64)
    if size == 1:
        if actions.shape == (batch, 1):
            actions = actions[:, 0]
        if actions.shape != (batch,):
            raise ValueError(
                f"{name} must have shape ({batch},) or ({batch}, 1), {what}; got {actions.shape}"
            )
    elif actions.shape != (batch, size):
        raise ValueError(f"{name} must have shape ({batch}, {size}), {what}; got {actions.shape}")
    if not np.all(np.isfinite(actions)):
        raise ValueError(f"{name} must be finite numbers ({what}); got {actions}")
    return actions


class EpisodeBatch:
    """A batch of independent episodes of one task.

    Subclasses set ``state_size``, ``default_horizon`` and ``horizon_reward`` and implement
    ``initial_states(rng, batch)``, ``_check_actions(actions)`` and ``_advance(states, actions)``.
    """

    state_size: ClassVar[int]
    default_horizon: ClassVar[int]
    horizon_reward: ClassVar[float] = 0.0
    state_names: ClassVar[str] = "the state"

    def __init__(self, batch: int, horizon: int | None = None) -> None:
        horizon = self.default_horizon if horizon is None else horizon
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

    # -- what a task provides --------------------------------------------------------------------------
    @staticmethod
    def initial_states(rng: np.random.Generator, batch: int) -> np.ndarray:
        raise NotImplementedError

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _advance(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(next states, rewards of the step, terminated by the step) for every episode of the batch."""
        raise NotImplementedError

    # -- the shared bookkeeping ------------------------------------------------------------------------
    def check_states(self, states: np.ndarray, name: str = "states") -> np.ndarray:
        return check_states(states, self.state_size, self.state_names, name)

    @property
    def states(self) -> np.ndarray:
        """(B, S) current states (a copy); frozen for episodes that have ended."""
        if self._states is None:
            raise RuntimeError(f"{type(self).__name__} has no state yet: call reset(rng) first.")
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
        """Start a new episode in every slot of the batch and return the (B, S) start states.

        Parameters
        ----------
        rng : numpy.random.Generator
            Draws the start states with ``initial_states``; not used when ``states`` is given.
        states : (B, S) array, optional
            Start the episodes from these states instead (e.g. to replay a trajectory).
        """
        if states is None:
            if rng is None:
                raise ValueError("reset needs an rng (np.random.default_rng(seed)) or explicit start states")
            start = self.initial_states(rng, self.batch)
        else:
            start = self.check_states(states).copy()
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
        """One step of every episode; returns (next_states, rewards, terminated, truncated).

        ``rewards`` are 0 for episodes that had already ended; ``terminated`` and ``truncated`` say whether
        the episode has ended that way, on this step or before. A termination on the horizon step counts
        as a termination, not a truncation.
        """
        if self._states is None:
            raise RuntimeError(f"{type(self).__name__}.step called before reset: call reset(rng) first.")
        actions = self._check_actions(actions)
        running = ~(self._terminated | self._truncated)
        proposed, rewards, terminates = self._advance(self._states, actions)
        self._elapsed_steps += 1
        reaches_horizon = ~terminates & (self._elapsed_steps >= self.horizon)
        if self.horizon_reward:
            rewards = rewards + np.where(reaches_horizon, self.horizon_reward, 0.0)
        rewards = np.where(running, rewards, 0.0)
        self._states = np.where(running[:, None], proposed, self._states)
        self._terminated = self._terminated | (running & terminates)
        self._truncated = self._truncated | (running & reaches_horizon)
        return self._states.copy(), rewards, self._terminated.copy(), self._truncated.copy()


class BatchEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """A task's :class:`EpisodeBatch` of one episode with Gymnasium's ``Env`` API.

    Subclasses set ``batch_class``, ``action_size``, ``start_option`` (the name of the ``reset`` option that
    gives the start) and the spaces. The Env truncates at its horizon by itself; do not wrap it in
    ``TimeLimit``. Stepping after the episode has ended returns the frozen state, reward 0 and the flags.
    """

    metadata: ClassVar[dict] = {"render_modes": [], "render_fps": 50}
    batch_class: ClassVar[type[EpisodeBatch]]
    action_size: ClassVar[int] = 1
    start_option: ClassVar[str] = "state"
    action_description: ClassVar[str] = "one value per action dimension"

    def __init__(self, horizon: int | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None:
            raise ValueError(
                f"{type(self).__name__} has no rendering; render_mode must be None, got {render_mode!r}"
            )
        self.render_mode = render_mode
        self._episode = self.batch_class(batch=1, horizon=horizon)

    def _start_states(self, value: Any) -> np.ndarray:
        """The (1, S) start state for ``options[start_option]``."""
        state = np.asarray(value, dtype=np.float64)
        if state.shape != (self._episode.state_size,):
            raise ValueError(
                f"options[{self.start_option!r}] must be {self._episode.state_names}; got shape {state.shape}"
            )
        return state[None, :]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = {} if options is None else options
        unknown = set(options) - {self.start_option}
        if unknown:
            raise ValueError(
                f"{type(self).__name__}.reset understands only the option {self.start_option!r}; got {sorted(unknown)}"
            )
        if self.start_option in options:
            states = self._episode.reset(states=self._start_states(options[self.start_option]))
        else:
            states = self._episode.reset(self.np_random)
        return states[0], {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64)
        if action.size != self.action_size:
            raise ValueError(
                f"the action is {self.action_description}, shape ({self.action_size},); got shape {action.shape}"
            )
        states, rewards, terminated, truncated = self._episode.step(action.reshape(1, self.action_size))
        return states[0], float(rewards[0]), bool(terminated[0]), bool(truncated[0]), {}

"""Any Gymnasium environment as a rollout worker: ``GymAdapter(env, spec)`` for the worker loop.

The adapter checks once that the environment fits the study (a Box observation of the policy's
observation size; a Box action of the policy's action size whose bounds hold the policy's action bounds,
or a Discrete action driven by a logistic policy whose two action values are valid actions), then passes
observations and actions through: observations flattened to float64, a Box action in the space's dtype and
clipped to its bounds, a Discrete action as the integer the policy chose. ``applied_action`` is that action as
the environment gets it, and the worker stores it (``run_episode``): the trajectory holds the applied
action, so the learned model is fitted on what the environment did. The check needs no server:
``mboa worker --gym`` makes the adapter before it creates the study, so a mismatch creates nothing. Gymnasium's
``terminated`` and ``truncated`` flags are kept apart: an episode cut by a ``TimeLimit`` is stored as
not terminated, so the learned models never mistake the time limit for a termination rule.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mboa.client.schema import StudySpec


class SpecMismatch(ValueError):
    """The environment's spaces do not fit the study's policy."""


class GymAdapter:
    """A ``gymnasium.Env`` wrapped for ``mboa.client.worker.run_episode``.

    Parameters
    ----------
    env
        The environment (e.g. ``gymnasium.make("CartPole-v1")``).
    spec
        The study it will serve; its policy must fit the environment's spaces.
    """

    def __init__(self, env: Any, spec: StudySpec):
        from gymnasium import spaces

        self.env, self.spec = env, spec
        policy = spec.policy
        observation_space, action_space = env.observation_space, env.action_space
        if not isinstance(observation_space, spaces.Box):
            raise SpecMismatch(f"the observation space must be a Box, got {observation_space}")
        if int(np.prod(observation_space.shape)) != policy.observation_size:
            raise SpecMismatch(
                f"the environment observes {int(np.prod(observation_space.shape))} values; "
                f"policy.observation_size is {policy.observation_size}"
            )
        if isinstance(action_space, spaces.Discrete):
            if policy.family != "logistic" or policy.action_size != 1:
                raise SpecMismatch(
                    "a Discrete action space needs a logistic policy with one action dimension "
                    "(action_values [[low, high]] naming two of its actions)"
                )
            valid = set(range(int(action_space.start), int(action_space.start + action_space.n)))
            chosen = {float(v) for v in policy.action_values[0]}
            if not chosen <= {float(v) for v in valid}:
                raise SpecMismatch(f"policy.action_values {sorted(chosen)} must be actions of {action_space}")
            self._discrete = True
        elif isinstance(action_space, spaces.Box):
            if int(np.prod(action_space.shape)) != policy.action_size:
                raise SpecMismatch(
                    f"the environment takes {int(np.prod(action_space.shape))} action values; "
                    f"the policy produces {policy.action_size}"
                )
            self._discrete = False
            self._action_shape, self._action_dtype = action_space.shape, action_space.dtype
            self._action_low = np.asarray(action_space.low, dtype=float).ravel()
            self._action_high = np.asarray(action_space.high, dtype=float).ravel()
            _check_action_bounds(policy, self._action_low, self._action_high, self._action_dtype)
        else:
            raise SpecMismatch(f"the action space must be a Box or Discrete, got {action_space}")

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        observation, info = self.env.reset(seed=seed, options=options)
        return np.asarray(observation, dtype=float).ravel(), info

    def _env_action(self, action: np.ndarray) -> Any:
        action = np.asarray(action, dtype=float).ravel()
        if self._discrete:
            return int(round(action[0]))
        cast = action.reshape(self._action_shape).astype(self._action_dtype)
        low = self._action_low.reshape(self._action_shape).astype(self._action_dtype)
        high = self._action_high.reshape(self._action_shape).astype(self._action_dtype)
        return np.minimum(np.maximum(cast, low), high)

    def applied_action(self, action: np.ndarray) -> np.ndarray:
        """The action as the environment gets it from ``step(action)``, as float64 (what the worker stores):
        for a Box, cast to the space's dtype and clipped to its bounds; for Discrete, the integer."""
        return np.asarray(self._env_action(action), dtype=float).ravel()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        observation, reward, terminated, truncated, info = self.env.step(self._env_action(action))
        return (
            np.asarray(observation, dtype=float).ravel(),
            float(reward),
            bool(terminated),
            bool(truncated),
            info,
        )

    def close(self) -> None:
        self.env.close()


def _check_action_bounds(policy, env_low: np.ndarray, env_high: np.ndarray, dtype) -> None:
    """SpecMismatch unless every action the policy may take is an action of the environment's Box.

    A linear-Gaussian policy acts in [action_low, action_high] (eq. 19's clip); a logistic one takes its two
    action values. Each must lie in the Box's [low, high] once cast to the Box's dtype (a float32 Box holds
    0.07 as 0.0700000003). Narrower bounds than the environment's are the spec's choice and are accepted.
    """
    if policy.family == "linear_gaussian":
        low, high = np.asarray(policy.action_low, dtype=float), np.asarray(policy.action_high, dtype=float)
        names = ("policy.action_low", "policy.action_high")
    else:
        values = np.asarray(policy.action_values, dtype=float)
        low, high = values.min(axis=1), values.max(axis=1)
        names = ("policy.action_values (lowest)", "policy.action_values (highest)")
    cast = np.float32 if np.dtype(dtype) == np.float32 else float
    for k in range(len(low)):
        box = f"[{_number(env_low[k])}, {_number(env_high[k])}]"
        if cast(low[k]) < cast(env_low[k]):
            raise SpecMismatch(
                f"{names[0]}[{k}] = {_number(low[k])} is below the environment's action bounds {box}: "
                "the environment would not apply such an action; set the spec's bounds inside the "
                "environment's"
            )
        if cast(high[k]) > cast(env_high[k]):
            raise SpecMismatch(
                f"{names[1]}[{k}] = {_number(high[k])} is above the environment's action bounds {box}: "
                "the environment would not apply such an action; set the spec's bounds inside the "
                "environment's"
            )


def _number(value: float) -> str:
    return f"{float(value):.9g}"


PENDULUM_ANGLE_ID = "mboa/PendulumAngle-v1"
"""Pendulum-v1 observing (theta, theta_dot) instead of (cos theta, sin theta, theta_dot): the id
``make_gym_env`` (and so ``mboa worker --gym``) takes for ``pendulum_angle_observation(make("Pendulum-v1"))``."""


def pendulum_angle_observation(env: Any) -> Any:
    """A Pendulum-v1 environment that observes ``(angle_normalize(theta), theta_dot)``, float64.

    The values are read from the environment's own state (``env.unwrapped.state``) and normalized by
    Gymnasium's ``angle_normalize``, so the angle is exactly the one Pendulum's reward is computed on, in
    [-pi, pi), and the speed exactly its (clipped) theta_dot; the dynamics, rewards and time limit are
    Pendulum's, unchanged. Declare the angle periodic (period 2 pi) and the speed bounded by 8 in the spec.
    """
    from gymnasium import spaces
    from gymnasium.envs.classic_control.pendulum import angle_normalize
    from gymnasium.wrappers import TransformObservation

    pendulum = env.unwrapped
    high = np.array([np.pi, float(pendulum.max_speed)])

    def observe(_observation: Any) -> np.ndarray:
        theta, theta_dot = pendulum.state
        return np.array([angle_normalize(theta), theta_dot], dtype=np.float64)

    return TransformObservation(env, observe, spaces.Box(-high, high, dtype=np.float64))


def make_gym_env(env_id: str, spec: StudySpec, **kwargs) -> GymAdapter:
    """``gymnasium.make(env_id, **kwargs)`` wrapped for the study; ``PENDULUM_ANGLE_ID``
    (``mboa/PendulumAngle-v1``) is Pendulum-v1 with ``pendulum_angle_observation``."""
    import gymnasium

    if env_id == PENDULUM_ANGLE_ID:
        return GymAdapter(pendulum_angle_observation(gymnasium.make("Pendulum-v1", **kwargs)), spec)
    return GymAdapter(gymnasium.make(env_id, **kwargs), spec)

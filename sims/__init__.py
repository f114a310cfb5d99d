"""The paper's benchmark tasks as vectorized numpy simulators, each with a Gymnasium Env and a study preset.

Each task module defines ``<Task>Batch`` (the one simulator, a batch of episodes), ``<Task>Env`` (the same
simulator with the Gymnasium ``Env`` API, a batch of one) and ``preset(name, algorithm, seed, **overrides)``
(its StudySpec: policy family and linear model features). Importing the package registers the four Envs
with Gymnasium as ``mboa/CartPole-v0``, ``mboa/MountainCar-v0``, ``mboa/Arm3Link-v0`` and ``mboa/Acrobot-v0``
(``mboa.sims.registration``).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

# task name -> (module, Env class name)
TASKS = {
    "cartpole": ("mboa.sims.cartpole", "CartPoleEnv"),
    "mountain_car": ("mboa.sims.mountain_car", "MountainCarEnv"),
    "arm": ("mboa.sims.arm", "ArmEnv"),
    "acrobot": ("mboa.sims.acrobot", "AcrobotEnv"),
}


@dataclass(frozen=True)
class Task:
    """A benchmark task: how to make its Env and its StudySpec preset."""

    name: str
    make_env: Any
    preset: Any


def tasks() -> list[str]:
    return sorted(TASKS)


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(tasks())}")
    module_name, env_name = TASKS[name]
    module = importlib.import_module(module_name)
    return Task(name, getattr(module, env_name), module.preset)


# The tasks as Gymnasium ids (gymnasium.make("mboa/CartPole-v0"), ...): registered on import, since
# Gymnasium 1.x loads no plugins (sims/registration.py).
from mboa.sims.registration import GYM_IDS as GYM_IDS  # noqa: E402
from mboa.sims.registration import register_envs  # noqa: E402

register_envs()

"""The paper's benchmark tasks as vectorized numpy simulators, each with a Gymnasium Env and a study preset."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Task:
    """A benchmark task: how to make its Env and its StudySpec preset."""

    name: str
    make_env: Any
    preset: Any


def tasks() -> dict[str, Task]:
    from sims import cartpole

    return {"cartpole": Task("cartpole", cartpole.CartPoleEnv, cartpole.preset)}


def get_task(name: str) -> Task:
    known = tasks()
    if name not in known:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(sorted(known))}")
    return known[name]

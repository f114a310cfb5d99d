"""JSON tells to arrays, and stored trajectories to JSON: the work the HTTP transport hands to its worker
processes (``mboa.service.http.JsonWorkers``) when a body is long.

A module of its own, importing only the wire contract, so that a worker process starts light (about half
the memory and a third of the time of importing the HTTP transport).
"""

from __future__ import annotations

import numpy as np
import pydantic_core
from pydantic import ValidationError

from mboa.client.schema import TellRequest


def validation_problems(error: ValidationError) -> list[dict]:
    """pydantic's errors without the input, and with their context as text (so they pickle)."""
    problems = error.errors(include_input=False, include_url=False)
    for problem in problems:
        if "ctx" in problem:
            problem["ctx"] = {key: str(value) for key, value in problem["ctx"].items()}
    return problems


def parse_json_tell(body: bytes) -> tuple[tuple | None, list[dict] | None]:
    """In a parser process: ((return, secret, (states, actions, rewards) or None, terminated), None) for a
    valid JSON tell, (None, problems) for an invalid one. The arrays are float64 and fully validated."""
    try:
        told = TellRequest.model_validate_json(body)
    except ValidationError as error:
        return None, validation_problems(error)
    trajectory = told.trajectory
    if trajectory is None:
        return (told.return_, told.secret, None, None), None
    return (told.return_, told.secret, trajectory.arrays(), trajectory.terminated), None


def trajectory_json(states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminated: bool) -> bytes:
    """A stored trajectory as the JSON of :class:`Trajectory` (in a JSON worker process, when it is long)."""
    document = {
        "states": states.tolist(),
        "actions": actions.tolist(),
        "rewards": rewards.tolist(),
        "terminated": bool(terminated),
    }
    return pydantic_core.to_json(document)  # about 3 times as fast as json.dumps

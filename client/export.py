"""A study's trials and trajectories as files numpy and pandas read directly (``mboa study export``).

``export_study(study, "pole.npz")`` writes three files (``FILE`` without ``.npz`` gets it added):

``pole.npz`` (``data = np.load("pole.npz")``; plain arrays, no pickles), one row per trial, ordered by id:
    ``trial_id`` (int64), ``state`` (str: running, complete, failed, abandoned), ``worker_id`` (str, "" if
    none), ``return`` (float64, nan unless complete), ``length`` (int64 steps, -1 if none), ``terminated``
    (int8: 1, 0, or -1 if unknown), ``beta``, ``model_mean``, ``predicted_mean``, ``predicted_sd``,
    ``ask_seconds`` (float64, nan where the ask computed none), ``created_at``, ``completed_at`` (Unix
    seconds, nan if not completed), ``requeued_from`` (int64, -1 if none), ``source`` (str), and ``theta``
    (float64, shape (n_trials, n_params)).
    The trajectories, concatenated in the same trial order: ``states`` (n_states, observation_size),
    ``actions`` (n_steps, action_size), ``rewards`` (n_steps,), with ``state_offsets`` and
    ``step_offsets`` (int64, n_trials + 1 each): trial row k's states are
    ``states[state_offsets[k]:state_offsets[k + 1]]`` (its steps + 1: the first observation and every
    one reached), its actions and rewards ``actions[step_offsets[k]:step_offsets[k + 1]]`` and likewise.
    A trial without a stored trajectory (not complete, or told without one) has empty ranges.
    And ``study`` (str), ``spec_json`` (str: the StudySpec as JSON) and ``format`` (str,
    ``mboa-study-export/1``), as 0-d arrays: ``str(data["spec_json"])``.
``pole.trials.csv`` (``pandas.read_csv``): the per-trial columns above, then ``theta_0`` ... ``theta_{d-1}``;
    a missing value is an empty cell.
``pole.steps.csv``: one row per step of every stored trajectory: ``trial_id``, ``step`` (0, 1, ...),
    ``state_0`` ..., ``action_0`` ..., ``reward``, ``next_state_0`` ...

Each file is written to a temporary name beside it and renamed, so a failed export leaves no partial file.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from mboa.client.schema import StudySpec, Trajectory, Trial
from mboa.client.study import ServiceError

FORMAT = "mboa-study-export/1"
FLOAT_COLUMNS = ("beta", "model_mean", "predicted_mean", "predicted_sd", "ask_seconds", "created_at")
TRIAL_COLUMNS = (
    "trial_id",
    "state",
    "worker_id",
    "return",
    "length",
    "terminated",
    "beta",
    "model_mean",
    "predicted_mean",
    "predicted_sd",
    "ask_seconds",
    "created_at",
    "completed_at",
    "requeued_from",
    "source",
)


def export_paths(out: str | os.PathLike) -> tuple[Path, Path, Path]:
    """The .npz, trials CSV and steps CSV that ``export_study`` writes for ``out``."""
    out = Path(out)
    stem = out.with_suffix("") if out.suffix == ".npz" else out
    return (
        stem.with_name(stem.name + ".npz"),
        stem.with_name(stem.name + ".trials.csv"),
        stem.with_name(stem.name + ".steps.csv"),
    )


def _float(value: float | None) -> float:
    return np.nan if value is None else float(value)


def study_arrays(
    spec: StudySpec, trials: list[Trial], trajectories: dict[int, Trajectory]
) -> dict[str, np.ndarray]:
    """The arrays of the .npz (module docstring) for ``trials`` and the ``trajectories`` of some of them."""
    trials = sorted(trials, key=lambda t: t.id)
    n_params = spec.policy.n_params
    observation_size, action_size = spec.policy.observation_size, spec.policy.action_size
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT),
        "study": np.array(spec.name),
        "spec_json": np.array(spec.model_dump_json()),
        "trial_id": np.array([t.id for t in trials], dtype=np.int64),
        "state": np.array([t.state for t in trials], dtype=str),
        "worker_id": np.array([t.worker_id or "" for t in trials], dtype=str),
        "return": np.array([_float(t.return_) for t in trials], dtype=float),
        "length": np.array([-1 if t.length is None else t.length for t in trials], dtype=np.int64),
        "terminated": np.array(
            [-1 if t.terminated is None else int(t.terminated) for t in trials], dtype=np.int8
        ),
        "completed_at": np.array([_float(t.completed_at) for t in trials], dtype=float),
        "requeued_from": np.array(
            [-1 if t.requeued_from is None else t.requeued_from for t in trials], dtype=np.int64
        ),
        "source": np.array([t.source or "" for t in trials], dtype=str),
        "theta": np.array([t.theta for t in trials], dtype=float).reshape(len(trials), n_params),
    }
    for column in FLOAT_COLUMNS:
        arrays[column] = np.array([_float(getattr(t, column)) for t in trials], dtype=float)
    states, actions, rewards = [], [], []
    state_offsets, step_offsets = [0], [0]
    for trial in trials:
        trajectory = trajectories.get(trial.id)
        if trajectory is not None:
            s = np.asarray(trajectory.states, dtype=float).reshape(-1, observation_size)
            r = np.asarray(trajectory.rewards, dtype=float)
            a = np.asarray(trajectory.actions, dtype=float).reshape(len(r), action_size)
            states.append(s)
            actions.append(a)
            rewards.append(r)
            state_offsets.append(state_offsets[-1] + len(s))
            step_offsets.append(step_offsets[-1] + len(r))
        else:
            state_offsets.append(state_offsets[-1])
            step_offsets.append(step_offsets[-1])
    arrays["states"] = np.concatenate(states) if states else np.zeros((0, observation_size))
    arrays["actions"] = np.concatenate(actions) if actions else np.zeros((0, action_size))
    arrays["rewards"] = np.concatenate(rewards) if rewards else np.zeros(0)
    arrays["state_offsets"] = np.array(state_offsets, dtype=np.int64)
    arrays["step_offsets"] = np.array(step_offsets, dtype=np.int64)
    return arrays


def _cell(value: Any) -> str:
    """A CSV cell: empty for a missing value (nan, -1 of an integer column is written by the caller)."""
    if isinstance(value, float | np.floating):
        return "" if np.isnan(value) else repr(float(value))
    return str(value)


def _trial_rows(arrays: dict[str, np.ndarray]) -> tuple[list[str], list[list[str]]]:
    n_params = arrays["theta"].shape[1]
    header = [*TRIAL_COLUMNS, *(f"theta_{j}" for j in range(n_params))]
    missing_if_negative = {"length", "terminated", "requeued_from"}
    rows = []
    for k in range(len(arrays["trial_id"])):
        row = []
        for column in TRIAL_COLUMNS:
            value = arrays[column][k]
            if column in missing_if_negative and value < 0:
                row.append("")
            else:
                row.append(_cell(value.item() if hasattr(value, "item") else value))
        row += [_cell(float(v)) for v in arrays["theta"][k]]
        rows.append(row)
    return header, rows


def _step_rows(arrays: dict[str, np.ndarray]) -> tuple[list[str], list[list[str]]]:
    states, actions, rewards = arrays["states"], arrays["actions"], arrays["rewards"]
    header = ["trial_id", "step"]
    header += [f"state_{j}" for j in range(states.shape[1])]
    header += [f"action_{j}" for j in range(actions.shape[1])]
    header += ["reward", *(f"next_state_{j}" for j in range(states.shape[1]))]
    rows = []
    state_offsets, step_offsets = arrays["state_offsets"], arrays["step_offsets"]
    for k, trial_id in enumerate(arrays["trial_id"]):
        first_state = int(state_offsets[k])
        for step, t in enumerate(range(int(step_offsets[k]), int(step_offsets[k + 1]))):
            s, s_next = states[first_state + step], states[first_state + step + 1]
            rows.append(
                [str(int(trial_id)), str(step)]
                + [repr(float(v)) for v in s]
                + [repr(float(v)) for v in actions[t]]
                + [repr(float(rewards[t]))]
                + [repr(float(v)) for v in s_next]
            )
    return header, rows


def _write_atomically(path: Path, write) -> None:
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "wb") as file:
            write(file)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    def write(file) -> None:
        import io

        text = io.TextIOWrapper(file, encoding="utf-8", newline="")
        writer = csv.writer(text)
        writer.writerow(header)
        writer.writerows(rows)
        text.flush()
        text.detach()

    _write_atomically(path, write)


def write_export(arrays: dict[str, np.ndarray], out: str | os.PathLike) -> tuple[Path, Path, Path]:
    """Write ``arrays`` (``study_arrays``) as the three files of ``export_paths(out)``; returns them."""
    npz, trials_csv, steps_csv = export_paths(out)
    _write_atomically(npz, lambda file: np.savez_compressed(file, **arrays))
    _write_csv(trials_csv, *_trial_rows(arrays))
    _write_csv(steps_csv, *_step_rows(arrays))
    return npz, trials_csv, steps_csv


def export_study(study, out: str | os.PathLike) -> tuple[Path, Path, Path]:
    """Read every trial of ``study`` (a client Study) and the trajectory of each complete one, and write
    the files of the module docstring; returns their paths (.npz, trials CSV, steps CSV)."""
    trials = study.trials()
    trajectories: dict[int, Trajectory] = {}
    for trial in trials:
        if trial.state != "complete":
            continue
        try:
            trajectories[trial.id] = study.trajectory(trial.id)
        except ServiceError as error:
            if error.status != 404:  # 404: told without a trajectory
                raise
    return write_export(study_arrays(study.spec, trials, trajectories), out)


def read_spec(data: Any) -> dict:
    """The StudySpec of a loaded export (``np.load(path)``) as a dict."""
    return json.loads(str(data["spec_json"]))

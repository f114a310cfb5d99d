"""The polish's start from the incumbent and its distance from completed thetas: BOA's regret and the tasks.

An ablation of two constants of ``service/optimizer/mboa.py``: ``POLISH_FROM_INCUMBENT`` (the local polish
of the acquisition also starts from the completed theta of the highest posterior mean, eq. 12, besides
DIRECT's best points) and ``POLISH_AVOID_DISTANCE`` (no polished point that near a completed theta is
proposed). Each setting is set in the process that runs the study, before it starts, and every other
constant stays at its default.

- Regret: this project's BOA at its StudySpec defaults on the test functions of ``bench/peers.py`` (Branin,
  Hartmann-6, Levy-8; the same wrapper and seeds as its regret part), simple regret per trial.
- Tasks: MBOA and BOA on the four tasks (``bench/demo.run_in_process``, as peers' tasks part), the best
  return so far per episode, the incumbent start off against on (the default), paired by seed.

Studies run in ``--jobs`` spawned processes with one BLAS thread each; the results do not depend on timing.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from mboa.bench import peers
from mboa.bench.results import write_result

#: The settings compared: a label and the constants it sets (the rest at their defaults).
SETTINGS = {
    "DIRECT's points only": {"POLISH_FROM_INCUMBENT": False},
    "+ incumbent, distance 0": {"POLISH_FROM_INCUMBENT": True, "POLISH_AVOID_DISTANCE": 0.0},
    "+ incumbent, distance 1e-4": {"POLISH_FROM_INCUMBENT": True, "POLISH_AVOID_DISTANCE": 1e-4},
    "+ incumbent, distance 1e-3 (default)": {},
}
#: The two settings the tasks compare: off, then the default.
TASK_SETTINGS = ("DIRECT's points only", "+ incumbent, distance 1e-3 (default)")


def apply(setting: str) -> None:
    """Set the optimizer's constants to ``setting``'s, the others back to their defaults."""
    from mboa.service.optimizer import mboa as optimizer_module

    for name, value in {**DEFAULTS, **SETTINGS[setting]}.items():
        setattr(optimizer_module, name, value)


def _defaults() -> dict:
    from mboa.service.optimizer import mboa as optimizer_module

    names = {name for values in SETTINGS.values() for name in values}
    return {name: getattr(optimizer_module, name) for name in sorted(names)}


DEFAULTS = _defaults()


def _regret_job(job: tuple) -> list[float]:
    setting, name, seed, count = job
    apply(setting)
    return peers.run_regret_one("boa", peers.PROBLEMS[name], seed, count, "se")


def _task_job(job: tuple) -> list[float]:
    setting, task, method, seed, episodes = job
    apply(setting)
    return peers._task_job((task, method, seed, episodes))


def task_label(method: str, setting: str) -> str:
    return f"{method}, {'incumbent' if SETTINGS[setting] == {} else 'no incumbent'}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", default="regret,tasks", help="regret, tasks, or both separated by a comma")
    parser.add_argument("--functions", default=",".join(peers.PROBLEMS))
    parser.add_argument("--seeds", type=int, default=20, help="regret: seeds 0..N-1")
    parser.add_argument("--tasks", default="cartpole,mountain_car,acrobot,arm")
    parser.add_argument("--task-seeds", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    parts = set(args.part.split(","))
    started, load = time.perf_counter(), peers.load()

    def log(message: str) -> None:
        print(f"[{time.perf_counter() - started:7.0f} s, load {peers.load()}] {message}", file=sys.stderr)

    sections = []
    if "regret" in parts:
        problems = [peers.PROBLEMS[name] for name in args.functions.split(",")]
        seeds = list(range(args.seeds))
        jobs = {
            (p.name, setting, seed): (setting, p.name, seed, p.trials)
            for p in sorted(problems, key=lambda p: -p.trials * p.dim)
            for setting in SETTINGS
            for seed in seeds
        }
        results = peers.run_jobs(_regret_job, jobs, args.jobs, log, "polish: regret")
        sections += [
            f"BOA (StudySpec defaults, `se` kernel, zero mean), simple regret per trial, seeds 0-{seeds[-1]}; "
            "the rows are the polish settings (the method column):",
            peers.regret_tables(results, problems, list(SETTINGS), seeds),
        ]
    if "tasks" in parts:
        tasks, seeds = args.tasks.split(","), list(range(args.task_seeds))
        jobs = {
            (task, task_label(method, setting), seed): (setting, task, method, seed, args.episodes)
            for task in tasks
            for method in ("mboa", "boa")
            for setting in TASK_SETTINGS
            for seed in seeds
        }
        results = peers.run_jobs(_task_job, jobs, args.jobs, log, "polish: tasks")
        labels = [task_label(m, s) for m in ("mboa", "boa") for s in TASK_SETTINGS]
        pairs = [(task_label(m, TASK_SETTINGS[1]), task_label(m, TASK_SETTINGS[0])) for m in ("mboa", "boa")]
        sections += [
            f"MBOA and BOA on the tasks' presets in-process, {args.episodes} episodes, seeds 0-{seeds[-1]}:",
            peers.task_tables(results, tasks, labels, seeds, dict.fromkeys(tasks, args.episodes)),
            peers.paired_table(results, tasks, pairs, seeds, "incumbent minus no incumbent", ("on", "off")),
        ]
    context = (
        f"Machine: {os.cpu_count()} cores, shared; load average (1/5/15 min) {load} at the start and "
        f"{peers.load()} at the end; wall time {time.perf_counter() - started:.0f} s; {args.jobs} process(es), "
        f"one BLAS thread each. Versions: {peers.versions()}. Code: {peers.git_state()}."
    )
    text = "\n\n".join([context, *sections])
    print(text)
    if args.write:
        write_result(
            args.write,
            "The polish's start from the incumbent: BOA's regret and the tasks",
            "mboa.bench.polish_incumbent",
            argv,
            text,
        )
    return 0


if __name__ == "__main__":
    with peers.limit_threads():
        sys.exit(main())

"""The paper's section 4 reproduced: every method on the four tasks, many seeds, figures and tables.

``mboa bench paper --task cartpole,arm --methods mboa,boa,qlearning,dynaq,olpomdp,lspi --seeds 30
--episodes 50 --out DIR`` runs

- MBOA and BOA (``--seeds`` seeds, ``--episodes`` episodes each): the first ``--server-seeds`` seeds through
  a real server (``mboa serve`` on a temporary SQLite file) and one ``mboa worker`` process over HTTP, the
  rest in-process with the optimizer and the same task directly. The in-process run draws its episodes
  from the generator the worker would have (``client.worker.episode_rng``), so for a seed both give the
  same returns (tests/test_paper.py checks it): the in-process seeds stand for the service.
- ``mboa-behaviour`` and ``boa-behaviour``: MBOA and BOA exactly so (the same presets, seeds, episode
  generators and server/in-process split), except that the study's spec has ``gp: {"kernel": "behaviour"}``,
  the behaviour-based kernel of Wilson, Fern & Tadepalli (JMLR 2014; service/optimizer/behaviour_kernel.py):
  policies compared by the divergence of their trajectory distributions, estimated from the stored
  trajectories by importance sampling. Through the server the study is created with that spec, and the
  kernel recorded (the CSV's ``kernel``) is the one of the spec the server reports for the created study.
- DYNA-Q (``--seeds`` seeds, ``--episodes`` episodes) and LSPI (``--seeds`` seeds, ``--model-free-episodes``),
- Q-learning and OLPOMDP (``--model-free-seeds`` seeds, ``--model-free-episodes`` episodes),

the baselines from :mod:`mboa.bench.baselines` with their tuned parameters, seeds in chunks stepped
together. ``--model-free-episodes paper`` (the default) is as many episodes as the paper's text says the
model-free methods needed (cart-pole "at least 250 additional episodes", the arm "1000 episodes"):
``PAPER_EPISODES``.

Besides the paper's four tasks there is ``pendulum``: Gymnasium's Pendulum-v1 observing the angle
(``mboa/PendulumAngle-v1``, ``mboa.client.gym.make_gym_env``) with the spec docs/specs/pendulum-v1.json,
except that its ``policy.noise_std`` is ``PENDULUM_NOISE_STD`` = 0.2 (10% of the torque bound 2) instead of
0: the behaviour kernel needs a stochastic policy, and every method on the task gets the same spec (the se
kernel's too), so that the kernels are compared on one policy family. Only the Bayesian methods run it (the
baselines have no pendulum task: the command refuses them there). Its server seeds run ``mboa worker --gym
mboa/PendulumAngle-v1 --spec FILE`` against the study created from the same spec. Its returns depend on the
start state as much as on the policy.

It writes into ``DIR``:

- ``runs/TASK/METHOD-E/…csv``: each unit of work (one seed of a Bayesian method, one chunk of a baseline's
  seeds) as it finishes; a rerun skips the units already there, so an interrupted run resumes.
- ``TASK.csv``: every episode's return (and for the Bayesian methods its length, beta and ask seconds, and
  whether it ran through the server): method, seed, episode, return, length, beta, ask_seconds, via; then,
  for the Bayesian methods, what the ask that chose the episode's theta knew (``GP_COLUMNS``): its source
  (initial, acquisition), the study's kernel, the fitted hyperparameters in return units (signal and noise
  variance, the se length scales separated by spaces, the behaviour kernel's alpha ``behaviour_scale`` and
  divergence unit D0, through the server read from the server's own record of the ask), and, in-process
  only, the fitted kernel's correlations k(a, b) / sf2 between the completed trials' policies (10th
  percentile, median, 90th percentile over the pairs) and for a behaviour kernel the median over the
  completed policies of the effective sample size 1 / sum w^2 of their importance weights over the stored
  trajectories (1: a policy's estimate rests on one trajectory) and of the weight of the policy's own
  trajectory.
- ``TASK.png``: the mean return per episode of each method with its 95% confidence band (Student t over
  seeds), the first ``--episodes`` episodes on the left and all on the right, in the manner of Fig. 1-4.
- ``TASK_beta.png``: MBOA's beta per episode (median and quartiles over seeds), for each kernel run.
- ``TASK.md``: the table per method: episodes until the best-so-far return first reaches the 95% mark
  (median over seeds, and how many seeds reached it), the mean return at episodes 5, 10, 25 and 50, and the
  final mean return. The 95% mark is 95% of the way from the lowest to the highest mean return any method
  had at any episode (95% of the best mean return itself when the lowest is 0; the returns of mountain car,
  acrobot and the arm are negative, where "95% of the best" has no meaning). Then, for each behaviour method
  run with its se counterpart, the paired difference (behaviour minus se) of the mean return over the first
  ``--episodes`` episodes (per seed, then the mean over the seeds both ran, with its 95% Student-t interval)
  and the episodes where their 95% bands lie apart; and a table of the Bayesian methods' GP: kernel, the
  median seconds of an acquisition ask, the median fitted alpha, and how often the fitted kernel was nearly
  constant (the 10th percentile of the correlations above 0.99) or nearly white (their 90th percentile below
  0.01), and the importance weights' median effective sample size.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BEHAVIOUR = "-behaviour"  # the suffix of a method run with gp.kernel "behaviour"
BAYESIAN = ("mboa", "boa", "mboa-behaviour", "boa-behaviour")
BASELINES = ("qlearning", "dynaq", "olpomdp", "lspi")
METHODS = BAYESIAN + BASELINES
DEFAULT_METHODS = ("mboa", "boa", *BASELINES)  # --methods without the behaviour kernel's runs
# (behaviour method, its se counterpart): the pairs the table compares seed by seed.
KERNEL_PAIRS = (("boa-behaviour", "boa"), ("mboa-behaviour", "mboa"))
# The methods run for --model-free-seeds seeds (the paper averaged Q-learning and OLPOMDP over 300 runs, "to
# control for the erratic behavior of these algorithms"); the others for --seeds.
MANY_SEED_METHODS = ("qlearning", "olpomdp")
# The methods run for --model-free-episodes episodes; the others (MBOA, BOA, DYNA-Q) for --episodes.
MODEL_FREE = ("qlearning", "olpomdp", "lspi")
# Episodes of the model-free methods, from the paper's text: cart-pole, "Q-Learning and OLPOMDP do not find
# comparable policies until after at least 250 additional episodes"; the arm, "the other model-free
# alternatives require 1000 episodes before converging"; mountain car and acrobot give no count.
PAPER_EPISODES = {"cartpole": 300, "arm": 1000, "mountain_car": 300, "acrobot": 300}
# Seeds a baseline steps together in one unit of work (its runs share one random generator): a result of
# the seed list, fixed here so that a rerun of a unit gives the same returns.
CHUNK = {"qlearning": 50, "olpomdp": 50, "dynaq": 10, "lspi": 30}
TABLE_EPISODES = (5, 10, 25, 50)
# Tasks where a longer episode is a better one (cart-pole: balancing for the whole horizon), whose table says
# when each method first ran an episode of the longest length.
LASTING = ("cartpole",)
# Tasks with a goal, and the return above which an episode reached it: every step not at the goal costs 1, so
# an episode that never reaches it returns minus its horizon, and one that does returns more (the goal's +100
# on a shorter episode). Their tables say how many seeds reached the goal and how often.
GOAL_ABOVE = {"mountain_car": -400.0, "acrobot": -500.0}
MARK = 0.95
# Gymnasium's Pendulum-v1 observing the angle, with docs/specs/pendulum-v1.json and a stochastic policy: the
# Bayesian methods only (the baselines have no such task).
PENDULUM = "pendulum"
PENDULUM_SPEC = Path(__file__).resolve().parent.parent / "docs" / "specs" / "pendulum-v1.json"
PENDULUM_NOISE_STD = 0.2  # N m: 10% of the torque bound 2; the spec's 0 is refused by a behaviour kernel
COLUMNS = ("method", "seed", "episode", "return", "length", "beta", "ask_seconds", "via")
# What the ask of each episode of a Bayesian method knew (see the module docstring).
GP_COLUMNS = (
    "source",
    "kernel",
    "signal_variance",
    "noise_variance",
    "length_scales",
    "behaviour_scale",
    "divergence_unit",
    "corr_p10",
    "corr_median",
    "corr_p90",
    "ess_median",
    "own_weight",
)
CSV_COLUMNS = COLUMNS + GP_COLUMNS
# A fitted kernel is "nearly constant" when the 10th percentile of its correlations between the completed
# policies is above NEARLY_ONE, "nearly white" when their 90th percentile is below NEARLY_ZERO.
NEARLY_ONE, NEARLY_ZERO = 0.99, 0.01


def algorithm_of(method: str) -> str:
    """The study's algorithm of a Bayesian method: mboa or boa."""
    return method.removesuffix(BEHAVIOUR)


def kernel_of(method: str) -> str:
    """The study's gp.kernel of a Bayesian method."""
    return "behaviour" if method.endswith(BEHAVIOUR) else "se"


def harness_tasks() -> list[str]:
    """The tasks of this command: the paper's four (mboa.sims) and pendulum."""
    from mboa.sims import tasks

    return sorted([*tasks(), PENDULUM])


@dataclass(frozen=True)
class Unit:
    """One piece of work: a method on a task for some seeds (one seed for a Bayesian method)."""

    task: str
    method: str
    seeds: tuple[int, ...]
    episodes: int
    via: str  # "server", "in-process" (the Bayesian methods) or "batch" (the baselines)

    def path(self, out: str) -> str:
        name = f"seed-{self.seeds[0]}" if len(self.seeds) == 1 else f"seeds-{self.seeds[0]}-{self.seeds[-1]}"
        return os.path.join(
            out, "runs", self.task, f"{self.method}-{self.episodes}", f"{name}-{self.via}.csv"
        )

    @property
    def cost(self) -> float:
        """A rough ordering key: the costliest units start first."""
        weight = {"mboa": 20.0, "mboa-behaviour": 25.0, "dynaq": 5.0, "boa-behaviour": 5.0, "lspi": 3.0}
        weight = {**weight, "boa": 2.0}.get(self.method, 0.05)
        return weight * len(self.seeds) * self.episodes


def plan(
    tasks: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    episodes: int,
    model_free_seeds: Sequence[int],
    model_free_episodes: int | None,
    server_seeds: int,
) -> list[Unit]:
    """The units of a run; ``model_free_episodes`` None means PAPER_EPISODES."""
    units = []
    for task in tasks:
        for method in methods:
            method_seeds = list(model_free_seeds if method in MANY_SEED_METHODS else seeds)
            n = episodes
            if method in MODEL_FREE:
                n = PAPER_EPISODES[task] if model_free_episodes is None else model_free_episodes
            if method in BAYESIAN:
                for i, seed in enumerate(method_seeds):
                    units.append(
                        Unit(task, method, (seed,), n, "server" if i < server_seeds else "in-process")
                    )
            else:
                size = CHUNK[method]
                for first in range(0, len(method_seeds), size):
                    units.append(Unit(task, method, tuple(method_seeds[first : first + size]), n, "batch"))
    return units


def study_spec(task: str, method: str, seed: int, episodes: int):
    """The StudySpec of one seed of a Bayesian method: the task's preset (for pendulum docs/specs/pendulum-v1.json
    with ``policy.noise_std`` = PENDULUM_NOISE_STD) named ``TASK-METHOD-SEED``, at most ``episodes`` trials,
    one random initial theta (as Algorithms 1 and 2 of the paper start; BOA's StudySpec default is 10), and
    for a behaviour method ``gp: {"kernel": "behaviour"}``; the rest at the algorithm's defaults."""
    from mboa.client.schema import StudySpec
    from mboa.sims import get_task

    overrides: dict = {"max_trials": episodes, "initial_design": {"n_random": 1}}
    if kernel_of(method) != "se":
        overrides["gp"] = {"kernel": kernel_of(method)}
    name, algorithm = f"{task}-{method}-{seed}", algorithm_of(method)
    if task == PENDULUM:
        data = json.loads(PENDULUM_SPEC.read_text())
        data["policy"]["noise_std"] = PENDULUM_NOISE_STD
        data.update(name=name, algorithm=algorithm, seed=seed, **overrides)
        return StudySpec.model_validate(data)
    return get_task(task).preset(name=name, algorithm=algorithm, seed=seed, **overrides)


def make_env(task: str, spec):
    """The environment of ``task`` for the study ``spec``: the task's Env, or for pendulum
    ``make_gym_env(PENDULUM_ANGLE_ID, spec)``, as the worker makes them."""
    if task == PENDULUM:
        from mboa.client.gym import PENDULUM_ANGLE_ID, make_gym_env

        return make_gym_env(PENDULUM_ANGLE_ID, spec)
    from mboa.sims import get_task

    return get_task(task).make_env()


def run_bayesian(task: str, method: str, seed: int, episodes: int, via: str) -> list[dict]:
    """One seed of a Bayesian method: rows of CSV_COLUMNS, in the order the episodes completed."""
    if method not in BAYESIAN:
        raise ValueError(f"{method!r} is not one of {BAYESIAN}")
    if via == "server":
        return run_served(task, method, seed, episodes)
    return run_in_process(task, method, seed, episodes)


def _row(
    method: str, seed: int, episode: int, via: str, kernel: str, ret, length, beta, seconds, info
) -> dict:
    return {
        "method": method,
        "seed": seed,
        "episode": episode,
        "return": ret,
        "length": length,
        "beta": beta,
        "ask_seconds": seconds,
        "via": via,
        "kernel": kernel,
        **hyperparameter_cells(info),
    }


def hyperparameter_cells(info: dict) -> dict:
    """The CSV cells of an ask's info: its source and reported hyperparameters (Optimizer.ask's
    ``AskInfo.hyperparameters``, as the server stores them)."""
    hp = info.get("hyperparameters") or {}
    lengths = hp.get("length_scales") or []
    return {
        "source": info.get("source"),
        "signal_variance": hp.get("signal_variance"),
        "noise_variance": hp.get("noise_variance"),
        "length_scales": " ".join(f"{v:.6g}" for v in lengths) if lengths else None,
        "behaviour_scale": hp.get("behaviour_scale"),
        "divergence_unit": hp.get("divergence_unit"),
    }


def kernel_diagnostics(data) -> dict:
    """What the fitted kernel of a data version (``Optimizer.data_version()``) says about the completed
    policies: the 10th percentile, median and 90th percentile of the correlations k(a, b) / sf2 over their
    pairs, and for a behaviour kernel the median effective sample size 1 / sum w^2 of each policy's
    importance weights over the stored trajectories and the median weight of its own trajectory."""
    X = np.asarray(data.X, dtype=float)
    n = len(X)
    if n < 2:
        return {}
    hp = data.fit.hyperparameters
    exponent = np.zeros((n, n))
    cells: dict = {}
    if data.behaviour is not None:
        own = data.behaviour.generating
        D = data.behaviour.divergence(own, own) / data.behaviour.unit
        exponent -= hp.behaviour_scale * D
        weights = (
            own.weights
        )  # row i: policy i's self-normalized weights over the trajectories (k ran theta_k)
        cells["ess_median"] = float(np.median(1.0 / np.sum(weights**2, axis=1)))
        cells["own_weight"] = float(np.median(np.diag(weights)))
    if hp.length_scales is not None:
        lengths = np.atleast_1d(np.asarray(hp.length_scales, dtype=float))
        exponent -= 0.5 * np.sum((X[:, None, :] - X[None, :, :]) ** 2 / lengths**2, axis=-1)
    correlations = np.exp(exponent)[~np.eye(n, dtype=bool)]
    p10, median, p90 = np.percentile(correlations, [10, 50, 90])
    cells.update(corr_p10=float(p10), corr_median=float(median), corr_p90=float(p90))
    return cells


def run_in_process(task: str, method: str, seed: int, episodes: int) -> list[dict]:
    """The study run sequentially in this process (Optimizer.ask, one episode, Optimizer.tell), the episodes
    drawn from the generator of the server path's one worker (``episode_rng(worker_seed(seed, 0),
    worker_id(0))``), as ``mboa.bench.demo.run_in_process`` does for the tasks' presets."""
    from mboa.bench.demo import worker_id, worker_seed
    from mboa.client.policies import Policy
    from mboa.client.worker import episode_rng, run_episode
    from mboa.service.optimizer import Optimizer

    spec = study_spec(task, method, seed, episodes)
    optimizer = Optimizer(spec)
    policy = Policy(spec.policy)
    env = make_env(task, spec)
    rng = episode_rng(worker_seed(seed, 0), worker_id(0))
    horizon = spec.model.horizon if spec.model else None
    rows = []
    try:
        for k in range(episodes):
            suggestion = optimizer.ask()
            info = suggestion.info
            # The data version the ask used (kept by the optimizer until the next tell: nothing is refitted).
            extra = kernel_diagnostics(optimizer.data_version()) if info.source == "acquisition" else {}
            ret, trajectory = run_episode(env, policy, suggestion.theta, rng, horizon)
            optimizer.tell(suggestion.key, ret, trajectory)
            reported = {"source": info.source, "hyperparameters": info.hyperparameters}
            row = _row(
                method,
                seed,
                k + 1,
                "in-process",
                spec.gp.kernel,
                float(ret),
                len(trajectory.rewards),
                info.beta,
                info.seconds,
                reported,
            )
            rows.append({**row, **extra})
    finally:
        close = getattr(env, "close", None)
        if close is not None:
            close()
    return rows


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tail(path: str, lines: int = 20) -> str:
    try:
        return "\n".join(Path(path).read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def stored_asks(db: str, study: str) -> dict[int, dict]:
    """The server's own record of each trial's ask (its stored info: source, hyperparameters), by trial id,
    read from the harness's temporary SQLite store; empty when it cannot be read."""
    try:
        with closing(sqlite3.connect(db, timeout=30)) as connection:
            query = "SELECT id, info_json FROM trials WHERE study = ?"
            return {int(i): json.loads(text) for i, text in connection.execute(query, (study,))}
    except (sqlite3.Error, ValueError):
        return {}


def run_served(task: str, method: str, seed: int, episodes: int) -> list[dict]:
    """One seed through a real server: ``mboa serve`` on a temporary SQLite file, the study created over HTTP
    from ``study_spec``, one ``mboa worker`` process (``--task TASK``, or for pendulum ``--gym
    mboa/PendulumAngle-v1 --spec`` the same spec) with ``mboa.bench.demo``'s worker id and seed, as
    ``mboa.bench.demo.run_with_workers`` runs the tasks' presets. The kernel recorded is the one in the spec
    the server reports for the study."""
    from mboa.bench.demo import start_server, worker_id, worker_seed
    from mboa.client.gym import PENDULUM_ANGLE_ID
    from mboa.client.http import Client

    spec = study_spec(task, method, seed, episodes)
    with tempfile.TemporaryDirectory(prefix="mboa-paper-") as tmp:
        port = _free_port()
        url = f"http://127.0.0.1:{port}"
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        db, server_log, worker_log = (os.path.join(tmp, f) for f in ("mboa.db", "server.log", "worker.log"))
        server = start_server(
            f"sqlite:///{db}", port, ["--no-zenoh"], server_log, "the server did not start", env
        )
        worker = None
        try:
            with Client(url) as client:
                study = client.create_study(spec)
                kernel = study.spec.gp.kernel  # the created study's, as the server reports it
                if task == PENDULUM:
                    spec_path = os.path.join(tmp, "spec.json")
                    Path(spec_path).write_text(spec.model_dump_json(by_alias=True))
                    source = ["--gym", PENDULUM_ANGLE_ID, "--spec", spec_path]
                else:
                    source = ["--task", task]
                command = [
                    sys.executable,
                    "-m",
                    "mboa",
                    "worker",
                    *source,
                    "--study",
                    spec.name,
                    "--http",
                    url,
                ]
                command += ["--worker-id", worker_id(0), "--seed", str(worker_seed(seed, 0)), "--quiet"]
                command += ["--no-progress", "--spool", os.path.join(tmp, "spool")]
                with open(worker_log, "w") as log:
                    worker = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=log, env=env)
                while True:
                    complete = study.trials("complete")
                    if len(complete) >= episodes:
                        break
                    if worker.poll() is not None and len(study.trials("complete")) < episodes:
                        raise RuntimeError(
                            f"the worker exited ({worker.returncode}) after {len(complete)} of {episodes} "
                            f"episodes: {_tail(worker_log)}"
                        )
                    time.sleep(0.2)
                worker.wait(timeout=120)
            asks = stored_asks(db, spec.name)
        except BaseException as error:
            if not isinstance(error, KeyboardInterrupt):
                error.add_note(f"server log: {_tail(server_log)}")
            raise
        finally:
            if worker is not None and worker.poll() is None:
                worker.terminate()
                worker.wait(timeout=30)
            server.terminate()
            server.wait(timeout=30)
    complete = sorted(complete, key=lambda t: (t.completed_at, t.id))
    return [
        _row(
            method,
            seed,
            k + 1,
            "server",
            kernel,
            trial.return_,
            trial.length,
            trial.beta,
            trial.ask_seconds,
            asks.get(trial.id, {"source": trial.source}),
        )
        for k, trial in enumerate(complete)
    ]


def run_baseline(task: str, method: str, seeds: Sequence[int], episodes: int) -> list[dict]:
    """A chunk of a baseline's seeds stepped together: rows of COLUMNS."""
    from mboa.bench.baselines.tune import method_module

    returns = method_module(method).run(task, list(seeds), episodes)
    return [
        {"method": method, "seed": seed, "episode": k + 1, "return": float(returns[i, k]), "via": "batch"}
        for i, seed in enumerate(seeds)
        for k in range(episodes)
    ]


def run_unit(unit: Unit, out: str) -> str:
    """Run ``unit`` and write its CSV (atomically: a killed run leaves no partial file). Returns the path."""
    if unit.method in BAYESIAN:
        rows = run_bayesian(unit.task, unit.method, unit.seeds[0], unit.episodes, unit.via)
    else:
        rows = run_baseline(unit.task, unit.method, unit.seeds, unit.episodes)
    path = unit.path(out)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_rows(path + ".tmp", rows)
    os.replace(path + ".tmp", path)
    return path


def write_rows(path: str, rows: Sequence[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, CSV_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({c: "" if row.get(c) is None else row[c] for c in CSV_COLUMNS})


def read_rows(path: str) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# -- the results of one task -----------------------------------------------------------------------------
@dataclass
class Curves:
    """Per method: the (seeds, episodes) returns, and for the Bayesian methods the lengths and betas."""

    returns: dict[str, np.ndarray]
    lengths: dict[str, np.ndarray]
    betas: dict[str, np.ndarray]
    seeds: dict[str, list[int]]
    via_server: dict[str, int]

    @classmethod
    def from_rows(cls, rows: Sequence[dict]) -> Curves:
        returns, lengths, betas, seeds, via_server = {}, {}, {}, {}, {}
        methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
        for method in methods:
            mine = [r for r in rows if r["method"] == method]
            method_seeds = sorted({int(r["seed"]) for r in mine})
            episodes = max(int(r["episode"]) for r in mine)
            index = {s: i for i, s in enumerate(method_seeds)}
            shape = (len(method_seeds), episodes)
            ret, length, beta = np.full(shape, np.nan), np.full(shape, np.nan), np.full(shape, np.nan)
            for r in mine:
                i, k = index[int(r["seed"])], int(r["episode"]) - 1
                ret[i, k] = float(r["return"])
                if r.get("length") not in (None, ""):
                    length[i, k] = float(r["length"])
                if r.get("beta") not in (None, ""):
                    beta[i, k] = float(r["beta"])
            returns[method], lengths[method], betas[method] = ret, length, beta
            seeds[method] = method_seeds
            via_server[method] = len({int(r["seed"]) for r in mine if r.get("via") == "server"})
        return cls(returns, lengths, betas, seeds, via_server)

    def mark(self) -> float:
        """95% of the way from the lowest to the highest mean return any method had at any episode."""
        means = [np.nanmean(r, axis=0) for r in self.returns.values()]
        low = min(float(np.min(m)) for m in means)
        high = max(float(np.max(m)) for m in means)
        return low + MARK * (high - low)


def confidence_band(returns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean, half width of the 95% confidence interval of the mean) per episode, Student t over seeds."""
    from scipy.stats import t

    n = returns.shape[0]
    mean = returns.mean(axis=0)
    if n < 2:
        return mean, np.zeros_like(mean)
    return mean, t.ppf(0.975, n - 1) * returns.std(axis=0, ddof=1) / np.sqrt(n)


def episodes_to_mark(returns: np.ndarray, mark: float) -> np.ndarray:
    """Per seed, the first episode (1-based) whose best-so-far return reaches ``mark``; inf where none does."""
    reached = np.maximum.accumulate(returns, axis=1) >= mark
    return np.where(reached.any(axis=1), reached.argmax(axis=1) + 1.0, np.inf)


def first_full_episode(lengths: np.ndarray) -> np.ndarray:
    """Per seed, the first episode (1-based) as long as the longest episode of any seed (the horizon on
    cart-pole); inf where none is."""
    full = lengths >= np.nanmax(lengths)
    return np.where(full.any(axis=1), full.argmax(axis=1) + 1.0, np.inf)


def _median_text(values: np.ndarray) -> str:
    median = float(np.median(values))
    reached = int(np.isfinite(values).sum())
    return f"{'never' if not np.isfinite(median) else f'{median:g}'} ({reached}/{len(values)})"


def bands_apart(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The episodes (1-based, over the episodes both ran) where the 95% band of ``a``'s mean return lies wholly
    below ``b``'s, and where it lies wholly above."""
    n = min(a.shape[1], b.shape[1])
    (mean_a, half_a), (mean_b, half_b) = confidence_band(a[:, :n]), confidence_band(b[:, :n])
    episodes = np.arange(1, n + 1)
    return episodes[mean_a + half_a < mean_b - half_b], episodes[mean_a - half_a > mean_b + half_b]


def _episodes_text(episodes: np.ndarray) -> str:
    if not len(episodes):
        return "none"
    return f"{len(episodes)} ({', '.join(map(str, episodes[:12]))}{', ...' if len(episodes) > 12 else ''})"


@dataclass(frozen=True)
class Paired:
    """The paired difference a - b of the per-seed mean return over the first ``episodes`` episodes, over
    the ``n`` seeds both ran: its mean and 95% Student-t interval, and in how many seeds a was higher."""

    mean: float
    low: float
    high: float
    n: int
    higher: int
    episodes: int

    def text(self) -> str:
        return (
            f"{self.mean:+.1f} [95% CI {self.low:+.1f}, {self.high:+.1f}], higher in {self.higher} of {self.n} "
            "seeds"
        )


def paired_difference(curves: Curves, a: str, b: str, episodes: int | None = None) -> Paired:
    """For every seed both ``a`` and ``b`` ran (same seed numbers: the same episode generator, the same
    initial design), the mean return over its first ``episodes`` episodes (default: all both ran) of ``a``
    minus that of ``b``; then the mean over those seeds with its 95% Student-t interval."""
    from scipy.stats import t

    common = sorted(set(curves.seeds[a]) & set(curves.seeds[b]))
    ra, rb = curves.returns[a], curves.returns[b]
    n_episodes = min(ra.shape[1], rb.shape[1], episodes or ra.shape[1])
    rows_a = [curves.seeds[a].index(seed) for seed in common]
    rows_b = [curves.seeds[b].index(seed) for seed in common]
    diff = ra[rows_a, :n_episodes].mean(axis=1) - rb[rows_b, :n_episodes].mean(axis=1)
    mean, n = float(np.mean(diff)), len(diff)
    half = float(t.ppf(0.975, n - 1) * np.std(diff, ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    return Paired(mean, mean - half, mean + half, n, int(np.sum(diff > 0)), n_episodes)


def _goal_text(returns: np.ndarray, above: float) -> str:
    reached = returns > above
    return f"{int(reached.any(axis=1).sum())}/{returns.shape[0]} ({reached.mean():.0%})"


def table(task: str, curves: Curves, episodes: int | None = None) -> str:
    """The markdown table of one task (see the module docstring); ``episodes``: the first episodes the
    kernels' paired comparison averages over (default: all)."""
    mark = curves.mark()
    header = (
        "| method | seeds (through the server) | episodes | episodes to the 95% mark: median (seeds that reached it) | "
        + " | ".join(f"mean return at {k}" for k in TABLE_EPISODES)
        + " | final mean return (95% CI) | first episode of the longest length: median (seeds) | median beta |"
    )
    if task not in LASTING:
        header = header.replace(" first episode of the longest length: median (seeds) |", "")
    if task in GOAL_ABOVE:
        goal = " seeds that reached the goal (share of all episodes) |"
        header = header.replace(" median beta |", goal + " median beta |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for method, returns in curves.returns.items():
        mean, half = confidence_band(returns)
        at = [f"{mean[k - 1]:.1f}" if k <= len(mean) else "-" for k in TABLE_EPISODES]
        lengths = curves.lengths[method]
        full = _median_text(first_full_episode(lengths)) if np.isfinite(lengths).all() else "-"
        betas = curves.betas[method]
        beta = f"{np.nanmedian(betas):.2f}" if np.isfinite(betas).any() else "-"
        cells = [
            method,
            f"{len(curves.seeds[method])} ({curves.via_server[method]})",
            f"{returns.shape[1]}",
            _median_text(episodes_to_mark(returns, mark)),
            *at,
            f"{mean[-1]:.1f} (+-{half[-1]:.1f})",
            *([full] if task in LASTING else []),
            *([_goal_text(returns, GOAL_ABOVE[task])] if task in GOAL_ABOVE else []),
            beta,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    if "mboa" in curves.returns and "boa" in curves.returns:
        worse, better = bands_apart(curves.returns["mboa"], curves.returns["boa"])
        lines.append(
            f"Episodes where MBOA's 95% band lies wholly below BOA's: {_episodes_text(worse)}; wholly above: "
            f"{_episodes_text(better)}."
        )
        lines.append("")
    for behaviour, se in KERNEL_PAIRS:
        if behaviour in curves.returns and se in curves.returns:
            paired = paired_difference(curves, behaviour, se, episodes)
            worse, better = bands_apart(curves.returns[behaviour], curves.returns[se])
            lines.append(
                f"{behaviour} minus {se}, the mean return over episodes 1-{paired.episodes} paired by seed: "
                f"{paired.text()}. Episodes where {behaviour}'s 95% band lies wholly below {se}'s: "
                f"{_episodes_text(worse)}; wholly above: {_episodes_text(better)}."
            )
            lines.append("")
    lines.append(
        f"The 95% mark of {task}: {mark:.1f} (95% of the way from the lowest to the highest mean return of any "
        "method at any episode)."
    )
    return "\n".join(lines)


def _cells(rows: Sequence[dict], column: str) -> np.ndarray:
    return np.array([float(r[column]) for r in rows if r.get(column) not in (None, "")], dtype=float)


def gp_table(rows: Sequence[dict]) -> str:
    """The Bayesian methods' GP, from the CSV's GP_COLUMNS: per method the kernel of its studies, the median
    seconds of its acquisition asks, the median fitted alpha (behaviour_scale) with its 10th-90th percentiles,
    the share of the in-process acquisition asks whose fitted kernel was nearly constant or nearly white over
    the completed policies, and the median effective sample size of the importance weights."""
    lines = [
        "| method | kernel | acquisition asks | median ask [s] | median alpha (10th-90th pct) | "
        f"nearly constant kernel (corr p10 > {NEARLY_ONE}) | nearly white kernel (corr p90 < {NEARLY_ZERO}) | "
        "median kernel correlation | median ESS of the importance weights (own trajectory's weight) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for method in BAYESIAN:
        mine = [r for r in rows if r["method"] == method]
        if not mine:
            continue
        kernels = sorted({r.get("kernel") or "?" for r in mine})
        acquisitions = [r for r in mine if r.get("source") == "acquisition"]
        asks = _cells(acquisitions, "ask_seconds")
        alpha = _cells(acquisitions, "behaviour_scale")
        p10, p90 = _cells(acquisitions, "corr_p10"), _cells(acquisitions, "corr_p90")
        median_corr, ess, own = (_cells(acquisitions, c) for c in ("corr_median", "ess_median", "own_weight"))
        alpha_text = "-"
        if alpha.size:
            low, high = np.percentile(alpha, [10, 90])
            alpha_text = f"{np.median(alpha):.3g} ({low:.3g}-{high:.3g})"
        cells = [
            method,
            ", ".join(kernels),
            f"{len(acquisitions)}",
            f"{np.median(asks):.3f}" if asks.size else "-",
            alpha_text,
            f"{int(np.sum(p10 > NEARLY_ONE))}/{p10.size}" if p10.size else "-",
            f"{int(np.sum(p90 < NEARLY_ZERO))}/{p90.size}" if p90.size else "-",
            f"{np.median(median_corr):.3f}" if median_corr.size else "-",
            f"{np.median(ess):.2f} ({np.median(own):.2f})" if ess.size else "-",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) if len(lines) > 2 else ""


# Colour and line style per method: the behaviour kernel's runs dashed.
STYLES = {
    "mboa": ("C0", "-"),
    "boa": ("C1", "-"),
    "qlearning": ("C2", "-"),
    "dynaq": ("C3", "-"),
    "olpomdp": ("C4", "-"),
    "lspi": ("C5", "-"),
    "mboa-behaviour": ("C9", "--"),
    "boa-behaviour": ("C6", "--"),
}


def figure(task: str, curves: Curves, episodes: int, path: str) -> None:
    """Fig. 1-4's manner: mean return per episode and its 95% band; the first ``episodes`` episodes on the
    left, every episode on the right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for method, returns in curves.returns.items():
        mean, half = confidence_band(returns)
        x = np.arange(1, len(mean) + 1)
        label = f"{method} ({returns.shape[0]} runs)"
        colour, style = STYLES.get(method, (None, "-"))
        for ax, last in zip(axes, (episodes, len(mean)), strict=True):
            ax.plot(x[:last], mean[:last], label=label, color=colour, linestyle=style)
            ax.fill_between(x[:last], (mean - half)[:last], (mean + half)[:last], alpha=0.2, color=colour)
    axes[0].set_title(f"{task}: the first {episodes} episodes")
    axes[1].set_title(f"{task}: every episode")
    for ax in axes:
        ax.set_xlabel("episode")
        ax.set_ylabel("return (mean over runs, 95% band)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def beta_figure(task: str, curves: Curves, path: str) -> bool:
    """MBOA's beta per episode: median and quartiles over seeds, for each kernel MBOA ran with. False when
    there is no MBOA run."""
    methods = [m for m in ("mboa", "mboa-behaviour") if m in curves.betas]
    if not methods:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for method in methods:
        betas = curves.betas[method]
        x = np.arange(1, betas.shape[1] + 1)
        keep = np.isfinite(betas).any(axis=0)
        if not keep.any():
            continue
        colour, style = STYLES[method]
        quartiles = np.nanpercentile(betas[:, keep], [25, 50, 75], axis=0)
        runs = f"{method}, {betas.shape[0]} runs"
        ax.plot(x[keep], quartiles[1], label=f"median ({runs})", color=colour, linestyle=style)
        ax.fill_between(x[keep], quartiles[0], quartiles[2], alpha=0.3, color=colour, label="quartiles")
    ax.set_xlabel("episode")
    ax.set_ylabel("beta (weight of the model's mean)")
    ax.set_title(f"{task}: MBOA's beta")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def summarize(task: str, units: Sequence[Unit], out: str, episodes: int) -> str:
    """Gather ``task``'s unit files into TASK.csv, TASK.png, TASK_beta.png and TASK.md; returns the table."""
    rows = [row for u in units if u.task == task for row in read_rows(u.path(out))]
    write_rows(os.path.join(out, f"{task}.csv"), rows)
    curves = Curves.from_rows(rows)
    figure(task, curves, episodes, os.path.join(out, f"{task}.png"))
    beta_figure(task, curves, os.path.join(out, f"{task}_beta.png"))
    text = table(task, curves, episodes)
    gp = gp_table(rows)
    if gp:
        text += (
            "\n\nThe Bayesian methods' GP (acquisition asks; the kernel correlations and weights in-process only):\n\n"
            + gp
        )
    with open(os.path.join(out, f"{task}.md"), "w") as f:
        f.write(f"# {task}\n\n![{task}]({task}.png)\n\n{text}\n")
    return text


# -- the command -----------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mboa.bench.baselines.tune import parse_seeds

    def seeds(text: str) -> list[int]:
        return list(range(int(text))) if text.isdigit() else parse_seeds(text)

    def episodes(text: str) -> int | None:
        return None if text == "paper" else int(text)

    parser.add_argument(
        "--task",
        default="cartpole,arm,mountain_car,acrobot",
        help="tasks, comma-separated, of cartpole, arm, mountain_car, acrobot and pendulum (the Bayesian methods "
        f"only; Pendulum-v1 with policy.noise_std {PENDULUM_NOISE_STD})",
    )
    parser.add_argument(
        "--methods",
        default=",".join(DEFAULT_METHODS),
        help=f"comma-separated, of {', '.join(METHODS)} (default {','.join(DEFAULT_METHODS)})",
    )
    parser.add_argument(
        "--seeds",
        type=seeds,
        default=list(range(30)),
        help="the Bayesian methods, DYNA-Q, LSPI: N (0..N-1) or 0-29",
    )
    parser.add_argument(
        "--episodes", type=int, default=50, help="episodes of the Bayesian methods and DYNA-Q"
    )
    parser.add_argument(
        "--model-free-seeds", type=seeds, default=list(range(300)), help="seeds of Q-learning and OLPOMDP"
    )
    parser.add_argument(
        "--model-free-episodes",
        type=episodes,
        default=None,
        metavar="N|paper",
        help="episodes of Q-learning, OLPOMDP and LSPI (default paper: "
        + ", ".join(f"{t} {n}" for t, n in PAPER_EPISODES.items())
        + ")",
    )
    parser.add_argument(
        "--server-seeds",
        type=int,
        default=5,
        help="how many of each Bayesian method's seeds run through a real server and worker (default 5)",
    )
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="processes running units")
    parser.add_argument("--out", required=True, help="output directory (resumed when it holds runs)")


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    task_names = [t for t in args.task.split(",") if t]
    methods = [m for m in args.methods.split(",") if m]
    known = harness_tasks()
    unknown = [t for t in task_names if t not in known] + [m for m in methods if m not in METHODS]
    if unknown or not task_names or not methods:
        print(
            f"mboa bench paper: unknown task or method {unknown}; tasks: {', '.join(known)}; methods: "
            f"{', '.join(METHODS)}",
            file=sys.stderr,
        )
        return 2
    baselines = [m for m in methods if m not in BAYESIAN]
    if PENDULUM in task_names and baselines:
        print(
            f"mboa bench paper: the baselines have no {PENDULUM} task ({', '.join(baselines)}); run {PENDULUM} "
            f"with the Bayesian methods only ({', '.join(BAYESIAN)})",
            file=sys.stderr,
        )
        return 2
    units = plan(
        task_names,
        methods,
        args.seeds,
        args.episodes,
        args.model_free_seeds,
        args.model_free_episodes,
        args.server_seeds,
    )
    todo = sorted((u for u in units if not os.path.exists(u.path(args.out))), key=lambda u: -u.cost)
    started = time.monotonic()
    # disable=None: no bar when stderr is not a terminal (CI, a log file)
    progress = tqdm(
        total=len(units), initial=len(units) - len(todo), unit="run", desc="mboa bench paper", disable=None
    )
    failures = []
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {pool.submit(run_unit, u, args.out): u for u in todo}
        for future in as_completed(futures):
            unit = futures[future]
            try:
                future.result()
            except Exception as error:  # one unit's failure is reported; the others still finish
                notes = "".join(f"\n  {note}" for note in getattr(error, "__notes__", []))
                failures.append(f"{unit.task} {unit.method} seeds {unit.seeds}: {error!r}{notes}")
            progress.set_postfix_str(f"{unit.task} {unit.method}")
            progress.update()
    progress.close()
    if failures:
        print(
            "mboa bench paper: these runs failed (rerun to retry them):", *failures, sep="\n", file=sys.stderr
        )
        return 1
    for task in task_names:
        print(f"\n## {task}\n\n{summarize(task, units, args.out, args.episodes)}")
    print(
        f"\nwall {time.monotonic() - started:.0f} s, {len(todo)} runs computed, {len(units) - len(todo)} resumed"
    )
    return 0


def marks_main(argv: list[str] | None = None) -> int:
    """``python -m mboa.bench.paper --csv DIR/TASK.csv --mark M [--mark M2] [--within 50]``: per method, the
    episodes until the best-so-far return first reaches each mark, over the first ``within`` episodes: the
    table's measure for marks other than its 95% one."""
    parser = argparse.ArgumentParser(description=marks_main.__doc__.splitlines()[0])
    parser.add_argument("--csv", required=True)
    parser.add_argument("--mark", type=float, action="append", required=True)
    parser.add_argument("--within", type=int, default=50)
    args = parser.parse_args(argv)
    curves = Curves.from_rows(read_rows(args.csv))
    lines = ["| mark | " + " | ".join(curves.returns) + " |", "|---|" + "---|" * len(curves.returns)]
    for mark in args.mark:
        cells = [_median_text(episodes_to_mark(r[:, : args.within], mark)) for r in curves.returns.values()]
        lines.append(f"| {mark:g} | " + " | ".join(cells) + " |")
    print(f"Episodes to the mark within the first {args.within}: median (seeds that reached it)\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(marks_main())

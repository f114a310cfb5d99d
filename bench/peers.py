"""This project's BOA (and MBOA) against two GP/EI peers: Optuna's ``GPSampler`` and scikit-optimize's
``Optimizer(base_estimator="GP", acq_func="EI")``.

Three parts, each selectable with ``--part``:

- ``latency``: the time from a told result to the next suggestion at n = 25, 50, 100, 200 and 400 told
  random points (the same points for every method), on Branin, Hartmann-6 and Levy-8. Each repetition is a
  fresh optimizer that holds n - 1 points (untimed), then is told the n-th and asked (timed): what a worker
  sees after its tell. This project's ``Optimizer.tell`` only stores, its ask fits the GP (no warm start
  from an earlier fit) and maximizes EI; Optuna's ``add_trial`` stores, and ``GPSampler.sample_relative``
  (GP fit and acquisition search) runs at the asked trial's first ``suggest_float`` (Optuna 5 computes
  ``Trial.relative_params`` lazily, a profile shows it), so ``study.ask()`` and the d ``suggest_float`` calls
  are timed; scikit-optimize's ``tell`` fits the GP and computes the next point, its ``ask`` hands it out.
  So every method is timed over tell + ask, cold. Optuna
  alone keeps a cache between asks (the kernel parameters of the previous fit start the next fit): the
  ``optuna-warm`` rows time the same ask with that cache filled by an untimed ask at n - 1 points (that
  trial is then failed, so it is not data), which is Optuna's steady state in a sequential study.
- ``regret``: simple regret (best value found so far minus the true minimum) per trial, 10 seeds (``--seeds``),
  60 trials, each method with its own default initial design, on the suite of ``bench/functions.py``: its
  development half (Branin, Hartmann-6, Levy-8, Styblinski-Tang-4, Rosenbrock-4), held-out half (Ackley-5
  on [-10, 30]^5, Michalewicz-5, Hartmann-3, Shekel-10, Dixon-Price-10) and transform half (Hartmann-6
  plus 3.32237, minus 10, times 100 and times 0.01, regrets in plain Hartmann-6's units), ``--half`` or
  ``--functions`` choosing. Per function: median and mean regret and the seeds above the function's
  threshold (the regret of the best of about 1000 random points) at trials 20, 40 and 60; per half a
  summary at trial 60 and the verdict, BOA against Optuna. ``--reuse DIR`` takes the runs already in
  DIR's per-trial CSVs (e.g. the peers', run once) and runs only the others.
- ``tasks``: MBOA on the cart-pole and mountain-car presets (in-process, as ``bench/task_returns.py``)
  against BOA and the peers treating the episode return as a black box of theta in [-1, 1]^d, with the
  same episode runner and the same episode random numbers per seed.

Test functions are minimized by the peers and their negation maximized by this project's BOA, whose search
box [-1, 1]^d is mapped affinely onto the function's domain. The peers search the function's own box.

The peers live in the ``bench`` extra (``pip install -e '.[bench]'``, PyTorch included); they are imported
inside the functions that use them, so the test functions here and ``--help`` need none of them.

    python -m mboa.bench.peers [--part latency|regret|tasks|all] [--seeds 10] [--write docs/results/peers.md]
    # the peers once, then this project's methods with the peers' runs reused:
    python -m mboa.bench.peers --part regret --methods optuna,skopt --seeds 20 --write peers_suite_peers.md
    python -m mboa.bench.peers --part regret --seeds 20 --reuse peers_suite_peers --write peers_suite.md
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # one BLAS/OpenMP thread for every method, before the peers load their libraries
    for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_variable] = "1"

import argparse  # noqa: E402
import csv  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

# The test functions live in bench/functions.py; their names stay importable from here (tests and other
# benchmarks import them from mboa.bench.peers).
from mboa.bench.functions import (  # noqa: E402, F401
    HALVES,
    LATENCY_FUNCTIONS,
    PROBLEMS,
    SUITE,
    Problem,
    branin,
    from_domain,
    hartmann6,
    levy,
    problems_of_half,
    to_domain,
)
from mboa.bench.results import print_above  # noqa: E402
from mboa.client.schema import ALGORITHM_DEFAULTS  # noqa: E402

SIZES = (25, 50, 100, 200, 400)
# boa-se: this project's BOA with the paper's se kernel, a supplementary row of the regret tables only;
# boa-constant (and mboa-constant on the tasks): gp.mean "constant", a constant prior mean fitted by eq. 15.
METHODS = ("boa", "boa-se", "optuna", "skopt")
LATENCY_METHODS = ("boa", "optuna", "optuna-warm", "skopt")
TASK_METHODS = ("mboa", "mboa-constant", "boa", "boa-constant", "optuna", "skopt")
CONSTANT = "-constant"  # the suffix of a method run with gp.mean "constant"
REGRET_AT = (20, 40, 60)
#: The size of BOA's default initial design, stated in the reports.
BOA_RANDOM_THETAS = ALGORITHM_DEFAULTS["boa"]["initial_design"][
    "n_random"
]  # the regret tables' trials; the summary and the verdict are at the last


NOTES = """## Setup

- Test functions (`bench/functions.py`, the definitions of the Virtual Library of Simulation Experiments,
  Surjanovic & Bingham), minimized by the peers on the function's own box; this project's BOA maximizes
  -f of the affine image of its theta in [-1, 1]^d. Latency: Branin on [-5, 10] x [0, 15] (minimum
  0.397887 at three points), Hartmann-6 on [0, 1]^6 (minimum -3.32237), and Levy-8 on [-10, 10]^8
  (minimum 0 at x = (1, ..., 1), 0.1 in each coordinate of [-1, 1]^8). Regret: the suite, in three halves.
  Development (what the defaults were tuned on): those three, Styblinski-Tang-4 on [-5, 5]^4 and
  Rosenbrock-4 on [-5, 10]^4. Held-out: Ackley-5 on the asymmetric box [-10, 30]^5 (so its minimizer, the
  origin, is not the box's center, where a DIRECT search starts), Michalewicz-5 (m = 10) on [0, pi]^5,
  Hartmann-3 on [0, 1]^3, Shekel-10 on [0, 10]^4 and Dixon-Price-10 on [-10, 10]^10. Transform:
  Hartmann-6 plus 3.32237, minus 10, times 100 and times 0.01, regrets divided by the scale, so a method
  whose search does not depend on the value's units gives plain Hartmann-6's rows there.
- This project's BOA: every StudySpec default for `algorithm: boa` (the `matern52_ard` kernel fitted under
  the gamma prior with 5 restarts below 50 trials, on the returns less their worst value over their spread,
  `gp.mean: worst`; log EI maximized by DIRECT with budget 400 and the default acquisition polish; the
  initial design of `ALGORITHM_DEFAULTS`, whose size the report's text states). Variants name what they
  change (`boa-se`, `-zero`, `-noprior`, ...: `VARIANTS`).
- Optuna: `GPSampler(seed=seed)` at its defaults (Matern-5/2 ARD kernel, log EI, 10 random startup trials,
  `deterministic_objective=False`), in-memory storage, `direction="minimize"`; greenlet installed, so its
  L-BFGS-B restarts run batched.
- scikit-optimize: `Optimizer(dims, base_estimator="GP", acq_func="EI", random_state=seed)`, its other
  defaults (Matern-5/2 ARD + white noise GP with 2 optimizer restarts, normalize_y; 10 random initial
  points; EI maximized by L-BFGS-B from the best 5 of 10 000 random points).
- One thread each: the BLAS variables, threadpoolctl's limit of 1 and `torch.set_num_threads(1)`; every
  process of the run likewise.
- The peers come from the `bench` extra, installed in a venv of their own:
  `python3.11 -m venv /work/peers-venv && /work/peers-venv/bin/pip install -e '.[bench]'` (PyTorch from
  the package registry with its CUDA libraries: the venv is about 5.8 GB)."""


def boa_spec(dim: int, seed: int, kernel: str | None = None, name: str = "peers", **gp):
    """This project's BOA study of a d-dimensional black box: every setting at the StudySpec default for
    BOA (client.schema.ALGORITHM_DEFAULTS: the matern52_ard kernel fitted under the gamma prior on the
    returns less their worst value over their spread, and its random initial design; log EI maximized by
    DIRECT with budget 400 and polished) but ``gp.kernel`` (when given) and the other ``gp`` fields given;
    the policy section only sets d (a linear policy on a d-dimensional observation, never run)."""
    from mboa.client.schema import StudySpec

    return StudySpec.model_validate(
        {
            "name": name,
            "algorithm": "boa",
            "seed": seed,
            "gp": gp if kernel is None else {"kernel": kernel, **gp},
            "policy": {
                "family": "linear_gaussian",
                "observation_size": dim,
                "features": [f"s[{i}]" for i in range(dim)],
                "action_low": [-1.0],
                "action_high": [1.0],
            },
        }
    )


# -- the methods: suggest(), told(x, y), preload(X, y); x in the box [lower, upper], y minimized ------------
class BoaMethod:
    """This project's ``Optimizer`` on [-1, 1]^d, maximizing -f of the mapped theta."""

    def __init__(self, lower, upper, seed: int, kernel: str | None = None, spec=None):
        from mboa.service.optimizer import Optimizer

        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.optimizer = Optimizer(spec if spec is not None else boa_spec(len(self.lower), seed, kernel))
        self._key: int | None = None

    def suggest(self) -> np.ndarray:
        suggestion = self.optimizer.ask()
        self._key, self.info = suggestion.key, suggestion.info
        return to_domain(suggestion.theta, self.lower, self.upper)

    def told(self, x, y: float) -> None:
        self.optimizer.tell(self._key, -float(y))

    def preload(self, X, y) -> None:
        for xi, yi in zip(X, y, strict=True):
            self.optimizer.observe(np.clip(from_domain(xi, self.lower, self.upper), -1, 1), -float(yi))


class _SquaredExponential:
    """Stands in for Optuna's ``Matern52Kernel`` (an autograd function of the scaled squared distance) in the
    diagnostic method ``optuna-se``: ``exp(-r2 / 2)``, eq. 17's profile, differentiated by PyTorch."""

    @staticmethod
    def apply(squared_distance):
        import torch

        return torch.exp(-0.5 * squared_distance)


class OptunaMethod:
    """Optuna's ``GPSampler(seed=seed)`` at its defaults (10 random startup trials), minimizing. With
    ``se_kernel`` (the method ``optuna-se``, a diagnostic, not a peer): the same sampler with its Matern 5/2
    kernel replaced by the squared exponential during each of its suggestions, which tells how much of a
    difference between BOA and Optuna the kernel makes."""

    def __init__(self, lower, upper, seed: int, se_kernel: bool = False):
        import optuna

        self.se_kernel = se_kernel

        self.optuna = optuna
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.distributions = {
            f"x{i}": optuna.distributions.FloatDistribution(float(lo), float(hi))
            for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=True))
        }
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.sampler = optuna.samplers.GPSampler(seed=seed)
        self.study = optuna.create_study(direction="minimize", sampler=self.sampler)
        self._trial = None

    def suggest(self) -> np.ndarray:
        from optuna._gp import gp as optuna_gp

        matern = optuna_gp.Matern52Kernel
        if self.se_kernel:
            optuna_gp.Matern52Kernel = _SquaredExponential
        try:
            self._trial = self.study.ask()  # the first suggest_float runs sample_relative: GP fit, EI search
            return np.array(
                [self._trial.suggest_float(k, d.low, d.high) for k, d in self.distributions.items()]
            )
        finally:
            optuna_gp.Matern52Kernel = matern

    def told(self, x, y: float) -> None:
        self.study.tell(self._trial, float(y))

    def fail_pending(self) -> None:
        self.study.tell(self._trial, state=self.optuna.trial.TrialState.FAIL)

    def preload(self, X, y) -> None:
        create = self.optuna.trial.create_trial
        self.study.add_trials(
            [
                create(
                    params={k: float(v) for k, v in zip(self.distributions, xi, strict=True)},
                    distributions=self.distributions,
                    value=float(yi),
                )
                for xi, yi in zip(X, y, strict=True)
            ]
        )


class SkoptMethod:
    """scikit-optimize's ``Optimizer(base_estimator="GP", acq_func="EI")`` at its other defaults (10 random
    initial points; the acquisition maximized by L-BFGS-B from the best of 10 000 random points)."""

    def __init__(self, lower, upper, seed: int):
        from skopt import Optimizer as SkOptimizer

        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        dims = [(float(lo), float(hi)) for lo, hi in zip(self.lower, self.upper, strict=True)]
        self.optimizer = SkOptimizer(dims, base_estimator="GP", acq_func="EI", random_state=seed)

    def suggest(self) -> np.ndarray:
        return np.array(self.optimizer.ask(), dtype=float)

    def told(self, x, y: float) -> None:
        self.optimizer.tell([float(v) for v in x], float(y))  # fits the GP and computes the next point

    def preload(self, X, y) -> None:
        self.optimizer.tell([[float(v) for v in xi] for xi in X], [float(v) for v in y], fit=False)


#: The variant suffixes of ``boa`` and ``mboa`` (``boa-se_ard-zero``, ``mboa-constant``): each sets one field of
#: the gp section.
VARIANTS = {
    "se": ("kernel", "se"),
    "se_ard": ("kernel", "se_ard"),
    "matern52": ("kernel", "matern52"),
    "matern52_ard": ("kernel", "matern52_ard"),
    "constant": ("mean", "constant"),
    "zero": ("mean", "zero"),
    "standardized": ("mean", "standardized"),
    "worst": ("mean", "worst"),
    "gamma": ("prior", "gamma"),
    "lognormal": ("prior", "lognormal"),
    "noprior": ("prior", "none"),
    "r1": ("restarts", 1),
    "r2": ("restarts", 2),
}


def gp_variant(name: str) -> tuple[str, dict]:
    """``boa``, ``mboa`` and their variants ``<algorithm>[-suffix]...`` (:data:`VARIANTS`: ``-se_ard`` for
    gp.kernel se_ard, ``-constant``, ``-zero`` (the paper's raw zero mean) or ``-standardized`` for gp.mean,
    ``-gamma``, ``-lognormal`` or ``-noprior`` for gp.prior; ``-init<N>`` for N random initial thetas): the
    algorithm and the gp section's overrides, with ``initial_design`` among them where ``-init<N>`` says so;
    ValueError for any other name."""
    algorithm, *suffixes = name.split("-")
    overrides = {}
    for suffix in suffixes:
        if suffix.startswith("init") and suffix[4:].isdigit() and int(suffix[4:]) >= 1:
            overrides["initial_design"] = {"n_random": int(suffix[4:])}
            continue
        if suffix not in VARIANTS:
            raise ValueError(f"unknown method {name!r}: unknown suffix {suffix!r}")
        field, value = VARIANTS[suffix]
        overrides[field] = value
    if algorithm not in ("boa", "mboa"):
        raise ValueError(f"unknown method {name!r}")
    return algorithm, overrides


def make_method(name: str, lower, upper, seed: int, kernel: str | None = None):
    if name.startswith("boa"):
        _, gp = gp_variant(name)
        initial = gp.pop("initial_design", None)
        spec = boa_spec(len(lower), seed, gp.pop("kernel", kernel), **gp)
        if initial is not None:
            spec = spec.model_copy(update={"initial_design": spec.initial_design.model_copy(update=initial)})
        return BoaMethod(lower, upper, seed, spec=spec)
    if name == "optuna-se":
        return OptunaMethod(lower, upper, seed, se_kernel=True)
    if name.startswith("optuna"):
        return OptunaMethod(lower, upper, seed)
    if name == "skopt":
        return SkoptMethod(lower, upper, seed)
    raise ValueError(f"unknown method {name!r}")


# -- latency -----------------------------------------------------------------------------------------------
def latency_points(problem: Problem, n: int, rep: int) -> tuple[np.ndarray, np.ndarray]:
    """n uniformly random points of the box and their values; the same for every method."""
    rng = np.random.default_rng([2024, problem.dim, n, rep])
    X = to_domain(rng.uniform(-1, 1, (n, problem.dim)), problem.lower, problem.upper)
    return X, problem.function(X)


def next_suggestion_seconds(method_name: str, problem: Problem, X, y, seed: int, kernel: str):
    """A fresh method holding X[:-1]; the time of telling X[-1] and asking for the next point, and for BOA
    the ask's AskInfo (else None)."""
    method = make_method(method_name, problem.lower, problem.upper, seed, kernel)
    method.preload(X[:-1], y[:-1])
    if method_name == "optuna-warm":
        method.suggest()  # fills the sampler's cache of kernel parameters at n - 1 points
        method.fail_pending()
    if isinstance(method, BoaMethod):
        started = time.perf_counter()
        method.optimizer.observe(from_domain(X[-1], problem.lower, problem.upper), -float(y[-1]))
        method.suggest()
        seconds = time.perf_counter() - started
        assert method.info.source == "acquisition", method.info.source
        return seconds, method.info
    if isinstance(method, OptunaMethod):
        started = time.perf_counter()
        method.preload(X[-1:], y[-1:])
        method.suggest()
    else:
        started = time.perf_counter()
        method.told(X[-1], y[-1])
        method.suggest()
    return time.perf_counter() - started, None


def repetitions(n: int, base: int) -> int:
    return base if n <= 100 else max(2, base // 2) if n <= 200 else max(2, base // 3)


def run_latency(problems, methods, sizes, reps: int, kernel: str, log) -> dict:
    results: dict = {}
    # A bar of the asks (the untimed first ones included) on stderr, only on a terminal (disable=None),
    # advanced after each ask's timing.
    asks = len(problems) * len(methods) * (1 + sum(repetitions(n, reps) for n in sizes))
    bar = tqdm(total=asks, desc="peers: ask latency", unit="ask", disable=None)
    for problem in problems:
        for method in methods:  # one untimed run first: imports, first-call costs
            X, y = latency_points(problem, sizes[0], 99)
            next_suggestion_seconds(method, problem, X, y, 0, kernel)
            bar.update()
        for n in sizes:
            bar.set_postfix_str(f"{problem.name} n={n}", refresh=False)
            for rep in range(repetitions(n, reps)):
                X, y = latency_points(problem, n, rep)
                for method in methods:
                    seconds, info = next_suggestion_seconds(method, problem, X, y, rep, kernel)
                    bar.update()
                    results.setdefault((problem.name, method, n), []).append(seconds)
                    if info is not None:  # BOA's own split of its ask
                        evaluations = info.n_evaluations + getattr(info, "polish_evaluations", 0)
                        split = {**info.timings, "evaluations": evaluations}
                        results.setdefault((problem.name, "boa-split", n), []).append(split)
            log(
                f"latency {problem.name} n={n}: "
                + ", ".join(f"{m} {np.median(results[(problem.name, m, n)]):.3f} s" for m in methods)
            )
    bar.close()
    return results


def latency_tables(results: dict, problems, methods, sizes) -> str:
    parts = []
    for problem in problems:
        head = " | ".join(f"{m} median | {m} p90" for m in methods)
        ratios = [m for m in methods if m != "boa"]
        lines = [
            f"**{problem.name}** (d = {problem.dim}), seconds from tell to the next suggestion\n",
            f"| n | reps | {head} | " + " | ".join(f"{m} / boa (median)" for m in ratios) + " |",
            "|---" * (2 + 2 * len(methods) + len(ratios)) + "|",
        ]
        for n in sizes:
            cells, medians = [], {}
            for m in methods:
                t = np.array(results[(problem.name, m, n)])
                medians[m] = float(np.median(t))
                cells.append(f"{medians[m]:.3f} | {np.percentile(t, 90):.3f}")
            reps = len(results[(problem.name, methods[0], n)])
            ratio = " | ".join(f"{medians[m] / medians['boa']:.1f}x" for m in ratios)
            lines.append(f"| {n} | {reps} | " + " | ".join(cells) + f" | {ratio} |")
        parts.append("\n".join(lines))
    if any(k[1] == "boa-split" for k in results):
        lines = [
            "BOA's own split of those asks (AskInfo, medians): the GP fit (eq. 15, with restarts) and the "
            "acquisition (log EI: the DIRECT search and, where the optimizer has one, its local polish) in "
            "seconds, and the acquisition's evaluations (DIRECT's and the polish's points)\n",
            "| n | "
            + " | ".join(f"{p.name} GP fit | {p.name} acquisition | {p.name} evaluations" for p in problems)
            + " |",
            "|---" * (1 + 3 * len(problems)) + "|",
        ]
        for n in sizes:
            cells = []
            for problem in problems:
                split = results[(problem.name, "boa-split", n)]
                cells.append(
                    f"{np.median([t['gp_fit'] for t in split]):.3f} | "
                    f"{np.median([t['acquisition'] for t in split]):.3f} | "
                    f"{np.median([t['evaluations'] for t in split]):.0f}"
                )
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


# -- regret ------------------------------------------------------------------------------------------------
def run_regret_one(method_name: str, problem: Problem, seed: int, trials: int, kernel: str) -> list[float]:
    method = make_method(method_name, problem.lower, problem.upper, seed, kernel)
    values = []
    for _ in range(trials):
        x = method.suggest()
        value = problem(x)
        method.told(x, value)
        values.append(value)
    return values


def simple_regret(values, minimum: float) -> np.ndarray:
    return np.minimum.accumulate(np.asarray(values, dtype=float)) - minimum


def _regret_job(job: tuple) -> list[float]:
    method, name, seed, count, kernel = job
    return run_regret_one(method, SUITE[name], seed, count, kernel)


def run_jobs(function, jobs: dict, workers: int, log, desc: str = "peers") -> dict:
    """``{key: function(job)}``, in ``workers`` spawned processes (one BLAS and torch thread each) when
    more than one; the results do not depend on timing, so they are the same either way. A bar of the jobs
    (``desc``) is on stderr while they run, only on a terminal (disable=None)."""
    results: dict = {}
    bar = tqdm(total=len(jobs), desc=desc, unit="run", disable=None)
    if workers <= 1:
        for key, job in jobs.items():
            results[key] = function(job)
            log(f"done {key}")
            bar.update()
        bar.close()
        return results
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context

    with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=limit_threads) as pool:
        futures = {pool.submit(function, job): key for key, job in jobs.items()}
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            log(f"done {futures[future]}")
            bar.update()
    bar.close()
    return results


def run_regret(
    problems,
    methods,
    seeds,
    kernel: str,
    log,
    trials: dict | None = None,
    workers: int = 1,
    reused: dict | None = None,
) -> dict:
    """``{(function, method, seed): values}`` of every run asked for: those in ``reused`` (as
    :func:`read_regret_runs` returns them) as they are, the others run (``workers`` processes)."""
    reused = reused or {}
    jobs = {}
    # The longest runs first, so that two workers finish together.
    for problem in sorted(problems, key=lambda p: -(trials or {}).get(p.name, p.trials) * p.dim):
        count = (trials or {}).get(problem.name, problem.trials)
        for method in sorted(methods, key=lambda m: m.startswith("boa")):
            for seed in seeds:
                if (problem.name, method, seed) not in reused:
                    jobs[(problem.name, method, seed)] = (method, problem.name, seed, count, kernel)
    results = {**reused, **run_jobs(_regret_job, jobs, workers, log, "peers: regret")}
    for problem in problems:
        for method in methods:
            finals = [problem.regret(results[(problem.name, method, s)])[-1] for s in seeds]
            log(f"regret {problem.name} {method}: median final {np.median(finals):.4g}")
    return results


def read_regret_runs(folder: Path, problems, methods, seeds, trials: dict | None = None) -> dict:
    """The runs of the ``regret_{function}.csv`` files :func:`write_regret_csv` wrote in ``folder`` that a
    run of ``problems`` x ``methods`` x ``seeds`` asks for and that have at least the trials it asks for
    (``trials``, else the problem's), cut to them: ``{(function, method, seed): values}`` (the raw values)."""
    runs: dict = {}
    for problem in problems:
        path = Path(folder) / f"regret_{problem.name}.csv"
        if not path.exists():
            continue
        count = (trials or {}).get(problem.name, problem.trials)
        by_run: dict = {}
        with open(path, newline="") as source:
            for row in csv.DictReader(source):
                run = by_run.setdefault((row["method"], int(row["seed"])), {})
                run[int(row["trial"])] = float(row["value"])
        for (method, seed), values in by_run.items():
            if method in methods and seed in seeds and all(t in values for t in range(1, count + 1)):
                runs[(problem.name, method, seed)] = [values[t] for t in range(1, count + 1)]
    return runs


def _by_half(problems) -> list[tuple[str, list]]:
    """The problems grouped by their half of the suite, development, held-out, transform (empty ones left
    out), each group in the given order."""
    return [(half, group) for half in HALVES if (group := [p for p in problems if p.half == half])]


def _regrets(results: dict, problem: Problem, method: str, seeds) -> np.ndarray:
    """The (seeds, trials) simple regrets of one method on one problem, in plain units."""
    count = min(len(results[(problem.name, method, s)]) for s in seeds)
    return np.array([problem.regret(results[(problem.name, method, s)][:count]) for s in seeds])


def _last_trial(results: dict, problem: Problem, methods, seeds) -> int:
    """The trial of the summary and the verdict: the last of REGRET_AT that every run reached, else the
    shortest run's last."""
    count = min(len(results[(problem.name, m, s)]) for m in methods for s in seeds)
    return min(count, REGRET_AT[-1])


def _above(regrets: np.ndarray, threshold: float) -> int:
    return int(np.sum(regrets > threshold))


def _caption(problem: Problem) -> str:
    units = f", regret divided by {problem.unit:g} (in {problem.transform_of}'s units)"
    units = "" if problem.unit == 1.0 else units
    return (
        f"**{problem.name}** (d = {problem.dim}, minimum {problem.minimum:.6g}, threshold "
        f"{problem.threshold:.3g}{units})"
    )


def regret_tables(results: dict, problems, methods, seeds) -> str:
    """Per half of the suite (development, held-out, transform): a table per function of each method's
    median and mean simple regret (plain units) and the seeds whose regret is above the function's
    threshold, at the trials of REGRET_AT it reached; then a summary, one row per function, at trial 60."""
    parts = []
    for half, group in _by_half(problems):
        parts.append(f"### {half.capitalize()} functions")
        for problem in group:
            last = _last_trial(results, problem, methods, seeds)
            at = [t for t in REGRET_AT if t < last] + [last]
            lines = [
                f"{_caption(problem)}: simple regret over {len(seeds)} seeds, median, mean and the seeds above "
                "the threshold\n",
                "| method | " + " | ".join(f"median {t} | mean {t} | above {t}" for t in at) + " |",
                "|---" * (1 + 3 * len(at)) + "|",
            ]
            for method in methods:
                r = _regrets(results, problem, method, seeds)
                cells = [
                    f"{np.median(r[:, t - 1]):.3g} | {np.mean(r[:, t - 1]):.3g} | "
                    f"{_above(r[:, t - 1], problem.threshold)}/{len(seeds)}"
                    for t in at
                ]
                lines.append(f"| {method} | " + " | ".join(cells) + " |")
            parts.append("\n".join(lines))
        lines = [
            f"Summary of the {half} functions at trial {REGRET_AT[-1]} (or the runs' last): median regret and "
            f"the seeds above the threshold, {len(seeds)} seeds\n",
            "| function | threshold | " + " | ".join(f"{m} median | {m} above" for m in methods) + " |",
            "|---" * (2 + 2 * len(methods)) + "|",
        ]
        for problem in group:
            last = _last_trial(results, problem, methods, seeds)
            cells = []
            for method in methods:
                r = _regrets(results, problem, method, seeds)[:, last - 1]
                cells.append(f"{np.median(r):.3g} | {_above(r, problem.threshold)}/{len(seeds)}")
            name = problem.name if last == REGRET_AT[-1] else f"{problem.name} (trial {last})"
            lines.append(f"| {name} | {problem.threshold:.3g} | " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


def write_regret_csv(results: dict, problems, methods, seeds, folder: Path) -> list[Path]:
    """``regret_{function}.csv`` per problem in ``folder``: method, seed, trial, the raw value (17 digits,
    so that ``--reuse`` reads back the run exactly) and the simple regret in plain units."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for problem in problems:
        path = folder / f"regret_{problem.name}.csv"
        with open(path, "w", newline="") as out:
            writer = csv.writer(out)
            writer.writerow(["method", "seed", "trial", "value", "regret"])
            for method in methods:
                for seed in seeds:
                    values = results[(problem.name, method, seed)]
                    for t, (v, r) in enumerate(zip(values, problem.regret(values), strict=True), 1):
                        writer.writerow([method, seed, t, f"{v:.17g}", f"{r:.6g}"])
        paths.append(path)
    return paths


# -- tasks -------------------------------------------------------------------------------------------------
def run_task_peer(task_name: str, episodes: int, seed: int, method_name: str) -> list[float]:
    """A peer (or this project's BOA through the same wrapper) on a task: theta in [-1, 1]^d, the return
    maximized as a black box; the episodes as ``bench/demo.run_in_process`` runs them for that seed."""
    from mboa.client.policies import Policy
    from mboa.client.worker import run_episode
    from mboa.sims import get_task

    task = get_task(task_name)
    spec = task.preset(name=f"{task_name}-{method_name}-{seed}", algorithm="boa", seed=seed)
    d = spec.n_params
    method = make_method(method_name, -np.ones(d), np.ones(d), seed)
    policy, env = Policy(spec.policy), task.make_env()
    rng = np.random.default_rng([seed, 7])
    returns = []
    for _ in range(episodes):
        theta = np.clip(method.suggest(), -1.0, 1.0)
        ret, _ = run_episode(env, policy, theta, rng, spec.model.horizon)
        method.told(theta, -float(ret))
        returns.append(float(ret))
    return returns


def _task_job(job: tuple) -> list[float]:
    task, method, seed, episodes = job
    if method.startswith(("mboa", "boa")):
        from mboa.bench.demo import run_in_process

        algorithm, gp = gp_variant(method)
        initial = gp.pop("initial_design", None)
        overrides = ({"gp": gp} if gp else {}) | ({"initial_design": initial} if initial else {})
        return run_in_process(task, episodes, seed, algorithm, overrides=overrides or None).returns
    return run_task_peer(task, episodes, seed, method)


def run_tasks(task_names, methods, seeds, episodes: dict, log, workers: int = 1) -> dict:
    jobs = {
        (task, method, seed): (task, method, seed, episodes[task])
        for task in task_names
        for method in methods
        for seed in seeds
    }
    results = run_jobs(_task_job, jobs, workers, log, "peers: tasks")
    for task in task_names:
        for method in methods:
            bests = [max(results[(task, method, s)]) for s in seeds]
            log(f"task {task} {method}: mean best {np.mean(bests):.1f}")
    return results


def mean_ci(values) -> tuple[float, float]:
    """The mean and the half-width of its 95% t interval."""
    from scipy.stats import t

    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return float(values.mean()), float("nan")
    half = t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / np.sqrt(len(values))
    return float(values.mean()), float(half)


def task_tables(results: dict, task_names, methods, seeds, episodes: dict) -> str:
    lines = []
    for task in task_names:
        count = episodes[task]
        at = sorted({t for t in (1, 5, 10, 15, 20, 30, 40, 50) if t <= count} | {count})
        lines += [
            f"**{task}**, best-so-far return: mean +- 95% CI half-width over {len(seeds)} seeds\n",
            "| method | " + " | ".join(f"episode {t}" for t in at) + " |",
            "|---" * (1 + len(at)) + "|",
        ]
        for method in methods:
            best = np.array([np.maximum.accumulate(results[(task, method, s)]) for s in seeds])
            cells = []
            for t in at:
                mean, half = mean_ci(best[:, t - 1])
                cells.append(f"{mean:.1f} +- {half:.1f}")
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines).rstrip()


def paired_constant_table(results: dict, task_names, methods, seeds) -> str:
    """For each method run with and without ``-constant``: the mean return over all its episodes, paired by
    seed, as gp.mean constant minus zero, with the 95% t interval of the paired difference."""
    pairs = [(m + CONSTANT, m) for m in methods if m + CONSTANT in methods]
    return paired_table(
        results, task_names, pairs, seeds, "gp.mean constant minus zero", ("constant", "zero")
    )


def paired_table(results: dict, task_names, pairs, seeds, difference: str, columns: tuple[str, str]) -> str:
    """The mean return over all episodes of each pair ``(a, b)`` of methods, paired by seed: a minus b (the
    ``difference`` named), with the 95% t interval of the paired difference; "" without pairs."""
    if not pairs:
        return ""
    lines = [
        f"Mean return over every episode, paired by seed ({len(seeds)} seeds): {difference}, "
        "with the 95% t interval of the paired difference\n",
        f"| task | pair | {columns[0]} | {columns[1]} | difference (95% interval) |",
        "|---|---|---|---|---|",
    ]
    for task in task_names:
        for first, second in pairs:
            a = np.array([np.mean(results[(task, first, s)]) for s in seeds])
            b = np.array([np.mean(results[(task, second, s)]) for s in seeds])
            mean, half = mean_ci(a - b)
            lines.append(
                f"| {task} | {first} - {second} | {a.mean():.1f} | {b.mean():.1f} | "
                f"{mean:+.1f} ({mean - half:+.1f}, {mean + half:+.1f}) |"
            )
    return "\n".join(lines)


def read_task_csv(path: Path) -> tuple[dict, list, list, list]:
    """(results, tasks, methods, seeds) of a ``tasks.csv`` that :func:`write_task_csv` wrote."""
    results: dict = {}
    with open(path, newline="") as source:
        for row in csv.DictReader(source):
            results.setdefault((row["task"], row["method"], int(row["seed"])), []).append(
                float(row["return"])
            )
    tasks, methods, seeds = (list(dict.fromkeys(key[i] for key in results)) for i in range(3))
    return results, tasks, methods, seeds


def write_task_csv(results: dict, task_names, methods, seeds, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "tasks.csv"
    with open(path, "w", newline="") as out:
        writer = csv.writer(out)
        writer.writerow(["task", "method", "seed", "episode", "return"])
        for task in task_names:
            for method in methods:
                for seed in seeds:
                    for k, ret in enumerate(results[(task, method, seed)], 1):
                        writer.writerow([task, method, seed, k, f"{ret:.6g}"])
    return path


# -- the run -----------------------------------------------------------------------------------------------
def limit_threads():
    """One thread for BLAS (threadpoolctl, for the libraries numpy already loaded) and for PyTorch."""
    from threadpoolctl import threadpool_limits

    limiter = threadpool_limits(limits=1)
    try:
        import torch

        torch.set_num_threads(1)
        torch.set_num_interop_threads(1)
    except (ImportError, RuntimeError):
        pass
    return limiter


def versions() -> str:
    import scipy

    from mboa import __version__

    parts = [f"Python {platform.python_version()}", f"numpy {np.__version__}", f"scipy {scipy.__version__}"]
    for module, label in (
        ("optuna", "optuna"),
        ("torch", "torch"),
        ("skopt", "scikit-optimize"),
        ("sklearn", "scikit-learn"),
    ):
        try:
            parts.append(f"{label} {__import__(module).__version__}")
        except ImportError:
            parts.append(f"{label} not installed")
    return f"mboa {__version__}; " + ", ".join(parts)


def git_state() -> str:
    import mboa

    here = Path(mboa.__file__).resolve().parent.parent  # the checkout the optimizer was imported from

    def git(*args: str) -> str:
        try:
            return subprocess.run(
                ["git", *args], cwd=here, capture_output=True, text=True, check=False
            ).stdout.strip()
        except OSError:
            return ""

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    # --porcelain's lines are "XY path"; strip() would eat the first line's leading blank (" M path").
    dirty = git("status", "--porcelain", "--no-renames", "--", "service", "client", "sims")
    if dirty:
        return f"commit {commit}, with uncommitted changes in: " + ", ".join(
            line.split(maxsplit=1)[1] for line in dirty.splitlines()
        )
    return f"commit {commit} (service/, client/, sims/ clean)"


def load() -> str:
    return "/".join(f"{v:.2f}" for v in os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0] + " " + __doc__.splitlines()[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--part", default="all", help="latency, regret, tasks, several of them separated by commas, or all"
    )
    parser.add_argument(
        "--functions",
        default=None,
        help="test functions, separated by commas (default: regret, the --half's functions of the suite; "
        f"latency, {','.join(LATENCY_FUNCTIONS)}); all: " + ",".join(SUITE),
    )
    parser.add_argument(
        "--half",
        choices=(*HALVES, "all"),
        default="all",
        help="regret: the suite's functions of this half (--functions, when given, wins)",
    )
    parser.add_argument(
        "--methods",
        default=None,
        help="the methods of each part (default: its own list): optuna, optuna-warm, skopt, and boa or mboa with "
        "the suffixes -se_ard (gp.kernel se_ard) and -constant (gp.mean constant), in that order",
    )
    parser.add_argument("--sizes", default=",".join(map(str, SIZES)), help="latency: told points n")
    parser.add_argument(
        "--reps", type=int, default=7, help="latency repetitions at n <= 100 (half at 200, a third at 400)"
    )
    parser.add_argument("--seeds", type=int, default=10, help="regret: seeds 0..N-1")
    parser.add_argument(
        "--trials", default=None, help="regret: trials per function, e.g. branin=60,levy8=100"
    )
    parser.add_argument("--task-seeds", type=int, default=5, help="tasks: seeds 0..N-1")
    parser.add_argument("--episodes", default="cartpole=30,mountain_car=30", help="tasks: episodes per task")
    parser.add_argument(
        "--boa-kernel",
        choices=("se", "se_ard", "matern52", "matern52_ard"),
        default=None,
        help="BOA's GP kernel (default: the StudySpec default for boa)",
    )
    parser.add_argument(
        "--jobs", type=int, default=1, help="processes for the regret and task runs (latency: always one)"
    )
    parser.add_argument(
        "--paired-from",
        default=None,
        help="print the gp.mean constant-minus-zero table of a tasks.csv this command wrote, and run nothing",
    )
    parser.add_argument("--write", default=None, help="write the tables to this Markdown file")
    parser.add_argument("--csv-dir", default=None, help="per-trial CSVs (default: <write without .md>/)")
    parser.add_argument(
        "--reuse",
        default=None,
        metavar="DIR",
        help="regret: take the runs already in DIR's regret_<function>.csv files (with at least the trials "
        "asked for) instead of running them; the CSVs written hold them too",
    )
    args = parser.parse_args(argv)
    if args.paired_from:
        print(paired_constant_table(*read_task_csv(Path(args.paired_from))))
        return 0

    limiter = limit_threads()  # noqa: F841 (kept for the whole run)
    named = None if args.functions is None else args.functions.split(",")
    unknown_functions = sorted(set(named or ()) - set(SUITE))
    if unknown_functions:
        parser.error(
            f"--functions: unknown {', '.join(unknown_functions)}; expected some of {', '.join(SUITE)}"
        )
    parts = ("latency", "regret", "tasks") if args.part == "all" else tuple(args.part.split(","))
    unknown = sorted(set(parts) - {"latency", "regret", "tasks"})
    if unknown:
        parser.error(f"--part: unknown part(s) {', '.join(unknown)}; expected latency, regret, tasks or all")
    chosen = None if args.methods is None else args.methods.split(",")
    for name in chosen or ():
        if not name.startswith(("optuna", "skopt")):
            try:
                gp_variant(name)
            except ValueError as error:
                parser.error(f"--methods: {error}")
    csv_dir = Path(args.csv_dir) if args.csv_dir else Path(args.write).with_suffix("") if args.write else None
    load_before, started = load(), time.monotonic()
    from threadpoolctl import threadpool_info

    blas = ", ".join(f"{i['internal_api']} {i['num_threads']}" for i in threadpool_info())

    def log(text: str) -> None:
        # Above the part's progress bar, when one is on the terminal (tqdm's class clears every bar).
        print_above(tqdm, f"[{time.monotonic() - started:6.0f} s, load {load()}] {text}", flush=True)

    sections = []
    if "latency" in parts:
        # boa first (the ratios are to it), then the peers and any boa variant asked for, in the order given
        methods = list(LATENCY_METHODS) if chosen is None else ["boa", *(m for m in chosen if m != "boa")]
        problems = [SUITE[name] for name in named or LATENCY_FUNCTIONS]
        sizes = [int(s) for s in args.sizes.split(",")]
        t0 = time.monotonic()
        results = run_latency(problems, methods, sizes, args.reps, args.boa_kernel, log)
        sections.append(
            "## Ask latency\n\nFresh optimizer per repetition holding n - 1 random points of the box (the same "
            "points for every method; repetition r uses its own points), then timed: tell the n-th point and "
            "ask for the next suggestion. `optuna-warm`: the same with Optuna's cache of the previous fit's "
            "kernel parameters filled by an untimed ask at n - 1 points. Median and 90th percentile over the "
            f"repetitions; part wall time {time.monotonic() - t0:.0f} s.\n\n"
            + latency_tables(results, problems, methods, sizes)
            + "\n\n"
            + latency_verdict(results, problems, sizes)
        )
        print(sections[-1], flush=True)
    if "regret" in parts:
        methods = list(METHODS) if chosen is None else chosen
        seeds = list(range(args.seeds))
        trials = dict(kv.split("=") for kv in args.trials.split(",")) if args.trials else {}
        trials = {k: int(v) for k, v in trials.items()}
        problems = [SUITE[name] for name in named] if named else problems_of_half(args.half)
        reused, note = {}, ""
        if args.reuse:
            reused = read_regret_runs(Path(args.reuse), problems, methods, seeds, trials)
            asked = len(problems) * len(methods) * len(seeds)
            log(f"regret: {len(reused)} of {asked} runs reused from {args.reuse}")
            note = f" {len(reused)} runs reused from `{args.reuse}` (their per-trial CSVs), the others run."
        t0 = time.monotonic()
        results = run_regret(problems, methods, seeds, args.boa_kernel, log, trials, args.jobs, reused)
        if csv_dir is not None:
            paths = write_regret_csv(results, problems, methods, seeds, csv_dir)
            note += " Per-trial values and regrets: " + ", ".join(f"`{p}`" for p in paths) + "."
        sections.append(
            "## Simple regret per trial\n\nRegret = (best value so far - the true minimum) / the function's "
            "unit (the same as the true maximum of -f minus this project's best so far, over the unit); the "
            "unit is 1 but for the scaled Hartmann-6 of the transform half (100 and 0.01), so every regret "
            "of that half is in plain Hartmann-6's units. Threshold: the regret of the best of about 1000 "
            "uniformly random points (the 0.1th percentile of the regret of 200 000, `bench/functions.py`); "
            "'above' counts the seeds whose regret is above it. A `boa-` method with suffixes is BOA with the "
            "gp fields they name (`VARIANTS`: `-se`, `-se_ard`, `-matern52` for gp.kernel, `-zero`, "
            "`-standardized`, `-constant` for gp.mean, `-noprior`, `-lognormal` for gp.prior) and the rest "
            "at BOA's defaults. Seeds "
            f"{seeds[0]}-{seeds[-1]}; initial designs: BOA {BOA_RANDOM_THETAS} random thetas (StudySpec "
            "default for boa), Optuna "
            "GPSampler 10 random trials (n_startup_trials default), scikit-optimize 10 random points "
            f"(n_initial_points default); {args.jobs} process(es), part wall time "
            f"{time.monotonic() - t0:.0f} s.{note}\n\n"
            + regret_tables(results, problems, methods, seeds)
            + "\n\n"
            + regret_verdict(results, problems, seeds, methods)
        )
        print(sections[-1], flush=True)
    if "tasks" in parts:
        methods = list(TASK_METHODS) if chosen is None else chosen
        seeds = list(range(args.task_seeds))
        episodes = {k: int(v) for k, v in (kv.split("=") for kv in args.episodes.split(","))}
        task_names = list(episodes)
        t0 = time.monotonic()
        results = run_tasks(task_names, methods, seeds, episodes, log, args.jobs)
        note = ""
        if csv_dir is not None:
            note = f" Per-episode returns: `{write_task_csv(results, task_names, methods, seeds, csv_dir)}`."
        sections.append(
            "## Tasks: the episode return as a black box\n\nMBOA and BOA: the task's preset in-process "
            "(`bench/demo.run_in_process`, as `bench/task_returns.py`); Optuna and scikit-optimize: theta "
            "in the preset's box [-1, 1]^d, the return maximized as a black box, the same policy, "
            "environment, horizon and episode random numbers (`np.random.default_rng([seed, 7])`) per seed. "
            f"Seeds {seeds[0]}-{seeds[-1]}; {args.jobs} process(es), part wall time "
            f"{time.monotonic() - t0:.0f} s.{note}\n\n"
            + task_tables(results, task_names, methods, seeds, episodes)
            + (
                "\n\n" + paired
                if (paired := paired_constant_table(results, task_names, methods, seeds))
                else ""
            )
        )
        print(sections[-1], flush=True)

    context = (
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, shared; load average (1/5/15 min) "
        f"{load_before} at the start and {load()} at the end; wall time {time.monotonic() - started:.0f} s. "
        f"One thread each: OPENBLAS/OMP/MKL_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}/"
        f"{os.environ.get('OMP_NUM_THREADS')}/{os.environ.get('MKL_NUM_THREADS')}, threadpoolctl limit 1 "
        f"(loaded: {blas}), torch.set_num_threads(1).\nVersions: {versions()}.\nCode: {git_state()}. "
        f"BOA's GP kernel: {args.boa_kernel or 'the default'}."
    )
    print(context)
    if args.write:
        from mboa.bench.results import write_result

        title = "This project's BOA and MBOA against Optuna's GPSampler and scikit-optimize"
        write_result(args.write, title, "mboa.bench.peers", argv, context, NOTES, *sections)
    return 0


def latency_verdict(results: dict, problems, sizes) -> str:
    lines = [
        "Target: BOA at least 2x faster than Optuna's GPSampler at every n, at least 5x at n <= 100 "
        "(medians)."
    ]
    for label in ("optuna", "optuna-warm"):
        if not any(k[1] == label for k in results):
            continue
        misses = []
        for problem in problems:
            for n in sizes:
                ratio = np.median(results[(problem.name, label, n)]) / np.median(
                    results[(problem.name, "boa", n)]
                )
                if ratio < (5 if n <= 100 else 2):
                    misses.append(f"{problem.name} n={n} ({ratio:.1f}x)")
        lines.append(
            f"- against `{label}`: "
            + ("met everywhere." if not misses else "missed at " + ", ".join(misses) + ".")
        )
    return "\n".join(lines)


def regret_verdict(results: dict, problems, seeds, methods) -> str:
    """Per half of the suite: whether BOA (``boa``) is no worse than Optuna (``optuna``) on every function
    at trial 60, in median regret and in seeds above the threshold, and the functions where it is not; for
    the transform half also how far BOA's regrets are from plain Hartmann-6's, seed by seed and trial by
    trial. "" without both methods."""
    if "boa" not in methods or "optuna" not in methods:
        return ""
    lines = [
        f"Target: on every function, BOA's median regret at trial {REGRET_AT[-1]} no worse than Optuna's and "
        "no more of its seeds above the threshold."
    ]
    for half, group in _by_half(problems):
        misses = []
        for problem in group:
            last = _last_trial(results, problem, ("boa", "optuna"), seeds)
            median, above = {}, {}
            for method in ("boa", "optuna"):
                r = _regrets(results, problem, method, seeds)[:, last - 1]
                median[method], above[method] = float(np.median(r)), _above(r, problem.threshold)
            if not (median["boa"] <= median["optuna"] and above["boa"] <= above["optuna"]):
                at = "" if last == REGRET_AT[-1] else f" at trial {last}"
                misses.append(
                    f"{problem.name}{at} (median BOA {median['boa']:.3g}, Optuna {median['optuna']:.3g}; "
                    f"above the threshold BOA {above['boa']}/{len(seeds)}, Optuna {above['optuna']}/{len(seeds)})"
                )
        line = (
            f"- {half}: met on all {len(group)} functions."
            if not misses
            else f"- {half}: met on {len(group) - len(misses)} of {len(group)} functions; not met on "
            + "; ".join(misses)
            + "."
        )
        if half == "transform":
            line += " " + transform_invariance(results, group, seeds)
        lines.append(line)
    return "\n".join(lines)


def transform_invariance(results: dict, transforms, seeds, method: str = "boa") -> str:
    """Whether ``method``'s regrets (plain units) on each transform problem equal those on the problem it
    transforms: the largest absolute difference over seeds and trials, when both were run with ``seeds``."""
    differences, missing = [], []
    for problem in transforms:
        plain = SUITE[problem.transform_of]
        if not all((plain.name, method, s) in results for s in seeds):
            missing.append(problem.name)
            continue
        transformed = _regrets(results, problem, method, seeds)
        original = _regrets(results, plain, method, seeds)
        count = min(transformed.shape[1], original.shape[1])
        differences.append((problem, float(np.max(np.abs(transformed[:, :count] - original[:, :count])))))
    if not differences:
        return f"{method}'s runs of the plain function with the same seeds are missing: no comparison."
    same = all(d <= 1e-9 for _, d in differences)
    text = (
        f"{method}'s regrets {'equal' if same else 'differ from'} plain {differences[0][0].transform_of}'s, "
        "seed by seed and trial by trial (largest absolute difference, plain units: "
        + ", ".join(f"{p.name} {d:.3g}" for p, d in differences)
        + ")."
    )
    if missing:
        text += f" Not compared (plain runs missing): {', '.join(missing)}."
    return text


if __name__ == "__main__":
    sys.exit(main())

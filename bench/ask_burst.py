"""Eight workers asking one MBOA cart-pole study at the same moment: when each gets its theta, and reads.

A real MBOA study on cart-pole (the preset: horizon 1000, its model rollouts N and DIRECT budget) is run
through ``Studies`` on a SQLite file until ``n_complete`` trials are complete, and one more trial is left
running (a worker busy with its episode, whose heartbeat is read below). Every measurement then starts
from a copy of that file in a new ``Studies`` (a restarted server: nothing computed yet), with no
suggestion computed ahead:

(a) one cold ask (Algorithm 2: model fit, eq. 18; rollouts of eq. 11; GP fit, eq. 15-16; DIRECT over
    expected improvement, eq. 5-6);
(b) 8 asks one after another, no tell in between;
(c) 8 threads asking at the same moment (a barrier): when each got its theta after the burst started, and
    the slowest over one cold ask;
(d) meanwhile one thread reads the study's summary and heartbeats the running trial in turn: latency
    p50 and max of each.

The memo of m(D, theta) (eq. 11) within a data version is reported as its hit rate over the asks that did
not build the data version: the DIRECT points whose model mean an earlier ask of the same data version had
computed, over the DIRECT points those asks evaluated. Everything is measured twice on the same study: with
the search as the optimizer makes it (each ask goes on from the data version's base DIRECT search) and with
the memo alone (every ask a DIRECT search from the whole box).

    python -m mboa.bench.ask_burst [--n-complete 20] [--workers 8] [--repeats 3] [--write FILE]

:func:`measure_burst` takes any ``ask`` and ``reads`` callables, so a transport benchmark can run the same
burst over HTTP or Zenoh.
"""

from __future__ import annotations

import json
import os

# The optimizer's matrices are small: one BLAS thread per process, as ``mboa serve`` sets it.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sqlite3  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Mapping  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mboa.bench.results import write_result  # noqa: E402
from mboa.client.policies import Policy  # noqa: E402
from mboa.client.worker import run_episode  # noqa: E402
from mboa.service.optimizer import mboa as mboa_optimizer  # noqa: E402
from mboa.service.store import open_store  # noqa: E402
from mboa.service.studies import Studies  # noqa: E402
from mboa.sims.cartpole import CartPoleEnv, preset  # noqa: E402

STUDY = "burst"


def measure_burst(
    ask: Callable[[str], Any],
    reads: Mapping[str, Callable[[], Any]] | None = None,
    n_workers: int = 8,
    read_interval: float = 0.01,
) -> dict:
    """``n_workers`` threads call ``ask(worker_id)`` at the same moment while one thread calls the reads.

    Parameters
    ----------
    ask
        Asks the study for a trial on behalf of ``worker_id`` and returns it (any transport).
    reads
        Name -> a call reading the study (summary, heartbeat, ...). They are called in turn, every
        ``read_interval`` seconds, from the start of the burst until the last ask is answered; every call
        is timed.
    n_workers
        How many asks make the burst.
    read_interval
        Pause between two rounds of reads (a worker heartbeats now and then, it does not spin).

    Returns
    -------
    dict
        ``answered_at``: seconds from the start of the burst (the barrier's release) to each ask's answer,
        in worker order; ``slowest``: their maximum; ``trials``: what each ``ask`` returned, in worker order;
        ``reads``: name -> list of latencies in seconds (at least one call each).
    """
    reads = dict(reads or {})
    barrier = threading.Barrier(n_workers + 1)
    started = [0.0] * n_workers
    answered = [0.0] * n_workers
    trials: list[Any] = [None] * n_workers
    errors: list[BaseException] = []
    done = threading.Event()
    latencies: dict[str, list[float]] = {name: [] for name in reads}

    def worker(i: int) -> None:
        barrier.wait()
        started[i] = time.perf_counter()
        try:
            trials[i] = ask(f"worker-{i}")
        except BaseException as error:  # reported after the burst
            errors.append(error)
        answered[i] = time.perf_counter()

    def reader() -> None:
        barrier.wait()
        while True:
            for name, read in reads.items():
                begun = time.perf_counter()
                read()
                latencies[name].append(time.perf_counter() - begun)
            if done.wait(read_interval):
                return

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(n_workers)]
    threads.append(threading.Thread(target=reader))
    for thread in threads:
        thread.start()
    for thread in threads[:-1]:
        thread.join()
    done.set()
    threads[-1].join()
    if errors:
        raise errors[0]
    start = min(started)
    answered_at = [t - start for t in answered]
    return {"answered_at": answered_at, "slowest": max(answered_at), "trials": trials, "reads": latencies}


def build_study(path: Path, n_complete: int, seed: int, bar: tqdm | None = None) -> None:
    """A real MBOA cart-pole study with ``n_complete`` complete trials and one running, in ``path``; ``bar``,
    if given, is advanced by one after each tell."""
    studies = Studies(open_store(f"sqlite:///{path}"), prefetch=False)
    spec = preset(name=STUDY, seed=seed)
    studies.create(spec)
    policy, env, rng = Policy(spec.policy), CartPoleEnv(), np.random.default_rng([seed, 11])
    for _ in range(n_complete):
        trial = studies.ask(STUDY, worker_id="history")
        ret, trajectory = run_episode(env, policy, trial.theta, rng, spec.model.horizon)
        studies.tell(STUDY, trial.id, ret, trajectory, secret=json.loads(trial.info_json)["secret"])
        if bar is not None:
            bar.update()
    studies.ask(STUDY, worker_id="busy", lease_seconds=3600.0)
    studies.close()


def restarted(base: Path, workdir: Path, name: str) -> Studies:
    """A new ``Studies`` on a copy of the study's file: a restarted server, nothing computed ahead."""
    copy = workdir / f"{name}.db"
    with sqlite3.connect(base) as source, sqlite3.connect(copy) as target:
        source.backup(target)
    return Studies(open_store(f"sqlite:///{copy}"), prefetch=False)


def memo_stats(trials) -> tuple[int, int]:
    """(DIRECT points whose m(D, theta) came from the memo, DIRECT points) over the trials' asks."""
    infos = [json.loads(t.info_json) for t in trials]
    return sum(i.get("memo_hits", 0) for i in infos), sum(i.get("n_evaluations", 0) for i in infos)


def later_asks(trials) -> list:
    """The trials whose ask did not build the data version (their GP fit took no time)."""
    return [t for t in trials if json.loads(t.info_json)["timings"].get("gp_fit", 0.0) == 0.0]


def asks_of_run(n_workers: int, repeats: int) -> int:
    """How many asks :func:`run` makes: ``repeats`` cold ones, ``n_workers`` in sequence, ``repeats`` bursts."""
    return repeats + n_workers + repeats * n_workers


def run(base: Path, workdir: Path, n_workers: int, repeats: int, bar: tqdm | None = None) -> dict:
    """(a)-(d) on copies of the study in ``base``; ``bar``, if given, is advanced by the asks made, between
    the measurements."""

    def done(asks: int) -> None:
        if bar is not None:
            bar.update(asks)

    cold = []
    for r in range(repeats):
        studies = restarted(base, workdir, f"cold{r}")
        begun = time.perf_counter()
        studies.ask(STUDY)
        cold.append(time.perf_counter() - begun)
        studies.close()
        done(1)

    studies = restarted(base, workdir, "sequential")
    sequential, sequential_trials = [], []
    for i in range(n_workers):
        begun = time.perf_counter()
        sequential_trials.append(studies.ask(STUDY, worker_id=f"worker-{i}"))
        sequential.append(time.perf_counter() - begun)
    studies.close()
    done(n_workers)

    bursts = []
    for r in range(repeats):
        studies = restarted(base, workdir, f"burst{r}")
        busy_trial = studies.trials(STUDY, "running")[0]
        busy, busy_secret = busy_trial.id, json.loads(busy_trial.info_json)["secret"]
        result = measure_burst(
            lambda worker_id, studies=studies: studies.ask(STUDY, worker_id=worker_id),
            {
                "summary": lambda studies=studies: studies.summary(STUDY),
                "heartbeat": lambda studies=studies, busy=busy, secret=busy_secret: studies.heartbeat(
                    STUDY, busy, secret
                ),
            },
            n_workers,
        )
        thetas = np.array([t.theta for t in result["trials"]])
        distance = np.abs(thetas[:, None] - thetas[None]).max(axis=2) + np.eye(n_workers)
        result["distinct"] = bool(distance.min() > 1e-9)
        infos = [json.loads(t.info_json) for t in sorted(result["trials"], key=lambda t: t.id)]
        result["batch_sizes"] = [i["batch_size"] for i in infos if i["batch_position"] == 0]  # in order
        result["memo"] = memo_stats(later_asks(result["trials"]))
        bursts.append(result)
        studies.close()
        done(n_workers)
    return {
        "cold": cold,
        "sequential": sequential,
        "sequential_memo": memo_stats(later_asks(sequential_trials)),
        "bursts": bursts,
    }


def tables(results: dict, n_workers: int, title: str) -> str:
    cold = float(np.median(results["cold"]))
    sequential = results["sequential"]
    lines = [
        f"### {title}",
        "",
        "| measurement | seconds |",
        "|---|---|",
        f"| (a) one cold ask, median of {len(results['cold'])} "
        f"({', '.join(f'{c:.3f}' for c in results['cold'])}) | {cold:.3f} |",
        f"| (b) {n_workers} asks one after another: total | {sum(sequential):.3f} |",
        f"| (b) each of them | {', '.join(f'{s:.3f}' for s in sequential)} |",
        "",
        f"| (c) burst | when each of the {n_workers} got its theta [s] | slowest [s] | slowest / cold ask "
        "| batches | distinct | memo hit rate, asks 2.. | summary p50 / max [ms] | heartbeat p50 / max [ms] "
        "| reads |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r, burst in enumerate(results["bursts"]):
        hits, points = burst["memo"]
        reads = burst["reads"]
        summary, heartbeat = np.array(reads["summary"]) * 1e3, np.array(reads["heartbeat"]) * 1e3
        lines.append(
            f"| {r + 1} | {', '.join(f'{t:.2f}' for t in sorted(burst['answered_at']))} | {burst['slowest']:.3f} "
            f"| {burst['slowest'] / cold:.2f} | {' + '.join(map(str, burst['batch_sizes']))} "
            f"| {'yes' if burst['distinct'] else 'NO'} | {hits / max(points, 1):.1%} ({hits}/{points}) "
            f"| {np.median(summary):.2f} / {summary.max():.2f} | {np.median(heartbeat):.2f} / {heartbeat.max():.2f} "
            f"| {len(summary) + len(heartbeat)} |"
        )
    ratios = [b["slowest"] / cold for b in results["bursts"]]
    hits, points = results["sequential_memo"]
    lines += [
        "",
        f"Slowest of the burst / one cold ask, median over {len(ratios)} bursts: **{np.median(ratios):.2f}**. "
        f"Memo hit rate of the asks 2..{n_workers} of (b): {hits / max(points, 1):.1%} ({hits}/{points} "
        "DIRECT points whose m(D, theta) an earlier ask of the data version had computed).",
    ]
    return "\n".join(lines)


SETTINGS = {
    "DIRECT warm-started from the data version's base search (as the optimizer runs)": 0.1,
    "memo alone: every ask a DIRECT search from the whole box (ACQUISITION_REFINE_FRACTION = 0)": 0.0,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-complete", type=int, default=20)
    parser.add_argument("--workers", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", default=None, help="also write the tables to this Markdown file")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    started = time.monotonic()
    texts = []
    with tempfile.TemporaryDirectory(prefix="mboa-burst-") as tmp:
        workdir = Path(tmp)
        base = workdir / "study.db"
        # Bars on stderr, only on a terminal (disable=None): the study's history, then the measured asks.
        with tqdm(total=args.n_complete, desc="MBOA cart-pole history", unit="trial", disable=None) as bar:
            build_study(base, args.n_complete, args.seed, bar)
        bar = tqdm(
            total=len(SETTINGS) * asks_of_run(args.workers, args.repeats),
            desc="cold asks and bursts",
            unit="ask",
            disable=None,
        )
        for title, fraction in SETTINGS.items():
            mboa_optimizer.ACQUISITION_REFINE_FRACTION = fraction
            texts.append(tables(run(base, workdir, args.workers, args.repeats, bar), args.workers, title))
        bar.close()
        mboa_optimizer.ACQUISITION_REFINE_FRACTION = SETTINGS[next(iter(SETTINGS))]
    load_after = os.getloadavg()
    spec = preset()
    text = "\n\n".join(texts)
    context = (
        f"cart-pole preset: horizon {spec.model.horizon}, {spec.model.rollouts} model rollouts, DIRECT budget "
        f"{spec.acquisition.budget} (locally_biased={spec.acquisition.locally_biased}), GP restarts "
        f"{mboa_optimizer.gp_restarts(spec.gp.restarts, args.n_complete)}; study: seed {args.seed}, "
        f"{args.n_complete} complete trials (run with the "
        "warm-started search) and 1 running; every measurement on a copy of the study in a new Studies "
        f"(nothing computed ahead, prefetch off); burst through Studies.ask from {args.workers} threads, "
        f"{os.cpu_count()} ask threads; reads every 10 ms from one more thread. Before this change the "
        f"{args.workers}th of {args.workers} concurrent asks waited about {args.workers} cold asks, and reads "
        "waited behind them (up to 28.6 s measured during a burst of 16).\n"
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"numpy {np.__version__}, BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS')}; load average (1, 5, "
        f"15 min) {', '.join(f'{v:.2f}' for v in load_before)} before and "
        f"{', '.join(f'{v:.2f}' for v in load_after)} after; benchmark wall time "
        f"{time.monotonic() - started:.0f} s."
    )
    print(text)
    print()
    print(context)
    if args.write:
        target = (
            f"Target: {args.workers} workers asking one cart-pole MBOA study at the same moment, at "
            f"{args.n_complete} completed trials, all have their thetas within 2x the time of one cold ask."
        )
        write_result(
            args.write,
            "Burst of concurrent asks on one study",
            "mboa.bench.ask_burst",
            argv,
            text,
            context,
            target,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

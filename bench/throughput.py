"""Server throughput: completed ask-tell cycles per second with 1 and 8 workers on one MBOA study, and with
1 and 4 studies, against a real server process over HTTP.

A real ``mboa serve`` (defaults: compute processes one per ask thread plus one for the background
suggestion, prefetch on) on a temporary SQLite file. Each study is the cart-pole preset (MBOA, horizon
1000), first filled with ``--warm`` episodes by one worker (not timed), so that every timed ask is
answered by expected improvement under the learned model. Then, timed, the workers (processes, as
``mboa worker`` runs them, each with its own HTTP client) loop ask, run the episode (the cart-pole
simulator), tell, until each study has ``--tells`` more completed trials. (Worker threads of one process
would share its GIL: a balancing episode is 1000 steps of the simulator in Python, and 8 such threads
measured the benchmark's own interpreter, not the server.) Every setting starts from the same number of trials per
study, so the asks of all settings are of the same sizes.

    python -m mboa.bench.throughput [--tells 24] [--warm 10] [--repeats 2] [--write docs/results/throughput.md]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np
from tqdm import tqdm

from mboa.bench.demo import _free_port, start_server
from mboa.bench.results import print_above, write_result
from mboa.client.http import Client
from mboa.client.policies import Policy
from mboa.client.worker import run_episode
from mboa.sims.cartpole import CartPoleEnv, preset

SETTINGS = (("1 study, 1 worker", 1, 1), ("1 study, 8 workers", 1, 8), ("4 studies, 1 worker each", 4, 4))


def _serve(tmp: str) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    server = start_server(f"sqlite:///{tmp}/t.db", port, ["--no-zenoh"], os.devnull, env=env)
    return server, f"http://127.0.0.1:{port}"


def _episode(spec, study, rng) -> None:
    trial = study.ask()
    ret, trajectory = run_episode(
        CartPoleEnv(), Policy(spec.policy), np.asarray(trial.theta), rng, spec.model.horizon
    )
    study.tell(trial, ret, trajectory)


def _worker(url: str, spec, w: int, seed: int, remaining, lock, ready, go) -> None:
    """One worker process: ask, run the episode, tell, while its study has trials left to take."""
    own = Client(url)
    study, rng = own.get_study(spec.name), np.random.default_rng([seed, 100 + w])
    ready.release()
    go.wait()
    while True:
        with lock:
            if remaining.value <= 0:
                break
            remaining.value -= 1
        _episode(spec, study, rng)
    own.close()


def run(n_studies: int, n_workers: int, tells: int, warm: int, seed: int) -> tuple[float, int]:
    """(seconds, tells) for ``tells`` more completed trials in each of ``n_studies`` studies, by ``n_workers``
    worker processes (as ``mboa worker`` runs them: each its own interpreter, so their simulators do not
    share one GIL), timed from the moment every worker has connected."""
    context = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="mboa-bench-") as tmp:
        server, url = _serve(tmp)
        workers = []
        try:
            client = Client(url)
            specs = [preset(name=f"t{k}", seed=seed + k) for k in range(n_studies)]
            for k, spec in enumerate(specs):  # the warm-up: one worker, not timed
                study, rng = client.create_study(spec), np.random.default_rng([seed, k])
                for _ in range(warm):
                    _episode(spec, study, rng)
            client.close()
            remaining = [context.Value("i", tells) for _ in specs]
            locks = [context.Lock() for _ in specs]
            ready, go = context.Semaphore(0), context.Event()
            for w in range(n_workers):
                k = w % n_studies
                args = (url, specs[k], w, seed, remaining[k], locks[k], ready, go)
                workers.append(context.Process(target=_worker, args=args, daemon=True))
                workers[-1].start()
            for _ in workers:
                ready.acquire()
            started = time.perf_counter()
            go.set()
            for process in workers:
                process.join()
            seconds = time.perf_counter() - started
            failed = [p.exitcode for p in workers if p.exitcode != 0]
            if failed:
                raise RuntimeError(f"worker processes failed: exit codes {failed}")
            return seconds, tells * n_studies
        finally:
            for process in workers:
                if process.is_alive():
                    process.kill()
            server.terminate()
            server.wait(timeout=60)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tells", type=int, default=24, help="timed completed trials per study")
    parser.add_argument("--warm", type=int, default=10, help="trials per study before the timing starts")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    started = time.perf_counter()
    rates: dict[str, list[float]] = {name: [] for name, _, _ in SETTINGS}
    # A bar of runs (repeats x settings) on stderr, only on a terminal (disable=None); each run's line is
    # printed above it.
    bar = tqdm(total=args.repeats * len(SETTINGS), desc="server throughput", unit="run", disable=None)
    for repeat in range(args.repeats):
        for name, n_studies, n_workers in SETTINGS:
            bar.set_postfix_str(name)
            seconds, count = run(n_studies, n_workers, args.tells, args.warm, args.seed + 10 * repeat)
            rates[name].append(count / seconds)
            print_above(
                bar, f"{name}: {count} tells in {seconds:.1f} s = {count / seconds:.2f} per s", flush=True
            )
            bar.update()
    bar.close()
    base = np.median(rates[SETTINGS[0][0]])
    lines = [
        "| setting | tells per second (each repeat) | median | / 1 study, 1 worker |",
        "|---|---|---|---|",
    ]
    for name, _, _ in SETTINGS:
        median = float(np.median(rates[name]))
        each = ", ".join(f"{r:.2f}" for r in rates[name])
        lines.append(f"| {name} | {each} | {median:.2f} | {median / base:.2f}x |")
    table = "\n".join(lines)
    context = (
        f"Cart-pole preset (MBOA, horizon 1000), {args.warm} trials per study before timing, then {args.tells} "
        "completed trials per study timed; workers are processes (spawned, each with its own HTTP client, "
        "timed once all have connected), running the cart-pole simulator; a real `mboa serve` (default compute "
        "processes, prefetch on) over loopback, BLAS pinned to one thread.\n"
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; load average "
        f"before {load_before[0]:.2f}, after {os.getloadavg()[0]:.2f}; wall time {time.perf_counter() - started:.0f} s."
    )
    print(table)
    print(context)
    if args.write:
        write_result(args.write, "Server throughput", "mboa.bench.throughput", argv, table, context)
    return 0


if __name__ == "__main__":
    sys.exit(main())

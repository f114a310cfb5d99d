"""HTTP against Zenoh, side by side on one server: ready asks, 1000-step tells, and a burst of cold asks.

One ``mboa serve`` process serves both transports on one ``Studies`` (HTTP on a loopback port, Zenoh
listening on another); the clients run in this process, one client (and for Zenoh one session) per worker
thread, as separate workers would have.

1. **Ready asks**: ask + tell round trips per second, and the latency of each ask and each tell (p50 and
   p99), with 1, 4 and 16 concurrent workers. The study's asks are ready by construction: a BOA study
   inside its initial design (``n_random`` = 1000) answers every ask with a random theta and no
   computation, and each tell carries the return alone, so what is measured is the transport and the
   store's commit, not the optimizer. Every (transport, workers) pair gets a fresh study.
2. **A 1000-step tell**: the bytes a cart-pole trajectory of 1000 steps takes on the wire (the HTTP JSON
   body against the binary tell of ``mboa.client.wire``) and the tell's latency, one worker.
3. **A burst of cold asks** (the batched asks of ``mboa.service.studies``): an MBOA cart-pole study with
   20 complete trials (``mboa.bench.ask_burst.build_study``) on a freshly started server, so nothing is
   computed ahead: one cold ask, 8 asks one after another, and 8 workers asking at the same moment
   (``mboa.bench.ask_burst.measure_burst``); each measurement on a new server started from a copy of the
   study's file.

    python -m mboa.bench.transport [--seconds 3] [--workers 1,4,16] [--write docs/results/transport.md]
"""

from __future__ import annotations

import os

# One BLAS thread per process, as ``mboa serve`` sets it (the server inherits this environment).
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mboa.bench.ask_burst import STUDY as BURST_STUDY  # noqa: E402
from mboa.bench.ask_burst import build_study, measure_burst  # noqa: E402
from mboa.bench.demo import _free_port, start_server  # noqa: E402
from mboa.bench.results import print_above, write_result  # noqa: E402
from mboa.client import Client, ZenohClient  # noqa: E402
from mboa.client.schema import InitialDesign, TellRequest, Trajectory  # noqa: E402
from mboa.client.wire import encode_tell  # noqa: E402
from mboa.sims.cartpole import preset  # noqa: E402

TRANSPORTS = ("http", "zenoh")


@contextmanager
def server(db_path: Path, log_path: Path):
    """A ``mboa serve`` process on ``db_path``; yields (HTTP URL, Zenoh endpoint)."""
    http_port = _free_port()
    url, endpoint = f"http://127.0.0.1:{http_port}", f"tcp/127.0.0.1:{_free_port()}"
    flags = ["--zenoh-listen", endpoint, "--log-level", "warning"]
    failure = f"the server did not start; see {log_path}"
    process = start_server(f"sqlite:///{db_path}", http_port, flags, log_path, failure)
    try:
        yield url, endpoint
    finally:
        process.terminate()
        process.wait(timeout=30)


def open_client(transport: str, url: str, endpoint: str):
    return Client(url) if transport == "http" else ZenohClient(endpoint)


def percentiles(seconds: list[float]) -> tuple[float, float]:
    values = np.asarray(seconds) * 1e3
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


# -- 1. ready asks -------------------------------------------------------------------------------------------
def ready_round_trips(transport: str, url: str, endpoint: str, name: str, workers: int, seconds: float):
    """``workers`` threads, each with its own client, ask and tell for ``seconds``."""
    spec = preset(name=name, algorithm="boa").model_copy(
        update={"initial_design": InitialDesign(n_random=1000)}
    )
    with open_client(transport, url, endpoint) as client:
        client.create_study(spec)
    clients = [open_client(transport, url, endpoint) for _ in range(workers)]
    asks: list[list[float]] = [[] for _ in range(workers)]
    tells: list[list[float]] = [[] for _ in range(workers)]
    start = threading.Barrier(workers + 1)
    stop = threading.Event()
    budget = 950 // workers  # stay inside the initial design: every ask is a random theta, nothing computed

    def work(k: int) -> None:
        study = clients[k].get_study(name)
        study.ask(worker_id=f"warm-{k}")  # connections and sessions warm, not timed
        start.wait()
        while not stop.is_set() and len(asks[k]) < budget:
            started = time.perf_counter()
            trial = study.ask(worker_id=f"w{k}")
            asked = time.perf_counter()
            study.tell(trial, float(k))
            asks[k].append(asked - started)
            tells[k].append(time.perf_counter() - asked)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(workers)]
    for thread in threads:
        thread.start()
    start.wait()
    began = time.perf_counter()
    stop.wait(seconds)
    stop.set()
    for thread in threads:
        thread.join()
    elapsed = time.perf_counter() - began
    for client in clients:
        client.close()
    all_asks = [s for per in asks for s in per]
    all_tells = [s for per in tells for s in per]
    return {
        "round_trips": len(all_asks),
        "per_second": len(all_asks) / elapsed,
        "ask_ms": percentiles(all_asks),
        "tell_ms": percentiles(all_tells),
    }


# -- 2. a 1000-step tell -------------------------------------------------------------------------------------
def cartpole_trajectory(steps: int, seed: int) -> Trajectory:
    """A trajectory of cart-pole's shapes (4 state variables, 1 action); the values do not matter here."""
    rng = np.random.default_rng(seed)
    states = rng.uniform(-0.05, 0.05, (steps + 1, 4))
    return Trajectory(
        states=states.tolist(),
        actions=rng.uniform(-1, 1, (steps, 1)).tolist(),
        rewards=rng.uniform(29, 30, steps).tolist(),
        terminated=False,
    )


def long_tells(transport: str, url: str, endpoint: str, name: str, repeats: int) -> dict:
    spec = preset(name=name, algorithm="boa").model_copy(
        update={"initial_design": InitialDesign(n_random=1000)}
    )
    trajectory = cartpole_trajectory(1000, seed=0)
    latencies = []
    with open_client(transport, url, endpoint) as client:
        study = client.create_study(spec)
        total = float(np.sum(trajectory.arrays()[2]))  # a tell's return is its rewards' sum
        study.tell(study.ask(worker_id="warm"), total, trajectory)
        for _ in range(repeats):
            trial = study.ask(worker_id="w")
            started = time.perf_counter()
            study.tell(trial, total, trajectory)
            latencies.append(time.perf_counter() - started)
    if transport == "http":
        body = TellRequest(return_=1.0, trajectory=trajectory).model_dump(mode="json", by_alias=True)
        size = len(json.dumps(body).encode())
    else:
        size = len(encode_tell(1.0, trajectory))
    return {"bytes": size, "tell_ms": percentiles(latencies)}


# -- 3. a burst of cold asks -------------------------------------------------------------------------------
def cold_asks(transport: str, base: Path, workdir: Path, workers: int) -> dict:
    """One cold ask, ``workers`` asks in sequence, and a burst of ``workers``: each on a new server."""
    results = {}
    for kind in ("one", "sequence", "burst"):
        db = workdir / f"{transport}-{kind}.db"
        shutil.copy(base, db)
        with server(db, workdir / "server.log") as (url, endpoint):
            clients = [open_client(transport, url, endpoint) for _ in range(workers)]
            studies = [c.get_study(BURST_STUDY) for c in clients]
            studies[0].summary()  # sessions open and warm
            if kind == "burst":
                by_worker = {f"worker-{k}": studies[k] for k in range(workers)}  # measure_burst's worker ids
                burst = measure_burst(lambda wid, s=by_worker: s[wid].ask(worker_id=wid), None, workers)
                thetas = {tuple(t.theta) for t in burst["trials"]}
                assert len(thetas) == workers, "every worker of a burst gets its own theta"
                results["burst_s"] = burst["slowest"]
            else:
                count = 1 if kind == "one" else workers
                started = time.perf_counter()
                for k in range(count):
                    studies[0].ask(worker_id=f"seq-{k}")
                results[f"{kind}_s"] = time.perf_counter() - started
            for c in clients:
                c.close()
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="duration of each ready-ask run")
    parser.add_argument("--workers", default="1,4,16", help="concurrent workers of the ready-ask runs")
    parser.add_argument("--tell-repeats", type=int, default=30)
    parser.add_argument("--burst-workers", type=int, default=8)
    parser.add_argument("--write", metavar="FILE", help="write the tables to this Markdown file")
    args = parser.parse_args(argv)
    worker_counts = [int(w) for w in args.workers.split(",")]

    ready, tells, cold = {}, {}, {}
    # A bar of the runs (ready-ask runs, 1000-step tells, the burst study's 20 trials counted as one, the
    # bursts) on stderr, only on a terminal (disable=None); advanced between the runs, the progress lines
    # printed above it.
    bar = tqdm(
        total=len(worker_counts) * len(TRANSPORTS) + 2 * len(TRANSPORTS) + 1,
        desc="HTTP and Zenoh",
        unit="run",
        disable=None,
    )
    with tempfile.TemporaryDirectory(prefix="mboa-transport-") as tmp:
        workdir = Path(tmp)
        with server(workdir / "ready.db", workdir / "server.log") as (url, endpoint):
            for workers in worker_counts:
                for transport in TRANSPORTS:
                    bar.set_postfix_str(f"ready asks, {transport}, {workers} workers")
                    name = f"ready-{transport}-{workers}"
                    ready[transport, workers] = ready_round_trips(
                        transport, url, endpoint, name, workers, args.seconds
                    )
                    print_above(
                        bar, transport, workers, ready[transport, workers], file=sys.stderr, flush=True
                    )
                    bar.update()
            for transport in TRANSPORTS:
                bar.set_postfix_str(f"1000-step tells, {transport}")
                tells[transport] = long_tells(
                    transport, url, endpoint, f"tell-{transport}", args.tell_repeats
                )
                print_above(bar, transport, tells[transport], file=sys.stderr, flush=True)
                bar.update()
        base = workdir / "burst.db"
        bar.set_postfix_str("the burst's MBOA study")
        build_study(base, n_complete=20, seed=0)
        bar.update()
        for transport in TRANSPORTS:
            bar.set_postfix_str(f"cold asks, {transport}")
            cold[transport] = cold_asks(transport, base, workdir, args.burst_workers)
            print_above(bar, transport, cold[transport], file=sys.stderr, flush=True)
            bar.update()
    bar.close()

    lines = [
        "## Ready asks: ask + tell round trips",
        "",
        "A BOA study inside its initial design (every ask a random theta, nothing computed; a tell carries the "
        "return alone), one client per worker thread, each run for "
        f"{args.seconds:g} s (or 950 round trips).",
        "",
        "| workers | transport | round trips / s | ask p50 [ms] | ask p99 [ms] | tell p50 [ms] | tell p99 [ms] |",
        "|---|---|---|---|---|---|---|",
    ]
    for workers in worker_counts:
        for transport in TRANSPORTS:
            r = ready[transport, workers]
            lines.append(
                f"| {workers} | {transport} | {r['per_second']:.0f} | {r['ask_ms'][0]:.2f} | {r['ask_ms'][1]:.2f} "
                f"| {r['tell_ms'][0]:.2f} | {r['tell_ms'][1]:.2f} |"
            )
    one = min(worker_counts)
    lines += [
        "",
        f"Targets (p50 of a ready ask, {one} worker): Zenoh at most 2 ms, measured "
        f"{ready['zenoh', one]['ask_ms'][0]:.2f} ms; HTTP at most 5 ms, measured "
        f"{ready['http', one]['ask_ms'][0]:.2f} ms. With more workers the round trips of both transports "
        "level off where one server process (its Python, one core at a time) and this load generator share "
        "the machine's two cores, and the latencies grow by queueing; which of the two saturates first was "
        "not profiled.",
    ]
    lines += [
        "",
        "## A 1000-step cart-pole tell",
        "",
        f"One worker, {args.tell_repeats} tells (states 1001 x 4, actions 1000 x 1, rewards 1000).",
        "",
        "| transport | payload [bytes] | tell p50 [ms] | tell p99 [ms] |",
        "|---|---|---|---|",
    ]
    for transport in TRANSPORTS:
        t = tells[transport]
        lines.append(f"| {transport} | {t['bytes']:,} | {t['tell_ms'][0]:.2f} | {t['tell_ms'][1]:.2f} |")
    http, zen = tells["http"], tells["zenoh"]
    lines += [
        "",
        f"The binary tell is {http['bytes'] / zen['bytes']:.1f}x smaller and its median "
        f"{http['tell_ms'][0] / zen['tell_ms'][0]:.1f}x faster.",
        "",
        f"## A burst of {args.burst_workers} cold asks",
        "",
        "MBOA on cart-pole with 20 complete trials and one running, each column on a freshly started server "
        "(nothing computed ahead).",
        "",
        f"| transport | one cold ask [s] | {args.burst_workers} asks one after another [s] | "
        f"{args.burst_workers} at once: the last answered [s] | last of the burst / one cold ask |",
        "|---|---|---|---|---|",
    ]
    for transport in TRANSPORTS:
        c = cold[transport]
        lines.append(
            f"| {transport} | {c['one_s']:.3f} | {c['sequence_s']:.3f} | {c['burst_s']:.3f} | "
            f"{c['burst_s'] / c['one_s']:.2f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        load = os.getloadavg()
        context = (
            f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at the end; one BLAS thread; "
            f"Python {platform.python_version()}."
        )
        argv_text = sys.argv[1:] if argv is None else argv
        write_result(
            args.write, "HTTP and Zenoh, side by side", "mboa.bench.transport", argv_text, text, context
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

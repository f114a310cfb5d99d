"""A bounded soak: many HTTP and Zenoh workers asking and telling on one server for a fixed time.

One ``mboa serve`` process (HTTP and Zenoh on free loopback ports, SQLite in a temporary directory) serves:

- cheap BOA studies (cart-pole's shapes, no model section, inside their initial design: every ask is a
  random theta, so what is exercised is the transports, the study bookkeeping and the store, not the
  optimizer). The workers are spread over ``--lanes`` lanes of studies so that no study's ask queue is the
  bottleneck; a lane's study holds ``--cheap-trials`` trials, and when it is finished its workers go on to
  the lane's next study (created by whichever worker gets there first). Every tell carries a
  ``--steps``-step trajectory;
- one MBOA study (the cart-pole preset, a small acquisition budget) worked by one HTTP and one Zenoh worker
  that run real cart-pole episodes, so model fits, rollouts and the prefetch compute throughout.

``--http-workers`` and ``--zenoh-workers`` threads (each with its own client from ``mboa.client.connect``;
in a few worker processes, so that the load generator is not one GIL) run ask/tell loops for ``--warm-up``
seconds and then ``--seconds`` more: the warm-up is the same load, in which the server's thread pools, its
allocator's arenas and the first studies reach their working size; the RSS is judged after it.
This process meanwhile samples the server's RSS (and the PSS of it with its child processes, the JSON
parsers) every second (psutil) and times ``/healthz`` and a study read every 100 ms. Measured: errors of
every kind, the longest time a worker went without completing a round trip (a deadlock shows as a worker
stuck until the end), asks and tells per second, the RSS over time and its slope over the seconds after
the warm-up ("flat after warm-up"; also per tell made in them), the p50/p99/max of ``/healthz`` and of the
read (over the whole run), the server's CPU share, and that every acknowledged tell is in the server's
counts at the end.

    python -m mboa.bench.soak --seconds 60 --http-workers 64 --zenoh-workers 16 --out docs/results/reliability.md
"""

from __future__ import annotations

import os

# One BLAS thread per process, as ``mboa serve`` sets it (the server and the worker processes inherit it).
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import multiprocessing  # noqa: E402
import platform  # noqa: E402
import queue  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import zlib  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

MODULE = "mboa.bench.soak"
HEALTH_EVERY = 0.1  # seconds between /healthz (and read) samples
RSS_EVERY = 1.0
SLOW_SECONDS = 2.0  # requests slower than this are listed with when they started


# -- the results file: each bench writes its own section ---------------------------------------------------
RELIABILITY_TITLE = "Reliability"
RELIABILITY_INTRO = (
    "Sections written by `bench/soak.py` and `bench/hostile.py` (each replaces its own, between its markers) "
    "on this project's 2-core development machine, which is shared and noisy: each section names its commit "
    "and the machine's load."
)


def write_section(path: str, key: str, text: str) -> None:
    """Replace the section ``key`` (between ``<!-- key -->`` and ``<!-- /key -->``) of the Markdown file
    ``path``, or append it; the file is created with a title when missing."""
    start, end = f"<!-- {key} -->", f"<!-- /{key} -->"
    block = f"{start}\n{text.rstrip()}\n{end}\n"
    try:
        current = Path(path).read_text()
    except FileNotFoundError:
        current = f"# {RELIABILITY_TITLE}\n\n{RELIABILITY_INTRO}\n\n"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end) + r"\n?", re.S)
    if pattern.search(current):
        updated = pattern.sub(lambda _: block, current, count=1)
    else:
        updated = current.rstrip() + "\n\n" + block
    Path(path).write_text(updated)


def command_line(module: str, argv: list[str] | None) -> str:
    return " ".join(["python", "-m", module, *(sys.argv[1:] if argv is None else argv)])


def machine_line(load_before: tuple[float, ...], load_after: tuple[float, ...]) -> str:
    return (
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; load average "
        f"(1/5/15 min) {'/'.join(f'{v:.2f}' for v in load_before)} before, "
        f"{'/'.join(f'{v:.2f}' for v in load_after)} after; one BLAS thread; Python "
        f"{platform.python_version()}; commit {git_commit()}."
    )


def git_commit() -> str:
    """The commit the bench ran on, with ``+changes`` when the working tree differs from it."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + (" with uncommitted changes" if dirty else "")


def percentile_ms(seconds: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(seconds) * 1e3, q)) if seconds else float("nan")


# -- the studies ------------------------------------------------------------------------------------------
def cheap_spec(lane: int, generation: int, trials: int):
    from mboa.client.schema import InitialDesign
    from mboa.sims.cartpole import preset

    return preset(
        name=f"soak-{lane}-{generation}",
        algorithm="boa",
        model=None,
        initial_design=InitialDesign(n_random=1000),
        max_trials=min(trials, 1000),  # inside the initial design: every ask is a random theta
    )


def mboa_spec(generation: int, trials: int):
    from mboa.sims.cartpole import preset

    return preset(name=f"soak-mboa-{generation}", acquisition={"budget": 60}, max_trials=trials)


def random_trajectory(steps: int, seed: int):
    from mboa.client.schema import Trajectory

    rng = np.random.default_rng(seed)
    return Trajectory.from_arrays(
        rng.uniform(-0.05, 0.05, (steps + 1, 4)),
        rng.uniform(-1, 1, (steps, 1)),
        rng.uniform(0, 1, steps),
        False,
    )


# -- the workers (in worker processes) --------------------------------------------------------------------
class Tally:
    """What one worker thread did."""

    def __init__(self):
        self.asks, self.tells = 0, 0
        self.ask_seconds: list[float] = []
        self.tell_seconds: list[float] = []
        self.errors: Counter = Counter()
        self.examples: list[str] = []
        self.told: dict[str, set[int]] = {}
        self.longest_gap = 0.0
        self.tells_warm = 0  # tells when the warm-up ended
        self.finished_studies = 0
        self.slow: list[tuple[float, str, str, float]] = []  # (start since go, operation, study, seconds)
        self.t0 = 0.0

    def timed(self, operation: str, study: str, started: float, ended: float) -> None:
        if ended - started > SLOW_SECONDS and len(self.slow) < 20:
            self.slow.append((started - self.t0, operation, study, ended - started))

    def error(self, error: BaseException) -> None:
        from mboa.client import ServiceError

        kind = type(error).__name__
        if isinstance(error, ServiceError):
            kind = f"{error.status} {error.code}"
        self.errors[kind] += 1
        if len(self.examples) < 3:
            self.examples.append(f"{kind}: {str(error)[:300]}")


def _worker_thread(kind, address, worker_id, lane, tally, go, stop, options) -> None:
    from mboa.client import StudyFinishedError, connect

    try:
        client = connect(address, timeout=30, retry_seconds=15)
    except Exception as error:  # noqa: BLE001 - every failure is counted
        tally.error(error)
        return
    seed = zlib.crc32(worker_id.encode())
    rng = np.random.default_rng(seed)
    generation = 0
    if kind == "mboa":
        from mboa.client.policies import Policy
        from mboa.client.worker import run_episode
        from mboa.sims.cartpole import CartPoleEnv

        env = CartPoleEnv()
        make_spec = lambda g: mboa_spec(g, options["mboa_trials"])  # noqa: E731
    else:
        trajectory = random_trajectory(options["steps"], seed) if options["steps"] else None
        make_spec = lambda g: cheap_spec(lane, g, options["cheap_trials"])  # noqa: E731
    study = None
    go.wait()
    last = tally.t0 = time.monotonic()
    warm = tally.t0 + options["warm_up"]
    try:
        while not stop.is_set():
            if warm is not None and time.monotonic() >= warm:
                tally.tells_warm, warm = tally.tells, None
            try:
                if study is None:
                    study = client.create_study(make_spec(generation))
                started = time.monotonic()
                trial = study.ask(worker_id=worker_id, lease_seconds=60)
                asked = time.monotonic()
                tally.asks += 1
                tally.ask_seconds.append(asked - started)
                tally.timed("ask", study.name, started, asked)
                if kind == "mboa":
                    policy = Policy(study.spec.policy)
                    ret, episode = run_episode(env, policy, np.asarray(trial.theta), rng, 1000)
                else:
                    ret, episode = float(np.sum(trajectory.arrays()[2])), trajectory  # its rewards' sum
                telling = time.monotonic()
                study.tell(trial, ret, episode)
                now = time.monotonic()
                tally.tells += 1
                tally.tell_seconds.append(now - telling)
                tally.timed("tell", study.name, telling, now)
                tally.told.setdefault(study.name, set()).add(trial.id)
                tally.longest_gap = max(tally.longest_gap, now - last)
                last = now
            except StudyFinishedError:
                tally.finished_studies += 1
                generation += 1
                study = None
            except Exception as error:  # noqa: BLE001 - every failure is counted, and the loop goes on
                tally.error(error)
                time.sleep(0.05)
    finally:
        tally.longest_gap = max(tally.longest_gap, time.monotonic() - last)
        client.close()


def worker_process(kind, address, ids, lanes, options, go, results) -> None:
    """Threads for ``ids`` (one per worker id) on ``address``; puts one summary per thread on ``results``."""
    if options.get("workers_nice"):  # the load generators give the server the CPU first (see --workers-nice)
        os.nice(options["workers_nice"])
    # What the threads import, imported here before they start: with sixteen threads importing at once, one
    # died of a RecursionError in numpy's lazy import of numpy.random in a 600 s soak (mboa/__init__.py now
    # imports numpy.random first; these imports keep the threads from importing anything concurrently).
    import mboa.client  # noqa: F401
    import mboa.client.worker  # noqa: F401
    import mboa.sims.cartpole  # noqa: F401

    go_here, stop = threading.Event(), threading.Event()
    tallies = [Tally() for _ in ids]
    threads = []
    for k, worker_id in enumerate(ids):
        thread_kind = "mboa" if worker_id.endswith("-mboa") else kind
        threads.append(
            threading.Thread(
                target=_worker_thread,
                args=(thread_kind, address, worker_id, lanes[k], tallies[k], go_here, stop, options),
                daemon=True,
            )
        )
    for thread in threads:
        thread.start()
    go.wait()
    go_here.set()
    time.sleep(options["warm_up"] + options["seconds"])
    stop.set()
    stuck = 0
    deadline = time.monotonic() + 40  # a round trip under way ends within the clients' timeouts
    for thread in threads:
        thread.join(max(deadline - time.monotonic(), 0))
        stuck += thread.is_alive()
    for worker_id, tally in zip(ids, tallies, strict=True):
        results.put(
            {
                "worker": worker_id,
                "transport": kind,
                "asks": tally.asks,
                "tells": tally.tells,
                "tells_warm": tally.tells_warm,
                "ask_seconds": tally.ask_seconds,
                "tell_seconds": tally.tell_seconds,
                "errors": dict(tally.errors),
                "examples": tally.examples,
                "told": {name: sorted(ids_) for name, ids_ in tally.told.items()},
                "longest_gap": tally.longest_gap,
                "finished_studies": tally.finished_studies,
                "slow": tally.slow,
            }
        )
    results.put({"stuck": stuck})


# -- sampling the server ----------------------------------------------------------------------------------
def tree_memory(process) -> tuple[int, int]:
    """(the RSS of a process, the PSS of it and its child processes together) in bytes. The children (a
    server's JSON parsing workers) share pages with it; PSS counts each shared page once across them."""
    import psutil

    rss, total = process.memory_info().rss, process.memory_full_info().pss
    for child in process.children(recursive=True):
        with contextlib.suppress(psutil.Error):  # a child that ended meanwhile
            total += child.memory_full_info().pss
    return rss, total


def tree_cpu(process) -> float:
    """User + system CPU seconds of a process and of its living child processes."""
    import psutil

    total = sum(process.cpu_times()[:2])
    for child in process.children(recursive=True):
        with contextlib.suppress(psutil.Error):
            total += sum(child.cpu_times()[:2])
    return total


def sample_server(
    pid: int, url: str, read_path: str, stop: threading.Event, out: dict
) -> list[threading.Thread]:
    import httpx
    import psutil

    process = psutil.Process(pid)
    out.update(rss=[], health=[], read=[], health_errors=[], t0=time.monotonic())
    out["cpu0"], out["machine0"] = tree_cpu(process), psutil.cpu_times()

    def rss() -> None:
        while not stop.is_set():
            try:
                out["rss"].append((time.monotonic() - out["t0"], *tree_memory(process)))
            except psutil.Error as error:
                out["health_errors"].append(f"rss: {error}")
            stop.wait(RSS_EVERY)
        try:  # the server's CPU time over the run, and the machine's busy share
            out["cpu"] = tree_cpu(process) - out["cpu0"]
            now, before = psutil.cpu_times(), out["machine0"]
            busy = sum(now) - now.idle - (sum(before) - before.idle)
            out["machine_busy"] = busy / max(sum(now) - sum(before), 1e-9)
            out["cpu_seconds"] = time.monotonic() - out["t0"]
        except psutil.Error:
            pass

    def health() -> None:
        with httpx.Client(base_url=url, timeout=30) as http:
            while not stop.is_set():
                for path, samples in (("/healthz", out["health"]), (read_path, out["read"])):
                    started = time.perf_counter()
                    try:
                        status = http.get(path).status_code
                        if status != 200:
                            out["health_errors"].append(f"GET {path}: {status}")
                    except httpx.HTTPError as error:
                        out["health_errors"].append(f"GET {path}: {type(error).__name__}: {error}")
                    samples.append(time.perf_counter() - started)
                stop.wait(HEALTH_EVERY)

    threads = [threading.Thread(target=f, daemon=True) for f in (rss, health)]
    for thread in threads:
        thread.start()
    return threads


def rss_slope(samples: list[tuple[float, int]], after: float = 0.0) -> tuple[float, float]:
    """(slope in MB per minute of a least-squares line through the samples from ``after`` seconds on, the
    same through all of them)."""
    times = np.array([sample[0] for sample in samples])
    mb = np.array([sample[1] for sample in samples]) / 2**20
    late = times >= after
    fit = lambda t, y: float(np.polyfit(t / 60, y, 1)[0]) if len(t) >= 3 else float("nan")  # noqa: E731
    return fit(times[late], mb[late]), fit(times, mb)


# -- the run ---------------------------------------------------------------------------------------------
def split(ids: list[str], per_process: int) -> list[list[str]]:
    return [ids[k : k + per_process] for k in range(0, len(ids), per_process)]


def run(args) -> dict:
    import httpx

    from mboa.bench.demo import _free_port, start_server

    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="mboa-soak-") as tmp:
        http_port = _free_port()
        url, endpoint = f"http://127.0.0.1:{http_port}", f"tcp/127.0.0.1:{_free_port()}"
        log_path = Path(tmp) / "server.log"
        flags = ["--zenoh-listen", endpoint, "--log-level", "warning"]
        server = start_server(f"sqlite:///{Path(tmp) / 'soak.db'}", http_port, flags, log_path)
        try:
            from mboa.client import connect

            with connect(url) as client:  # the first studies exist before the workers start
                client.create_study(mboa_spec(0, args.mboa_trials))
                for lane in range(args.lanes):
                    client.create_study(cheap_spec(lane, 0, args.cheap_trials))
            options = {
                "seconds": args.seconds,
                "warm_up": args.warm_up,
                "steps": args.steps,
                "cheap_trials": args.cheap_trials,
                "mboa_trials": args.mboa_trials,
                "workers_nice": args.workers_nice,
            }
            http_ids = [f"http-{k}" for k in range(args.http_workers)]
            zenoh_ids = [f"zenoh-{k}" for k in range(args.zenoh_workers)]
            if args.mboa_workers:  # the last worker of each transport works the MBOA study
                http_ids[-1] += "-mboa"
                if zenoh_ids:
                    zenoh_ids[-1] += "-mboa"
            context = multiprocessing.get_context("spawn")
            go, results = context.Event(), context.Queue()
            processes = []
            lane_of = {wid: k % args.lanes for k, wid in enumerate(http_ids + zenoh_ids)}
            for kind, address, ids in (("http", url, http_ids), ("zenoh", endpoint, zenoh_ids)):
                for group in split(ids, args.threads_per_process):
                    lanes = [lane_of[w] for w in group]
                    processes.append(
                        context.Process(
                            target=worker_process, args=(kind, address, group, lanes, options, go, results)
                        )
                    )
            for process in processes:
                process.start()
            time.sleep(args.warm_seconds)  # processes up, clients connected
            stop, samples = threading.Event(), {}
            samplers = sample_server(server.pid, url, "/v1/studies/soak-mboa-0", stop, samples)
            # A bar of the soak's seconds on stderr, only on a terminal (disable=None): this process waits
            # for the workers' summaries a second at a time and moves the bar between the waits (as before,
            # it gives up when no summary came for seconds + 120 s).
            total = args.warm_up + args.seconds
            bar = tqdm(total=round(total), desc="soak", unit="s", disable=None)
            started = time.monotonic()
            go.set()
            summaries, stuck, finished = [], 0, 0
            patience = started + total + 120
            while finished < len(processes):
                try:
                    item = results.get(timeout=1.0)
                except queue.Empty:
                    if time.monotonic() > patience:
                        raise
                    bar.update(min(round(time.monotonic() - started), bar.total) - bar.n)
                    if bar.n >= bar.total:
                        bar.set_postfix_str("waiting for the workers' summaries", refresh=False)
                    continue
                patience = time.monotonic() + total + 120
                if "stuck" in item:
                    stuck += item["stuck"]
                    finished += 1
                else:
                    summaries.append(item)
            bar.update(bar.total - bar.n)
            bar.close()
            elapsed = total
            stop.set()
            for thread in samplers:
                thread.join(timeout=35)
            for process in processes:
                process.join(timeout=30)
            wall = time.monotonic() - started
            with httpx.Client(base_url=url, timeout=60) as http:
                up = http.get("/healthz").status_code == 200
                counts = {s["name"]: s["n_complete"] for s in http.get("/v1/studies").json()}
        finally:
            server.terminate()
            try:
                server.wait(timeout=30)
            except subprocess.TimeoutExpired:
                server.kill()
        log = log_path.read_text(errors="replace")
    told: dict[str, set[int]] = {}
    for summary in summaries:
        for name, ids_ in summary["told"].items():
            told.setdefault(name, set()).update(ids_)
    missing = {
        name: len(ids_) - counts.get(name, 0)
        for name, ids_ in told.items()
        if counts.get(name, 0) < len(ids_)
    }
    return {
        "summaries": summaries,
        "stuck": stuck,
        "elapsed": elapsed,
        "wall": wall,
        "samples": samples,
        "up": up,
        "told": sum(len(v) for v in told.values()),
        "stored": sum(counts.get(name, 0) for name in told),
        "missing": missing,
        "studies": len(counts),
        "log_errors": len(re.findall(r"Traceback|ERROR", log)),
        "load_before": load_before,
        "load_after": os.getloadavg(),
    }


def report(args, result, argv) -> str:
    summaries = result["summaries"]
    samples = result["samples"]
    errors: Counter = Counter()
    examples: list[str] = []
    for s in summaries:
        errors.update(s["errors"])
        examples += [f"{s['worker']}: {e}" for e in s["examples"]]
    by_transport = {}
    for transport in ("http", "zenoh"):
        mine = [s for s in summaries if s["transport"] == transport]
        asks = [x for s in mine for x in s["ask_seconds"]]
        tells = [x for s in mine for x in s["tell_seconds"]]
        by_transport[transport] = {
            "workers": len(mine),
            "asks": sum(s["asks"] for s in mine),
            "tells": sum(s["tells"] for s in mine),
            "ask": (percentile_ms(asks, 50), percentile_ms(asks, 99)),
            "tell": (percentile_ms(tells, 50), percentile_ms(tells, 99)),
        }
    mboa = [s for s in summaries if s["worker"].endswith("-mboa")]
    rss = samples.get("rss", [])
    slope_late, slope_whole = rss_slope(rss, args.warm_up) if rss else (float("nan"), float("nan"))
    rss_mb = [sample[1] / 2**20 for sample in rss]
    warm_mb = next((sample[1] / 2**20 for sample in rss if sample[0] >= args.warm_up), float("nan"))
    late_tells = sum(s["tells"] - s["tells_warm"] for s in summaries)
    pss_mb = [sample[2] / 2**20 for sample in rss]
    health, read = samples.get("health", []), samples.get("read", [])
    longest_gap = max((s["longest_gap"] for s in summaries), default=float("nan"))
    seconds = result["elapsed"]
    server_cpu = samples.get("cpu", float("nan")) / samples.get("cpu_seconds", float("nan"))
    total_tells = sum(s["tells"] for s in summaries)
    error_total = sum(errors.values()) + len(samples.get("health_errors", []))
    lines = [
        "## Soak"
        + (f", the load generators at nice {args.workers_nice}" if args.workers_nice else "")
        + ("" if args.mboa_workers else ", without the MBOA study")
        + (
            f", studies of {args.cheap_trials} trials finishing throughout"
            if args.cheap_trials != 1000
            else ""
        )
        + (f", after a warm-up of {args.warm_up:g} s" if args.warm_up != 60 else ""),
        "",
        f"Command: `{command_line(MODULE, argv)}`",
        "",
        f"One server (HTTP and Zenoh, SQLite), {args.http_workers} HTTP and {args.zenoh_workers} Zenoh workers "
        f"for {args.warm_up:g} s of warm-up and {args.seconds:g} s after it, each a thread with its own client, "
        f"{args.threads_per_process} to a worker process. "
        f"Cheap BOA studies ({args.lanes} lanes, {args.cheap_trials} trials a study, every tell with a "
        f"{args.steps}-step trajectory, asks inside the initial design); one MBOA cart-pole study (acquisition "
        f"budget 60, {args.mboa_trials} trials a study) worked by {len(mboa)} of the workers with real episodes."
        + (
            f" The worker processes run at nice {args.workers_nice}: on this machine they share the server's two "
            "cores, where a deployment's workers run on machines of their own."
            if args.workers_nice
            else ""
        ),
        "",
        "| transport | workers | asks | tells | tells / s | ask p50 [ms] | ask p99 [ms] | tell p50 [ms] | "
        "tell p99 [ms] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for transport, t in by_transport.items():
        lines.append(
            f"| {transport} | {t['workers']} | {t['asks']} | {t['tells']} | {t['tells'] / seconds:.0f} | "
            f"{t['ask'][0]:.1f} | {t['ask'][1]:.1f} | {t['tell'][0]:.1f} | {t['tell'][1]:.1f} |"
        )
    lines += [
        "",
        "| measure | value |",
        "|---|---|",
        f"| errors (worker requests, /healthz and reads) | {error_total}"
        + (f": {dict(errors)}" if errors else "")
        + " |",
        f"| workers stuck at the end (deadlock) | {result['stuck']} |",
        f"| longest time a worker went without completing a round trip | {longest_gap:.2f} s |",
        f"| acknowledged tells / stored in the server's counts | {result['told']} / {result['stored']}"
        + (f" (missing: {result['missing']})" if result["missing"] else "")
        + " |",
        f"| MBOA trials told | {sum(s['tells'] for s in mboa)} |",
        f"| asks + tells per second, all workers | {(sum(s['asks'] for s in summaries) + total_tells) / seconds:.0f} |",
        f"| studies at the end | {result['studies']} |",
        f"| server RSS: start / after the warm-up / peak / end (PSS with its parser processes: peak) | "
        f"{rss_mb[0]:.0f} / {warm_mb:.0f} / {max(rss_mb):.0f} / {rss_mb[-1]:.0f} MB ({max(pss_mb):.0f} MB) |"
        if rss_mb
        else "| server RSS | not sampled |",
        f"| RSS slope after the warm-up (whole run); per tell after the warm-up | {slope_late:+.1f} MB/min "
        f"({slope_whole:+.1f} MB/min); "
        f"{slope_late * 2**20 / 60 / max(late_tells / args.seconds, 1e-9) / 1024:+.2f} KB per tell |",
        f"| /healthz p50 / p99 / max ({len(health)} samples; target p99 < 50 ms) | "
        f"{percentile_ms(health, 50):.1f} / {percentile_ms(health, 99):.1f} / "
        f"{max(health, default=float('nan')) * 1e3:.1f} ms |",
        f"| GET the MBOA study p50 / p99 / max ({len(read)} samples) | {percentile_ms(read, 50):.1f} / "
        f"{percentile_ms(read, 99):.1f} / {max(read, default=float('nan')) * 1e3:.1f} ms |",
        f"| server CPU, with its child processes (100% = one core) / machine busy | {server_cpu * 100:.0f}% / "
        f"{samples.get('machine_busy', float('nan')) * 100:.0f}% of {os.cpu_count()} cores |",
        f"| server up at the end; errors in its log | {'yes' if result['up'] else 'NO'}; {result['log_errors']} |",
        "",
        machine_line(result["load_before"], result["load_after"]),
    ]
    slow = sorted((x for s in summaries for x in s["slow"]), key=lambda x: -x[3])
    if slow:
        count = sum(len(s["slow"]) for s in summaries)
        lines += ["", f"Requests over {SLOW_SECONDS:g} s ({count}, at most 20 a worker), the slowest:", ""]
        lines += [f"- {op} on {name}: {secs:.1f} s, started at {at:.1f} s" for at, op, name, secs in slow[:8]]
    if examples or samples.get("health_errors"):
        lines += ["", "First errors:", ""]
        lines += [f"- `{e}`" for e in (examples + samples.get("health_errors", []))[:12]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="seconds of load after the warm-up")
    parser.add_argument(
        "--warm-up", type=float, default=60.0, help="seconds of the same load before them (0: none)"
    )
    parser.add_argument("--http-workers", type=int, default=64)
    parser.add_argument("--zenoh-workers", type=int, default=16)
    parser.add_argument("--threads-per-process", type=int, default=16)
    parser.add_argument("--lanes", type=int, default=8, help="cheap studies worked at once")
    parser.add_argument(
        "--cheap-trials", type=int, default=1000, help="trials of a cheap study (at most 1000)"
    )
    parser.add_argument(
        "--steps", type=int, default=50, help="steps of a cheap study's trajectories (0: tells without one)"
    )
    parser.add_argument("--mboa-trials", type=int, default=40)
    parser.add_argument("--mboa-workers", type=int, default=1, choices=(0, 1), help="1: one per transport")
    parser.add_argument("--warm-seconds", type=float, default=5.0)
    parser.add_argument(
        "--workers-nice",
        type=int,
        default=0,
        help="run the load generators' processes at this nice value: they share the server's cores here, "
        "where a deployment's workers run on machines of their own",
    )
    parser.add_argument("--out", metavar="FILE", help="write the section to this Markdown file")
    args = parser.parse_args(argv)
    result = run(args)
    text = report(args, result, argv)
    print(text)
    if args.out:
        key = (
            "soak"
            + (f"-nice-{args.workers_nice}" if args.workers_nice else "")
            + ("" if args.mboa_workers else "-boa")
            + (f"-{args.cheap_trials}-trials" if args.cheap_trials != 1000 else "")
            + (f"-{args.seconds:g}-s" if args.seconds != 60 else "")
            + (f"-warm-{args.warm_up:g}-s" if args.warm_up != 60 else "")
        )
        write_section(args.out, key, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

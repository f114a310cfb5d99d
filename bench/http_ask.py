"""The ask latency a worker sees over HTTP, with and without the suggestion computed ahead after each tell.

A real server process (``mboa serve``) on a temporary SQLite file runs an MBOA cart-pole study; one worker
runs real episodes, tells them, waits ``gap`` seconds (a robot resetting) and asks again. The time of the
ask request, as the client measures it, is reported for each setting.

    python -m mboa.bench.http_ask [--episodes 12] [--gaps 0,1] [--write docs/results/http_ask.md]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time

import numpy as np
from tqdm import tqdm

from mboa.bench.demo import _free_port, _mboa_command
from mboa.bench.results import print_above, write_result
from mboa.client.http import Client
from mboa.client.policies import Policy
from mboa.client.worker import run_episode
from mboa.sims.cartpole import CartPoleEnv, preset


def run(prefetch: bool, gap: float, episodes: int, seed: int, bar: tqdm | None = None) -> list[float]:
    """The client's time of each ask answered by expected improvement; ``bar``, if given, is advanced by one
    after each episode's tell and pause."""
    with tempfile.TemporaryDirectory(prefix="mboa-bench-") as tmp:
        port = _free_port()
        command = [
            *_mboa_command(),
            "serve",
            "--storage",
            f"sqlite:///{tmp}/b.db",
            "--http",
            f"127.0.0.1:{port}",
        ]
        server = subprocess.Popen(
            command + ([] if prefetch else ["--no-prefetch"]), stderr=subprocess.DEVNULL
        )
        try:
            client = Client(f"http://127.0.0.1:{port}")
            for _ in range(300):
                try:
                    client.health()
                    break
                except Exception:
                    time.sleep(0.1)
            spec = preset(name="bench", seed=seed)
            study = client.create_study(spec)
            policy, env, rng = Policy(spec.policy), CartPoleEnv(), np.random.default_rng(seed)
            latencies = []
            for _ in range(episodes):
                started = time.perf_counter()
                trial = study.ask()
                if trial.source == "acquisition":
                    latencies.append(time.perf_counter() - started)
                study.tell(trial, *run_episode(env, policy, np.asarray(trial.theta), rng, spec.model.horizon))
                time.sleep(gap)
                if bar is not None:
                    bar.update()
            client.close()
            return latencies
        finally:
            server.terminate()
            server.wait(timeout=30)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--gaps", default="0,1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    lines = [
        "| seconds between tell and ask | next suggestion computed ahead | median ask [s] | max ask [s] | asks |",
        "|---|---|---|---|---|",
    ]
    gaps = [float(g) for g in args.gaps.split(",")]
    # A bar of episodes (gaps x with and without prefetch x episodes) on stderr, only on a terminal
    # (disable=None); the table's lines are printed above it.
    bar = tqdm(total=len(gaps) * 2 * args.episodes, desc="asks over HTTP", unit="episode", disable=None)
    for gap in gaps:
        for prefetch in (False, True):
            bar.set_postfix_str(f"gap {gap:g} s, prefetch {'on' if prefetch else 'off'}")
            latencies = run(prefetch, gap, args.episodes, args.seed, bar)
            lines.append(
                f"| {gap:g} | {'yes' if prefetch else 'no (--no-prefetch)'} | {np.median(latencies):.3f} | "
                f"{max(latencies):.3f} | {len(latencies)} |"
            )
            print_above(bar, lines[-1], flush=True)
    bar.close()
    text = "\n".join(lines)
    context = (
        "One worker, real cart-pole episodes (the preset), a real server process over HTTP on loopback; the ask "
        "time is the client's, for asks answered by expected improvement (the first, random, ask is left out)."
    )
    print(context)
    if args.write:
        write_result(
            args.write,
            "Ask latency over HTTP, as a worker sees it",
            "mboa.bench.http_ask",
            argv,
            text,
            context,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

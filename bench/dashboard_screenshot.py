"""The screenshot of the dashboard in docs/dashboard.png: a real MBOA study's page while it runs.

Starts ``mboa serve`` on a fresh SQLite file in a temporary folder (a free loopback port, no Zenoh), creates
the task's preset study, runs ``mboa worker --processes 2`` against it, and once ``--trials`` trials are
complete (the workers still running) photographs /dashboard/{study} in headless Chromium: Debian's
``chromium`` driven by Playwright (the ``test`` extra), never a browser Playwright downloads.

    python -m mboa.bench.dashboard_screenshot [--task mountain_car] [--trials 18] [--out docs/dashboard.png]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from mboa.sims import get_task, tasks


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(check, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        if time.monotonic() > deadline:
            raise SystemExit(f"dashboard_screenshot: {what} did not happen within {timeout:.0f} s")
        time.sleep(0.25)


def healthy(url: str) -> bool:
    try:
        return httpx.get(f"{url}/healthz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--task", choices=tasks(), default="mountain_car", help="the preset study (default mountain_car)"
    )
    parser.add_argument(
        "--trials", type=int, default=18, help="complete trials before the picture (default 18)"
    )
    parser.add_argument("--out", type=Path, default=Path("docs/dashboard.png"), help="the PNG to write")
    parser.add_argument("--chromium", default="/usr/bin/chromium", help="the Chromium executable")
    parser.add_argument("--seed", type=int, default=0, help="the study's seed")
    args = parser.parse_args(argv)
    from playwright.sync_api import sync_playwright  # the test extra's; only this script needs it here

    study = f"{args.task.replace('_', '-')}-mboa"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as folder:
        url = f"http://127.0.0.1:{free_port()}"
        serve = [sys.executable, "-m", "mboa", "serve", "--storage", f"sqlite:///{folder}/mboa.db"]
        server = subprocess.Popen(
            [*serve, "--http", url.removeprefix("http://"), "--no-zenoh"], env=env, stderr=subprocess.DEVNULL
        )
        workers = None
        try:
            wait_for(lambda: healthy(url), 60, "the server's start")
            spec = get_task(args.task).preset(name=study, seed=args.seed)
            reply = httpx.post(f"{url}/v1/studies", json=spec.model_dump(mode="json", by_alias=True))
            reply.raise_for_status()
            workers = subprocess.Popen(
                [sys.executable, "-m", "mboa", "worker", "--task", args.task, "--study", study, "--http", url]
                + ["--processes", "2", "--episodes", str(args.trials + 20), "--quiet"],
                env={**env, "XDG_STATE_HOME": folder},
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )

            def complete() -> int:
                return httpx.get(f"{url}/v1/studies/{study}").json()["n_complete"]

            wait_for(lambda: complete() >= args.trials, 900, f"{args.trials} complete trials")
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(executable_path=args.chromium, headless=True)
                page = browser.new_page(viewport={"width": 1280, "height": 900})
                page.goto(f"{url}/dashboard/{study}")
                page.wait_for_function(
                    "(n) => Number(document.getElementById('chart-return').dataset.points) >= n",
                    arg=args.trials,
                    timeout=30_000,
                )
                if workers.poll() is not None:
                    raise SystemExit("dashboard_screenshot: the workers ended before the picture")
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out), full_page=True)
                browser.close()
            print(f"wrote {args.out}: study {study}, {complete()} complete trials")
        finally:
            for process in (workers, server):
                if process is not None and process.poll() is None:
                    process.terminate()
                    process.wait(timeout=20)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Shared fixtures: a real ``mboa serve`` process (uvicorn on a loopback port, and Zenoh on another when
asked for) on a real SQLite file. Every server gets free ports: never Zenoh's default 7447. And the helpers
of the service's tests over HTTP and over Zenoh: a quick cart-pole spec, an episode, stored trajectories."""

from __future__ import annotations

import json
import multiprocessing
import os
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from mboa.client.policies import Policy
from mboa.client.worker import run_episode
from mboa.sims.cartpole import CartPoleEnv, preset

ROOT = Path(__file__).resolve().parents[1]

# One BLAS thread, as ``mboa serve`` and the benchmarks pin it: on this 2-core machine two BLAS threads made
# the optimizer's small linear algebra several times slower (the cart-pole study test took 4x as long). The
# variables reach every process the tests start; this process's numpy was imported by a plugin before this
# file, so its pools are limited through threadpoolctl (``make test`` sets the variables before pytest).
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
for _variable in BLAS_THREAD_VARIABLES:
    os.environ.setdefault(_variable, "1")
threadpool_limits(1)


def pytest_sessionstart(session) -> None:
    """Compile the optimizer's numba kernels into numba's cache once, before any test: otherwise the first
    servers and compute processes to run an ask would each compile them at the same time (seconds each)."""
    from mboa.service.optimizer.compiled import warm_up

    warm_up()


def run_studies(runs: Sequence[tuple]) -> list:
    """``mboa.bench.demo.run_in_process(*args)`` for every ``args`` of ``runs``, two at a time in spawned
    processes: the suite runs one test at a time, so the second core is otherwise idle. In the order of
    ``runs``; each run is the same as in this process."""
    from mboa.bench.demo import run_in_process

    with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_in_process, *args) for args in runs]
        return [future.result() for future in futures]


def small_spec(name: str = "pole", **overrides):
    """The cart-pole preset with a small acquisition budget, so every ask is quick."""
    return preset(name=name, acquisition={"budget": 60}, **overrides)


def episode(spec, theta, seed: int = 0):
    return run_episode(
        CartPoleEnv(), Policy(spec.policy), np.asarray(theta), np.random.default_rng(seed), 1000
    )


def altered(ret: float, trajectory, by: float = 1.0):
    """Another valid tell of the same episode: its last reward and so its return ``by`` higher (a tell's
    return must be the sum of its rewards)."""
    states, actions, rewards = trajectory.arrays()
    rewards = rewards.copy()
    rewards[-1] += by
    return ret + by, type(trajectory).from_arrays(states, actions, rewards, trajectory.terminated)


def secret_of(trial) -> str | None:
    """The secret of a trial from the service (a ``TrialRecord``, as ``Studies`` returns it, or a ``Trial``
    reply to an ask), which its tell, heartbeat and fail need."""
    if hasattr(trial, "info_json"):
        return json.loads(trial.info_json).get("secret")
    return trial.secret


def trajectory_rows(db_path, study: str) -> int:
    with sqlite3.connect(db_path) as db:
        return db.execute("SELECT COUNT(*) FROM trajectories WHERE study=?", (study,)).fetchone()[0]


def one_line_error(result: subprocess.CompletedProcess, code: int, *fragments: str) -> str:
    """A command's refusal: exit ``code``, one line on stderr holding each fragment, no traceback, nothing on
    stdout. Returns the line."""
    assert result.returncode == code, (result.returncode, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert result.stdout == ""
    return lines[0]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_zenoh_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@dataclass
class RunningServer:
    url: str
    process: subprocess.Popen
    db_path: Path
    log_path: Path
    zenoh_endpoint: str | None = None  # where it listens for Zenoh workers, None for --no-zenoh

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def kill(self) -> None:
        """SIGKILL: the process gets no chance to flush or clean up."""
        self.process.kill()
        self.process.wait()


def start_server(
    db_path: Path,
    log_path: Path,
    storage: str | None = None,
    zenoh_endpoint: str | None = None,
    http_port: int | None = None,
    extra_args: tuple[str, ...] = (),
    http_host: str = "127.0.0.1",
) -> RunningServer:
    """``mboa serve`` on the SQLite file ``db_path``, or on the store URL ``storage`` if given; HTTP on
    ``http_host`` (reached on 127.0.0.1 either way) and ``http_port`` (default a free port), Zenoh on
    ``zenoh_endpoint`` (default none: ``--no-zenoh``), and ``extra_args`` on its command line (a token file,
    limits). Returns once /healthz answers."""
    port = http_port or free_port()
    if zenoh_endpoint:
        zenoh_flags = ["--zenoh-listen", zenoh_endpoint]
    else:  # HTTP only, unless the extra arguments join a Zenoh router
        zenoh_flags = [] if "--zenoh-connect" in extra_args else ["--no-zenoh"]
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mboa",
            "serve",
            "--storage",
            storage or f"sqlite:///{db_path}",
            "--http",
            f"{http_host}:{port}",
            *zenoh_flags,
            *extra_args,
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=open(log_path, "a"),
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    url = f"http://127.0.0.1:{port}"
    wait_until_healthy(url, process, log_path)
    return RunningServer(url, process, db_path, log_path, zenoh_endpoint)


def wait_until_healthy(url: str, process: subprocess.Popen, log_path: Path, timeout: float = 60) -> None:
    """Return once the server ``process`` started answers ``{url}/healthz`` with 200.

    Raises
    ------
    RuntimeError
        The process ended, or ``timeout`` seconds passed, first; the message holds the server's log.
    """
    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if process.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"server did not start; log:\n{log_path.read_text()}")
        time.sleep(0.1)


@contextmanager
def stopped_at_exit(start_one: Callable[..., RunningServer]) -> Iterator[Callable[..., RunningServer]]:
    """``start_one`` that also keeps every server it starts; all of them are stopped when the block ends."""
    started: list[RunningServer] = []

    def start(*args, **kwargs) -> RunningServer:
        server = start_one(*args, **kwargs)
        started.append(server)
        return server

    try:
        yield start
    finally:
        for server in started:
            server.stop()


@pytest.fixture
def server_factory(tmp_path):
    """start(db_name="mboa.db", zenoh_endpoint=None, http_port=None, extra_args=()) -> RunningServer; every
    server started is stopped at the end. Pass ``zenoh_endpoint=free_zenoh_endpoint()`` to serve Zenoh too,
    and ``extra_args`` for more of ``mboa serve``'s options."""

    def start(
        db_name: str = "mboa.db",
        zenoh_endpoint: str | None = None,
        http_port: int | None = None,
        extra_args: tuple[str, ...] = (),
        http_host: str = "127.0.0.1",
    ) -> RunningServer:
        return start_server(
            tmp_path / db_name,
            tmp_path / "server.log",
            zenoh_endpoint=zenoh_endpoint,
            http_port=http_port,
            extra_args=tuple(extra_args),
            http_host=http_host,
        )

    with stopped_at_exit(start) as start_kept:
        yield start_kept


@pytest.fixture(autouse=True, scope="session")
def _private_state_home(tmp_path_factory):
    """Workers' default spools (``mboa worker`` without ``--spool``) under a test directory, not the home of
    whoever runs the tests."""
    previous = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("state"))
    yield
    if previous is None:
        os.environ.pop("XDG_STATE_HOME", None)
    else:
        os.environ["XDG_STATE_HOME"] = previous


@pytest.fixture
def serve(server_factory):
    """serve(*flags) -> RunningServer: ``mboa serve --no-zenoh *flags`` (a token file, limits); stopped at
    the end of the test."""
    return lambda *flags, **kwargs: server_factory(extra_args=flags, **kwargs)


@pytest.fixture
def server(server_factory) -> RunningServer:
    return server_factory()


@pytest.fixture
def postgres_server_factory(tmp_path):
    """start() -> RunningServer on a fresh PostgreSQL database (tests/stores.py) that every server started in
    the test shares; the servers are stopped and the database dropped at the end."""
    from tests.stores import fresh_postgres_database

    with fresh_postgres_database() as storage:

        def start(db_name: str = "mboa.db") -> RunningServer:
            return start_server(tmp_path / db_name, tmp_path / "server.log", storage)

        with stopped_at_exit(start) as start_kept:  # stopped before the database is dropped
            yield start_kept


@pytest.fixture
def zenoh_server(server_factory) -> RunningServer:
    """A server listening for Zenoh on a free loopback port (and HTTP on another)."""
    return server_factory(zenoh_endpoint=free_zenoh_endpoint())

"""Workers that survive outages of the server: real ``mboa worker`` processes against a real ``mboa serve``
that is SIGKILLed and restarted on the same SQLite file and port.

- a tell pending while the server is away longer than the request's retry deadline (the trial's lease) is
  kept in the worker's spool, sent when the server is back, and stored exactly once; the worker lives on;
- an ask whose reply is lost (the server answers, the reply never reaches the worker, the server is killed)
  is asked again with the same request id after the restart and gets the same trial: no orphan;
- a worker killed with a tell in its spool leaves it there, and the next worker on that spool sends it;
- and the spool's own rules: atomic files, locks that keep live workers' tells to themselves, a damaged file
  set aside, not deleted.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mboa.client import Client
from mboa.client.schema import Trajectory
from mboa.client.spool import REJECTED, Spool, decode_entry
from mboa.sims import get_task
from tests.conftest import ROOT, free_port

LEASE = 2.0  # the shortest lease there is (MIN_LEASE_SECONDS): the request deadline passes quickly


def study_spec(name: str, task: str = "acrobot", max_trials: int = 20):
    """A BOA study of ``task`` with a small acquisition budget: asks take milliseconds. Acrobot's episodes
    (500 steps, ~0.15 s) leave time to catch a worker in the middle of one."""
    return get_task(task).preset(
        name=name, algorithm="boa", max_trials=max_trials, acquisition={"budget": 60}
    )


def start_worker(
    tmp_path: Path,
    study: str,
    address: list[str],
    worker_id: str,
    spool: Path,
    *,
    episodes: int | None = None,
    lease: float = LEASE,
    task: str = "acrobot",
    seed: int = 0,
    extra: tuple[str, ...] = (),
    env: dict[str, str] | None = None,
) -> subprocess.Popen:
    """``mboa worker`` as a process; its stdout (one JSON line per acknowledged tell) and stderr go to
    ``{worker_id}.out`` and ``{worker_id}.err`` in ``tmp_path``."""
    command = [sys.executable, "-m", "mboa", "worker", "--task", task, "--study", study, *address]
    command += ["--worker-id", worker_id, "--spool", str(spool), "--lease-seconds", str(lease)]
    command += ["--seed", str(seed), *extra]
    if episodes is not None:
        command += ["--episodes", str(episodes)]
    return subprocess.Popen(
        command,
        cwd=ROOT,
        stdout=open(tmp_path / f"{worker_id}.out", "a"),
        stderr=open(tmp_path / f"{worker_id}.err", "a"),
        env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
    )


def told(tmp_path: Path, worker_id: str) -> list[dict]:
    """The acknowledged tells a worker printed."""
    path = tmp_path / f"{worker_id}.out"
    return [json.loads(line) for line in path.read_text().splitlines() if line.startswith("{")]


def log_of(tmp_path: Path, worker_id: str) -> str:
    return (tmp_path / f"{worker_id}.err").read_text()


def wait_for(condition, timeout: float, what: str, interval: float = 0.01):
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(interval)


def freeze_mid_episode(worker: subprocess.Popen, url: str, study: str, worker_id: str, spool: Path):
    """SIGSTOP ``worker`` while it runs an episode (its trial running, its tell not yet written to the
    spool, so not sent either); returns that trial. The worker stays stopped."""
    with Client(url, retries=0) as client:
        remote = client.get_study(study)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert worker.poll() is None, "the worker ended"
            running = [t for t in remote.trials(state="running") if t.worker_id == worker_id]
            if running:
                os.kill(worker.pid, signal.SIGSTOP)
                trial = remote.trial(running[0].id)
                if trial.state == "running" and not Spool(spool).files():
                    return trial
                os.kill(worker.pid, signal.SIGCONT)
            time.sleep(0.005)
    raise AssertionError("never caught the worker in the middle of an episode")


def trajectory_count(db_path: Path, study: str, trial_id: int) -> int:
    with sqlite3.connect(db_path) as db:
        return db.execute(
            "SELECT COUNT(*) FROM trajectories WHERE study=? AND trial_id=?", (study, trial_id)
        ).fetchone()[0]


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.kill()
        process.wait()


def test_a_tell_pending_through_a_long_outage_is_stored_once_and_the_worker_lives_on(
    server_factory, tmp_path
):
    port = free_port()
    first = server_factory(http_port=port)
    with Client(first.url) as client:
        client.create_study(study_spec("outage"))
    spool = tmp_path / "spool"
    worker = start_worker(tmp_path, "outage", ["--http", first.url], "w1", spool, episodes=3)
    try:
        trial = freeze_mid_episode(worker, first.url, "outage", "w1", spool)
        first.kill()
        killed_at = time.monotonic()
        os.kill(worker.pid, signal.SIGCONT)
        # The episode ends and its tell goes to the spool before anything is sent.
        path = wait_for(lambda: Spool(spool).files(), 30, "the tell in the spool")[0]
        spooled = decode_entry(path.read_bytes(), path)
        assert (spooled.study, spooled.trial_id) == ("outage", trial.id)
        # Away for longer than the request's deadline (the lease) and more: the worker waits, saying so.
        time.sleep(max(0.0, killed_at + 4 * LEASE + 1.0 - time.monotonic()))
        assert worker.poll() is None, f"the worker died of the outage:\n{log_of(tmp_path, 'w1')}"
        log = log_of(tmp_path, "w1")
        assert (
            f"waiting for the MBOA server at {first.url} to send the tell of trial {trial.id} of study outage"
            in log
        )
        assert f"the lease of trial {trial.id} of study outage has run out" in log
        assert told(tmp_path, "w1") == [] or trial.id not in {t["trial"] for t in told(tmp_path, "w1")}
        assert Spool(spool).files() == [path]

        second = server_factory(http_port=port)
        assert worker.wait(timeout=120) == 0, log_of(tmp_path, "w1")
    finally:
        stop(worker)
    log = log_of(tmp_path, "w1")
    assert f"the MBOA server at {first.url} is back" in log
    lines = [t for t in told(tmp_path, "w1") if t["trial"] == trial.id]
    assert len(lines) == 1 and lines[0]["return"] == spooled.ret
    with Client(second.url) as client:
        trials = client.get_study("outage").trials()
    stored = {t.id: t for t in trials}
    assert stored[trial.id].state == "complete" and stored[trial.id].return_ == spooled.ret
    assert trajectory_count(second.db_path, "outage", trial.id) == 1
    assert len([t for t in trials if t.state == "complete"]) == len(told(tmp_path, "w1")) == 3
    assert Spool(spool).files() == [] and not (spool / REJECTED).exists()


class LossyProxy:
    """A TCP proxy to a server's HTTP port that loses the reply to the first ask of ``study``: it forwards the
    request, keeps the server's reply from the client (``ask_answered`` is set then), and closes the client's
    connection once ``release`` is set. Everything else passes through, with the Host header made the
    server's (which checks it)."""

    def __init__(self, upstream_port: int, study: str):
        self.upstream_port = upstream_port
        self._ask = f"POST /v1/studies/{study}/ask ".encode()
        self.ask_answered = threading.Event()
        self.release = threading.Event()
        self._lost = False
        self._lock = threading.Lock()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._host = re.compile(rb"(?im)^host: 127\.0\.0\.1:%d\r$" % self.port)
        self._sockets: list[socket.socket] = [self._listener]
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def close(self) -> None:
        self.release.set()
        for s in self._sockets:
            _close(s)

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        try:
            upstream = socket.create_connection(("127.0.0.1", self.upstream_port))
        except OSError:
            _close(client)  # the server is down: the client sees its connection closed
            return
        self._sockets += [client, upstream]
        losing = threading.Event()
        threading.Thread(target=self._to_server, args=(client, upstream, losing), daemon=True).start()
        try:
            while data := upstream.recv(65536):
                if losing.is_set():
                    self.ask_answered.set()
                    self.release.wait()
                    break
                client.sendall(data)
        except OSError:
            pass
        finally:
            _close(client)
            _close(upstream)

    def _to_server(self, client: socket.socket, upstream: socket.socket, losing: threading.Event) -> None:
        try:
            while data := client.recv(65536):
                with self._lock:
                    if not self._lost and self._ask in data:
                        self._lost = True
                        losing.set()
                upstream.sendall(self._host.sub(b"host: 127.0.0.1:%d\r" % self.upstream_port, data))
        except OSError:
            pass
        finally:
            _close(upstream)


def _close(s: socket.socket) -> None:
    """Shut down, then close: a bare close leaves the connection open while another thread's recv holds
    the socket, and the peer would never hear of it."""
    with contextlib.suppress(OSError):
        s.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        s.close()


def test_an_ask_whose_reply_is_lost_gets_the_same_trial_again_and_leaves_no_orphan(server_factory, tmp_path):
    port = free_port()
    first = server_factory(http_port=port)
    with Client(first.url) as client:
        client.create_study(study_spec("lost", task="mountain_car", max_trials=5))
    proxy = LossyProxy(port, "lost")
    worker = start_worker(
        tmp_path,
        "lost",
        ["--http", proxy.url],
        "w2",
        tmp_path / "spool",
        episodes=2,
        lease=30,
        task="mountain_car",
    )
    try:
        assert proxy.ask_answered.wait(60), "the worker's first ask never got an answer"
        with Client(first.url, retries=0) as client:
            created = client.get_study("lost").trials()
        assert [(t.state, t.worker_id) for t in created] == [("running", "w2")]
        first.kill()  # the reply is lost with the server
        proxy.release.set()
        time.sleep(1.0)
        assert worker.poll() is None, log_of(tmp_path, "w2")
        second = server_factory(http_port=port)
        assert worker.wait(timeout=120) == 0, log_of(tmp_path, "w2")
    finally:
        stop(worker)
        proxy.close()
    lines = told(tmp_path, "w2")
    assert [line["trial"] for line in lines] == [created[0].id, created[0].id + 1], (
        "the repeated ask got another trial"
    )
    with Client(second.url) as client:
        trials = client.get_study("lost").trials()
    assert [(t.id, t.state) for t in trials] == [(line["trial"], "complete") for line in lines], (
        "an orphan trial"
    )
    assert [t.return_ for t in trials] == [line["return"] for line in lines]


def test_a_spooled_tell_survives_the_worker_and_the_next_worker_sends_it(server_factory, tmp_path):
    port = free_port()
    first = server_factory(http_port=port)
    with Client(first.url) as client:
        client.create_study(study_spec("respool"))
    spool = tmp_path / "spool"
    worker = start_worker(tmp_path, "respool", ["--http", first.url], "w3", spool)
    try:
        trial = freeze_mid_episode(worker, first.url, "respool", "w3", spool)
        first.kill()
        os.kill(worker.pid, signal.SIGCONT)
        path = wait_for(lambda: Spool(spool).files(), 30, "the tell in the spool")[0]
        time.sleep(0.5)  # it tries to send it, and waits
        worker.kill()  # the worker dies too, with its tell unacknowledged
        worker.wait()
    finally:
        stop(worker)
    spooled = decode_entry(path.read_bytes(), path)
    assert spooled.trial_id == trial.id and spooled.secret and spooled.trajectory is not None
    second = server_factory(http_port=port)
    successor = start_worker(tmp_path, "respool", ["--http", second.url], "w4", spool, episodes=1, seed=1)
    try:
        assert successor.wait(timeout=120) == 0, log_of(tmp_path, "w4")
    finally:
        stop(successor)
    lines = told(tmp_path, "w4")
    assert lines[0] == {
        "worker": "w4",
        "trial": trial.id,
        "return": spooled.ret,
        "replayed": True,
        "length": len(spooled.trajectory.rewards),
    }
    assert len(lines) == 2 and "replayed" not in lines[1]
    with Client(second.url) as client:
        remote = client.get_study("respool")
        stored = remote.trial(trial.id)
        assert stored.state == "complete" and stored.return_ == spooled.ret
        assert remote.trajectory(trial.id) == spooled.trajectory
    assert trajectory_count(second.db_path, "respool", trial.id) == 1
    assert Spool(spool).files() == [] and not (spool / REJECTED).exists()


ADMIN_TOKEN = "admin-" + "a" * 32
WORKER_TOKEN = "worker-" + "b" * 32


def test_the_worker_takes_its_token_from_a_file_or_the_environment(server_factory, tmp_path, monkeypatch):
    """Against a server with tokens: ``--token-file`` and ``MBOA_TOKEN`` both work; a wrong token is a one-line
    error and exit status 2 at once (the worker does not wait for a server that refuses it), without the
    token in it."""
    tokens = tmp_path / "tokens.json"
    tokens.write_text(
        json.dumps(
            {
                "tokens": [
                    {"name": "ops", "role": "admin", "token": ADMIN_TOKEN},
                    {"name": "rig", "role": "worker", "token": WORKER_TOKEN, "studies": ["tok*"]},
                ]
            }
        )
    )
    tokens.chmod(0o600)
    monkeypatch.setenv("MBOA_TOKEN_FILE", str(tokens))  # the server started next reads it
    server = server_factory()
    with Client(server.url, token=ADMIN_TOKEN) as client:
        client.create_study(study_spec("tok", task="mountain_car", max_trials=10))
    token_file = tmp_path / "worker.token"
    token_file.write_text(f"# the lab rig's token\n{WORKER_TOKEN}\n")
    wrong_file = tmp_path / "wrong.token"
    wrong_file.write_text("not-the-token-" + "c" * 32)
    http = ["--http", server.url]
    spool = tmp_path / "spool"
    cases = {
        "from-file": start_worker(
            tmp_path,
            "tok",
            http,
            "from-file",
            spool,
            episodes=1,
            task="mountain_car",
            extra=("--token-file", str(token_file)),
        ),
        "from-env": start_worker(
            tmp_path,
            "tok",
            http,
            "from-env",
            spool,
            episodes=1,
            task="mountain_car",
            env={"MBOA_TOKEN": WORKER_TOKEN},
        ),
        "wrong": start_worker(
            tmp_path,
            "tok",
            http,
            "wrong",
            spool,
            episodes=1,
            task="mountain_car",
            extra=("--token-file", str(wrong_file)),
        ),
    }
    try:
        codes = {name: process.wait(timeout=120) for name, process in cases.items()}
    finally:
        for process in cases.values():
            stop(process)
    assert codes == {"from-file": 0, "from-env": 0, "wrong": 2}, {n: log_of(tmp_path, n) for n in cases}
    assert [len(told(tmp_path, name)) for name in ("from-file", "from-env")] == [1, 1]
    refused = log_of(tmp_path, "wrong")
    assert "401" in refused and "c" * 32 not in refused and len(refused.strip().splitlines()) == 1


# -- the spool's own rules ----------------------------------------------------------------------------------
def _trajectory(steps: int = 3) -> Trajectory:
    rng = np.random.default_rng(steps)
    return Trajectory.from_arrays(
        rng.normal(size=(steps + 1, 2)), rng.normal(size=(steps, 1)), rng.normal(size=steps), True
    )


def test_spool_files_are_written_whole_private_and_read_back_bit_for_bit(tmp_path):
    spool = Spool(tmp_path / "s")
    ret = 0.1 + 0.2  # not a short decimal: bit for bit or not at all
    entry = spool.put("pole", 7, "s3cret", ret, _trajectory(), "w")
    assert [p.name for p in (tmp_path / "s").iterdir()] == ["pole.7.tell"], "a temporary file was left"
    assert (tmp_path / "s").stat().st_mode & 0o777 == 0o700
    assert entry.path.stat().st_mode & 0o777 == 0o600
    back = decode_entry(entry.path.read_bytes(), entry.path)
    assert (back.study, back.trial_id, back.secret, back.worker_id) == ("pole", 7, "s3cret", "w")
    assert back.ret == ret and back.trajectory == _trajectory()
    spool.done(entry)
    assert spool.files() == []


def test_a_live_workers_tells_are_its_own_and_a_dead_ones_are_anyones(tmp_path):
    """The lock is held by the writing process: a second process on the spool does not take the tell while
    the writer lives, and does once it is gone (SIGKILL)."""
    script = (
        "import sys, time; from mboa.client.spool import Spool; "
        "Spool(sys.argv[1]).put('pole', 1, 'x', 1.5, None, 'w'); print('spooled', flush=True); time.sleep(60)"
    )
    writer = subprocess.Popen(
        [sys.executable, "-c", script, str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert writer.stdout.readline().strip() == "spooled"
        assert list(Spool(tmp_path).pending()) == [], "a live worker's tell was taken"
        writer.kill()
        writer.wait()
        taken = list(Spool(tmp_path).pending("pole"))
        assert [(t.trial_id, t.ret, t.trajectory) for t in taken] == [(1, 1.5, None)]
        assert list(Spool(tmp_path).pending("other")) == []
    finally:
        stop(writer)


@pytest.mark.parametrize("damage", ["truncated", "flipped", "not a spool file"])
def test_a_damaged_spool_file_is_set_aside_not_deleted(tmp_path, damage):
    spool = Spool(tmp_path)
    entry = spool.put("pole", 2, "x", 3.0, _trajectory(), "w")
    spool.release(entry)
    data = entry.path.read_bytes()
    if damage == "truncated":
        data = data[:-5]
    elif damage == "flipped":
        data = data[:-1] + bytes([data[-1] ^ 1])
    else:
        data = b"hello\n" + data
    entry.path.write_bytes(data)
    assert list(spool.pending()) == []
    assert spool.files() == []
    assert (tmp_path / REJECTED / "pole.2.tell").read_bytes() == data
    assert (tmp_path / REJECTED / "pole.2.tell.reason").read_text().strip()

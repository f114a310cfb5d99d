"""``mboa worker`` as a new user meets it: the real executable against a real server (or none).

- a ``--gym`` spec that does not fit the environment is refused in one line before anything is sent: no
  study is left behind;
- wrong arguments are one line and exit 2, never a traceback;
- with no server at the start it says so in one line naming the address and ``mboa serve``, waits, and runs
  once one starts there; ``--wait-for-server`` gives up with exit 3;
- the progress bar is drawn on stderr when it is a terminal, and only then; stdout's JSON lines are the same.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import pty
import select
import struct
import subprocess
import termios
import time

import pytest

from mboa.cli import main
from mboa.client import connect
from mboa.sims import get_task
from tests.conftest import ROOT, free_port, one_line_error

MBOA = str(ROOT / ".venv" / "bin" / "mboa")
CARTPOLE_SPEC = ROOT / "docs" / "specs" / "cartpole-v1.json"


def worker(*args: str, timeout: float = 120, **options) -> subprocess.CompletedProcess:
    return subprocess.run(
        [MBOA, "worker", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, **options
    )


def test_a_gym_spec_that_does_not_fit_is_refused_before_anything_is_created(server, tmp_path):
    spec = json.loads(CARTPOLE_SPEC.read_text())
    spec["policy"]["observation_size"] = 5
    spec["policy"]["observation_scale"] = [1.0] * 5
    misfit = tmp_path / "misfit.json"
    misfit.write_text(json.dumps(spec))
    result = worker("--gym", "CartPole-v1", "--spec", str(misfit), "--study", "mis", "--http", server.url)
    one_line_error(
        result, 2, str(misfit), "does not fit --gym CartPole-v1", "observes 4 values", "observation_size is 5"
    )
    with connect(server.url) as client:
        assert client.studies() == [], "nothing was created on the server"
    # The corrected spec under the same name is then accepted: nothing conflicts with it.
    fitting = worker(
        "--gym", "CartPole-v1", "--spec", str(CARTPOLE_SPEC), "--study", "mis", "--http", server.url,
        "--episodes", "1", "--spool", str(tmp_path / "spool"),
    )  # fmt: skip
    assert fitting.returncode == 0, fitting.stderr
    assert [json.loads(line)["trial"] for line in fitting.stdout.splitlines()] == [0]


@pytest.mark.parametrize(
    ("arguments", "fragments"),
    [
        (("--task", "cartpole", "--lease-seconds", "1"), ("--lease-seconds", "greater than or equal to 2")),
        (("--task", "cartpole", "--worker-id", "a/b"), ("--worker-id",)),
        (("--task", "cartpole", "--episodes", "-1"), ("--episodes must be at least 0",)),
        (("--task", "cartpole", "--token-file", "/nonexistent/token"), ("--token-file", "No such file")),
        (("--gym", "CartPole-v1", "--spec", "/nonexistent/spec.json"), ("--spec", "No such file")),
        (("--gym", "NoSuchEnvironment-v0", "--spec", str(CARTPOLE_SPEC)), ("--gym NoSuchEnvironment-v0",)),
        (("--gym", "CartPole-v1"), ("--gym needs --spec",)),
        (("--task", "cartpole", "--http", "127.0.0.1:8080"), ("--http needs an http:// or https:// URL",)),
    ],
)
def test_wrong_arguments_are_one_line_before_any_server_is_asked(arguments, fragments):
    """In this process (``mboa.cli.main``: the executable's code without a process start each), and the
    first once through the executable."""
    nowhere = f"http://127.0.0.1:{free_port()}"  # nothing listens: the check must not need a server
    arguments = (*arguments, "--study", "s")
    arguments = arguments if "--http" in arguments else (*arguments, "--http", nowhere)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["worker", *arguments])
    one_line_error(subprocess.CompletedProcess([], code, out.getvalue(), err.getvalue()), 2, *fragments)


def test_a_wrong_argument_through_the_executable():
    nowhere = f"http://127.0.0.1:{free_port()}"
    result = worker(
        "--task", "cartpole", "--study", "s", "--lease-seconds", "1", "--http", nowhere, timeout=60
    )
    one_line_error(result, 2, "--lease-seconds")


def _read_line(stream, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if select.select([stream], [], [], 0.5)[0]:
            return stream.readline()
    raise AssertionError("no line within the timeout")


def test_with_no_server_it_says_so_in_one_line_and_runs_once_one_starts(server_factory, tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    process = subprocess.Popen(
        [MBOA, "worker", "--task", "acrobot", "--study", "late", "--create", "--episodes", "1", "--http", url]
        + ["--spool", str(tmp_path / "spool")],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        first = _read_line(process.stderr, 60)
        assert url in first and "start one with: mboa serve" in first and "waiting for it" in first, first
        time.sleep(1.5)  # it goes on waiting, without a line per attempt
        assert process.poll() is None
        server_factory(http_port=port)
        stdout, rest = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0, rest
    assert "Traceback" not in first + rest
    assert f"the MBOA server at {url} answers after" in rest
    assert [json.loads(line)["trial"] for line in stdout.splitlines()] == [0]


def test_wait_for_server_gives_up_with_exit_3():
    url = f"http://127.0.0.1:{free_port()}"
    result = worker("--task", "acrobot", "--study", "s", "--http", url, "--wait-for-server", "1", timeout=60)
    assert result.returncode == 3, result.stderr
    assert "Traceback" not in result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert url in last and "after 1 s" in last and "mboa serve" in last, last


def test_the_progress_bar_is_drawn_on_a_terminal_only(server, tmp_path):
    spec = get_task("acrobot").preset(name="bar", algorithm="boa", max_trials=10, acquisition={"budget": 60})
    with connect(server.url) as client:
        client.create_study(spec)
    arguments = ["--task", "acrobot", "--study", "bar", "--http", server.url, "--episodes", "2"]
    arguments += ["--spool", str(tmp_path / "spool")]

    controller, terminal = pty.openpty()
    fcntl.ioctl(terminal, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    process = subprocess.Popen(
        [MBOA, "worker", *arguments], cwd=ROOT, stdout=subprocess.PIPE, stderr=terminal
    )
    os.close(terminal)
    drawn = b""
    while True:  # read the terminal until the worker has closed it
        try:
            chunk = os.read(controller, 4096)
        except OSError:  # EIO: every writer has closed the terminal
            break
        if not chunk:
            break
        drawn += chunk
    stdout, _ = process.communicate(timeout=120)
    os.close(controller)
    assert process.returncode == 0
    lines = [json.loads(line) for line in stdout.decode().splitlines()]
    assert [set(line) for line in lines] == [{"worker", "trial", "return", "length"}] * 2
    text = drawn.decode(errors="replace")
    best = max(line["return"] for line in lines)
    assert "2/2" in text and f"best={best:.6g}" in text, text

    plain = worker(*arguments, "--worker-id", "plain")  # stderr is a pipe: no bar
    assert plain.returncode == 0, plain.stderr
    assert len(plain.stdout.splitlines()) == 2
    assert "episode/s" not in plain.stderr and "best=" not in plain.stderr


def test_without_http_or_zenoh_the_server_is_mboa_url(monkeypatch):
    def run(*arguments: str) -> subprocess.CompletedProcess:
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(["worker", "--task", "acrobot", "--study", "s", *arguments])
        return subprocess.CompletedProcess([], code, out.getvalue(), err.getvalue())

    monkeypatch.delenv("MBOA_URL", raising=False)
    one_line_error(run(), 2, "give --http URL or --zenoh ENDPOINT, or set MBOA_URL")
    nowhere = f"http://127.0.0.1:{free_port()}"
    monkeypatch.setenv("MBOA_URL", nowhere)
    result = run("--wait-for-server", "0")
    assert result.returncode == 3 and nowhere in result.stderr.strip().splitlines()[-1], result.stderr
    monkeypatch.setenv("MBOA_URL", "127.0.0.1:8080")  # no scheme: taken as a Zenoh endpoint, which it is not
    one_line_error(run(), 2)

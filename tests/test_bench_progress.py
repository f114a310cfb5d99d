"""The progress bars of the benchmarks and the demo: on stderr when it is a terminal, nowhere when it is
not, and the printed table the same either way (bench/policy_box.py, a one-second benchmark, stands for all
the benchmarks: each draws its bar with ``tqdm(..., disable=None)`` and prints above it with
``mboa.bench.results.print_above``)."""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios
import threading

from mboa.bench.results import print_above

COMMAND = [sys.executable, "-m", "mboa.bench.policy_box", "--thetas", "400"]
BAR_CHARACTERS = ("\r", "\x1b[", "\u2588", "step/s", "cartpole: 400 episodes")


def _run_with_stderr_on_a_terminal(command: list[str] = COMMAND) -> tuple[str, str]:
    """(stdout through a pipe, what was written to the pseudo-terminal that is the benchmark's stderr)."""
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))  # rows, columns
    written = bytearray()

    def drain() -> None:  # the terminal's side, read until the benchmark has closed it
        while True:
            try:
                chunk = os.read(leader, 4096)
            except OSError:  # EIO: no process holds the terminal any more
                return
            if not chunk:
                return
            written.extend(chunk)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=follower, text=True)
        os.close(follower)
        stdout, _ = process.communicate(timeout=120)
        reader.join(timeout=30)
    finally:
        os.close(leader)
    assert process.returncode == 0
    return stdout, written.decode(errors="replace")


def test_the_bar_is_on_a_terminal_only_and_the_table_is_the_same():
    on_terminal, terminal = _run_with_stderr_on_a_terminal()
    # The bar's last state: every one of the batch's 1000 time steps done, with its description and unit.
    assert "cartpole: 400 episodes: 100%" in terminal, terminal[-2000:]
    assert "1000/1000" in terminal and "step/s" in terminal
    assert "| cartpole (1000 steps) | 400 |" not in terminal  # the table is on stdout, not with the bar

    piped = subprocess.run(COMMAND, capture_output=True, text=True, timeout=120, check=True)
    assert piped.stderr == ""  # stderr a pipe: no bar at all
    assert not any(c in piped.stdout for c in BAR_CHARACTERS)
    assert piped.stdout == on_terminal
    lines = piped.stdout.splitlines()
    assert lines[0].startswith("| task | thetas |") and lines[2].startswith("| cartpole (1000 steps) | 400 |")


def test_print_above_prints_what_print_prints(capsys):
    from tqdm import tqdm

    with tqdm(total=2, disable=None) as bar:  # disabled: pytest's stderr is not a terminal
        print_above(bar, "a", 1, sep="|", end="!\n", flush=True)
        print_above(bar, "to stderr", file=sys.stderr)
        print_above(tqdm, "through the class")
    out, err = capsys.readouterr()
    assert out == "a|1!\nthrough the class\n"
    assert err == "to stderr\n"


def test_the_demo_draws_its_bar_of_episodes_on_a_terminal_only():
    demo = [
        sys.executable,
        "-m",
        "mboa",
        "demo",
        "--task",
        "mountain_car",
        "--episodes",
        "3",
        "--workers",
        "0",
    ]
    table, terminal = _run_with_stderr_on_a_terminal(demo)
    assert "mountain_car mboa: 100%" in terminal and "3/3" in terminal and "best=" in terminal, terminal
    piped = subprocess.run(demo, capture_output=True, text=True, timeout=120, check=True)
    assert piped.stderr == ""
    for stdout in (
        table,
        piped.stdout,
    ):  # the table alone on stdout either way: a header, 3 episodes, a summary
        lines = stdout.splitlines()
        assert lines[1].split() == ["episode", "trial", "return", "length", "best", "beta", "ask", "[s]"]
        assert [line.split()[0] for line in lines[2:5]] == ["1", "2", "3"] and lines[5].startswith("summary:")
        assert not any(c in stdout for c in BAR_CHARACTERS)

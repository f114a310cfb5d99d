"""``mboa study``: the real ``mboa`` executable against a real ``mboa serve`` (HTTP and Zenoh, SQLite).

Every subcommand, its text and ``--json`` output checked against what the Python client reads; the export
read back with numpy and the csv module and compared with the trajectories the server stores; the
confirmation of ``delete`` typed on a real pseudo-terminal; and the errors: one line, the documented exit
code, never a traceback.
"""

from __future__ import annotations

import csv
import json
import os
import pty
import select
import subprocess
import time

import numpy as np
import pytest

from mboa.client import connect
from mboa.service.auth import token_digest
from tests.conftest import (
    ROOT,
    episode,
    free_port,
    free_zenoh_endpoint,
    one_line_error,
    small_spec,
    start_server,
)

MBOA = str(ROOT / ".venv" / "bin" / "mboa")
CARTPOLE_SPEC = ROOT / "docs" / "specs" / "cartpole-v1.json"


def _environment(extra: dict | None = None) -> dict:
    environment = {
        k: v for k, v in os.environ.items() if k not in ("MBOA_URL", "MBOA_TOKEN", "MBOA_TOKEN_FILE")
    }
    return {**environment, **(extra or {})}


def mboa(*args: str, env: dict | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [MBOA, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=_environment(env),
        stdin=subprocess.DEVNULL,
    )


def in_process(*args: str) -> tuple[int, str, str]:
    """``mboa.cli.main(args)`` in this process: (exit code, stdout, stderr). The same code as the executable
    without a process's start (seconds on a loaded machine), for the variations of what the executable
    itself is tested on."""
    import contextlib
    import io

    from mboa.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exit:
            code = exit.code
    return code, out.getvalue(), err.getvalue()


def one_line_error_in_process(result: tuple[int, str, str], code: int, *fragments: str) -> str:
    return one_line_error(subprocess.CompletedProcess([], result[0], result[1], result[2]), code, *fragments)


@pytest.fixture(scope="module")
def populated(tmp_path_factory):
    """One server for the module (HTTP and Zenoh) with study ``pole``: 4 complete trials, one given up
    (abandoned) and one running. Tests that change studies use names of their own."""
    directory = tmp_path_factory.mktemp("study-command")
    server = start_server(
        directory / "mboa.db", directory / "server.log", zenoh_endpoint=free_zenoh_endpoint()
    )
    spec = small_spec("pole", max_trials=20)
    with connect(server.url) as client:
        study = client.create_study(spec)
        for k in range(4):
            trial = study.ask(worker_id=f"w{k % 2}")
            study.tell(trial, *episode(spec, trial.theta, seed=k))
        study.fail(study.ask(worker_id="w0"), reason="test")
        study.ask(worker_id="w1", lease_seconds=3600)  # left running
    yield server
    server.stop()


def test_create_list_show_best_and_trials(populated):
    url = populated.url
    http = ("--http", url)
    created = mboa("study", "create", "--preset", "acrobot", "--name", "ac", "--algorithm", "boa", *http)
    assert created.returncode == 0, created.stderr
    assert "study ac created: boa" in created.stdout
    assert f"mboa worker --task acrobot --study ac --http {url}" in created.stdout
    again = in_process("study", "create", "--preset", "acrobot", "--name", "ac", "--algorithm", "boa", *http)
    assert again[0] == 0 and "exists already with this spec" in again[1]
    conflict = mboa("study", "create", "--preset", "acrobot", "--name", "ac", "--max-trials", "7", *http)
    one_line_error(conflict, 1, "study ac exists with a different spec", "mboa study delete ac")
    from_file = in_process("study", "create", "--spec", str(CARTPOLE_SPEC), "--name", "gym-pole", *http)
    assert from_file[0] == 0, from_file[2]
    assert "mboa worker --gym ENV_ID" in from_file[1]

    with connect(url) as client:
        study = client.get_study("pole")
        summary, best, trials = study.summary(), study.best(), study.trials()
        assert client.get_study("ac").spec.algorithm == "boa"
        assert client.get_study("gym-pole").spec.policy.observation_size == 4

    listed = mboa("study", "list", "--json", env={"MBOA_URL": url})  # the address from MBOA_URL
    assert listed.returncode == 0, listed.stderr
    by_name = {s["name"]: s for s in json.loads(listed.stdout)}
    assert {"pole", "ac", "gym-pole"} <= set(by_name)
    assert (by_name["pole"]["n_trials"], by_name["pole"]["n_complete"], by_name["pole"]["n_running"]) == (
        6,
        4,
        1,
    )
    table = in_process("study", "list", *http)[1].splitlines()
    assert table[0].split() == [
        "name", "algorithm", "params", "trials", "complete", "running", "best", "finished", "created"
    ]  # fmt: skip
    assert sorted(line.split()[0] for line in table[1:]) == sorted(by_name)
    pole_row = next(line.split() for line in table[1:] if line.startswith("pole "))
    assert pole_row[1:6] == ["mboa", "4", "6", "4", "1"]

    shown = json.loads(in_process("study", "show", "pole", "--json", *http)[1])
    assert shown["n_complete"] == summary.n_complete == 4
    assert shown["best_return"] == pytest.approx(best.return_)
    assert shown["best_trial"]["id"] == best.id and shown["spec"]["name"] == "pole"
    text = in_process("study", "show", "pole", *http)[1]
    assert f"best: trial {best.id}" in text and "6 of at most 20 (4 complete, 1 running)" in text
    assert '"observation_size": 4' in text

    best_json = json.loads(mboa("study", "best", "pole", "--json", *http).stdout)
    assert best_json == {"trial": best.id, "return": best.return_, "theta": best.theta}
    assert in_process("study", "best", "pole", *http)[1].startswith(f"trial {best.id}: return ")
    empty = in_process("study", "best", "ac", "--json", *http)
    assert empty[0] == 0 and json.loads(empty[1]) is None

    every = json.loads(in_process("study", "trials", "pole", "--json", *http)[1])
    assert [t["id"] for t in every] == [t.id for t in trials]
    assert [t["state"] for t in every] == [t.state for t in trials]
    assert all("secret" not in t for t in every)
    complete = mboa("study", "trials", "pole", "--state", "complete", *http).stdout.splitlines()
    assert complete[0].split() == ["id", "state", "return", "length", "beta", "ask_s", "worker"]
    rows = [line.split() for line in complete[1:]]
    expected = [t for t in trials if t.state == "complete"]
    assert [int(r[0]) for r in rows] == [t.id for t in expected]
    assert [float(r[2]) for r in rows] == pytest.approx([t.return_ for t in expected], rel=1e-5)
    assert [int(r[3]) for r in rows] == [t.length for t in expected]
    assert [r[6] for r in rows] == [t.worker_id for t in expected]

    # The same over Zenoh.
    over_zenoh = mboa("study", "best", "pole", "--json", "--zenoh", populated.zenoh_endpoint)
    assert over_zenoh.returncode == 0, over_zenoh.stderr
    assert json.loads(over_zenoh.stdout) == best_json


def test_export_is_read_back_by_numpy_and_csv(populated, tmp_path):
    result = mboa("study", "export", "pole", "--out", str(tmp_path / "pole.npz"), "--http", populated.url)
    assert result.returncode == 0, result.stderr
    npz, trials_csv, steps_csv = (tmp_path / n for n in ("pole.npz", "pole.trials.csv", "pole.steps.csv"))
    assert result.stdout.split() == [str(npz), str(trials_csv), str(steps_csv)]
    with connect(populated.url) as client:
        study = client.get_study("pole")
        trials = sorted(study.trials(), key=lambda t: t.id)
        stored = {t.id: study.trajectory(t.id) for t in trials if t.state == "complete"}
    assert len(stored) == 4 and len(trials) == 6

    data = np.load(npz)  # no pickles: allow_pickle stays False
    assert str(data["format"]) == "mboa-study-export/1" and str(data["study"]) == "pole"
    assert json.loads(str(data["spec_json"]))["name"] == "pole"
    assert data["trial_id"].tolist() == [t.id for t in trials]
    assert data["state"].tolist() == [t.state for t in trials]
    assert data["theta"].shape == (len(trials), 4)
    np.testing.assert_array_equal(data["theta"], np.array([t.theta for t in trials]))
    returns = np.array([np.nan if t.return_ is None else t.return_ for t in trials])
    np.testing.assert_array_equal(data["return"], returns)
    assert data["length"].tolist() == [-1 if t.length is None else t.length for t in trials]
    assert data["worker_id"].tolist() == [t.worker_id for t in trials]
    for k, trial in enumerate(trials):
        states = data["states"][data["state_offsets"][k] : data["state_offsets"][k + 1]]
        actions = data["actions"][data["step_offsets"][k] : data["step_offsets"][k + 1]]
        rewards = data["rewards"][data["step_offsets"][k] : data["step_offsets"][k + 1]]
        if trial.id in stored:
            expected_states, expected_actions, expected_rewards = stored[trial.id].arrays()
            np.testing.assert_array_equal(states, expected_states)
            np.testing.assert_array_equal(actions, expected_actions)
            np.testing.assert_array_equal(rewards, expected_rewards)
            assert rewards.sum() == pytest.approx(trial.return_)
        else:  # failed and running trials have no trajectory
            assert len(states) == len(actions) == len(rewards) == 0

    with trials_csv.open(newline="") as file:
        rows = list(csv.DictReader(file))
    assert [int(r["trial_id"]) for r in rows] == [t.id for t in trials]
    assert [r["state"] for r in rows] == [t.state for t in trials]
    for row, trial in zip(rows, trials, strict=True):
        assert [float(row[f"theta_{j}"]) for j in range(4)] == trial.theta
        assert row["return"] == ("" if trial.return_ is None else repr(trial.return_))
        assert row["length"] == ("" if trial.length is None else str(trial.length))
    with steps_csv.open(newline="") as file:
        steps = list(csv.DictReader(file))
    assert len(steps) == sum(len(t.rewards) for t in stored.values())
    first = next(iter(stored))
    first_rows = [r for r in steps if int(r["trial_id"]) == first]
    states, actions, rewards = stored[first].arrays()
    assert [int(r["step"]) for r in first_rows] == list(range(len(rewards)))
    assert [float(r["reward"]) for r in first_rows] == rewards.tolist()
    assert [float(r["next_state_2"]) for r in first_rows] == states[1:, 2].tolist()
    assert [float(r["action_0"]) for r in first_rows] == actions[:, 0].tolist()


def test_plot_writes_the_image(populated, tmp_path):
    out = tmp_path / "pole.png"
    result = mboa("study", "plot", "pole", "--out", str(out), "--http", populated.url)
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    wrong = in_process("study", "plot", "pole", "--out", str(tmp_path / "pole.xyz"), "--http", populated.url)
    one_line_error_in_process(wrong, 2, "pole.xyz", ".png")
    nowhere = in_process(
        "study", "plot", "pole", "--out", str(tmp_path / "no" / "p.png"), "--http", populated.url
    )
    one_line_error_in_process(nowhere, 2, "does not exist")


def _delete_on_a_terminal(url: str, name: str, typed: str) -> tuple[int, str]:
    """``mboa study delete NAME`` with stdin and stderr on a pseudo-terminal, typing ``typed`` once asked."""
    controller, terminal = pty.openpty()
    process = subprocess.Popen(
        [MBOA, "study", "delete", name, "--http", url],
        cwd=ROOT,
        stdin=terminal,
        stdout=subprocess.PIPE,
        stderr=terminal,
        env=_environment(),
    )
    os.close(terminal)
    seen = b""
    deadline = time.monotonic() + 30
    while b"Type the study's name to confirm:" not in seen and time.monotonic() < deadline:
        if select.select([controller], [], [], 1.0)[0]:
            seen += os.read(controller, 4096)
    os.write(controller, typed.encode() + b"\n")
    stdout, _ = process.communicate(timeout=30)
    while select.select([controller], [], [], 0.2)[0]:
        try:
            seen += os.read(controller, 4096)
        except OSError:
            break
    os.close(controller)
    return process.returncode, seen.decode(errors="replace") + stdout.decode()


def names(url: str, token: str | None = None) -> set[str]:
    with connect(url, token=token) as client:
        return {s.name for s in client.studies()}


def test_delete_asks_for_the_name_on_a_terminal_and_refuses_without_one(populated):
    url = populated.url
    with connect(url) as client:
        doomed = client.create_study(small_spec("doomed"))
        trial = doomed.ask()
        doomed.tell(trial, *episode(doomed.spec, trial.theta))
    assert in_process("study", "create", "--preset", "cartpole", "--name", "other", "--http", url)[0] == 0
    no_terminal = mboa("study", "delete", "doomed", "--http", url)
    one_line_error(no_terminal, 2, "refusing to delete study doomed", "--yes")
    assert {"doomed", "other"} <= names(url)

    code, seen = _delete_on_a_terminal(url, "doomed", "other")
    assert code == 1 and "its 1 trials (1 complete, 0 running)" in seen and "not deleted" in seen, seen
    assert {"doomed", "other"} <= names(url)
    code, seen = _delete_on_a_terminal(url, "doomed", "doomed")
    assert code == 0 and "deleted study doomed (1 trials)" in seen, seen
    assert "doomed" not in names(url)

    gone = mboa("study", "delete", "other", "--yes", "--http", url)
    assert gone.returncode == 0 and gone.stdout == "deleted study other (0 trials)\n"
    listed = in_process("study", "list", "--json", "--http", url)
    assert listed[0] == 0 and not {"doomed", "other"} & {s["name"] for s in json.loads(listed[1])}
    one_line_error(
        mboa("study", "delete", "other", "--yes", "--http", url), 1, "no study other", "mboa study list"
    )
    # The name can be created again, with another spec.
    again = in_process("study", "create", "--preset", "acrobot", "--name", "doomed", "--http", url)
    assert again[0] == 0 and "study doomed created" in again[1]


def test_errors_are_one_line_with_the_documented_exit_code(populated, tmp_path):
    nowhere = f"http://127.0.0.1:{free_port()}"
    started = time.monotonic()
    line = one_line_error(mboa("study", "list", "--http", nowhere), 3, nowhere, "mboa serve")
    assert time.monotonic() - started < 10, "an unreachable server is said at once, not waited for"
    assert "Connection refused" in line
    one_line_error(mboa("study", "show", "pole", env={"MBOA_URL": nowhere}), 3, nowhere, "mboa serve")
    one_line_error_in_process(in_process("study", "delete", "pole", "--yes", "--http", nowhere), 3, nowhere)
    zenoh = f"tcp/127.0.0.1:{free_port()}"
    one_line_error(mboa("study", "list", "--zenoh", zenoh), 3, zenoh, "mboa serve")

    http = ("--http", populated.url)
    one_line_error(mboa("study", "show", "nope", *http), 1, "no study nope", "mboa study list")
    for command in (("best", "nope"), ("trials", "nope"), ("export", "nope", "--out", str(tmp_path / "x"))):
        one_line_error_in_process(in_process("study", *command, *http), 1, "no study nope", "mboa study list")
    one_line_error_in_process(in_process("study", "show", "Not-A-Name", *http), 2, "invalid study name")

    spec = json.loads(CARTPOLE_SPEC.read_text())
    spec["policy"]["gain"] = "strong"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(spec))
    one_line_error(
        mboa("study", "create", "--spec", str(bad), "--name", "bad", *http), 2, str(bad), "policy.gain"
    )
    (tmp_path / "broken.json").write_text("{not json")
    broken = in_process("study", "create", "--spec", str(tmp_path / "broken.json"), *http)
    one_line_error_in_process(broken, 2, "broken.json", "not JSON")
    absent = in_process("study", "create", "--spec", str(tmp_path / "absent.json"), *http)
    one_line_error_in_process(absent, 2, "absent.json", "No such file")
    # Checked before anything is sent: a bad spec with an unreachable server is still exit 2.
    one_line_error_in_process(in_process("study", "create", "--spec", str(bad), "--http", nowhere), 2, "gain")
    assert "bad" not in names(populated.url)


def test_tokens_are_asked_for_and_checked(serve, tmp_path):
    admin, reader = "admin-token-for-the-study-command", "read-token-for-the-study-command"
    tokens = tmp_path / "tokens.json"
    tokens.write_text(
        json.dumps(
            {
                "tokens": [
                    {"name": "ops", "role": "admin", "sha256": token_digest(admin)},
                    {"name": "viewer", "role": "read", "sha256": token_digest(reader)},
                ]
            }
        )
    )
    server = serve("--token-file", str(tokens))
    http = ("--http", server.url)
    one_line_error(mboa("study", "list", *http), 1, "needs a token", "--token-file", "MBOA_TOKEN")
    reader_file = tmp_path / "reader.token"
    reader_file.write_text(reader + "\n")
    wrong_file = tmp_path / "wrong.token"
    wrong_file.write_text("# a comment line\nwrong\n")
    wrong = in_process("study", "list", "--token-file", str(wrong_file), *http)
    one_line_error_in_process(wrong, 1, "does not accept the token of --token-file")
    with connect(server.url, token=admin) as client:
        client.create_study(small_spec("pole"))
    listed = in_process("study", "list", "--json", "--token-file", str(reader_file), *http)
    assert listed[0] == 0 and [s["name"] for s in json.loads(listed[1])] == ["pole"]
    refused = mboa("study", "delete", "pole", "--yes", "--token-file", str(reader_file), *http)
    one_line_error(refused, 1, "the token may not do this")
    missing = in_process("study", "list", "--token-file", str(tmp_path / "none"), *http)
    one_line_error_in_process(missing, 2, "--token-file")
    assert names(server.url, token=admin) == {"pole"}


def test_help_documents_the_exit_codes_and_gives_examples():
    top = mboa("study", "--help")
    assert top.returncode == 0
    for fragment in ("exit codes:", "3  no server answers", "MBOA_URL", "MBOA_TOKEN"):
        assert fragment in top.stdout
    for command in ("create", "list", "show", "best", "trials", "export", "plot", "delete"):
        code, text, _ = in_process("study", command, "--help")
        assert code == 0 and "example" in text and f"mboa study {command}" in text and "--http URL" in text
        assert "exit codes:" in text, command
    assert "state_offsets" in in_process("study", "export", "--help")[1]

"""The rollout-worker command: run a benchmark task, or any Gymnasium environment, against a study.

    mboa worker --task cartpole --study NAME (--http URL | --zenoh ENDPOINT | $MBOA_URL) [--episodes N] [--create]
    mboa worker --gym CartPole-v1 --spec docs/specs/cartpole-v1.json --study NAME --zenoh tcp/HOST:7447

With ``--gym`` the study is created from ``--spec`` (its name replaced by ``--study``) when it does not
exist yet; when it does, the server's spec is used and a given ``--spec`` must be the same. The spec file and
the environment's fit to it (observation size, action size and type, action bounds:
``mboa.client.gym.GymAdapter``) are checked before anything is sent, so a misfit is one line, exit 2, and
no study on the server. Each episode prints one JSON line on stdout (worker, trial, return, length); when
stderr is a terminal, a progress bar of the episodes with the best return so far is drawn there as well
(``--no-progress``: none). ``--processes K`` runs K such loops in parallel processes, with worker ids
``{worker_id}-{k}`` and seeds ``seed + k``, under one bar; the command fails when any of them does, and
Ctrl-C or SIGTERM stops them all (their running trials are failed, so their thetas are asked again).

A server that has not answered yet when the worker starts (not started, or still starting) is waited for:
one line on stderr names the address and ``mboa serve``, another every 30 s while it waits, and one when it
answers. ``--wait-for-server SECONDS`` gives up after that long instead (exit 3). Once the server has
answered, the worker never dies of an outage: it waits for it (one line on stderr when it starts waiting,
saying what for, again every 10 s, and one when the server is back), and keeps every tell in its spool
(``--spool DIR``, default ``$XDG_STATE_HOME/mboa/spool/{study}`` or ``~/.local/state/mboa/spool/{study}``)
until the server has acknowledged it; a worker started on a spool sends what an earlier one left there
first. The server's token comes from ``--token-file PATH`` (a file holding the one token) or the
``MBOA_TOKEN`` environment variable; ``--zenoh-config FILE`` is a Zenoh JSON5 configuration (user and
password, TLS) for ``--zenoh``.

Errors are one line on stderr. Exit codes: 0 the episodes are done (or the study is finished); 1 the
server refused a request during the run for good; 2 a wrong argument or input, found before the first
episode (an option, the spec file, its fit to the environment, the token file, the spool, or the server's
refusal to start: no such study without ``--create``, a token it does not accept, a spec that conflicts
with the study's); 3 no server answered within ``--wait-for-server``; 130 Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from pydantic import ValidationError

from mboa.client.schema import AskRequest, StudySpec
from mboa.client.spool import Spool, default_directory
from mboa.client.study import ServiceError, ServiceUnavailableError, address_from_environment, connect
from mboa.client.wire import is_study_name
from mboa.client.worker import TRANSIENT_STATUSES, run_worker
from mboa.sims import get_task, tasks


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--task", choices=tasks(), help="one of the paper's benchmark tasks")
    source.add_argument("--gym", metavar="ENV_ID", help="a Gymnasium environment id, e.g. CartPole-v1")
    parser.add_argument("--spec", metavar="SPEC.json", help="the StudySpec for --gym (JSON file)")
    parser.add_argument("--study", required=True, help="the study's name")
    server = parser.add_mutually_exclusive_group()
    server.add_argument(
        "--http", metavar="URL", help="the server over HTTP, e.g. http://127.0.0.1:8080 (default $MBOA_URL)"
    )
    server.add_argument(
        "--zenoh",
        metavar="ENDPOINT",
        help="the server over Zenoh, e.g. tcp/127.0.0.1:7447 (default $MBOA_URL)",
    )
    parser.add_argument(
        "--episodes", type=int, default=None, help="stop after this many episodes of this worker"
    )
    parser.add_argument("--worker-id", default=None, help="default: hostname-pid")
    parser.add_argument("--seed", type=int, default=0, help="seed of this worker's episodes")
    parser.add_argument("--lease-seconds", type=float, default=60.0)
    parser.add_argument(
        "--processes", type=int, default=1, metavar="K", help="run K workers in parallel processes"
    )
    parser.add_argument("--create", action="store_true", help="with --task: create the study from the preset")
    parser.add_argument("--quiet", action="store_true", help="print nothing per episode")
    parser.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bar (default: a bar of episodes and the best return on stderr when it is a terminal)",
    )
    parser.add_argument(
        "--wait-for-server",
        type=float,
        default=None,
        metavar="SECONDS",
        help="when no server has answered yet at the start, give up (exit 3) after this long "
        "(default: wait for it for ever, saying so); outages after the first answer are always waited out",
    )
    parser.add_argument(
        "--spool",
        metavar="DIR",
        default=None,
        help="where tells wait until the server acknowledged them "
        "(default $XDG_STATE_HOME/mboa/spool/STUDY, or ~/.local/state/mboa/spool/STUDY)",
    )
    parser.add_argument(
        "--token-file",
        metavar="PATH",
        default=None,
        help="a file holding the server's token for this worker (default: the MBOA_TOKEN variable)",
    )
    parser.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help="a Zenoh JSON5 configuration for --zenoh (user and password, TLS certificates)",
    )


def _default_worker_id() -> str:
    """hostname-pid, with anything that may not be in a worker id (or a Zenoh key) replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9_.:-]", "_", f"{socket.gethostname()}-{os.getpid()}")[:128]


def _stop_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)


# Each request is sent once by the transport (no retries of its own): the worker loop
# (mboa.client.worker.Patience) sends it again as long as it takes, and says what it waits for.


def read_token_file(path: str) -> str:
    """The token in a file: its first line that is neither empty nor a ``#`` comment."""
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            return line
    raise ValueError(f"{path} holds no token")


def _check_zenoh_config(path: str) -> None:
    """ValueError when ``path`` is not a Zenoh configuration: a worker would otherwise wait for ever for a
    session that cannot open."""
    import zenoh

    try:
        zenoh.Config.from_file(path)
    except Exception as error:
        raise ValueError(f"--zenoh-config {path}: {error}") from None


def _connect_options(args: argparse.Namespace) -> dict:
    """The options of ``connect`` for this worker: its token, its Zenoh configuration, and no retries in the
    transport (see ``Patience``)."""
    options: dict = {"retries": 0}
    if args.token_file:
        options["token"] = read_token_file(args.token_file)  # else the client reads MBOA_TOKEN
    if args.zenoh_config:
        options["config_file"] = args.zenoh_config
    return options


def _validation_line(error: ValidationError) -> str:
    """A pydantic error in one line: the first problem's field path and message."""
    problems = error.errors()
    first = problems[0]
    where = ".".join(str(p) for p in first["loc"]) or "(the whole document)"
    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
    return f"{where}: {first['msg']}{more}"


class UsageError(Exception):
    """A wrong argument or input file, said in one line before anything is sent (exit 2)."""


def _check_arguments(args: argparse.Namespace, worker_id: str) -> None:
    """UsageError for what would otherwise fail later (or with a traceback): names, numbers, option pairs.
    Without --http and --zenoh, the server is $MBOA_URL (an http:// URL or a Zenoh endpoint)."""
    if args.http is None and args.zenoh is None:
        address = address_from_environment(None)
        if address is None:
            raise UsageError("which server? give --http URL or --zenoh ENDPOINT, or set MBOA_URL")
        if address.startswith(("http://", "https://")):
            args.http = address
        else:
            args.zenoh = address
    if args.gym and not args.spec:
        raise UsageError("--gym needs --spec SPEC.json (the study's policy and model)")
    if args.spec and not args.gym:
        raise UsageError("--spec is for --gym (a --task study's spec is its preset)")
    if args.create and args.gym:
        raise UsageError("--create is for --task (with --gym the study is created from --spec)")
    if args.processes < 1:
        raise UsageError("--processes must be at least 1")
    if args.episodes is not None and args.episodes < 0:
        raise UsageError(f"--episodes must be at least 0, got {args.episodes}")
    if args.zenoh_config and not args.zenoh:
        raise UsageError("--zenoh-config is for --zenoh")
    if args.wait_for_server is not None and args.wait_for_server < 0:
        raise UsageError(f"--wait-for-server must be at least 0 seconds, got {args.wait_for_server}")
    if not is_study_name(args.study):
        raise UsageError(
            f"invalid study name {args.study!r} (lowercase letters, digits, '_' and '-', at most 64)"
        )
    try:
        AskRequest(worker_id=worker_id, lease_seconds=args.lease_seconds)
    except ValidationError as error:
        field = error.errors()[0]["loc"][0]
        flag = "--worker-id" if field == "worker_id" else "--lease-seconds"
        raise UsageError(f"{flag}: {error.errors()[0]['msg']}") from None
    if args.http and not args.http.startswith(("http://", "https://")):
        raise UsageError(
            f"--http needs an http:// or https:// URL, e.g. http://127.0.0.1:8080; got {args.http!r}"
        )
    if args.zenoh and args.zenoh.startswith(("http://", "https://")):
        raise UsageError(f"--zenoh needs a Zenoh endpoint such as tcp/127.0.0.1:7447, got {args.zenoh!r}")


def _load_spec(path: str, name: str) -> StudySpec:
    """The StudySpec of ``--spec`` with its name replaced by ``--study``; UsageError naming the file and
    the field."""
    try:
        data = json.loads(Path(path).read_text())
    except OSError as error:
        raise UsageError(f"--spec {path}: {error.strerror or error}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise UsageError(f"--spec {path}: not JSON: {error}") from None
    if not isinstance(data, dict):
        raise UsageError(f"--spec {path}: a StudySpec is a JSON object, not {type(data).__name__}")
    try:
        return StudySpec.model_validate({**data, "name": name})
    except ValidationError as error:
        raise UsageError(f"--spec {path}: {_validation_line(error)}") from None


def _gym_env(args: argparse.Namespace, spec: StudySpec):
    """The environment of ``--gym``, checked against the spec (SpecMismatch: the spaces or bounds do not fit);
    UsageError for either, or for an environment Gymnasium cannot make."""
    import gymnasium

    from mboa.client.gym import SpecMismatch, make_gym_env

    try:
        return make_gym_env(args.gym, spec)
    except SpecMismatch as error:
        raise UsageError(f"--spec {args.spec} does not fit --gym {args.gym}: {error}") from None
    except gymnasium.error.Error as error:
        raise UsageError(f"--gym {args.gym}: {type(error).__name__}: {error}") from None


def _server_refused(error: ServiceError, args: argparse.Namespace, address: str) -> str:
    """One line for a refusal of the server before the first episode (with its reply), saying what to do."""
    if error.status == 401:
        return f"the server at {address} refused the token ({error}): give --token-file PATH or MBOA_TOKEN"
    if error.status == 403:
        return f"the server at {address} forbids this token to run study {args.study} ({error})"
    if error.status == 404:
        return (
            f"no study {args.study} at {address} ({error}): add --create to create it from the preset, or: "
            f"mboa study create --preset {args.task} --name {args.study}"
        )
    if error.status == 409:
        return (
            f"study {args.study} exists with a different spec ({error}): use another --study, or delete it "
            f"with: mboa study delete {args.study}"
        )
    return f"the server at {address} refused: {error}"


_GAVE_UP = re.compile(r" \(gave up after [0-9.]+ s\)$")
_RUST_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")
FIRST_CONTACT_REPORT_SECONDS = (
    30.0  # how often a worker that has never reached its server says it still waits
)


class NeverReached(Exception):
    """No server answered within ``--wait-for-server`` seconds of the start (exit 3)."""


def _first_contact(args: argparse.Namespace, address: str, load, sleep=time.sleep):
    """``load(client)`` on a new client (``connect``), waiting for a server that has not answered yet.

    A worker that has never reached a server says so once, in one line naming the address and ``mboa
    serve``, and waits (saying so again every 30 s) until one answers, or for ``--wait-for-server`` seconds
    (then NeverReached). Returns (client, what ``load`` returned); a refusal (a ServiceError that is not a
    server starting up) is raised."""
    options = _connect_options(args)
    started = time.monotonic()
    last_report: float | None = None
    client = None
    while True:
        try:
            if client is None:
                client = connect(address, **options)
            loaded = load(client)
            if last_report is not None:
                waited = time.monotonic() - started
                print(
                    f"mboa worker: the MBOA server at {address} answers after {waited:.0f} s", file=sys.stderr
                )
            return client, loaded
        except ServiceUnavailableError as error:
            reason = _RUST_LOCATION.sub("", _GAVE_UP.sub("", error.reason)).strip()
        except ServiceError as error:
            if error.status not in TRANSIENT_STATUSES:
                if client is not None:
                    client.close()
                raise
            reason = str(error)
        now = time.monotonic()
        waited = now - started
        limit = args.wait_for_server
        if limit is not None and waited >= limit:
            if client is not None:
                client.close()
            raise NeverReached(
                f"no MBOA server answers at {address} ({reason}) after {waited:.0f} s: start one with: "
                "mboa serve (or point --http, --zenoh or MBOA_URL at one)"
            )
        if last_report is None:
            until = "for ever" if limit is None else f"up to {limit:g} s (--wait-for-server)"
            print(
                f"mboa worker: no MBOA server answers at {address} ({reason}): start one with: mboa serve "
                f"(or point --http, --zenoh or MBOA_URL at one); waiting for it {until}, Ctrl-C to stop",
                file=sys.stderr,
                flush=True,
            )
            last_report = now
        elif now - last_report >= FIRST_CONTACT_REPORT_SECONDS:
            print(
                f"mboa worker: still no MBOA server at {address} after {waited:.0f} s",
                file=sys.stderr,
                flush=True,
            )
            last_report = now
        pause = 1.0 if limit is None else min(1.0, max(limit - waited, 0.0))
        sleep(pause)


def main(args: argparse.Namespace) -> int:
    try:
        return _main(args)
    except KeyboardInterrupt:  # Ctrl-C while waiting for a server or loading: no traceback
        print("mboa worker: interrupted", file=sys.stderr)
        return 130


def _main(args: argparse.Namespace) -> int:
    worker_id = args.worker_id or _default_worker_id()
    try:
        _check_arguments(args, worker_id)
        if args.zenoh_config:
            _check_zenoh_config(args.zenoh_config)
        if args.token_file:
            try:
                read_token_file(args.token_file)
            except OSError as error:
                raise UsageError(f"--token-file {args.token_file}: {error.strerror or error}") from None
        # Everything that needs no server is checked before anything is sent: the spec file, and the
        # environment against it (spaces, action bounds), so a misfit leaves nothing on the server.
        spec = _load_spec(args.spec, args.study) if args.gym else None
        env = _gym_env(args, spec) if args.gym else None
    except (UsageError, ValueError, OSError) as error:
        print(f"mboa worker: {error}", file=sys.stderr)
        return 2
    if args.processes > 1:
        if env is not None:
            env.close()
        return _run_processes(args, worker_id)
    signal.signal(signal.SIGTERM, _stop_on_sigterm)
    address = args.http or args.zenoh

    def load(client):
        if args.gym:
            return client.create_study(spec)
        try:
            return client.get_study(args.study)
        except ServiceError as error:
            if error.status != 404 or not args.create:
                raise
        return client.create_study(get_task(args.task).preset(name=args.study))

    try:
        client, study = _first_contact(args, address, load)
    except NeverReached as error:
        print(f"mboa worker: {error}", file=sys.stderr)
        return 3
    except ServiceError as error:  # the study, token or spec given is wrong: bad input, as before the start
        print(f"mboa worker: {_server_refused(error, args, address)}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as error:
        print(f"mboa worker: {error}", file=sys.stderr)
        return 2
    with client:
        try:
            spool = Spool(args.spool or default_directory(args.study))
        except (ValueError, OSError) as error:
            print(f"mboa worker: --spool: {error}", file=sys.stderr)
            return 2
        if env is None:
            env = get_task(args.task).make_env()
        progress = _progress(args, study)

        def report(trial, ret, trajectory):
            progress.episode(ret)
            if not args.quiet:
                line = {
                    "worker": worker_id,
                    "trial": trial.id,
                    "return": ret,
                    "length": len(trajectory.rewards),
                }
                progress.write(line)

        def replayed(trial, tell):
            if not args.quiet:
                line = {"worker": worker_id, "trial": trial.id, "return": tell.ret, "replayed": True}
                if tell.trajectory is not None:
                    line["length"] = len(tell.trajectory.rewards)
                progress.write(line)

        try:
            with progress:
                run_worker(
                    study,
                    env,
                    episodes=args.episodes,
                    worker_id=worker_id,
                    seed=args.seed,
                    lease_seconds=args.lease_seconds,
                    on_episode=report,
                    spool=spool,
                    on_replayed=replayed,
                )
        except (ServiceError, ServiceUnavailableError) as error:
            print(f"mboa worker {worker_id}: {error}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            return 130
    return 0


class _Progress:
    """A tqdm bar of this worker's episodes on stderr, with the best return so far; shown only when stderr
    is a terminal (tqdm's ``disable=None``) and not ``--no-progress``. The JSON lines on stdout are
    written as before (one write each), with the bar cleared around them; log lines go above it."""

    def __init__(self, total: int | None, description: str, disable: bool | None):
        from tqdm import tqdm

        self._tqdm = tqdm
        self.bar = tqdm(total=total, unit="episode", desc=description, disable=disable, file=sys.stderr)
        self.best: float | None = None
        self._redirect = None
        self._lock = threading.Lock()

    def __enter__(self) -> _Progress:
        if not self.bar.disable:
            from tqdm.contrib.logging import logging_redirect_tqdm

            self._redirect = logging_redirect_tqdm()
            self._redirect.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._redirect is not None:
            self._redirect.__exit__(*exc)
        self.bar.close()

    def episode(self, ret: float) -> None:
        with self._lock:
            self.best = ret if self.best is None else max(self.best, ret)
            self.bar.set_postfix(best=f"{self.best:.6g}", refresh=False)
            self.bar.update(1)

    def write(self, line: dict) -> None:
        """One JSON line on stdout (``_print_line``), the bar cleared around it."""
        self.write_text(json.dumps(line) + "\n")

    def write_text(self, text: str) -> None:
        with self._lock:
            if self.bar.disable:
                _write(text)
                return
            with self._tqdm.external_write_mode(file=sys.stdout):
                _write(text)


def _progress(args: argparse.Namespace, study) -> _Progress:
    return _Progress(args.episodes, args.study, True if args.no_progress else None)


def _print_line(line: dict) -> None:
    """One JSON line in one write: ``--processes`` children share the parent's stdout, and ``print``
    writes the text and its newline separately, so two children's lines could interleave. A pipe
    keeps a single write of at most PIPE_BUF (4096) bytes whole."""
    _write(json.dumps(line) + "\n")


def _write(text: str) -> None:
    sys.stdout.write(text)
    sys.stdout.flush()


def _child_command(args: argparse.Namespace, worker_id: str, k: int, relayed: bool = False) -> list[str]:
    """The ``mboa worker`` command of the k-th of ``--processes`` workers (``relayed``: its stdout is read
    by the parent, which shows one progress bar for all of them)."""
    command = [sys.executable, "-m", "mboa", "worker", "--study", args.study]
    command += ["--task", args.task] if args.task else ["--gym", args.gym]
    command += ["--http", args.http] if args.http else ["--zenoh", args.zenoh]
    if args.spec:
        command += ["--spec", args.spec]
    if args.episodes is not None:
        command += ["--episodes", str(args.episodes)]
    command += ["--worker-id", f"{worker_id}-{k}", "--seed", str(args.seed + k)]
    command += ["--lease-seconds", str(args.lease_seconds), "--no-progress"]
    quiet = args.quiet and not relayed  # the parent's bar counts the children's lines
    command += [flag for flag, on in (("--create", args.create), ("--quiet", quiet)) if on]
    if args.wait_for_server is not None:
        command += ["--wait-for-server", str(args.wait_for_server)]
    for flag, value in (
        ("--spool", args.spool),
        ("--token-file", args.token_file),
        ("--zenoh-config", args.zenoh_config),
    ):
        if value:
            command += [flag, value]
    return command


def _run_processes(args: argparse.Namespace, worker_id: str) -> int:
    """K worker processes; the first failure's exit status, or 0 when every one succeeded.

    The children write their JSON lines to this process's stdout; when the progress bar is shown (stderr is a
    terminal), they write them to a pipe instead, and this process passes every line on unchanged (one
    write each) and counts it on one bar for all of them."""
    total = None if args.episodes is None else args.episodes * args.processes
    progress = _Progress(total, args.study, True if args.no_progress else None)
    relayed = not progress.bar.disable
    children = [
        subprocess.Popen(
            _child_command(args, worker_id, k, relayed),
            stdout=subprocess.PIPE if relayed else None,
            text=relayed,
        )
        for k in range(args.processes)
    ]
    readers = [
        threading.Thread(target=_relay, args=(child.stdout, progress, args.quiet), daemon=True)
        for child in children
        if relayed
    ]
    for reader in readers:
        reader.start()
    with progress:
        code = _wait_for_children(children, worker_id)
        for reader in readers:
            reader.join(timeout=5)
    return code


def _relay(stream, progress: _Progress, quiet: bool) -> None:
    """Pass a child's JSON lines on to stdout (unless ``quiet``), counting its episodes on the bar."""
    for text in stream:
        try:
            line = json.loads(text)
        except ValueError:
            line = None
        if (
            isinstance(line, dict)
            and not line.get("replayed")
            and isinstance(line.get("return"), int | float)
        ):
            progress.episode(float(line["return"]))
        if not quiet:
            progress.write_text(text if text.endswith("\n") else text + "\n")


def _wait_for_children(children: list[subprocess.Popen], worker_id: str) -> int:
    """Wait for every child (Ctrl-C or SIGTERM stops them all); the first failure's exit status, or 0."""

    def stop(signum=None, frame=None) -> None:
        for child in children:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)

    previous = signal.signal(signal.SIGTERM, _stop_on_sigterm)
    try:
        while any(child.poll() is None for child in children):
            time.sleep(0.1)
    except (KeyboardInterrupt, SystemExit) as interrupt:
        stop()
        for child in children:
            try:
                child.wait(timeout=30)
            except subprocess.TimeoutExpired:
                child.kill()
        return 130 if isinstance(interrupt, KeyboardInterrupt) else 143
    finally:
        signal.signal(signal.SIGTERM, previous)
    codes = [child.returncode for child in children]
    failed = [(k, code) for k, code in enumerate(codes) if code != 0]
    for k, code in failed:
        print(f"mboa worker: process {k} ({worker_id}-{k}) exited with status {code}", file=sys.stderr)
    if not failed:
        return 0
    code = failed[0][1]
    return code if code > 0 else 128 - code  # killed by signal N: 128 + N, as a shell reports it

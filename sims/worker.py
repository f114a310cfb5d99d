"""The rollout-worker command: run a benchmark task, or any Gymnasium environment, against a study.

    mboa worker --task cartpole --study NAME (--http URL | --zenoh ENDPOINT) [--episodes N] [--create]
    mboa worker --gym CartPole-v1 --spec docs/specs/cartpole-v1.json --study NAME --zenoh tcp/HOST:7447

With ``--gym`` the study is created from ``--spec`` (its name replaced by ``--study``) when it does not
exist yet; when it does, the server's spec is used and a given ``--spec`` must be the same. Each episode
prints one JSON line (worker, trial, return, length). ``--processes K`` runs K such loops in parallel
processes, with worker ids ``{worker_id}-{k}`` and seeds ``seed + k``; the command fails when any of them
does, and Ctrl-C or SIGTERM stops them all (their running trials are failed, so their thetas are asked
again).

The worker never dies of an outage of the server: it waits for it (one line on stderr when it starts
waiting, saying what for, again every 10 s, and one when the server is back), and keeps every tell in its
spool (``--spool DIR``, default ``$XDG_STATE_HOME/mboa/spool/{study}`` or
``~/.local/state/mboa/spool/{study}``) until the server has acknowledged it; a worker started on a spool
sends what an earlier one left there first. The server's token comes from ``--token-file PATH`` (a file
holding the one token) or the ``MBOA_TOKEN`` environment variable; ``--zenoh-config FILE`` is a Zenoh JSON5
configuration (user and password, TLS) for ``--zenoh``.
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
import time
from pathlib import Path

from mboa.client.schema import StudySpec
from mboa.client.spool import Spool, default_directory
from mboa.client.study import ServiceError, ServiceUnavailableError, connect
from mboa.client.wire import is_study_name
from mboa.client.worker import Patience, run_worker
from mboa.sims import get_task, tasks


def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--task", choices=tasks(), help="one of the paper's benchmark tasks")
    source.add_argument("--gym", metavar="ENV_ID", help="a Gymnasium environment id, e.g. CartPole-v1")
    parser.add_argument("--spec", metavar="SPEC.json", help="the StudySpec for --gym (JSON file)")
    parser.add_argument("--study", required=True, help="the study's name")
    server = parser.add_mutually_exclusive_group(required=True)
    server.add_argument("--http", metavar="URL", help="the server over HTTP, e.g. http://127.0.0.1:8080")
    server.add_argument("--zenoh", metavar="ENDPOINT", help="the server over Zenoh, e.g. tcp/127.0.0.1:7447")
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


def _spec_from_file(path: str, name: str) -> StudySpec:
    data = json.loads(Path(path).read_text())
    return StudySpec.model_validate({**data, "name": name})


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


def main(args: argparse.Namespace) -> int:
    worker_id = args.worker_id or _default_worker_id()
    if args.gym and not args.spec:
        print("mboa worker: --gym needs --spec SPEC.json (the study's policy and model)", file=sys.stderr)
        return 2
    if args.processes < 1:
        print("mboa worker: --processes must be at least 1", file=sys.stderr)
        return 2
    if args.processes > 1:
        return _run_processes(args, worker_id)
    signal.signal(signal.SIGTERM, _stop_on_sigterm)
    if args.zenoh_config and not args.zenoh:
        print("mboa worker: --zenoh-config is for --zenoh", file=sys.stderr)
        return 2
    if not is_study_name(args.study):
        print(f"mboa worker: invalid study name {args.study!r}", file=sys.stderr)
        return 2
    address = args.http or args.zenoh
    try:
        if args.zenoh_config:
            _check_zenoh_config(args.zenoh_config)
        options = _connect_options(args)
        client = Patience(address, "open a session").call(lambda: connect(address, **options))
    except (ValueError, OSError) as error:
        print(f"mboa worker: {error}", file=sys.stderr)
        return 2
    with client:
        try:
            if args.gym:
                from mboa.client.gym import make_gym_env

                spec = _spec_from_file(args.spec, args.study)
                # The environment is checked against the spec (spaces, action bounds) before the study is
                # created: a mismatch (SpecMismatch, a ValueError) leaves nothing on the server.
                env = make_gym_env(args.gym, spec)
                study = Patience(address, f"create or load study {args.study}").call(
                    lambda: client.create_study(spec)
                )
            else:
                try:
                    study = Patience(address, f"load study {args.study}").call(
                        lambda: client.get_study(args.study)
                    )
                except ServiceError as error:
                    if error.status != 404 or not args.create:
                        raise
                    preset = get_task(args.task).preset(name=args.study)
                    study = Patience(address, f"create study {args.study}").call(
                        lambda: client.create_study(preset)
                    )
            spool = Spool(args.spool or default_directory(args.study))
        except (ServiceError, ValueError, OSError) as error:
            print(f"mboa worker: {error}", file=sys.stderr)
            return 2
        if not args.gym:
            env = get_task(args.task).make_env()

        def report(trial, ret, trajectory):
            if not args.quiet:
                line = {
                    "worker": worker_id,
                    "trial": trial.id,
                    "return": ret,
                    "length": len(trajectory.rewards),
                }
                _print_line(line)

        def replayed(trial, tell):
            if not args.quiet:
                line = {"worker": worker_id, "trial": trial.id, "return": tell.ret, "replayed": True}
                if tell.trajectory is not None:
                    line["length"] = len(tell.trajectory.rewards)
                _print_line(line)

        try:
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


def _print_line(line: dict) -> None:
    """One JSON line in one write: ``--processes`` children share the parent's stdout, and ``print``
    writes the text and its newline separately, so two children's lines could interleave. A pipe
    keeps a single write of at most PIPE_BUF (4096) bytes whole."""
    sys.stdout.write(json.dumps(line) + "\n")
    sys.stdout.flush()


def _child_command(args: argparse.Namespace, worker_id: str, k: int) -> list[str]:
    """The ``mboa worker`` command of the k-th of ``--processes`` workers."""
    command = [sys.executable, "-m", "mboa", "worker", "--study", args.study]
    command += ["--task", args.task] if args.task else ["--gym", args.gym]
    command += ["--http", args.http] if args.http else ["--zenoh", args.zenoh]
    if args.spec:
        command += ["--spec", args.spec]
    if args.episodes is not None:
        command += ["--episodes", str(args.episodes)]
    command += ["--worker-id", f"{worker_id}-{k}", "--seed", str(args.seed + k)]
    command += ["--lease-seconds", str(args.lease_seconds)]
    command += [flag for flag, on in (("--create", args.create), ("--quiet", args.quiet)) if on]
    for flag, value in (
        ("--spool", args.spool),
        ("--token-file", args.token_file),
        ("--zenoh-config", args.zenoh_config),
    ):
        if value:
            command += [flag, value]
    return command


def _run_processes(args: argparse.Namespace, worker_id: str) -> int:
    """K worker processes; the first failure's exit status, or 0 when every one succeeded."""
    children = [subprocess.Popen(_child_command(args, worker_id, k)) for k in range(args.processes)]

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

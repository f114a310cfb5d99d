"""The rollout-worker command: run one of the benchmark tasks against a study on a server."""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys

from client.http import Client, ServiceError
from client.worker import run_worker
from sims import get_task, tasks


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True, choices=tasks(), help="the benchmark task to run")
    parser.add_argument("--study", required=True, help="the study's name")
    parser.add_argument("--http", required=True, metavar="URL", help="the server, e.g. http://127.0.0.1:8080")
    parser.add_argument(
        "--episodes", type=int, default=None, help="stop after this many episodes of this worker"
    )
    parser.add_argument("--worker-id", default=None, help="default: hostname-pid")
    parser.add_argument("--seed", type=int, default=0, help="seed of this worker's episodes")
    parser.add_argument("--lease-seconds", type=float, default=60.0)
    parser.add_argument(
        "--create", action="store_true", help="create the study from the task's preset if missing"
    )
    parser.add_argument("--quiet", action="store_true", help="print nothing per episode")


def main(args: argparse.Namespace) -> int:
    task = get_task(args.task)
    worker_id = args.worker_id or f"{socket.gethostname()}-{os.getpid()}"
    with Client(args.http) as client:
        try:
            study = client.get_study(args.study)
        except ServiceError as error:
            if error.status != 404 or not args.create:
                print(f"mboa worker: {error}", file=sys.stderr)
                return 2
            study = client.create_study(task.preset(name=args.study))

        def report(trial, ret, trajectory):
            if not args.quiet:
                print(
                    json.dumps(
                        {
                            "worker": worker_id,
                            "trial": trial.id,
                            "return": ret,
                            "length": len(trajectory.rewards),
                        }
                    )
                )

        run_worker(
            study,
            task.make_env(),
            episodes=args.episodes,
            worker_id=worker_id,
            seed=args.seed,
            lease_seconds=args.lease_seconds,
            on_episode=report,
        )
    return 0

"""The crash test: the server is SIGKILLed at random moments while several ``mboa worker`` processes run a
study, and restarted on the same store (same HTTP port, same Zenoh endpoint) each time; on SQLite and on
PostgreSQL.

The moments come from a seeded generator: for each kill, a number of complete trials to wait for (spread
over the study) and a jitter after it, and a downtime before the restart. The workers (three over HTTP, one
over Zenoh, real processes) print one JSON line for every tell the server acknowledged. At the end:

- no worker died: each ran until the study was finished and exited with 0;
- every acknowledged tell is stored, once, with its return and its trajectory, and nothing else is: the
  complete trials are exactly the acknowledged tells (so their number is the number of episodes the workers
  completed, and no episode was lost);
- no trial is left running (no orphan of a lost ask reply, nothing past its lease), and no tell in a spool.
"""

from __future__ import annotations

import json
import random
import time
from pathlib import Path

import httpx
import pytest

from mboa.client import Client
from mboa.sims.cartpole import preset
from tests.conftest import free_port, free_zenoh_endpoint, start_server, stopped_at_exit
from tests.stores import KINDS, query, store_url
from tests.test_worker_outage import log_of, start_worker, stop, told

KILLS = 20
MAX_TRIALS = 60
LEASE = 3.0  # short: outages outlast some leases, so late tells and repeated thetas are part of the test
HTTP_WORKERS = 3
SEED = 10_2026


def complete_count(url: str) -> int | None:
    """The study's number of complete trials, or None when the server does not answer."""
    try:
        reply = httpx.get(f"{url}/v1/studies/crash", timeout=5)
        return reply.json()["n_complete"] if reply.status_code == 200 else None
    except httpx.HTTPError:
        return None


@pytest.mark.parametrize("kind", KINDS)
def test_every_acknowledged_tell_survives_random_kills_of_the_server(kind, tmp_path):
    rng = random.Random(SEED + KINDS.index(kind))
    thresholds = sorted(rng.randint(1, int(0.9 * MAX_TRIALS)) for _ in range(KILLS))
    http_port, endpoint = free_port(), free_zenoh_endpoint()
    started = time.monotonic()
    with store_url(kind, tmp_path) as storage, stopped_at_exit(start_server) as start:

        def restart():
            return start(tmp_path / "unused.db", tmp_path / "server.log", storage, endpoint, http_port)

        server = restart()
        with Client(server.url) as client:
            client.create_study(
                preset(name="crash", algorithm="boa", max_trials=MAX_TRIALS, acquisition={"budget": 60})
            )
        ids = [f"http-{k}" for k in range(HTTP_WORKERS)] + ["zenoh-0"]
        workers = {
            worker_id: start_worker(
                tmp_path,
                "crash",
                ["--zenoh", endpoint] if worker_id.startswith("zenoh") else ["--http", server.url],
                worker_id,
                tmp_path / f"spool-{worker_id}",
                lease=LEASE,
                task="cartpole",
                seed=k,
            )
            for k, worker_id in enumerate(ids)
        }
        kills, restarts = 0, 0.0
        try:
            for threshold in thresholds:
                deadline = time.monotonic() + 60
                while (complete_count(server.url) or 0) < threshold:
                    assert time.monotonic() < deadline, f"no progress to {threshold} complete trials"
                    dead = {w: p.poll() for w, p in workers.items() if p.poll() is not None}
                    assert not dead, f"workers ended: {dead}\n" + "\n".join(log_of(tmp_path, w) for w in dead)
                    time.sleep(0.02)
                time.sleep(rng.uniform(0.0, 0.3))
                server.kill()
                kills += 1
                time.sleep(rng.uniform(0.0, 0.6))
                restarting = time.monotonic()
                server = restart()
                restarts += time.monotonic() - restarting
            ending = time.monotonic()
            codes = {worker_id: process.wait(timeout=120) for worker_id, process in workers.items()}
            ending = time.monotonic() - ending
        finally:
            for process in workers.values():
                stop(process)
        elapsed = time.monotonic() - started

        logs = {worker_id: log_of(tmp_path, worker_id) for worker_id in ids}
        assert codes == dict.fromkeys(ids, 0), "a worker died:\n" + "\n".join(logs.values())
        assert not [w for w, log in logs.items() if "Traceback" in log], "\n".join(logs.values())

        lines = [line for worker_id in ids for line in told(tmp_path, worker_id)]
        acknowledged = {line["trial"]: line["return"] for line in lines}
        assert len(acknowledged) == len(lines), "a tell was acknowledged twice"
        with Client(server.url) as client:
            trials = client.get_study("crash").trials()
        complete = {t.id: t.return_ for t in trials if t.state == "complete"}
        lost = {k: v for k, v in acknowledged.items() if complete.get(k) != v}
        assert not lost, f"acknowledged tells lost or changed: {lost}"
        assert complete == acknowledged, "complete trials that no worker completed"
        rows = dict(
            query(
                storage,
                "SELECT trial_id, COUNT(*) FROM trajectories WHERE study=? GROUP BY trial_id",
                ("crash",),
            )
        )
        assert rows == dict.fromkeys(complete, 1), "a trajectory stored twice, or without its tell"
        left = [p.name for worker_id in ids for p in (tmp_path / f"spool-{worker_id}").rglob("*.tell")]
        assert left == [], f"tells left in the workers' spools: {left}"
        running = [(t.id, t.worker_id, t.lease_deadline) for t in trials if t.state == "running"]
        assert running == [], f"trials left running: {running}"
        assert kills >= 20

        summary = {
            "store": kind,
            "kills": kills,
            "acknowledged_tells": len(acknowledged),
            "complete_trials": len(complete),
            "lost_episodes": len(lost),
            "failed_trials": sum(t.state == "failed" for t in trials),  # leases that ran out in an outage
            "abandoned_trials": sum(t.state == "abandoned" for t in trials),
            "tells_by_worker": {worker_id: len(told(tmp_path, worker_id)) for worker_id in ids},
            "waits": sum(log.count("waiting for the MBOA server") for log in logs.values()),
            "seconds": round(elapsed, 1),
            "restart_seconds": round(restarts, 1),  # from the kill's downtime to /healthz answering
            "after_the_kills_seconds": round(ending, 1),
        }
        print(json.dumps(summary))
        with open(Path(tmp_path) / "summary.json", "w") as file:
            json.dump(summary, file)

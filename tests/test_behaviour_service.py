"""The behaviour-based kernel (gp.kernel behaviour, se*behaviour, se_ard*behaviour) through the service: a real
``mboa serve`` over HTTP on loopback, on a real SQLite file. A study with such a kernel asks what an in-process
optimizer fed the same episodes asks, also after a restart on the same store; the specs it refuses and the
tells without trajectory it refuses are 422 and change nothing."""

from __future__ import annotations

import json
import sqlite3

import httpx
import numpy as np
import pytest

from mboa.client.http import Client
from mboa.client.policies import Policy
from mboa.client.wire import encode_tell
from mboa.client.worker import run_episode
from mboa.service.optimizer import Optimizer
from mboa.sims import cartpole, mountain_car
from tests.conftest import episode, small_spec, trajectory_rows

EPISODES = 6
SAME = (
    1e-12  # the restarted server, the live one and the in-process optimizer agree to this (bitwise, in fact)
)
NO_TRAJECTORY = "trajectory: a study with a behaviour kernel needs the trajectory of every episode"


def behaviour_spec(task: str, algorithm: str, kernel: str):
    """A small study of ``task`` with the gp ``kernel``: DIRECT budget 60, few model rollouts (MBOA), one
    random initial theta (BOA's default is 10), so that the GP asks from the second episode on."""
    module = {"cartpole": cartpole, "mountain_car": mountain_car}[task]
    overrides = {}
    if algorithm == "mboa":
        model = module.preset().model.model_dump(mode="json")
        overrides["model"] = {**model, "rollouts": 3}
    return module.preset(
        name="behaviour",
        algorithm=algorithm,
        seed=0,
        gp={"kernel": kernel},
        acquisition={"budget": 60},
        initial_design={"n_random": 1},
        **overrides,
    )


def environment(task: str):
    return {"cartpole": cartpole.CartPoleEnv, "mountain_car": mountain_car.MountainCarEnv}[task]()


def stored_infos(db_path, study: str) -> dict[int, dict]:
    """Every trial's info as the server stored it (the ask's hyperparameters are there, not in the reply)."""
    with sqlite3.connect(db_path) as db:
        rows = db.execute("SELECT id, info_json FROM trials WHERE study=?", (study,)).fetchall()
    return {trial_id: json.loads(info) for trial_id, info in rows}


def assert_behaviour_hyperparameters(stored: dict, expected: dict, kernel: str) -> None:
    """The ask's stored hyperparameters have the behaviour kernel's alpha and D0, as the optimizer's."""
    assert {"behaviour_scale", "divergence_unit"} <= stored.keys(), stored
    assert stored["behaviour_scale"] > 0 and stored["divergence_unit"] > 0, stored
    assert len(stored["length_scales"]) == (0 if kernel == "behaviour" else 1), stored
    assert stored.keys() == expected.keys()
    for name, value in expected.items():
        assert stored[name] == pytest.approx(value, rel=1e-9, abs=0), name


def assert_same_theta(served, expected) -> None:
    assert served.id == expected.key
    difference = np.abs(np.subtract(served.theta, expected.theta)).max()
    assert difference <= SAME, (
        f"trial {served.id}: the server asked {served.theta}, in-process {expected.theta}"
    )


@pytest.mark.parametrize(
    ("task", "algorithm", "kernel"),
    [("cartpole", "boa", "behaviour"), ("mountain_car", "mboa", "se*behaviour")],
    ids=["boa-behaviour-cartpole", "mboa-se*behaviour-mountain_car"],
)
def test_a_behaviour_kernel_study_asks_the_same_theta_after_a_restart(
    server_factory, task, algorithm, kernel
):
    """Six episodes with the real simulator, each asked of the server and of an in-process optimizer fed the
    same episodes (the same thetas every time); then the server is stopped before the next ask and started
    again on the same SQLite file: its ask is the in-process optimizer's, with the behaviour kernel's
    hyperparameters (behaviour_scale, divergence_unit) in the trial's stored info."""
    spec = behaviour_spec(task, algorithm, kernel)
    reference = Optimizer(spec)
    first = server_factory()
    with Client(first.url) as client:
        study = client.create_study(spec)
        assert study.spec.gp.kernel == kernel and study.spec.needs_trajectories
        for k in range(EPISODES):
            trial = study.ask()
            expected = reference.ask()
            assert_same_theta(trial, expected)
            assert trial.source == ("initial" if k == 0 else "acquisition")
            rng = np.random.default_rng(k)
            ret, trajectory = run_episode(
                environment(task), Policy(spec.policy), np.asarray(trial.theta), rng, spec.episode_steps
            )
            assert study.tell(trial, ret, trajectory).state == "complete"
            reference.tell(expected.key, ret, trajectory)
        before = study.trials()
    assert trajectory_rows(first.db_path, "behaviour") == EPISODES
    infos = stored_infos(first.db_path, "behaviour")
    for k in range(1, EPISODES):  # every acquisition ask stored the behaviour kernel's hyperparameters
        assert {"behaviour_scale", "divergence_unit"} <= infos[k]["hyperparameters"].keys(), infos[k]
    # Stopped before the next ask: the restarted server has to rebuild the study from the store alone.
    first.stop()
    second = server_factory()
    assert second.db_path == first.db_path
    with Client(second.url) as client:
        study = client.get_study("behaviour")
        assert study.spec == spec
        assert study.trials() == before, "the restarted server does not report the same trials"
        asked = study.ask()
    expected = reference.ask()
    assert_same_theta(asked, expected)
    assert asked.source == "acquisition" and expected.info.source == "acquisition"
    assert asked.predicted_mean == pytest.approx(expected.info.predicted_mean, rel=1e-9)
    assert asked.predicted_sd == pytest.approx(expected.info.predicted_sd, rel=1e-9)
    assert all(np.abs(np.subtract(asked.theta, t.theta)).max() > 1e-9 for t in before)
    stored = stored_infos(second.db_path, "behaviour")[asked.id]["hyperparameters"]
    assert_behaviour_hyperparameters(stored, expected.info.hyperparameters, kernel)


def test_a_bad_behaviour_spec_is_422_and_creates_no_study(server):
    """A behaviour kernel with a deterministic policy (noise_std 0), behaviour_scale with the se kernel, a
    fixed fit of the behaviour kernel without behaviour_scale and a length scale for the behaviour kernel
    alone: each is 422 naming what is wrong, and no study exists afterwards (over HTTP and in the store)."""
    good = small_spec(name="refused", algorithm="boa", gp={"kernel": "behaviour"}).model_dump(mode="json")

    def with_changes(policy: dict | None = None, gp: dict | None = None) -> dict:
        return {**good, "policy": {**good["policy"], **(policy or {})}, "gp": gp or good["gp"]}

    fixed = {"fit": "fixed", "signal_variance": 1.0, "noise_variance": 0.1}
    refused = {
        "noise_std": [
            with_changes(policy={"noise_std": 0.0}, gp={"kernel": kernel})
            for kernel in ("behaviour", "se*behaviour", "se_ard*behaviour")
        ],
        "behaviour_scale": [
            with_changes(gp={"kernel": "se", "behaviour_scale": 1.0}),
            with_changes(gp={"kernel": "se", **fixed, "length_scale": 0.5, "behaviour_scale": 1.0}),
            with_changes(gp={"kernel": "behaviour", **fixed}),
            with_changes(gp={"kernel": "se*behaviour", **fixed, "length_scale": 0.5}),
        ],
        "length_scale": [
            with_changes(gp={"kernel": "behaviour", **fixed, "behaviour_scale": 1.0, "length_scale": 0.5})
        ],
    }
    for named, bodies in refused.items():
        for body in bodies:
            reply = httpx.post(f"{server.url}/v1/studies", json=body)
            assert reply.status_code == 422, (body["gp"], body["policy"]["noise_std"], reply.text)
            assert reply.json()["code"] == "invalid"
            messages = " ".join(problem["msg"] for problem in reply.json()["detail"])
            assert named in messages, (named, reply.json())
    assert httpx.get(f"{server.url}/v1/studies").json() == []
    assert httpx.get(f"{server.url}/healthz").json()["studies"] == 0
    assert httpx.get(f"{server.url}/v1/studies/refused").status_code == 404
    with sqlite3.connect(server.db_path) as db:
        assert db.execute("SELECT COUNT(*) FROM studies").fetchone()[0] == 0
    # A fixed fit of the behaviour kernel with its behaviour_scale (and no length scale) is accepted.
    accepted = with_changes(gp={"kernel": "behaviour", **fixed, "behaviour_scale": 2.0})
    reply = httpx.post(f"{server.url}/v1/studies", json=accepted)
    assert reply.status_code == 201, reply.text
    assert reply.json()["spec"]["gp"]["behaviour_scale"] == 2.0
    assert [s["name"] for s in httpx.get(f"{server.url}/v1/studies").json()] == ["refused"]


def test_a_tell_without_trajectory_to_a_boa_behaviour_study_is_422_and_the_trial_keeps_running(server):
    """BOA keeps only returns with the se kernel, but a behaviour kernel needs every trajectory: a tell
    without one (JSON or binary) is 422 with the message saying so, the trial stays running with nothing
    stored, and the tell with its trajectory then completes it. A BOA study with the se kernel still takes a
    tell without trajectory."""
    spec = small_spec(name="pole", algorithm="boa", gp={"kernel": "behaviour"})
    with Client(server.url) as client:
        study = client.create_study(spec)
        trial = study.ask(lease_seconds=600)
        ret, trajectory = episode(spec, trial.theta)
        tell = f"{server.url}/v1/studies/pole/trials/{trial.id}/tell"
        refusals = [
            httpx.post(tell, json={"return": ret, "secret": trial.secret}),
            httpx.post(
                tell,
                content=encode_tell(ret, None, trial.secret),
                headers={"content-type": "application/octet-stream"},
            ),
        ]
        for reply in refusals:
            assert reply.status_code == 422, reply.text
            assert reply.json() == {"detail": NO_TRAJECTORY, "code": "invalid"}
        assert study.trial(trial).state == "running"
        assert study.summary().n_complete == 0
        assert trajectory_rows(server.db_path, "pole") == 0
        told = study.tell(trial, ret, trajectory)
        assert told.state == "complete" and told.return_ == pytest.approx(ret)
        assert told.length == len(trajectory.rewards)
        assert trajectory_rows(server.db_path, "pole") == 1
        # The refusal is the behaviour kernel's: the same BOA study with the se kernel takes a bare return.
        se = client.create_study(small_spec(name="pole-se", algorithm="boa"))
        bare = se.ask()
        bare_return, _ = episode(se.spec, bare.theta)
        assert se.tell(bare, bare_return).state == "complete"
        assert trajectory_rows(server.db_path, "pole-se") == 0

"""What the service tells a user about the learned model, and the tells it refuses, on a real server over
HTTP and Zenoh: a trial's m(theta) and GP prediction at ask time, the study's diagnostics (held-out one-step
errors of eq. 18, the correlation of m with the returns, beta), and a return that is not its rewards' sum."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from mboa.client.http import Client
from mboa.client.schema import ModelDiagnostics
from mboa.client.study import ServiceError
from mboa.client.zenoh_client import ZenohClient
from mboa.service.optimizer.diagnostics import model_diagnostics
from mboa.service.optimizer.models import EpisodeData
from tests.conftest import episode, small_spec, trajectory_rows


def test_trials_and_diagnostics_show_the_model_and_both_transports_agree(zenoh_server):
    spec = small_spec(initial_design={"n_random": 2})
    with Client(zenoh_server.url) as client:
        study = client.create_study(spec)
        for k in range(5):
            trial = study.ask(worker_id="w")
            study.tell(trial, *episode(spec, trial.theta, seed=k))
        trials = study.trials()
        reported = study.diagnostics()
        trajectories = [study.trajectory(t) for t in trials]
    acquired = [t for t in trials if t.source == "acquisition"]
    assert len(acquired) == 3 and all(t.model_mean is not None and t.predicted_sd > 0 for t in acquired)
    assert all(t.model_mean is None and t.predicted_mean is None for t in trials if t.source == "initial")
    # The same computation on what the API gives anyone: the stored trajectories and the trials' m(theta).
    episodes = [EpisodeData(*tr.arrays(), tr.terminated) for tr in trajectories]
    order = np.argsort([t.completed_at for t in trials], kind="stable")
    expected = model_diagnostics(
        spec,
        [episodes[i] for i in order],
        [(trials[i].model_mean, trials[i].return_) for i in order],
        [t.beta for t in trials],
        [np.array(trials[i].theta) for i in order],
        reported.gp_at_bounds,  # the last acquisition ask's fit, which the server alone records
    )
    assert reported == expected
    assert all(name.endswith(("_low", "_high")) for name in reported.gp_at_bounds)
    assert reported.n_episodes == 5 and len(reported.state_rmse) == 4
    assert reported.held_out_return_correlation is not None and reported.n_held_out_returns == 5
    assert reported.model_return_correlation is not None and reported.beta_recent == [
        t.beta for t in acquired
    ]
    with ZenohClient(zenoh_server.zenoh_endpoint) as client:
        assert client.get_study(spec.name).diagnostics() == reported
    raw = httpx.get(f"{zenoh_server.url}/v1/studies/{spec.name}/diagnostics").json()
    assert ModelDiagnostics.model_validate(raw) == reported


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_a_return_that_is_not_the_sum_of_its_rewards_is_refused_and_nothing_is_stored(
    zenoh_server, transport
):
    spec = small_spec(name=f"sum-{transport}")
    with Client(zenoh_server.url) as http:
        http.create_study(spec)
    client = Client(zenoh_server.url) if transport == "http" else ZenohClient(zenoh_server.zenoh_endpoint)
    with client:
        study = client.get_study(spec.name)
        trial = study.ask(worker_id="w")
        value, trajectory = episode(spec, trial.theta, seed=1)
        with pytest.raises(ServiceError) as refused:
            study.tell(trial, 2 * value + 50.0, trajectory)
        assert refused.value.status == 422 and "does not match the sum" in str(refused.value)
        assert study.trial(trial).state == "running"
        assert trajectory_rows(zenoh_server.db_path, spec.name) == 0
        assert study.tell(trial, value, trajectory).state == "complete"

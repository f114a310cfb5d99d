"""The optimizer limits BLAS to one thread while it computes an ask, in any caller's process, and gives the
caller's setting back after (service/optimizer/blas.py). Checked in a fresh interpreter whose BLAS was set
to three threads (OpenBLAS would otherwise take one per core), as a program of a user's might set it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from tests.conftest import ROOT

PROGRAM = """
import json
import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_info, threadpool_limits
threadpool_limits(3)
import mboa.service.optimizer.mboa as mboa_module
from mboa.service.optimizer import Optimizer
from mboa.sims.cartpole import preset

def blas_threads():
    return sorted({pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"})

seen = {"before": blas_threads(), "fit": [], "rollouts": []}
fit_gp = mboa_module.fit_gp
def recording_fit_gp(*args, **kwargs):
    seen["fit"].append(blas_threads())
    return fit_gp(*args, **kwargs)
mboa_module.fit_gp = recording_fit_gp
model_mean = mboa_module.model_mean
def recording_model_mean(*args, **kwargs):
    seen["rollouts"].append(blas_threads())
    return model_mean(*args, **kwargs)
mboa_module.model_mean = recording_model_mean

for algorithm in ("boa", "mboa"):
    spec = preset(name=algorithm, algorithm=algorithm, acquisition={"budget": 30}, initial_design={"n_random": 1})
    optimizer = Optimizer(spec)
    rng = np.random.default_rng(0)
    for k in range(3):
        suggestion = optimizer.ask()
        states = rng.normal(size=(6, 4)) * 0.05
        trajectory = {"states": states, "actions": rng.normal(size=(5, 1)), "rewards": np.ones(5)}
        from mboa.service.optimizer.models import EpisodeData
        optimizer.tell(suggestion.key, 5.0 + k, EpisodeData(states, trajectory["actions"], np.ones(5) + k / 5, False))
    optimizer.data_version()
seen["after"] = blas_threads()
print(json.dumps(seen))
"""


def test_an_ask_runs_blas_single_threaded_and_gives_the_callers_threads_back() -> None:
    environment = {
        name: value
        for name, value in os.environ.items()
        if name not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    }
    done = subprocess.run(
        [sys.executable, "-c", PROGRAM],
        cwd=ROOT,
        env=environment,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert seen["before"] == [3] and seen["after"] == [3], seen
    assert seen["fit"] and all(threads == [1] for threads in seen["fit"]), seen["fit"]
    assert seen["rollouts"] and all(threads == [1] for threads in seen["rollouts"]), seen["rollouts"]

"""Finished studies leave memory (Studies.trim_memory): a retired study answers every read, replayed tell,
repeated ask and late tell exactly as before, from the store, and holds almost nothing in between (its
complete trials were never in memory: service/trial_table.py; its optimizer and request ids go). Real
SQLite files, the real optimizer (cart-pole preset, small budgets)."""

from __future__ import annotations

import gc
import tracemalloc

import numpy as np
import pytest

from mboa.service.store import open_store
from mboa.service.studies import Conflict, Studies, StudyFinished, trial_view
from mboa.sims.cartpole import preset
from tests.conftest import secret_of
from tests.test_studies import FakeClock, episode, small_spec


def finish(studies: Studies, name: str, n: int, request_prefix: str = "req") -> list:
    trials = []
    for k in range(n):
        trial = studies.ask(name, worker_id=f"w{k}", request_id=f"{request_prefix}-{name}-{k:06d}")
        studies.tell(name, trial.id, *episode(trial.theta, seed=k), secret=secret_of(trial))
        trials.append(trial)
    return trials


def view(trial) -> dict:
    return trial_view(trial).model_dump()


def views(studies: Studies, name: str) -> list:
    return [view(t) for t in studies.trials(name)]


@pytest.fixture
def opened(tmp_path):
    made: list[Studies] = []

    def make(**options) -> Studies:
        made.append(Studies(open_store(f"sqlite:///{tmp_path / 'r.db'}"), **options))
        return made[-1]

    yield make
    for studies in made:
        studies.close()


def test_a_finished_study_is_retired_and_answers_as_before(opened):
    studies = opened(prefetch=False)
    studies.create(small_spec(max_trials=4))
    studies.create(small_spec("open"))
    trials = finish(studies, "p", 4)
    finish(studies, "open", 2)
    before = (studies.summary("p"), views(studies, "p"), view(studies.best("p")), view(studies.trial("p", 2)))
    assert studies.trim_memory() == ["p"]  # the open study stays as it is
    state = studies.get("p")
    assert state.retired and state.optimizer is None and state._requests is None
    assert state.table.open_trials() == []  # no trial of it in memory
    assert studies.get("open").optimizer is not None
    assert studies.summary("p") == before[0]  # from the counts kept, nothing read back
    assert state._requests is None
    assert (views(studies, "p"), view(studies.best("p")), view(studies.trial("p", 2))) == before[1:]
    last = trials[-1]
    record = studies.trial("p", last.id)
    again, replayed = studies.tell("p", last.id, *episode(last.theta, seed=3), secret=secret_of(last))
    assert replayed and view(again) == view(record)
    with pytest.raises(Conflict, match="different return"):
        studies.tell("p", last.id, 12345.0, episode(last.theta, seed=3)[1], secret=secret_of(last))
    assert studies.ask("p", request_id=f"req-p-{2:06d}").id == trials[2].id  # a repeated ask: its trial
    with pytest.raises(StudyFinished):
        studies.ask("p", request_id="a-new-request-000001")
    assert studies.trim_memory(read_back_seconds=0.0) == ["p"] and state._requests is None  # dropped again
    assert studies.summary("p") == before[0]


def test_a_late_tell_to_a_retired_study_is_stored_and_counted(opened):
    clock = FakeClock()
    studies = opened(prefetch=False, clock=clock)
    studies.create(small_spec(max_trials=3))
    lost = studies.ask("p", worker_id="slow", lease_seconds=5.0)
    clock.advance(10.0)
    studies.expire_leases()  # failed; its theta is the next ask's
    finish(studies, "p", 3)
    assert studies.trim_memory() == ["p"]
    ret, trajectory = episode(lost.theta, seed=99)
    completed, replayed = studies.tell("p", lost.id, ret, trajectory, secret=secret_of(lost))
    assert not replayed and completed.state == "complete" and completed.value == ret
    assert studies.trim_memory(read_back_seconds=0.0) == []  # the tell read nothing back to drop
    summary = studies.summary("p")
    assert (summary.n_trials, summary.n_complete, summary.n_running) == (4, 4, 0)
    assert studies.trial("p", lost.id).value == ret


def test_a_restarted_server_loads_finished_studies_retired(opened, tmp_path):
    first = opened(prefetch=False)
    first.create(small_spec(max_trials=3))
    first.create(small_spec("open"))
    finish(first, "p", 3)
    finish(first, "open", 2)
    expected = (first.summary("p"), views(first, "p"))
    first.close()
    second = opened(prefetch=False)
    assert second.get("p").retired and second.get("p").optimizer is None
    assert (second.summary("p"), views(second, "p")) == expected
    opened_again = second.get("open")
    assert not opened_again.retired and opened_again.optimizer.n_complete == 2


def test_retiring_frees_what_finished_studies_held(opened):
    """Ten finished BOA studies of 80 trials: retired, each holds about what its spec and best trial take
    (under 16 kB), whatever its number of trials, and under half of what it held while it was open (its
    optimizer, request ids and the rest of an open study's bookkeeping)."""
    studies = opened(prefetch=False)
    spec = preset(name="b", algorithm="boa", model=None, initial_design={"n_random": 80}, max_trials=80)
    studies.create(spec.model_copy(update={"name": "warm"}))  # the first study's one-off allocations
    finish(studies, "warm", 80)
    studies.trim_memory()
    gc.collect()
    tracemalloc.start()
    try:
        start = tracemalloc.get_traced_memory()[0]
        for k in range(10):
            studies.create(spec.model_copy(update={"name": f"b{k}"}))
            finish(studies, f"b{k}", 80)
        gc.collect()
        held = tracemalloc.get_traced_memory()[0] - start
        assert len(studies.trim_memory()) == 10
        gc.collect()
        left = tracemalloc.get_traced_memory()[0] - start
    finally:
        tracemalloc.stop()
    assert held > 10 * 80 * 100, f"the studies held only {held} bytes: the measure is wrong"
    assert left < 10 * 16_000 and left < held / 2, f"retired studies still hold {left} of {held} bytes"
    assert np.isfinite(studies.summary("b3").best_return)

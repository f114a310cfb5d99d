"""Schemathesis against a live ``mboa serve``: every operation of its /openapi.json, with bodies, paths and
queries that fit the schema (positive) and that do not (negative), on random names and on studies and trials
that exist (running trials, whose secret some of the cases carry). No reply may be a 5xx, and every error
reply must be JSON ``{"detail": ..., "code": ...}``.

Deterministic (hypothesis derandomized, no example database) and bounded: ``EXAMPLES`` cases per operation,
mode and target, a few hundred in all, well under two minutes. The test knows nothing of the routes but what
the schema says, so it keeps up with new routes and new request fields.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from contextlib import suppress

import httpx
import requests
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from mboa.client.schema import InitialDesign
from mboa.sims.cartpole import preset

EXAMPLES = 12  # per operation, generation mode and target (random names, or studies that exist)
CASE_SETTINGS = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=list(HealthCheck),
)


def make_studies(url: str) -> list[dict]:
    """Two cheap studies (inside their initial design: every ask is a random theta) with running trials.
    Returns path parameters that exist: {"name", "trial_id", "secret"} (the secret None when the server
    gives none)."""
    targets = []
    with httpx.Client(base_url=url, timeout=60) as http:
        for spec in (
            preset(name="fuzz-mboa", initial_design=InitialDesign(n_random=1000)),
            preset(name="fuzz-boa", algorithm="boa", model=None, initial_design=InitialDesign(n_random=1000)),
        ):
            created = http.post("/v1/studies", json=spec.model_dump(mode="json", by_alias=True))
            assert created.status_code == 201, created.text
            for k in range(6):
                reply = http.post(
                    f"/v1/studies/{spec.name}/ask", json={"worker_id": f"fuzz-{k}", "lease_seconds": 3600}
                )
                assert reply.status_code == 200, reply.text
                trial = reply.json()
                targets.append({"name": spec.name, "trial_id": trial["id"], "secret": trial.get("secret")})
    return targets


def error_body_problem(response) -> str | None:
    """What is wrong with an error reply's body, or None when it is JSON {detail, code}."""
    try:
        body = response.json()
    except ValueError:
        return f"not JSON (Content-Type {response.headers.get('content-type')!r})"
    if not isinstance(body, dict) or "detail" not in body or not isinstance(body.get("code"), str):
        return f"not {{detail, code}}: {json.dumps(body)[:200]}"
    return None


def test_schemathesis_finds_no_server_error_and_every_error_is_json(server_factory):
    server = server_factory()
    # This configuration, not one discovered on disk; the reproductions show secrets unfiltered.
    config = schemathesis.Config.from_dict({"output": {"sanitization": {"enabled": False}}})
    schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json", config=config)
    operations = [result.ok() for result in schema.get_all_operations()]
    # Deleting a study last: the cases of every other operation run on the studies and trials that exist.
    operations.sort(key=lambda operation: operation.method.upper() == "DELETE")
    assert len(operations) >= 10, [op.label for op in operations]
    targets = make_studies(server.url)
    session = requests.Session()
    statuses: Counter = Counter()
    problems: list[str] = []
    started = time.monotonic()

    def check(case, target: dict | None, with_secret: bool) -> None:
        if target is not None and with_secret and target["secret"] and isinstance(case.body, dict):
            case.body["secret"] = target["secret"]  # a case on a trial it may complete or fail
        response = case.call(base_url=server.url, session=session, timeout=60)
        statuses[response.status_code] += 1
        problem = None
        if response.status_code >= 500:
            problem = f"{response.status_code}: {response.text[:300]}"
        elif response.status_code >= 400:
            problem = error_body_problem(response)
        if problem is not None:
            problems.append(
                f"{case.operation.label}: {problem}\n    {case.as_curl_command(base_url=server.url)}"
            )

    for operation in operations:
        names = [parameter.name for parameter in operation.path_parameters]
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            strategies = [st.tuples(operation.as_strategy(mode), st.none(), st.just(False))]
            if "name" in names:  # the same operation on studies and trials that exist
                strategies.append(
                    st.sampled_from(targets).flatmap(
                        lambda target, op=operation, mode=mode, names=names: st.tuples(
                            op.as_strategy(mode, path_parameters={k: target[k] for k in names}),
                            st.just(target),
                            st.booleans(),
                        )
                    )
                )
            for strategy in strategies:

                @CASE_SETTINGS
                @given(strategy)
                def run(generated):
                    check(*generated)

                # Unsatisfiable: e.g. no negative case exists for an operation without parameters.
                with suppress(Unsatisfiable):
                    run()

    elapsed = time.monotonic() - started
    cases = sum(statuses.values())
    log = server.log_path.read_text()[-3000:] if problems else ""
    assert not problems, f"{len(problems)} of {cases} cases failed:\n" + "\n".join(problems[:20]) + "\n" + log
    assert cases >= 300, f"only {cases} cases ran: {dict(statuses)}"
    classes: Counter = Counter()
    for status, n in statuses.items():
        classes[status // 100 * 100] += n
    assert classes[400] > 0 and classes[200] > 0, dict(statuses)
    assert server.process.poll() is None, "the server ended during the run"
    assert httpx.get(f"{server.url}/healthz", timeout=10).status_code == 200
    print(f"{cases} cases in {elapsed:.1f} s: {dict(sorted(statuses.items()))}")

"""The dashboard: an index of the studies and a live page per study, served by the server itself.

Routes (added to the application by :func:`add_dashboard`):

- ``GET /`` redirects to ``/dashboard``.
- ``GET /dashboard`` is the index of studies, ``GET /dashboard/{name}`` one study's page: the return per
  trial with the best so far, beta (eq. 16) over trials, the ask time per trial, for an MBOA study m(theta)
  of eq. 11 at ask time against the realized return, and a table of the trials. The pages hold no data
  and need no token (like /docs); their scripts fetch everything from the JSON API with the token the user
  pastes into the page's form on a 401 (kept in the tab's sessionStorage).
- ``GET /dashboard/assets/dashboard.js`` and ``/dashboard/assets/dashboard.css``: the pages' only script and
  style, hand-written files of this package (service/dashboard/): nothing is loaded from elsewhere.
- ``GET /v1/studies/{name}/columns?after=ID&also=ID,ID``: the trials with an id above ``after`` (at most
  ``limit``) and the trials listed in ``also``, as one array per field (:class:`TrialColumns`), authorized
  like every other read route (the ``read`` action on the study). The page asks for what is new each
  second: ``after`` its highest id, ``also`` the trials it still shows as running or failed (a failed
  trial's late tell still completes it), so a study of thousands of trials costs a few bytes a poll.

The pages are sent with a Content-Security-Policy that allows scripts, styles and fetches from this server
only, and no inline script or style; the script writes every server value with ``textContent`` (study names
and worker ids are user input), never as HTML.
"""

from __future__ import annotations

import bisect
import json
from pathlib import Path

from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.params import Depends
from fastapi.responses import RedirectResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from mboa.service.studies import Studies

STATIC = Path(__file__).resolve().parent / "dashboard"
PAGES = {"index": "index.html", "study": "study.html"}
ASSETS = {"dashboard.js": "text/javascript; charset=utf-8", "dashboard.css": "text/css; charset=utf-8"}

# The pages' policy: their own script and style only (no inline ones), fetches to this server only, not
# framed, no form posted anywhere (the token form is handled by the script).
CONTENT_SECURITY_POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
SECURITY_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}

# The most trials one reply of the columns route holds beyond ``after`` (the page asks again for the rest),
# and the most ids ``also`` may list.
MAX_COLUMNS_LIMIT = 10_000
MAX_ALSO_IDS = 500
ALSO_PATTERN = r"^[0-9]{1,12}(,[0-9]{1,12})*$"


class TrialColumns(BaseModel):
    """Trials as columns: the ``i``-th trial of the reply is ``id[i]``, ``state[i]``, ``return[i]``, ...,
    in increasing id order: the trials listed in ``also`` first (those that exist), then those after
    ``after``."""

    model_config = ConfigDict(populate_by_name=True)

    study: str = Field(description="the study's name")
    created_at: float = Field(
        description="when the study was created: a page that sees it change (the study was deleted and "
        "created again under the same name) starts over"
    )
    algorithm: str = Field(description="mboa or boa")
    n_trials: int = Field(description="the study's trials, all states")
    last_id: int = Field(
        description="the highest id of this reply's trials after `after`, or `after` itself if none: the "
        "next request's `after`"
    )
    more: bool = Field(description="more trials follow last_id than `limit` let into this reply: ask again")
    id: list[int] = Field(description="the trials' ids")
    state: list[str] = Field(description="running, complete, failed or abandoned")
    return_: list[float | None] = Field(alias="return", description="the told return (null until complete)")
    length: list[int | None] = Field(description="the episode's steps (null without a trajectory)")
    beta: list[float | None] = Field(description="beta of eq. 16 at ask time (null for BOA or no fit)")
    model_mean: list[float | None] = Field(
        description="m(theta) of eq. 11 at ask time: the model's predicted return (MBOA acquisitions only)"
    )
    ask_seconds: list[float | None] = Field(description="the optimizer's compute time of the trial's theta")
    worker_id: list[str | None] = Field(description="who ran (or runs) the trial")


def columns_of(studies: Studies, name: str, after: int, also: list[int], limit: int) -> TrialColumns:
    """The reply of the columns route for study ``name``."""
    summary = studies.summary(name)
    trials = studies.trials(name)  # in id order
    ids = [t.id for t in trials]
    start = bisect.bisect_right(ids, after)
    new = trials[start : start + limit]
    wanted = sorted({i for i in also if i <= after})
    listed = []
    for trial_id in wanted:
        at = bisect.bisect_left(ids, trial_id)
        if at < len(ids) and ids[at] == trial_id:
            listed.append(trials[at])
    rows = listed + new
    infos = [json.loads(t.info_json) for t in rows]
    return TrialColumns(
        study=name,
        created_at=summary.created_at,
        algorithm=summary.algorithm,
        n_trials=len(trials),
        last_id=new[-1].id if new else after,
        more=start + limit < len(trials),
        id=[t.id for t in rows],
        state=[t.state for t in rows],
        return_=[t.value for t in rows],
        length=[t.length for t in rows],
        beta=[info.get("beta") for info in infos],
        model_mean=[info.get("model_mean") for info in infos],
        ask_seconds=[info.get("seconds") for info in infos],
        worker_id=[t.worker_id for t in rows],
    )


def _file(name: str) -> bytes:
    return (STATIC / name).read_bytes()


def add_dashboard(app: FastAPI, studies: Studies, reads: Depends) -> None:
    """Add the dashboard's routes (this module's docstring) to ``app``, which serves ``studies``; ``reads``
    is the dependency of the application's read routes (the bearer token's ``read`` action on the study in
    the path), which the columns route uses as they do."""
    # Imported here, not at the top: service/http.py imports this module, and these are its own.
    from mboa.service.http import StudyName, errors

    pages = {page: _file(file) for page, file in PAGES.items()}  # read once: a missing file fails here
    assets = {asset: _file(asset) for asset in ASSETS}

    def page(kind: str) -> Response:
        return Response(pages[kind], media_type="text/html; charset=utf-8", headers=SECURITY_HEADERS)

    @app.get("/", include_in_schema=False)
    async def root(request: Request):
        return RedirectResponse(
            request.scope.get("root_path", "").rstrip("/") + "/dashboard", status_code=307
        )

    @app.get("/dashboard", include_in_schema=False)
    async def dashboard_index():
        return page("index")

    @app.get("/dashboard/assets/{asset}", include_in_schema=False)
    async def dashboard_asset(asset: str):
        if asset not in assets:
            raise StarletteHTTPException(404, "no such dashboard file")
        return Response(assets[asset], media_type=ASSETS[asset], headers=SECURITY_HEADERS)

    @app.get("/dashboard/{name}", include_in_schema=False)
    async def dashboard_study(name: str = StudyName):
        return page("study")

    @app.get(
        "/v1/studies/{name}/columns",
        tags=["trials"],
        response_model=TrialColumns,
        response_model_by_alias=True,
        responses=errors(401, 403, 404, 422),
        dependencies=[reads],
    )
    def trial_columns(
        name: str = StudyName,
        after: int = Query(
            default=-1, ge=-1, description="only trials with a higher id (-1: from the first)"
        ),
        also: str | None = Query(
            default=None,
            pattern=ALSO_PATTERN,
            max_length=13 * MAX_ALSO_IDS,
            description=f"comma-separated ids (at most {MAX_ALSO_IDS}) of trials at or below `after` to "
            "send again: those the caller holds as running or failed, whose state may have changed",
        ),
        limit: int = Query(
            default=5000, ge=1, le=MAX_COLUMNS_LIMIT, description="at most this many trials after `after`"
        ),
    ):
        """A study's trials as one array per field, for a page that fetches only what is new: the trials
        after ``after`` (at most ``limit``; ``more`` says whether others follow ``last_id``) and those listed
        in ``also``."""
        listed = [] if also is None else [int(i) for i in also.split(",")]
        if len(listed) > MAX_ALSO_IDS:
            problem = {"loc": ("query", "also"), "msg": f"at most {MAX_ALSO_IDS} ids", "type": "too_long"}
            raise RequestValidationError([problem])
        return columns_of(studies, name, after, listed, limit)

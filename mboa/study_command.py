"""The ``mboa study`` command: create, list, show, export, plot and delete the studies of a running server.

    mboa study create --preset cartpole --name pole        a study from a task's preset
    mboa study create --spec docs/specs/cartpole-v1.json --name gym-pole
    mboa study list [--json]                                every study: trials, complete, running, best
    mboa study show pole [--json]                           its counts, best trial and spec
    mboa study best pole [--json]                           the best trial's return and theta
    mboa study trials pole [--state complete] [--json]      a table: id, state, return, length, beta, ask s, worker
    mboa study export pole --out pole.npz                   pole.npz, pole.trials.csv and pole.steps.csv
    mboa study plot pole --out pole.png                     the learning curve (needs mboa[plot])
    mboa study delete pole [--yes]                          asks you to type the name unless --yes

The server: ``--http URL`` or ``--zenoh ENDPOINT`` (on every subcommand), else the ``MBOA_URL`` environment
variable (an http:// URL or a Zenoh endpoint), else http://127.0.0.1:8080. Its token: ``--token-file PATH``
(a file holding the token), else ``MBOA_TOKEN``. These commands do not wait for a server that is away (a
worker does): a connection is given 5 s, a reply 60 s.

The export (``mboa.client.export``): ``FILE.npz`` holds one row per trial, ordered by id (``trial_id``,
``state``, ``worker_id``, ``return``, ``length``, ``terminated``, ``beta``, ``model_mean``,
``predicted_mean``, ``predicted_sd``, ``ask_seconds``, ``created_at``, ``completed_at``, ``requeued_from``,
``source``, and ``theta`` of shape (trials, params)) and every stored trajectory concatenated: ``states``,
``actions``, ``rewards`` with ``state_offsets`` and ``step_offsets`` (trials + 1 each: trial row k's states are
``states[state_offsets[k]:state_offsets[k + 1]]``, its actions and rewards
``[step_offsets[k]:step_offsets[k + 1]]``), and ``spec_json``. ``FILE.trials.csv`` has the per-trial columns
and ``theta_0`` ...; ``FILE.steps.csv`` one row per step (``trial_id``, ``step``, ``state_*``, ``action_*``,
``reward``, ``next_state_*``). ``np.load`` and ``pandas.read_csv`` read them as they are.

Errors are one line on stderr saying what to do. Exit codes:

    0  done
    1  the server refused (no such study, a token without the right, a spec that conflicts), or a
       deletion was not confirmed
    2  bad usage or input (an option, a spec file that does not validate, a file that cannot be written,
       matplotlib missing for plot, delete without --yes when not on a terminal)
    3  no server answers at the address (start one with: mboa serve)
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from mboa.client.schema import StudySpec, Trial
from mboa.client.study import (
    ServiceClient,
    ServiceError,
    ServiceUnavailableError,
    address_from_environment,
    connect,
)
from mboa.client.wire import is_study_name

DEFAULT_URL = "http://127.0.0.1:8080"
CONNECT_SECONDS = 5.0  # how long a connection may take before the server is taken as unreachable
REPLY_SECONDS = 60.0  # how long a reply may take (an export of thousands of trajectories reads many)
EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_UNREACHABLE = 0, 1, 2, 3
STATES = ("running", "complete", "failed", "abandoned")

_EXIT_CODES = """exit codes:
  0  done
  1  the server refused (no such study, a token without the right, a conflicting spec),
     or a deletion was not confirmed
  2  bad usage or input (an option, a spec file, a file that cannot be written, plot without matplotlib,
     delete without --yes when not on a terminal)
  3  no server answers at the address (start one with: mboa serve)"""

_SERVER_HELP = f"""the server: --http URL or --zenoh ENDPOINT, else $MBOA_URL (either kind), else {DEFAULT_URL};
the token: --token-file PATH, else $MBOA_TOKEN"""


class CommandError(Exception):
    """A one-line message for stderr and the exit code."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


# -- arguments -------------------------------------------------------------------------------------------


def _server_options() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    group = common.add_argument_group("the server (every subcommand)")
    group.add_argument(
        "--http",
        metavar="URL",
        help=f"the server over HTTP, e.g. --http http://127.0.0.1:8080 (default $MBOA_URL, else {DEFAULT_URL})",
    )
    group.add_argument(
        "--zenoh", metavar="ENDPOINT", help="the server over Zenoh, e.g. --zenoh tcp/127.0.0.1:7447"
    )
    group.add_argument(
        "--token-file",
        metavar="PATH",
        help="a file holding the server's token, e.g. --token-file ~/.mboa/token (default $MBOA_TOKEN)",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh JSON5 configuration for --zenoh (user and password, TLS), e.g. --zenoh-config zenoh.json5",
    )
    return common


def _json_option(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--json", action="store_true", help=f"print {what} as JSON instead of text")


def _name_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", metavar="NAME", help="the study's name, e.g. pole (see: mboa study list)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The subcommands of ``mboa study`` on ``parser``."""
    from mboa.sims import tasks

    parser.description = "Create, inspect, export, plot and delete the studies of a running MBOA server."
    parser.epilog = (
        f"{_SERVER_HELP}\n\n{_EXIT_CODES}\n\nexample: mboa study list --http http://127.0.0.1:8080"
    )
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    common = _server_options()
    actions = parser.add_subparsers(dest="study_command", required=True, metavar="COMMAND")

    def add(name: str, help: str, epilog: str) -> argparse.ArgumentParser:
        return actions.add_parser(
            name,
            help=help,
            description=help[0].upper() + help[1:] + ".",
            parents=[common],
            epilog=f"{epilog}\n\n{_SERVER_HELP}\n\n{_EXIT_CODES}",
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )

    create = add(
        "create",
        "create a study from a task's preset or a StudySpec JSON file (the same spec again loads it)",
        "examples:\n"
        "  mboa study create --preset cartpole --name pole --max-trials 30\n"
        "  mboa study create --spec docs/specs/cartpole-v1.json --name gym-pole\n"
        "A spec file is validated before anything is sent; an error names the file and the field.",
    )
    source = create.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--preset", choices=tasks(), metavar="TASK", help=f"a benchmark task's preset: {', '.join(tasks())}"
    )
    source.add_argument(
        "--spec", metavar="FILE", help="a StudySpec as JSON, e.g. docs/specs/cartpole-v1.json"
    )
    create.add_argument(
        "--name", help="the study's name (default: the preset's task, or the file's name field)"
    )
    create.add_argument("--algorithm", choices=("mboa", "boa"), help="replace the spec's algorithm")
    create.add_argument("--seed", type=int, help="replace the spec's seed, e.g. --seed 3")
    create.add_argument("--max-trials", type=int, metavar="N", help="replace the spec's budget, e.g. 30")
    create.set_defaults(handler=_create)

    listing = add("list", "list the server's studies", "example:\n  mboa study list --json | jq '.[].name'")
    _json_option(listing, "the list")
    listing.set_defaults(handler=_list)

    show = add(
        "show", "show a study: its counts, best trial and spec", "example:\n  mboa study show pole --json"
    )
    _name_argument(show)
    _json_option(show, "the study (its spec, counts and best trial)")
    show.set_defaults(handler=_show)

    best = add(
        "best",
        "print the best complete trial's return and theta",
        'example:\n  mboa study best pole --json   # {"trial": 7, "return": 1000.0, "theta": [...]}\n'
        "With no complete trial yet: a line saying so (null with --json), exit 0.",
    )
    _name_argument(best)
    _json_option(best, "the trial")
    best.set_defaults(handler=_best)

    trials = add(
        "trials",
        "a table of a study's trials: id, state, return, length, beta, ask seconds, worker",
        "example:\n  mboa study trials pole --state complete",
    )
    _name_argument(trials)
    trials.add_argument("--state", choices=STATES, help="only trials in this state, e.g. --state complete")
    _json_option(trials, "the trials (every field)")
    trials.set_defaults(handler=_trials)

    export = add(
        "export",
        "write a study's trials and trajectories as .npz and CSV files",
        "example:\n  mboa study export pole --out pole.npz\n"
        "writes pole.npz (np.load: per-trial columns, theta (trials, params), the trajectories concatenated\n"
        "as states/actions/rewards with state_offsets and step_offsets, spec_json), pole.trials.csv\n"
        "(one row per trial, theta_0 ...) and pole.steps.csv (one row per step); see the module\n"
        "mboa.client.export for every column.",
    )
    _name_argument(export)
    export.add_argument(
        "--out", required=True, metavar="FILE", help="e.g. --out pole.npz (.npz is added when missing)"
    )
    export.set_defaults(handler=_export)

    plot = add(
        "plot",
        "draw a study's learning curve: return per episode, the best so far, and beta for MBOA",
        "example:\n  mboa study plot pole --out pole.png   # .png, .pdf or .svg\nneeds matplotlib: "
        "pip install 'mboa[plot]'",
    )
    _name_argument(plot)
    plot.add_argument("--out", required=True, metavar="FILE", help="the image, e.g. --out pole.png")
    plot.set_defaults(handler=_plot)

    delete = add(
        "delete",
        "delete a study with its trials and trajectories (asks you to type its name)",
        "examples:\n  mboa study delete pole          # asks: type the study's name to confirm\n"
        "  mboa study delete pole --yes    # no question (for scripts; needed when not on a terminal)",
    )
    _name_argument(delete)
    delete.add_argument("--yes", action="store_true", help="delete without asking")
    delete.set_defaults(handler=_delete)


# -- the connection and its errors ---------------------------------------------------------------------------


def _address(args: argparse.Namespace) -> str:
    if args.http is not None and args.zenoh is not None:
        raise CommandError("give --http URL or --zenoh ENDPOINT, not both", EXIT_USAGE)
    if args.http is not None:
        if not args.http.startswith(("http://", "https://")):
            raise CommandError(f"--http needs an http:// or https:// URL, got {args.http!r}", EXIT_USAGE)
        return args.http
    if args.zenoh is not None:
        if args.zenoh.startswith(("http://", "https://")):
            raise CommandError(
                f"--zenoh needs a Zenoh endpoint such as tcp/127.0.0.1:7447, got {args.zenoh!r}", 2
            )
        return args.zenoh
    return address_from_environment(None) or DEFAULT_URL


def _token(args: argparse.Namespace) -> str | None:
    if not args.token_file:
        return None
    try:
        lines = Path(args.token_file).expanduser().read_text().splitlines()
    except OSError as error:
        raise CommandError(f"--token-file {args.token_file}: {error.strerror or error}", EXIT_USAGE) from None
    for line in lines:
        if line.strip() and not line.strip().startswith("#"):
            return line.strip()
    raise CommandError(f"--token-file {args.token_file}: holds no token", EXIT_USAGE)


def _connect(args: argparse.Namespace) -> ServiceClient:
    """A client that does not wait for an absent server: no retries, a short connection timeout."""
    address = args.address
    options: dict[str, Any] = {"retries": 0, "retry_seconds": 0.0, "timeout": REPLY_SECONDS}
    token = _token(args)
    if token is not None:
        options["token"] = token
    if args.zenoh_config:
        if not address.startswith(("http://", "https://")):
            options["config_file"] = args.zenoh_config
        else:
            raise CommandError("--zenoh-config is for a Zenoh endpoint (--zenoh)", EXIT_USAGE)
    try:
        client = connect(address, **options)
    except ValueError as error:
        raise CommandError(str(error), EXIT_USAGE) from None
    http = getattr(client.transport, "_http", None)
    if http is not None:  # the HTTP transport: a short connect timeout, the reply timeout as given
        import httpx

        http.timeout = httpx.Timeout(REPLY_SECONDS, connect=CONNECT_SECONDS)
    return client


_GAVE_UP = re.compile(r" \(gave up after [0-9.]+ s\)$")
_RUST_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")


def _unreachable(error: ServiceUnavailableError, address: str) -> str:
    reason = _RUST_LOCATION.sub("", _GAVE_UP.sub("", error.reason)).strip()
    return (
        f"no MBOA server answers at {address} ({reason}): start one with: mboa serve "
        "(or point --http, --zenoh or MBOA_URL at one)"
    )


def _detail(error: ServiceError) -> str:
    detail = error.detail
    if isinstance(detail, list):  # a 422's [{loc, msg, type}]
        detail = "; ".join(
            f"{'.'.join(str(p) for p in item.get('loc', ()))}: {item.get('msg')}"
            if isinstance(item, dict)
            else str(item)
            for item in detail
        )
    return " ".join(str(detail).split())


def _refused(error: ServiceError, args: argparse.Namespace) -> str:
    address, name = args.address, getattr(args, "name", None)
    detail = _detail(error)
    if error.status == 401:
        if args.token_file or os.environ.get("MBOA_TOKEN"):
            where = f"--token-file {args.token_file}" if args.token_file else "MBOA_TOKEN"
            return f"the server at {address} does not accept the token of {where} ({detail}): check it"
        return (
            f"the server at {address} needs a token: give --token-file PATH or set MBOA_TOKEN "
            "(made with: mboa token new)"
        )
    if error.status == 403:
        return (
            f"the token may not do this at {address} ({detail}): use a token whose role and studies allow it "
            "(read: list and show; worker: create and run; admin: everything)"
        )
    if error.status == 404 and name is not None:
        return f"no study {name} at {address} (mboa study list)"
    if error.status == 404:
        return f"{address} answered 404 ({detail}): is it an MBOA server?"
    if error.status == 409 and args.study_command == "create":
        return (
            f"study {name} exists with a different spec: choose another --name, "
            f"or delete it first with: mboa study delete {name}"
        )
    return f"the server at {address} refused: HTTP {error.status}: {detail}"


def main(args: argparse.Namespace) -> int:
    """Run one ``mboa study`` subcommand; the exit code of the module docstring."""
    command = f"mboa study {args.study_command}"
    try:
        args.address = _address(args)
        if getattr(args, "name", None) is not None and not is_study_name(args.name):
            raise CommandError(
                f"invalid study name {args.name!r} (lowercase letters, digits, '_' and '-', at most 64)",
                EXIT_USAGE,
            )
        return args.handler(args)
    except CommandError as error:
        print(f"{command}: {error}", file=sys.stderr)
        return error.code
    except ServiceUnavailableError as error:
        print(f"{command}: {_unreachable(error, args.address)}", file=sys.stderr)
        return EXIT_UNREACHABLE
    except ServiceError as error:
        print(f"{command}: {_refused(error, args)}", file=sys.stderr)
        return EXIT_REFUSED
    except ValidationError as error:  # a reply that is no MBOA reply
        print(f"{command}: unexpected reply from {args.address}: {_validation_line(error)}", file=sys.stderr)
        return EXIT_REFUSED
    except KeyboardInterrupt:
        print(f"{command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `mboa study list | head -1`
        sys.stderr.close()
        return EXIT_OK


def _validation_line(error: ValidationError) -> str:
    problems = error.errors()
    first = problems[0]
    where = ".".join(str(p) for p in first["loc"]) or "(the whole document)"
    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
    return f"{where}: {first['msg']}{more}"


# -- output helpers ------------------------------------------------------------------------------------------


def _print_json(value: Any) -> None:
    print(json.dumps(value, indent=2))


def _number(value: float | None, spec: str = ".6g") -> str:
    return "-" if value is None else format(value, spec)


def _table(header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(cell) for cell in column) for column in zip(header, *rows, strict=True)]
    for row in [header, *rows]:
        print("  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip())


def _when(timestamp: float | None) -> str:
    return "-" if timestamp is None else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(timestamp))


def _trial_json(trial: Trial) -> dict:
    return trial.model_dump(mode="json", by_alias=True, exclude={"secret"})


# -- the subcommands -----------------------------------------------------------------------------------------


def _spec(args: argparse.Namespace) -> StudySpec:
    overrides = {
        key: value
        for key, value in (
            ("algorithm", args.algorithm),
            ("seed", args.seed),
            ("max_trials", args.max_trials),
        )
        if value is not None
    }
    if args.preset:
        from mboa.sims import get_task

        try:
            return get_task(args.preset).preset(name=args.name or args.preset, **overrides)
        except ValidationError as error:
            raise CommandError(f"preset {args.preset}: {_validation_line(error)}", EXIT_USAGE) from None
    path = args.spec
    try:
        data = json.loads(Path(path).read_text())
    except OSError as error:
        raise CommandError(f"{path}: {error.strerror or error}", EXIT_USAGE) from None
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CommandError(f"{path}: not JSON: {error}", EXIT_USAGE) from None
    if not isinstance(data, dict):
        raise CommandError(f"{path}: a StudySpec is a JSON object, not {type(data).__name__}", EXIT_USAGE)
    if args.name:
        overrides["name"] = args.name
    try:
        return StudySpec.model_validate({**data, **overrides})
    except ValidationError as error:
        hint = " (give --name NAME)" if any(e["loc"] == ("name",) for e in error.errors()) else ""
        raise CommandError(f"{path}: {_validation_line(error)}{hint}", EXIT_USAGE) from None


def _create(args: argparse.Namespace) -> int:
    spec = _spec(args)  # checked before anything is sent
    args.name = spec.name
    with _connect(args) as client:
        try:
            client.get_study(spec.name)
            existed = True
        except ServiceError as error:
            if error.status != 404:
                raise
            existed = False
        study = client.create_study(spec)
        summary = study.summary()
    what = "exists already with this spec" if existed else "created"
    print(
        f"study {spec.name} {what}: {spec.algorithm}, {summary.n_params} parameters, "
        f"{summary.n_trials} of at most {spec.max_trials} trials"
    )
    server = (
        f"--http {args.address}"
        if args.address.startswith(("http://", "https://"))
        else f"--zenoh {args.address}"
    )
    if args.preset:
        hint = f"mboa worker --task {args.preset} --study {spec.name} {server}"
    else:
        hint = f"mboa worker --gym ENV_ID --spec {args.spec} --study {spec.name} {server}"
    print(f"run a worker with: {hint}")
    return EXIT_OK


def _list(args: argparse.Namespace) -> int:
    with _connect(args) as client:
        studies = client.studies()
    if args.json:
        _print_json([s.model_dump(mode="json") for s in studies])
        return EXIT_OK
    if not studies:
        print(f"no studies at {args.address} (create one with: mboa study create --preset cartpole)")
        return EXIT_OK
    rows = [
        [
            s.name,
            s.algorithm,
            str(s.n_params),
            str(s.n_trials),
            str(s.n_complete),
            str(s.n_running),
            _number(s.best_return),
            "yes" if s.finished else "no",
            _when(s.created_at),
        ]
        for s in studies
    ]
    _table(
        ["name", "algorithm", "params", "trials", "complete", "running", "best", "finished", "created"], rows
    )
    return EXIT_OK


def _show(args: argparse.Namespace) -> int:
    with _connect(args) as client:
        study = client.get_study(args.name)
        view = study.summary()
        best = study.best()
    if args.json:
        _print_json(
            {**view.model_dump(mode="json"), "best_trial": None if best is None else _trial_json(best)}
        )
        return EXIT_OK
    spec = view.spec
    print(
        f"study {view.name}: {view.algorithm}, {view.n_params} parameters, created {_when(view.created_at)}"
    )
    print(
        f"trials: {view.n_trials} of at most {spec.max_trials} ({view.n_complete} complete, "
        f"{view.n_running} running){', finished' if view.finished else ''}"
    )
    if best is None:
        print("best: no complete trial yet")
    else:
        print(f"best: trial {best.id}, return {_number(best.return_)}, theta {_theta(best.theta)}")
    print("spec:")
    print(_readable_json(spec.model_dump(mode="json", exclude_none=True)))
    return EXIT_OK


def _readable_json(value: Any, indent: str = "") -> str:
    """JSON indented by object, with every list of numbers or strings on one line."""
    inner = indent + "  "
    if isinstance(value, dict) and value:
        items = [f"{inner}{json.dumps(key)}: {_readable_json(item, inner)}" for key, item in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(value, list) and any(isinstance(item, dict | list) for item in value):
        items = [inner + _readable_json(item, inner) for item in value]
        return "[\n" + ",\n".join(items) + "\n" + indent + "]"
    return json.dumps(value)


def _theta(theta: list[float]) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in theta) + "]"


def _best(args: argparse.Namespace) -> int:
    with _connect(args) as client:
        best = client.get_study(args.name).best()
    if args.json:
        _print_json(None if best is None else {"trial": best.id, "return": best.return_, "theta": best.theta})
    elif best is None:
        print(f"study {args.name} has no complete trial yet")
    else:
        print(f"trial {best.id}: return {_number(best.return_)}")
        print(f"theta: {_theta(best.theta)}")
    return EXIT_OK


def _trials(args: argparse.Namespace) -> int:
    with _connect(args) as client:
        trials = client.get_study(args.name).trials(state=args.state)
    if args.json:
        _print_json([_trial_json(t) for t in trials])
        return EXIT_OK
    if not trials:
        print(f"study {args.name} has no {args.state + ' ' if args.state else ''}trials")
        return EXIT_OK
    rows = [
        [
            str(t.id),
            t.state,
            _number(t.return_),
            "-" if t.length is None else str(t.length),
            _number(t.beta, ".3f"),
            _number(t.ask_seconds, ".3f"),
            t.worker_id or "-",
        ]
        for t in trials
    ]
    _table(["id", "state", "return", "length", "beta", "ask_s", "worker"], rows)
    return EXIT_OK


def _writable(path: str) -> None:
    parent = Path(path).expanduser().resolve().parent
    if not parent.is_dir():
        raise CommandError(f"--out {path}: the folder {parent} does not exist", EXIT_USAGE)
    if not os.access(parent, os.W_OK):
        raise CommandError(f"--out {path}: cannot write in {parent}", EXIT_USAGE)


def _export(args: argparse.Namespace) -> int:
    from mboa.client.export import export_study

    _writable(args.out)
    with _connect(args) as client:
        study = client.get_study(args.name)
        try:
            paths = export_study(study, Path(args.out).expanduser())
        except OSError as error:
            raise CommandError(f"--out {args.out}: {error.strerror or error}", EXIT_USAGE) from None
    for path in paths:
        print(path)
    return EXIT_OK


def _plot(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("matplotlib") is None:
        raise CommandError("needs matplotlib, which is not installed: pip install 'mboa[plot]'", EXIT_USAGE)
    from matplotlib.figure import Figure

    from mboa.client.plot import plot_study

    _writable(args.out)
    suffix = Path(args.out).suffix.lstrip(".").lower()
    supported = Figure().canvas.get_supported_filetypes()
    if suffix not in supported:
        raise CommandError(
            f"--out {args.out}: give a file ending in one of .{', .'.join(sorted(supported))} (e.g. .png)",
            EXIT_USAGE,
        )
    with _connect(args) as client:
        study = client.get_study(args.name)
        try:
            plot_study(study, out=str(Path(args.out).expanduser()))
        except OSError as error:
            raise CommandError(f"--out {args.out}: {error.strerror or error}", EXIT_USAGE) from None
    print(args.out)
    return EXIT_OK


def _confirm(name: str, what: str) -> None:
    """Ask for the study's name on the terminal; CommandError unless it is typed."""
    if not sys.stdin.isatty():
        raise CommandError(
            f"refusing to delete study {name} without confirmation: not on a terminal; give --yes", EXIT_USAGE
        )
    sys.stderr.write(f"delete {what}? This cannot be undone.\nType the study's name to confirm: ")
    sys.stderr.flush()
    answer = sys.stdin.readline()
    if answer.strip() != name:
        raise CommandError(f"not deleted: {answer.strip()!r} is not {name!r}", EXIT_REFUSED)


def _delete(args: argparse.Namespace) -> int:
    with _connect(args) as client:
        view = client.get_study(args.name).summary()  # a missing study is said before anything is asked
        what = (
            f"study {view.name} at {args.address} with its {view.n_trials} trials ({view.n_complete} complete, "
            f"{view.n_running} running) and their trajectories"
        )
        if not args.yes:
            _confirm(args.name, what)
        trials = client.delete_study(args.name)
    print(f"deleted study {args.name} ({trials} trials)")
    return EXIT_OK

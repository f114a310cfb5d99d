"""The ``mboa`` command: ``serve``, ``worker``, ``demo``, ``bench``, ``store`` and ``token``.

This is the one module that ties the parts together (the server, the tasks of ``sims`` and the demo of
``bench``); each subcommand imports its part only when it runs.
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import ipaddress
import json
import logging
import os
import socket
import sys

from mboa import environment

# The optimizer's matrices are small: a multithreaded BLAS only spins a second core for no gain (measured:
# the same ask time with one thread, half the CPU). Set before numpy is imported; the environment wins.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")


LOG_LEVELS = ("critical", "error", "warning", "info", "debug", "trace")


def _serve_arguments(parser: argparse.ArgumentParser) -> None:
    from mboa.service.store import DEFAULT_STORAGE

    parser.add_argument("--storage", default=DEFAULT_STORAGE, help=f"store URL (default {DEFAULT_STORAGE})")
    parser.add_argument("--http", default="127.0.0.1:8080", metavar="HOST:PORT", help="where to serve HTTP")
    parser.add_argument(
        "--log-level",
        default="info",
        choices=LOG_LEVELS,
        help="the server's log level (default info: a line per study created and per ask, tell and failed "
        "trial, with study, trial, worker, seconds and beta)",
    )
    parser.add_argument(
        "--access-log", action="store_true", help="also log every HTTP request (uvicorn's access log)"
    )
    parser.add_argument(
        "--no-prefetch",
        action="store_true",
        help="do not compute the next suggestion in the background after a tell",
    )
    parser.add_argument(
        "--compute-processes",
        type=_non_negative_int,
        metavar="N",
        help="worker processes that compute asks (default: one per core, plus one for the background "
        "suggestion); 0 computes them in the server's own threads, where they hold the GIL",
    )
    zenoh = parser.add_argument_group("Zenoh (the workers' transport; HTTP is served as well)")
    zenoh.add_argument(
        "--zenoh-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="listen for Zenoh workers there (repeatable; default tcp/127.0.0.1:7447 unless --zenoh-connect)",
    )
    zenoh.add_argument(
        "--zenoh-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="join the Zenoh router at ENDPOINT (repeatable)",
    )
    zenoh.add_argument(
        "--zenoh-scouting", action="store_true", help="enable Zenoh multicast scouting (off by default)"
    )
    zenoh.add_argument("--no-zenoh", action="store_true", help="serve HTTP only")
    zenoh.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh JSON5 config (user/password, TLS) merged under MBOA's settings (deploy/zenoh/README.md)",
    )
    security = parser.add_argument_group("security (docs/security.md)")
    security.add_argument(
        "--token-file",
        metavar="PATH",
        help="the bearer tokens and their roles (default $MBOA_TOKEN_FILE); none: no authentication",
    )
    security.add_argument(
        "--allow-host",
        action="append",
        default=[],
        metavar="HOST[:PORT]",
        help="another Host header value to accept (repeatable; the bound address, and localhost, 127.0.0.1 "
        "and [::1] on a loopback or wildcard bind, are accepted); without a port, also HOST:PORT of --http; "
        "'*' accepts any",
    )
    security.add_argument(
        "--insecure-no-auth",
        action="store_true",
        help="serve a non-loopback address without a token file (anyone who reaches it may do anything)",
    )
    limits = parser.add_argument_group("limits (default: those of mboa.service.studies.Limits)")
    limits.add_argument("--max-studies", type=_positive_int, metavar="N", help="studies the server holds")
    limits.add_argument(
        "--max-running-trials", type=_positive_int, metavar="N", help="running trials per study"
    )
    limits.add_argument(
        "--max-queued-asks",
        type=_positive_int,
        metavar="N",
        help="asks waiting per study; more are answered 429 with Retry-After",
    )


def _positive_int(text: str, least: int = 1) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"must be at least {least}, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    return _positive_int(text, least=0)


def _is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address, IPv6 with or without brackets) is a loopback address."""
    host = host.strip("[]").lower()
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # another name: whatever it resolves to, it is not known to be loopback


def _is_wildcard(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.strip("[]")).is_unspecified
    except ValueError:
        return False


def _host_value(host: str, port: int) -> str:
    """The Host header a client sends for ``host`` (brackets around an IPv6 address) and ``port``."""
    host = host.strip("[]").lower()
    if ":" in host:
        host = f"[{host}]"
    return host if port == 80 else f"{host}:{port}"


def allowed_hosts(host: str, port: int, extra: list[str]) -> list[str]:
    """The Host header values the HTTP server accepts when bound to ``host:port``.

    The bound address; on a loopback bind also ``localhost``, ``127.0.0.1`` and ``[::1]``; on a wildcard
    bind (0.0.0.0, ::) those and this machine's host name, since the bound address is no name a client
    uses. Then ``extra`` (``--allow-host``): a value without a port is accepted as given and with ``port``.
    """
    names = [] if _is_wildcard(host) else [host]
    if _is_loopback(host) or _is_wildcard(host):
        names += ["localhost", "127.0.0.1", "::1"]
    if _is_wildcard(host):
        names.append(socket.gethostname())
    values = [_host_value(name, port) for name in names]
    for value in extra:
        value = value.strip().lower()
        values.append(value)
        if ":" not in value.rpartition("]")[2]:  # no port (an IPv6 address's colons are inside brackets)
            values.append(f"{value}:{port}")
    return list(dict.fromkeys(values))


def _endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint such as ``tcp/127.0.0.1:7447`` or ``tls/[::1]:7447#iface=lo``."""
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    address = locator.partition("/")[2]
    return address.rpartition(":")[0] or address


def _missing_server_extra(command: str) -> str | None:
    """The message for a base install (a worker's) that lacks what ``command`` needs, or None."""
    missing = [name for name in ("scipy", "fastapi", "uvicorn") if importlib.util.find_spec(name) is None]
    if not missing:
        return None
    return (
        f"mboa {command}: needs the server extra ({', '.join(missing)} not installed); "
        "install it with: pip install 'mboa[server]'"
    )


def _missing_paper_extra() -> str | None:
    """The message when what ``mboa bench paper`` draws and reports with is not installed, or None."""
    missing = [name for name in ("matplotlib", "tqdm") if importlib.util.find_spec(name) is None]
    if not missing:
        return None
    return f"mboa bench paper: needs {', '.join(missing)}; install them with: pip install 'mboa[paper]'"


def _authenticator(args: argparse.Namespace):
    """The Authenticator of --token-file (or $MBOA_TOKEN_FILE; raises ValueError for a bad file)."""
    from mboa.service.auth import Authenticator

    return Authenticator.from_file(args.token_file) if args.token_file else Authenticator.open()


def _exposed(args: argparse.Namespace, host: str) -> list[str]:
    """What this server would serve on a non-loopback address: ["HTTP on 0.0.0.0", "Zenoh on tcp/...",
    "Zenoh via tcp/router:7447"] (a router elsewhere passes on the queries of whoever reaches it)."""
    exposed = [] if _is_loopback(host) else [f"HTTP on {host}"]
    if not args.no_zenoh:
        exposed += [f"Zenoh on {e}" for e in args.zenoh_listen if not _is_loopback(_endpoint_host(e))]
        exposed += [f"Zenoh via {e}" for e in args.zenoh_connect if not _is_loopback(_endpoint_host(e))]
    return exposed


def serve(args: argparse.Namespace) -> int:
    """HTTP and (unless --no-zenoh) Zenoh in one process, on one ``Studies``."""
    logging.getLogger("mboa").setLevel("DEBUG" if args.log_level == "trace" else args.log_level.upper())
    host, _, port = args.http.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        print(f"mboa serve: --http must be HOST:PORT, got {args.http!r}", file=sys.stderr)
        return 2
    if args.no_zenoh and (
        args.zenoh_listen or args.zenoh_connect or args.zenoh_scouting or args.zenoh_config
    ):
        print("mboa serve: --no-zenoh cannot be combined with other --zenoh options", file=sys.stderr)
        return 2
    try:
        authenticator = _authenticator(args)
    except ValueError as error:  # one line naming the file and what is wrong; never a token
        print(f"mboa serve: {error}", file=sys.stderr)
        return 2
    exposed = "" if authenticator.enabled else " and ".join(_exposed(args, host))
    if exposed and not args.insecure_no_auth:
        print(
            f"mboa serve: refusing to serve {exposed} without authentication (anyone who reaches it could "
            "run and read every study): give --token-file (see mboa token new), or --insecure-no-auth",
            file=sys.stderr,
        )
        return 2
    if exposed:
        print(f"mboa serve: WARNING: serving {exposed} without authentication", file=sys.stderr)
    hosts = allowed_hosts(host, int(port), args.allow_host)
    if _is_wildcard(host) and not args.allow_host:
        print(
            f"mboa serve: bound to {host}: accepting the Host headers {', '.join(hosts)}; "
            "add the names clients use with --allow-host NAME",
            file=sys.stderr,
        )

    import uvicorn

    from mboa.service.http import create_app
    from mboa.service.store import open_store
    from mboa.service.studies import Limits, Studies

    given = {
        "max_studies": args.max_studies,
        "max_running_trials": args.max_running_trials,
        "max_queued_asks": args.max_queued_asks,
    }
    limits = Limits(**{field: value for field, value in given.items() if value is not None})
    try:
        store = open_store(args.storage)
    except Exception as error:  # a bad URL, an unreachable store, a store of a newer schema (SchemaTooNew)
        # The store's message names the store (with any password hidden); the URL itself is not echoed.
        print(f"mboa serve: cannot open the store: {error}", file=sys.stderr)
        return 2
    ask_threads = os.cpu_count() or 2
    processes = args.compute_processes
    if processes is None:  # a process free for every thread that computes: the ask threads and the prefetch
        processes = ask_threads + (0 if args.no_prefetch else 1)
    studies = Studies(
        store,
        prefetch=not args.no_prefetch,
        ask_threads=ask_threads,
        limits=limits,
        compute_processes=processes,
    )
    bridge = None
    if not args.no_zenoh:
        import zenoh

        from mboa.service.zenoh_bridge import DEFAULT_ENDPOINT, ZenohBridge

        listen = args.zenoh_listen or ([] if args.zenoh_connect else [DEFAULT_ENDPOINT])
        try:
            bridge = ZenohBridge.open(
                studies,
                listen,
                args.zenoh_connect,
                scouting=args.zenoh_scouting,
                authenticator=authenticator,
                config_file=args.zenoh_config,
            )
        except zenoh.ZError as error:
            studies.close()
            print(
                f"mboa serve: cannot open the Zenoh session (listen {listen}, connect {args.zenoh_connect}): "
                f"{error}\nuse --zenoh-listen ENDPOINT for another endpoint, or --no-zenoh",
                file=sys.stderr,
            )
            return 2

    class Server(uvicorn.Server):
        def handle_exit(self, sig, frame) -> None:
            # Zenoh stops first (queries in progress answered), before the lifespan closes the studies.
            if bridge is not None:
                bridge.close()
            super().handle_exit(sig, frame)

    app = create_app(studies, authenticator=authenticator, allowed_hosts=hosts)
    config = uvicorn.Config(
        app, host=host.strip("[]"), port=int(port), log_level=args.log_level, access_log=args.access_log
    )
    # Everything imported and loaded so far lives as long as the server: out of the cyclic collector's
    # reach, so that a full collection scans only what serving creates. Without this each one scanned the
    # ~90 000 objects of the imported libraries and held the GIL for 40-50 ms (measured), the /healthz p99.
    gc.collect()
    gc.freeze()
    try:
        Server(config).run()
    finally:
        if bridge is not None:
            bridge.close()
    return 0


def _token_arguments(parser: argparse.ArgumentParser) -> None:
    from mboa.service.auth import ROLES

    actions = parser.add_subparsers(dest="token_command", required=True)
    new = actions.add_parser(
        "new",
        help="make a token: prints it (only this once), then its token file entry (its digest, not the token)",
    )
    new.add_argument("--name", required=True, help="who holds it (unique in the token file)")
    new.add_argument("--role", required=True, choices=ROLES)
    new.add_argument(
        "--study",
        dest="studies",
        action="append",
        metavar="PATTERN",
        help="a study name pattern it may touch (repeatable, fnmatch: 'arm-*'; default every study)",
    )
    new.add_argument("--add-to", metavar="FILE", help="append the entry to this token file (new: mode 0600)")


def token(args: argparse.Namespace) -> int:
    """``mboa token new``: stdout gets the token on its first line and the entry's JSON on its second."""
    from mboa.service.auth import add_to_file, new_token, token_entry

    secret = new_token()
    try:
        entry = token_entry(args.name, args.role, secret, args.studies)
        if args.add_to:
            add_to_file(args.add_to, entry)
    except ValueError as error:
        print(f"mboa token: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"mboa token: cannot write {args.add_to!r}: {error.strerror or error}", file=sys.stderr)
        return 2
    print(secret)
    print(json.dumps(entry))
    where = f"added to {args.add_to}" if args.add_to else 'add the second line to the token file\'s "tokens"'
    print(
        f"mboa token: the first line is the token, shown only now: give it to {args.name!r} "
        f"(MBOA_TOKEN); the entry holds its SHA-256 only ({where})",
        file=sys.stderr,
    )
    return 0


def _paper():
    from mboa.bench import paper

    return paper


def _paper_doc() -> str:
    return _paper().__doc__


def main(argv: list[str] | None = None) -> int:
    from mboa import study_command
    from mboa.bench import demo
    from mboa.service.store import copy as store_copy
    from mboa.sims import worker

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    parser = argparse.ArgumentParser(prog="mboa", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    serve_parser = commands.add_parser(
        "serve",
        help="run the optimization server",
        description="Run the optimization server. Every option --some-option may be given as the "
        "environment variable MBOA_SOME_OPTION instead (docs/configuration.md); the command line wins.",
    )
    _serve_arguments(serve_parser)
    worker.add_arguments(commands.add_parser("worker", help="run a benchmark task as a rollout worker"))
    demo.add_arguments(commands.add_parser("demo", help="run a whole study and print a line per episode"))
    bench = commands.add_parser(
        "bench", help="benchmarks: `mboa bench paper` reproduces the paper's section 4"
    )
    benchmarks = bench.add_subparsers(dest="benchmark", required=True)
    paper_parser = benchmarks.add_parser(
        "paper",
        help="every method on the paper's tasks, many seeds: per-episode returns, figures, tables",
        description=_paper_doc(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _paper().add_arguments(paper_parser)
    store_copy.add_arguments(commands.add_parser("store", help="copy one store into another"))
    _token_arguments(commands.add_parser("token", help="make bearer tokens for --token-file"))
    study_command.add_arguments(
        commands.add_parser("study", help="create, list, show, export, plot and delete studies")
    )
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["serve"]:
        try:
            argv = ["serve", *environment.arguments(serve_parser, argv[1:]), *argv[1:]]
        except environment.BadVariable as error:
            print(f"mboa serve: {error}", file=sys.stderr)
            return 2
    args = parser.parse_args(argv)
    if args.command in ("serve", "demo", "bench"):
        message = _missing_server_extra(args.command) or (
            _missing_paper_extra() if args.command == "bench" else None
        )
        if message:
            print(message, file=sys.stderr)
            return 2
    handlers = {
        "serve": serve,
        "worker": worker.main,
        "demo": demo.main,
        "bench": lambda a: _paper().main(a),
        "store": store_copy.main,
        "token": token,
        "study": study_command.main,
    }
    return handlers[args.command](args)


if __name__ == "__main__":
    sys.exit(main())

"""The ``mdb`` command: router, run, status (and up, view as they land)."""

from __future__ import annotations

import argparse
import json
import sys

import msgspec

from mdb import __version__
from mdb.bus import DEFAULT_ROUTER_CONFIG, BusError, BusOptions, add_bus_arguments, open_session
from mdb.config import ConfigError
from mdb.logs import setup_logging
from mdb.supervision import die_with_supervisor


def _cmd_router(ns: argparse.Namespace) -> int:
    from mdb import router

    setup_logging("router", ns.log_level)
    opts = BusOptions.from_env(default_config=DEFAULT_ROUTER_CONFIG).with_args(ns)
    opts.mode = "router"
    router.serve(opts)
    return 0


def _cmd_run(ns: argparse.Namespace, rest: list[str]) -> int:
    from mdb import service

    if ns.service is None:
        print("services: " + (", ".join(sorted(service.SERVICES)) or "(none yet)"))
        return 0
    try:
        spec = service.load_spec(ns.service)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return service.run(spec, rest)


def _cmd_status(ns: argparse.Namespace) -> int:
    from mdb import status

    opts = BusOptions.from_env().with_args(ns)
    robot = ns.robot or "*"
    opts.robot = robot if robot != "*" else opts.robot
    with open_session(opts) as session:
        entries = status.collect(session, robot, ns.timeout)
    if ns.json:
        print(json.dumps([{"robot": e.robot, "service": e.service, "instance": e.instance,
                           "status": msgspec.to_builtins(e.status) if e.status else None}
                          for e in entries], indent=2))
    elif not entries:
        print(f"no live services for robot {robot!r}")
    else:
        print(status.table(entries))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mdb", description=__doc__)
    parser.add_argument("--version", action="version", version=f"mdb {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("router", help="run the embedded Zenoh router",
                       description="Run eclipse-zenoh in router mode from a JSON5 file "
                                   "(default broker_config/router.json5) until Ctrl-C.")
    add_bus_arguments(p, default_config="broker_config/router.json5")
    p.add_argument("--log-level", default=None)

    p = sub.add_parser("run", help="run one service in the foreground", add_help=False,
                       description="mdb run SERVICE [service flags]; mdb run SERVICE --help")
    p.add_argument("service", nargs="?", help="service name (omit to list them)")

    p = sub.add_parser("up", help="start this host's share of a deployment",
                       description="Start the router and the processes of a deployment file, "
                                   "restart crashed ones, stop all on Ctrl-C, print a summary.")
    p.add_argument("deployment", help="deployment file, e.g. deploy/local.toml")
    p.add_argument("--host", help="start only this host's share of a multi-host file")
    p.add_argument("--run-id", help="recording id shared by every host of the run (default: name-date)")
    p.add_argument("--rerun", help="off | file | grpc:URL (stream to a running viewer); overrides the file")
    p.add_argument("--lockstep", dest="timing", action="store_const", const="lockstep",
                   help="each iteration waits for every model's evolution and the behaviour's command: "
                        "a reproducible run (the file's `timing` otherwise)")
    p.add_argument("--seed", type=int, help="run seed (the file's `seed` otherwise)")
    p.add_argument("--log-level", default=None)

    p = sub.add_parser("view", help="merge a run's recordings and open them in Rerun",
                       description="Merge runs/<run>/rrd/*.rrd with the default blueprint into "
                                   "runs/<run>/all.rrd and open the Rerun viewer on it.")
    p.add_argument("run", help="the run directory, e.g. runs/paper-20261213-120000")
    p.add_argument("--no-open", action="store_true", help="only merge")
    p.add_argument("--web", action="store_true", help="serve the web viewer instead of the native one")
    p.add_argument("--no-compact", dest="compact", action="store_false",
                   help="merge without compacting small chunks into few (faster to write, larger)")

    sub.add_parser("sim", help="run the simulated robot (a TCP client of the gateway)", add_help=False)

    p = sub.add_parser("status", help="list the live services of a robot",
                       description="Every live service (from liveliness) with its status.")
    add_bus_arguments(p)
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for replies")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")

    sub.add_parser("contract", help="print the bus contract table, from the services' declarations",
                   description="Every key of the bus with who publishes, subscribes, answers and asks "
                               "(mdb/contract.py), as the Markdown table of the README.")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    die_with_supervisor()
    parser = build_parser()
    if argv[:1] == ["sim"]:
        from sim.robot import main as sim_main

        return sim_main(argv[1:])
    if argv[:1] == ["run"]:
        # Everything after the service name belongs to the service's own parser.
        ns, rest = parser.parse_known_args(argv[:2])
        rest = argv[2:]
        if ns.service in ("-h", "--help"):
            ns.service = None
        return _cmd_run(ns, rest)
    ns = parser.parse_args(argv)
    try:
        if ns.command == "router":
            return _cmd_router(ns)
        if ns.command == "status":
            return _cmd_status(ns)
        if ns.command == "contract":
            from mdb.contract import markdown, shipped_specs

            print(markdown(shipped_specs()))
            return 0
        if ns.command == "view":
            from mdb.dashboard import view

            return view(ns.run, open_viewer=not ns.no_open, web=ns.web, compact=ns.compact)
        if ns.command == "up":
            from mdb.launcher import up

            setup_logging("up", ns.log_level)
            return up(ns.deployment, ns.host, ns.run_id, ns.rerun, ns.timing, ns.seed)
    except (BusError, ConfigError, ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    parser.error(f"unknown command {ns.command}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())

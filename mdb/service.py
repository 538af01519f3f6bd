"""What a service is, and how ``mdb run <service>`` starts one in the foreground.

A service module exposes a :class:`ServiceSpec`: its name, its configuration schema and a
``setup(runtime, config)`` function that declares subscriptions, publishers, queryables
and timers on the runtime and returns the service's state object (or None). The runtime
then does the work until SIGINT/SIGTERM; if the state object has ``close()``, it is
called on the way out (flush a database, write a checkpoint).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable

from mdb import config as cfg
from mdb.contract import Port
from mdb.bus import BusError, BusOptions, add_bus_arguments
from mdb.logs import setup_logging
from mdb.run_context import RunContext, add_run_arguments
from mdb.runtime import Runtime

log = logging.getLogger("mdb.service")

# Services that ship with the project, by the name used in `mdb run` and deployment files.
SERVICES: dict[str, str] = {
    "robot_gateway": "services.robot_gateway.service:SPEC",
    "memory": "services.memory.service:SPEC",
    "evolver": "services.evolver.service:SPEC",
    "dms": "services.dms.service:SPEC",
    "behavior": "services.behavior.service:SPEC",
}


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    summary: str
    config: type[cfg.Config]
    setup: Callable[[Runtime, Any], Any]
    # Deliberative services run at lower CPU priority than the reactive path.
    nice: int = 0
    # "idle": Linux's SCHED_IDLE, for work that may use every spare cycle but must never
    # delay the reactive path (a waking reactive thread preempts it at once; nice alone
    # still let evolvers delay the loop's wake-ups by milliseconds under load, measured).
    sched: str = "normal"
    # What it publishes, subscribes to, answers, asks and announces (mdb/contract.py).
    ports: tuple[Port, ...] = ()
    # Top-level tables of an experiment file this service shares with others ([division]).
    shared: tuple[str, ...] = ()
    # Validation that needs more than the configuration's own fields (the robot file it
    # names, the model division): run before the bus opens; a ValueError names the file.
    check: Callable[[Any], None] | None = None


def load_spec(name: str) -> ServiceSpec:
    """A shipped service by name, or any ``package.module:ATTRIBUTE`` spec."""
    target = SERVICES.get(name, name)
    if ":" not in target:
        known = ", ".join(sorted(SERVICES)) or "none yet"
        raise cfg.ConfigError(f"unknown service {name!r} (known: {known}; or give module:SPEC)")
    module_name, _, attr = target.partition(":")
    try:
        spec = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise cfg.ConfigError(f"service {name!r}: cannot load {target} ({exc})") from None
    if not isinstance(spec, ServiceSpec):
        raise cfg.ConfigError(f"service {name!r}: {target} is not a ServiceSpec")
    return spec


def build_parser(spec: ServiceSpec, prog: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog or f"mdb run {spec.name}", description=spec.summary)
    parser.add_argument("--config", metavar="FILE",
                        help=f"TOML file with this service's settings (its [{spec.name}] table, "
                             "or the whole file); flags override it")
    parser.add_argument("--instance", help="instance id (default: <host>-<pid>); "
                        "keep it fixed for a worker that must resume its checkpoint")
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING (env MDB_LOG_LEVEL)")
    parser.add_argument("--nice", type=int, default=None,
                        help=f"CPU niceness increment (default {spec.nice})")
    parser.add_argument("--sched", choices=SCHED_POLICIES, default=None,
                        help=f"CPU scheduling class (env MDB_SCHED; default {spec.sched}; idle = SCHED_IDLE, "
                             "runs only on otherwise idle cores)")
    add_bus_arguments(parser)
    add_run_arguments(parser)
    cfg.add_arguments(parser.add_argument_group(f"{spec.name} settings"), spec.config, skip=("seed",))
    return parser


def _section(path: str, name: str) -> str | None:
    data = cfg.read_toml(path)
    return name if isinstance(data.get(name), dict) else None


@dataclass(frozen=True)
class Invocation:
    """A service's command line, parsed: its configuration, bus, run and instance."""

    conf: Any
    bus: BusOptions
    run: RunContext
    instance: str | None
    log_level: str | None
    nice: int
    sched: str = "normal"


def parse(spec: ServiceSpec, argv: list[str] | None = None, prog: str | None = None,
          env: dict[str, str] | None = None) -> Invocation:
    """``mdb run SPEC argv`` as values; raises ``ConfigError``/``ValueError`` on bad input."""
    env = os.environ if env is None else env
    ns = build_parser(spec, prog).parse_args(argv)
    if ns.config:
        ns.config = cfg.resolve_path(ns.config)
    conf = cfg.from_args(ns, spec.config, ns.config, _section(ns.config, spec.name) if ns.config else None,
                         spec.shared)
    if spec.check is not None:
        try:
            spec.check(conf)
        except ValueError as exc:
            raise cfg.ConfigError(f"{ns.config or 'the command line'}: {exc}") from None
    return Invocation(conf=conf, bus=BusOptions.from_env(env=env).with_args(ns),
                      run=RunContext.from_env(env).with_args(ns),
                      instance=ns.instance or env.get("MDB_INSTANCE"), log_level=ns.log_level,
                      nice=spec.nice if ns.nice is None else ns.nice, sched=_sched(ns.sched, env, spec))


def _sched(flag: str | None, env, spec: ServiceSpec) -> str:
    """--sched, else MDB_SCHED (e.g. "normal" on a machine busy with other work, where an
    idle-class evolver would get no CPU at all), else the service's own default."""
    value = flag or env.get("MDB_SCHED") or spec.sched
    if value not in SCHED_POLICIES:
        raise cfg.ConfigError(f"MDB_SCHED: expected one of {list(SCHED_POLICIES)}, got {value!r}")
    return value


SCHED_POLICIES = ("normal", "idle")


def apply_priority(nice: int, sched: str) -> None:
    """Lower this process's CPU priority before any thread starts (threads inherit it)."""
    if nice:
        os.nice(nice)
    if sched == "idle" and hasattr(os, "SCHED_IDLE"):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except OSError as exc:  # not fatal: the service still runs, at its nice level
            logging.getLogger("mdb.service").warning("cannot set SCHED_IDLE: %s", exc)


def run(spec: ServiceSpec, argv: list[str] | None = None, prog: str | None = None) -> int:
    """Parse flags, build the configuration, run the service until stopped; exit code."""
    try:
        inv = parse(spec, argv, prog)
    except (cfg.ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    setup_logging(f"{spec.name}/{inv.instance or os.getpid()}", inv.log_level)
    # In lockstep nothing has a deadline and the robot waits for the evolvers: SCHED_IDLE
    # would only let any other load on the machine starve the run.
    apply_priority(inv.nice, "normal" if inv.run.lockstep else inv.sched)
    conf = inv.conf
    try:
        with Runtime(spec.name, inv.bus, inv.instance, run=inv.run) as rt:
            state = spec.setup(rt, conf)
            try:
                rt.run()
            finally:
                close = getattr(state, "close", None)
                if callable(close):
                    close()
    except BusError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except cfg.ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0

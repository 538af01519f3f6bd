"""Bus sessions: Zenoh configuration from the JSON5 files, with flag and environment overrides.

Precedence, lowest first: the JSON5 file (``broker_config/client.json5`` unless
``--zenoh-config``/``MDB_ZENOH_CONFIG`` names another), then environment variables
(``MDB_MODE``, ``MDB_CONNECT``, ``MDB_LISTEN``, comma separated), then flags
(``--mode``, ``--connect``, ``--listen``). The robot name (``--robot``/``MDB_ROBOT``) is
not a Zenoh setting but the ``<robot>`` key segment.

Zenoh errors are translated here into :class:`BusError` with a message that says what to
check, so no caller needs to know zenoh's exception types.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Mapping

import zenoh

from mdb import keys

REPO_ROOT = Path(__file__).resolve().parents[1]
BROKER_CONFIG = Path(os.environ.get("MDB_BROKER_CONFIG", REPO_ROOT / "broker_config"))
DEFAULT_CLIENT_CONFIG = BROKER_CONFIG / "client.json5"
DEFAULT_ROUTER_CONFIG = BROKER_CONFIG / "router.json5"
DEFAULT_ROBOT = "aibo"
MSGPACK = zenoh.Encoding("application/msgpack")


class BusError(Exception):
    """The bus could not be configured or reached."""


@dataclass
class BusOptions:
    """Where a process finds the bus, and which robot's key space it works in."""

    zenoh_config: Path | None = None
    mode: str | None = None
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    robot: str = DEFAULT_ROBOT

    @classmethod
    def from_env(cls, default_config: Path = DEFAULT_CLIENT_CONFIG,
                 env: Mapping[str, str] | None = None) -> "BusOptions":
        env = os.environ if env is None else env
        split = lambda s: [e.strip() for e in s.split(",") if e.strip()]  # noqa: E731
        return cls(
            zenoh_config=Path(env["MDB_ZENOH_CONFIG"]) if env.get("MDB_ZENOH_CONFIG") else default_config,
            mode=env.get("MDB_MODE") or None,
            connect=split(env.get("MDB_CONNECT", "")),
            listen=split(env.get("MDB_LISTEN", "")),
            robot=env.get("MDB_ROBOT") or DEFAULT_ROBOT,
        )

    def with_args(self, ns: argparse.Namespace) -> "BusOptions":
        return BusOptions(
            zenoh_config=Path(ns.zenoh_config) if getattr(ns, "zenoh_config", None) else self.zenoh_config,
            mode=getattr(ns, "mode", None) or self.mode,
            connect=getattr(ns, "connect", None) or self.connect,
            listen=getattr(ns, "listen", None) or self.listen,
            robot=getattr(ns, "robot", None) or self.robot,
        )

    def to_env(self) -> dict[str, str]:
        """The same options as environment variables, for child processes."""
        env = {"MDB_ROBOT": self.robot}
        if self.zenoh_config:
            env["MDB_ZENOH_CONFIG"] = str(self.zenoh_config)
        if self.mode:
            env["MDB_MODE"] = self.mode
        if self.connect:
            env["MDB_CONNECT"] = ",".join(self.connect)
        if self.listen:
            env["MDB_LISTEN"] = ",".join(self.listen)
        return env


def add_bus_arguments(parser: argparse.ArgumentParser, default_config: str = "broker_config/client.json5") -> None:
    g = parser.add_argument_group("bus")
    g.add_argument("--zenoh-config", metavar="FILE",
                   help=f"Zenoh JSON5 configuration (default: {default_config}; env MDB_ZENOH_CONFIG)")
    g.add_argument("--mode", choices=["client", "peer", "router"],
                   help="Zenoh mode, overriding the file (env MDB_MODE)")
    g.add_argument("-e", "--connect", action="append", metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/10.0.0.2:7447; repeatable (env MDB_CONNECT)")
    g.add_argument("-l", "--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on; repeatable (env MDB_LISTEN)")
    g.add_argument("--robot", help=f"robot name, the <robot> key segment (default {DEFAULT_ROBOT}; env MDB_ROBOT)")


def zenoh_config(opts: BusOptions) -> zenoh.Config:
    """Build the Zenoh configuration for ``opts``, raising :class:`BusError` on bad input."""
    keys.check_segment(opts.robot, "robot")
    path = opts.zenoh_config
    try:
        if path is None:
            cfg = zenoh.Config()
        else:
            if not Path(path).is_file():
                raise BusError(f"{path}: Zenoh configuration file not found")
            cfg = zenoh.Config.from_file(str(path))
        if opts.mode:
            cfg.insert_json5("mode", json.dumps(opts.mode))
        if opts.connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
        if opts.listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    except zenoh.ZError as exc:
        raise BusError(f"{path or 'Zenoh configuration'}: {exc}") from None
    return cfg


@contextlib.contextmanager
def open_session(opts: BusOptions) -> Iterator[zenoh.Session]:
    """A Zenoh session that is closed on every path out (see the exit-hang pitfall)."""
    cfg = zenoh_config(opts)
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        where = ", ".join(opts.connect) or f"the endpoints in {opts.zenoh_config}"
        raise BusError(f"cannot open the bus ({exc}); is a router running at {where}?") from None
    try:
        yield session
    finally:
        session.close()

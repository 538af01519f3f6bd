"""Deployment files: which processes run on which host, and how they are restarted.

```toml
name = "local"
robot = "aibo"

[[hosts]]
name = "local"
router = true                      # this host runs a Zenoh router
listen = ["tcp/127.0.0.1:7447"]
connect = []                       # other hosts' routers

[[process]]
name = "gateway"
command = ["run", "robot_gateway"] # an `mdb` sub-command line
restart = "on-failure"             # always | on-failure | never
max_restarts = 5                   # given up on after this many restarts within...
restart_window_s = 60.0            # ...any window this long (0: the whole run)
```

The same file is used on every host of a LAN; ``mdb up FILE --host NAME`` starts only that
host's share.
"""

from __future__ import annotations

from pathlib import Path

from mdb.config import Config, check_choice, check_range, load
from mdb.run_context import TIMINGS

RESTART_POLICIES = ("always", "on-failure", "never")


class HostConfig(Config):
    name: str
    router: bool = True
    router_config: str = "broker_config/router.json5"
    listen: list[str] = []
    connect: list[str] = []


class ProcessConfig(Config):
    name: str
    command: list[str]
    host: str = ""                 # "": the first host
    restart: str = "on-failure"
    max_restarts: int = 5          # restarts allowed within any restart_window_s (see mdb/restart.py)
    restart_window_s: float = 60.0 # 0: max_restarts counts over the whole run
    main: bool = False             # the run ends when this process exits with 0
    env: dict[str, str] = {}

    def __post_init__(self) -> None:
        check_choice("restart", self.restart, RESTART_POLICIES)
        check_range("max_restarts", self.max_restarts, 0)
        check_range("restart_window_s", self.restart_window_s, 0.0)
        if not self.command:
            raise ValueError("command: an mdb sub-command is needed, e.g. [\"run\", \"robot_gateway\"]")


class GoalConfig(Config):
    """What the progress line counts from the perceptions: the robot reaching ``target``
    (within ``distance`` m and ``angle`` rad), shown as ``name``. No target: nothing counted."""

    target: str = ""
    distance: float = 0.35
    angle: float = 0.5
    name: str = "reached"


class Deployment(Config):
    hosts: list[HostConfig]
    process: list[ProcessConfig] = []
    name: str = "run"
    robot: str = "aibo"
    run_dir: str = "runs"
    rerun: str = "file"            # off | file | grpc:URL
    timing: str = "free"           # free | lockstep (see README: timing)
    seed: int = 0                  # the run seed every generator derives from
    stop_timeout_s: float = 10.0
    # `main` processes (the robot) start once every other service of the deployment is up
    # on the bus; after this long without them the run starts anyway (free) or fails (lockstep).
    ready_timeout_s: float = 60.0
    goal: GoalConfig = GoalConfig()

    def __post_init__(self) -> None:
        if not self.hosts:
            raise ValueError("hosts: at least one host is needed")
        names = [h.name for h in self.hosts]
        if len(set(names)) != len(names):
            raise ValueError(f"hosts: duplicate host names in {names}")
        procs = [p.name for p in self.process]
        if len(set(procs)) != len(procs):
            raise ValueError(f"process: duplicate process names in {procs}")
        for i, p in enumerate(self.process):
            if p.host and p.host not in names:
                raise ValueError(f"process[{i}].host: unknown host {p.host!r}, hosts are {names}")
        if self.rerun not in ("off", "file") and not self.rerun.startswith("grpc:"):
            raise ValueError(f"rerun: expected 'off', 'file' or 'grpc:URL', got {self.rerun!r}")
        check_choice("timing", self.timing, TIMINGS)
        check_range("ready_timeout_s", self.ready_timeout_s, 0.0)

    def host(self, name: str | None) -> HostConfig:
        if name is None:
            if len(self.hosts) > 1:
                raise ValueError(f"this deployment has hosts {[h.name for h in self.hosts]}: choose one with --host")
            return self.hosts[0]
        for h in self.hosts:
            if h.name == name:
                return h
        raise ValueError(f"--host {name!r}: not in the deployment (hosts: {[h.name for h in self.hosts]})")

    def processes_of(self, host: str) -> list[ProcessConfig]:
        first = self.hosts[0].name
        return [p for p in self.process if (p.host or first) == host]


def service_of(process: ProcessConfig) -> tuple[str, str] | None:
    """(service, instance) a process announces on the bus, for ``run SERVICE`` commands of
    the shipped services; None for anything else (the simulated robot, custom specs)."""
    from mdb.service import SERVICES

    cmd = process.command
    if len(cmd) < 2 or cmd[0] != "run" or cmd[1] not in SERVICES:
        return None
    instance = process.name
    for flag, value in zip(cmd, cmd[1:]):
        if flag == "--instance":
            instance = value
    return cmd[1], instance


def load_deployment(path: str | Path) -> Deployment:
    return load(path, Deployment)

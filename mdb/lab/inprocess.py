"""A deployment's services and its simulated robot in one process, over the in-process bus.

:class:`InProcessRun` reads the same deployment file ``mdb up`` runs: every ``run SERVICE``
process becomes the same service class, configured from the same command line, on a
runtime of its own with the same instance name, over one :class:`~mdb.localbus.LocalBus`;
the ``sim`` process becomes its :class:`~sim.world.World`, driven directly through the
gateway's :class:`~services.robot_gateway.link.RobotLink` instead of TCP. The run is in
lockstep, so it depends on its seed alone: it makes exactly the decisions
``mdb up FILE --lockstep`` makes over the real bus, with one island per model or several
(tests check both), many times faster, and without sockets, threads or a router. The
benchmarks run it over many seeds.
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from mdb import keys
from mdb import service as svc
from mdb.bus import BusOptions
from mdb.config import ConfigError, resolve_path
from mdb.deployment import Deployment, ProcessConfig, load_deployment
from mdb.digest import Digest
from mdb.localbus import BusStalled, LocalBus
from mdb.messages import Action, ModelBest, Motivation, Satisfaction
from mdb.run_context import RunContext
from mdb.runtime import Runtime

log = logging.getLogger("mdb.lab")


@dataclass
class Iteration:
    """What one iteration did, as the bus saw it."""

    seq: int
    action: dict[str, float]
    source: str
    why: str = ""
    fitness: dict[str, float] = field(default_factory=dict)   # model -> newest best's fitness
    satisfaction: float | None = None
    motivation: str = ""
    skill: str = ""
    wellbeing: float | None = None


class _Observer:
    """The lab's own eyes on the bus: actions, bests, satisfaction, motivation."""

    def __init__(self, rt: Runtime) -> None:
        self.fitness: dict[str, float] = {}
        self.action: Action | None = None
        self.satisfaction: Satisfaction | None = None
        self.motivation: Motivation | None = None
        r = rt.robot
        rt.subscribe(keys.action(r), Action, lambda m, k: setattr(self, "action", m))
        rt.subscribe(keys.model_best(r, "*", "*"), ModelBest, lambda m, k: self.fitness.__setitem__(m.model, m.fitness))
        rt.subscribe(keys.satisfaction(r), Satisfaction, lambda m, k: setattr(self, "satisfaction", m))
        rt.subscribe(keys.motivation(r), Motivation, lambda m, k: setattr(self, "motivation", m))


def _sim_config(process: ProcessConfig):
    from mdb import config as cfg
    from sim.robot import SimConfig
    from sim.robot import build_parser

    ns = build_parser().parse_args(process.command[1:])
    section = None
    if ns.config:
        ns.config = cfg.resolve_path(ns.config)
        section = "sim" if isinstance(cfg.read_toml(ns.config).get("sim"), dict) else None
    return cfg.from_args(ns, SimConfig, ns.config, section)


def world_and_robot(deployment: str | Path | Deployment):
    """The deployment's simulated world and its robot description (for evaluation episodes)."""
    from services.robot_gateway.service import robot_config

    d = deployment if isinstance(deployment, Deployment) else load_deployment(resolve_path(deployment))
    sim = next((p for p in d.process if p.command[:1] == ["sim"]), None)
    gateway = next((p for p in d.process if p.command[:2] == ["run", "robot_gateway"]), None)
    if sim is None or gateway is None:
        raise ConfigError("the deployment needs a robot_gateway and a sim process")
    spec = svc.load_spec("robot_gateway")
    conf = svc.parse(spec, gateway.command[2:], env={}).conf
    return _sim_config(sim).world, robot_config(conf)


class InProcessRun:
    """One lockstep run of ``deployment`` in this process. Use as a context manager.

    ``edit(process_name, conf) -> conf`` may change a service's configuration before it
    is built (the benchmarks' variants); ``iterations`` defaults to the sim's.
    """

    def __init__(self, deployment: str | Path | Deployment, seed: int = 0, *, run_dir: Path | None = None,
                 edit=None, period_s: float = 0.1) -> None:
        self.deployment = deployment if isinstance(deployment, Deployment) else \
            load_deployment(resolve_path(deployment))
        self.seed = seed
        self._stack = contextlib.ExitStack()
        if run_dir is None:
            run_dir = Path(self._stack.enter_context(tempfile.TemporaryDirectory(prefix="mdb-lab-")))
        self.context = RunContext(run_id=f"lab-{seed}", run_dir=run_dir, rerun="off", seed=seed,
                                  timing="lockstep")
        self.bus = LocalBus()
        self.period_s = period_s
        self.services: dict[str, Any] = {}     # process name -> the service's state object
        self.runtimes: dict[str, Runtime] = {}
        self.records: list[Iteration] = []
        self.actions = Digest()   # the same records as the simulated robot's summary digests
        self._edit = edit or (lambda name, conf: conf)
        self._build()

    # --- building ---------------------------------------------------------------------

    def _runtime(self, service: str, instance: str) -> Runtime:
        rt = Runtime(service, BusOptions(robot=self.deployment.robot), instance, run=self.context,
                     transport=self.bus.transport())
        self._stack.enter_context(rt)
        self.runtimes[instance] = rt
        return rt

    def _build(self) -> None:
        from services.robot_gateway.service import Gateway
        from sim.world import World

        sim = None
        try:
            for p in self.deployment.process:
                if p.command[:1] == ["sim"]:
                    sim = p
                    continue
                if p.command[:1] != ["run"] or len(p.command) < 2:
                    raise ConfigError(f"process {p.name!r}: the lab runs `run SERVICE` and `sim` processes only")
                spec = svc.load_spec(p.command[1])
                inv = svc.parse(spec, p.command[2:], env={"MDB_INSTANCE": p.name, **p.env})
                conf = self._edit(p.name, inv.conf)
                rt = self._runtime(spec.name, inv.instance or p.name)
                if spec.name == "robot_gateway":
                    state = Gateway(rt, conf, serve_tcp=False)
                    self.gateway = state
                else:
                    state = spec.setup(rt, conf)
                self.services[p.name] = state
                close = getattr(state, "close", None)
                if callable(close):
                    self._stack.callback(close)
                rt.ready()
            if sim is None or not hasattr(self, "gateway"):
                raise ConfigError("the deployment needs a robot_gateway and a sim process")
            self.sim = self._edit(sim.name, _sim_config(sim))
            self.world = self._stack.enter_context(World(self.sim.world))
            self.observer = _Observer(self._runtime("lab", "observer"))
            self.link = self.gateway.links[self.sim.robot]
            self.behavior = next((s for s in self.services.values() if type(s).__name__ == "Behavior"), None)
            self.dms = next((s for s in self.services.values() if type(s).__name__ == "DmsService"), None)
            self.bus.run_until_idle()
            world_seed = self.seed if self.sim.seed is None else self.sim.seed
            self.frame = self.world.reset(world_seed)
        except BaseException:
            self._stack.close()
            raise

    def service(self, name: str) -> Any:
        return self.services[name]

    # --- running ----------------------------------------------------------------------

    @property
    def iterations(self) -> int:
        return self.sim.iterations

    def step(self) -> Iteration:
        """One iteration: frame -> perception -> (the whole brain, in lockstep) -> action."""
        f = self.frame
        seq = f.seq
        self.link.sense(seq, f.time, f.image, f.sensors)
        if not self.bus.run_until(lambda: self.link.mailbox.has(seq)):
            waits = self.behavior.barrier.missing(seq) if self.behavior is not None else []
            raise BusStalled(f"iteration {seq}: no command came; the behaviour waits for: "
                             f"{'; '.join(waits) or 'nothing (no behaviour service?)'}")
        actuators, source = self.link.act(seq)
        self.actions.add([seq, {k: float(v) for k, v in sorted(actuators.items())}, source])
        self.bus.run_until_idle()
        self.bus.advance(self.period_s)
        o = self.observer
        record = Iteration(seq=seq, action=dict(actuators), source=source,
                           why=self._why(),
                           fitness=dict(o.fitness),
                           satisfaction=o.satisfaction.value if o.satisfaction and o.satisfaction.seq == seq else None,
                           motivation=o.motivation.motivation if o.motivation else "",
                           skill=o.motivation.skill if o.motivation else "",
                           wellbeing=o.motivation.wellbeing if o.motivation else None)
        self.records.append(record)
        self.frame = self.world.step(actuators)
        return record

    def _why(self) -> str:
        last = self.behavior.selection.last if self.behavior is not None else None
        return last.why if last is not None else ""

    def run(self, iterations: int | None = None) -> list[Iteration]:
        for _ in range(self.iterations if iterations is None else iterations):
            self.step()
        return self.records

    def catches(self) -> list[int]:
        from sim.records import iterations_of

        return iterations_of(self.world.events, "catch")

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> "InProcessRun":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def replace_config(conf, **changes):
    """A configuration with some fields changed (nested ones as ``a__b=value``)."""
    nested: dict[str, dict] = {}
    flat = {}
    for name, value in changes.items():
        head, _, rest = name.partition("__")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[name] = value
    for head, sub in nested.items():
        flat[head] = replace_config(getattr(conf, head), **sub)
    return msgspec.structs.replace(conf, **flat)

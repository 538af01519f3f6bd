"""The behaviour process: the current models, action selection by imagination, and (when
configured) behaviour evolution shipped to the gateway's reactive executor."""

from __future__ import annotations

import numpy as np
import rerun as rr

from mdb import keys
from mdb.config import Config, check_choice, check_range, resolve_path
from mdb.division import DivisionConfig, divide
from mdb.messages import BehaviorCurrent, Command, ModelBest, Perception, StmSnapshot, StmVersion
from mdb.robot_config import load_robot
from mdb.runtime import Runtime
from mdb.service import ServiceSpec
from mdb.trace import Tracer, open_recording
from services.behavior.controllers import ControllerConfig, ControllerEvolver
from services.behavior.imagination import Imagination
from services.behavior.models import CurrentModels

NAME = "behavior"


class BehaviorConfig(Config):
    robot_config: str = "deploy/robots/aibo.toml"
    division: DivisionConfig = DivisionConfig()   # must be the memory's division
    actuator: str = "angular_speed"
    candidates: int = 11                          # actions imagined per decision
    selection: str = "direct"                     # direct: command each iteration; evolved: ship controllers
    explore_iterations: int = 30                  # epsilon decays from epsilon_start to epsilon_end over these
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    controller: ControllerConfig = ControllerConfig()
    evolve_every_s: float = 0.5
    seed: int = 0
    query_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        check_choice("selection", self.selection, ["direct", "evolved"])
        check_range("candidates", self.candidates, 2, 1001)
        check_range("explore_iterations", self.explore_iterations, 0)


class Behavior:
    def __init__(self, rt: Runtime, conf: BehaviorConfig) -> None:
        self.rt, self.conf = rt, conf
        robot = load_robot(resolve_path(conf.robot_config))
        self.division = divide(robot, conf.division)
        if conf.actuator not in robot.actuator_ranges():
            raise ValueError(f"actuator: {conf.actuator!r} is not an actuator of the robot")
        lo, hi = robot.actuator_ranges()[conf.actuator]
        self.actions = np.linspace(lo, hi, conf.candidates)
        self.defaults = robot.actuator_defaults()
        self.required = set(robot.perception_ranges())
        self.models = CurrentModels({m: s.n_inputs for m, s in self.division.models.items()})
        self.imagination = Imagination(self.division, self.models, conf.actuator)
        self.rng = np.random.default_rng(conf.seed)
        self.decisions = 0
        self.tracer = Tracer(open_recording(f"{NAME}-{rt.instance}"))
        r = rt.robot
        self.command_pub = rt.publisher(keys.command(r), express=True)
        rt.subscribe(keys.model_best(r, "*", "*"), ModelBest, self._on_best)
        rt.subscribe(keys.stm_version(r, "*"), StmVersion, self._on_version)
        if conf.selection == "direct":
            rt.subscribe(keys.perception(r), Perception, self._on_perception)
        else:
            self._setup_evolution(robot)
        for model in self.division.models:  # the memory may already hold data
            rt.call_soon(self._fetch, model)

    # --- models ---------------------------------------------------------------------

    def _on_best(self, best: ModelBest, key: str) -> None:
        if best.model not in self.models.slots:
            return  # another division's model (e.g. an experiment with more targets)
        try:
            if self.models.offer(best.model, best.genome):
                self.rt.count("model_swaps")
        except ValueError as exc:
            self.rt.reject(key, str(exc))

    def _on_version(self, v: StmVersion, key: str) -> None:
        if v.model in self.models.slots and v.version != self.models.slots[v.model].version:
            self._fetch(v.model)

    def _fetch(self, model: str) -> None:
        selector = keys.stm(self.rt.robot, model)
        for snap in self.rt.query(selector, StmSnapshot, self.conf.query_timeout_s):
            if snap.inputs.cols != self.division.models[model].n_inputs:
                self.rt.reject(selector, f"StmSnapshot: {snap.inputs.cols} inputs, model {model} has "
                                         f"{self.division.models[model].n_inputs}")
                continue
            self.models.new_snapshot(model, snap.version, snap.inputs.array(), snap.targets.array())
            self._trace_fig3(model, snap.version)
        self.rt.set_status(models={m: {"version": s.version, "score": s.score if np.isfinite(s.score) else None,
                                       "swaps": s.swaps} for m, s in self.models.slots.items()})

    def _trace_fig3(self, model: str, version: int) -> None:
        """The paper's Fig. 3: the STM's targets against the current model's outputs."""
        slot = self.models.slots[model]
        if slot.current is None or not self.tracer.enabled:
            return
        from mdb.genome import forward

        idx = np.arange(len(slot.y), dtype=np.float32)
        stm = np.column_stack([idx, slot.y[:, 0]])
        pred = np.column_stack([idx, forward(slot.current, slot.x)[:, 0]])

        def log(rec: rr.RecordingStream) -> None:
            rec.set_time("stm_version", sequence=version)
            rec.log(f"behavior/stm_vs_model/{model}", rr.LineStrips2D(
                [stm, pred], colors=[(200, 200, 200), (40, 40, 40)], labels=["STM", "model"]))

        self.tracer.submit(log)

    # --- direct action selection -----------------------------------------------------

    def _epsilon(self) -> float:
        c = self.conf
        if self.decisions >= c.explore_iterations:
            return c.epsilon_end
        frac = self.decisions / max(c.explore_iterations, 1)
        return c.epsilon_start + (c.epsilon_end - c.epsilon_start) * frac

    def _on_perception(self, p: Perception, key: str) -> None:
        missing = sorted(self.required - set(p.sensors))
        if missing:
            self.rt.reject(key, f"Perception: missing sensors {missing}")
            return  # no command: the gateway's reactive executor acts on its own
        others = {k: v for k, v in self.defaults.items() if k != self.conf.actuator}
        imagined = self.imagination.imagine(p, self.actions, others)
        explore = self.rng.random() < self._epsilon()
        if imagined is None or explore:
            value, why = float(self.rng.choice(self.actions)), ("explore" if imagined is not None else "no_model")
        else:
            value, why = float(self.actions[imagined.best]), "imagined"
        self.decisions += 1
        self.rt.count(f"decisions.{why}")
        if self.decisions % 50 == 0:
            self.rt.log.info("%d decisions: %s", self.decisions,
                             {k: self.rt.counter(f"decisions.{k}") for k in ("imagined", "explore", "no_model")})
        self.command_pub.put(Command(seq=p.seq, actuators={self.conf.actuator: value}, stamp=p.stamp, by=why))
        sat = None if imagined is None else imagined.satisfaction.copy()

        def log(rec: rr.RecordingStream) -> None:
            rec.set_time("iteration", sequence=p.seq)
            rec.log("behavior/command", rr.Scalars(value))
            rec.log("behavior/decision", rr.TextLog(why))
            if sat is not None:
                rec.log("behavior/candidates", rr.BarChart(sat))
                rec.log("behavior/predicted_satisfaction", rr.Scalars(float(sat.max())))

        self.tracer.submit(log)

    # --- behaviour evolution -----------------------------------------------------------

    def _setup_evolution(self, robot) -> None:
        sat = next(s for s in self.division.models.values() if s.kind == "satisfaction")
        self.controller_inputs = list(sat.inputs)
        self.evolver = ControllerEvolver(self.division, self.models, self.conf.actuator, self.controller_inputs,
                                         self.conf.controller, self.conf.seed)
        self.shipped = None
        self.version = 0
        self.behavior_pub = self.rt.publisher(keys.behavior_current(self.rt.robot))
        self.rt.every(self.conf.evolve_every_s, self._evolve)

    def _starts(self) -> np.ndarray | None:
        """Imagined start states: the STM inputs of a model that reads the controller's inputs."""
        for spec in self.evolver.dynamics:
            slot = self.models.slots[spec.id]
            if len(slot.x):
                cols = [spec.inputs.index(n) for n in self.controller_inputs if n in spec.inputs]
                if len(cols) == len(self.controller_inputs):
                    return slot.x[:, cols]
        return None

    def _evolve(self) -> None:
        starts = self._starts()
        if starts is None or not self.evolver.ready():
            return
        genome, fitness = self.evolver.evolve(starts)
        shipped_now = self.evolver.score(self.shipped, starts) if self.shipped is not None else -np.inf
        self.rt.count("controller_generations", self.conf.controller.generations)
        if fitness > shipped_now:  # better on the current models: replace the reactive behaviour
            self.shipped = genome
            self.version += 1
            self.behavior_pub.put(BehaviorCurrent(
                genome=self.evolver.export(genome), inputs=self.controller_inputs, outputs=[self.conf.actuator],
                fitness=fitness, version=self.version,
                models={m: s.version for m, s in self.models.slots.items()}))
            self.rt.count("behaviors_shipped")
            self.rt.set_status(behavior_version=self.version, behavior_fitness=fitness)

    def close(self) -> None:
        self.tracer.close()


def setup(rt: Runtime, conf: BehaviorConfig) -> Behavior:
    return Behavior(rt, conf)


SPEC = ServiceSpec(name=NAME, summary="current models, action selection by imagination, behaviour evolution",
                   config=BehaviorConfig, setup=setup, nice=0)

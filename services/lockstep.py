"""The MDB's services' logic composed in one process, in lockstep: for reproducible
experiments and benchmarks (bench/learning.py) and for tests of learning dynamics.

Each iteration: the sim's frame goes through the gateway's link (perception package and
reactive executor), the DMS's satisfaction, the memory (pairs, STMs); every model's island
runs ``generations`` generations on its newest STM; the behaviour's coherent current models
take the islands' bests; and the behaviour chooses the next action by imagination. The
same code runs in the services; only the bus between them is left out, so that a run
depends on its seed alone (the distributed lockstep of DESIGN.md section 4 needs the bus).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mdb.config import resolve_path
from mdb.division import DivisionConfig
from mdb.messages import Action, ModelBest, Perception, Satisfaction
from mdb.robot_config import load_robot
from services.behavior.imagination import Imagination
from services.behavior.models import CurrentModels
from services.dms.core import DmsConfig, satisfaction
from services.evolver.algorithms import AlgorithmConfig
from services.evolver.island import Island, IslandConfig
from services.memory.core import Memory, MemoryConfig
from services.memory.ltm import Ltm
from services.memory.stm import StmConfig
from services.robot_gateway.link import RobotLink
from sim.world import World, WorldConfig


@dataclass
class LockstepConfig:
    seed: int = 0
    division: DivisionConfig = field(default_factory=lambda: DivisionConfig(
        action_inputs=["angular_speed"], targets=["ball"], internal=False, max_change={"ball_distance": 0.3}))
    stm: StmConfig = field(default_factory=lambda: StmConfig(capacity=20))
    island: IslandConfig = field(default_factory=lambda: IslandConfig(
        hidden=(4,), algorithm=AlgorithmConfig(name="jade", population=20)))
    generations: int = 20
    explore_iterations: int = 20
    candidates: int = 11
    robot_config: str = "deploy/robots/aibo.toml"
    world: WorldConfig = field(default_factory=WorldConfig)
    ltm_seeding: bool = False     # on a change of motivation, seed every island from the LTM
    ltm_seeds: int = 3


@dataclass
class Record:
    iteration: int
    action: float
    how: str
    fitness: dict[str, float]


class Lockstep:
    def __init__(self, config: LockstepConfig, motivation: str = "play") -> None:
        self.c = config
        self.motivation = motivation
        robot = load_robot(resolve_path(config.robot_config))
        self._tmp = tempfile.TemporaryDirectory()
        self.memory = Memory(MemoryConfig(division=config.division, stm=config.stm), robot,
                             Ltm(Path(self._tmp.name) / "ltm.sqlite"))
        self.memory.motivation = motivation
        self.islands = {m: Island(IslandConfig(**{**_fields(config.island), "seed": config.seed * 100 + i}),
                                  spec.n_inputs)
                        for i, (m, spec) in enumerate(self.memory.models.items())}
        self.models = CurrentModels({m: s.n_inputs for m, s in self.memory.models.items()})
        self.imagination = Imagination(self.memory.division, self.models, "angular_speed")
        self._perceptions: list[Perception] = []
        self.link = RobotLink("aibo", robot, self._perceptions.append, lambda a: None, command_timeout_s=0.0)
        self.world = World(config.world)
        self.frame = self.world.reset(config.seed)
        lo, hi = robot.actuator_ranges()["angular_speed"]
        self.actions = np.linspace(lo, hi, config.candidates)
        self.rng = np.random.default_rng(config.seed)
        self.dms = DmsConfig()
        self.previous: Action | None = None
        self.iteration = 0
        self.records: list[Record] = []

    def set_motivation(self, motivation: str) -> None:
        """The DMS's dominant motivation changes: as the evolver service does, islands are
        seeded with the LTM's best models for the current STM (when configured)."""
        if motivation == self.motivation:
            return
        self.motivation = motivation
        self.memory.motivation = motivation
        if not self.c.ltm_seeding:
            return
        for model, island in self.islands.items():
            if island.ready:
                reply = self.memory.ltm_best(model, self.c.ltm_seeds)
                island.seed([e.genome for e in reply.entries if island.fits(e.genome) is None])

    def step(self) -> Record:
        f = self.frame
        self.link.iteration(f["seq"], f["time"], f["camera"]["data"], f["sensors"])
        p = self._perceptions[-1]
        self.memory.add_perception(p)
        self.memory.add_satisfaction(Satisfaction(seq=p.seq, value=satisfaction(self.motivation, p, self.previous, self.dms),
                                                  motivation=self.motivation))
        fitness = {}
        for model, island in self.islands.items():
            snap = self.memory.stms[model].snapshot()
            if len(snap.inputs) < 3:
                continue
            if snap.version != island.stm_version:
                island.set_stm(snap.version, snap.inputs, snap.targets)
            for _ in range(self.c.generations):
                island.step()
            genome, fitness[model] = island.best()
            # The memory sees every best, as on the bus, and keeps the successful, stable ones.
            self.memory.on_model_best(ModelBest(model=model, worker="lockstep", genome=genome,
                                                fitness=fitness[model], stm_version=snap.version,
                                                generation=island.generation))
            self.models.offer(model, genome)
            self.models.new_snapshot(model, snap.version, snap.inputs, snap.targets)
        explore = self.rng.random() < max(0.05, 1.0 - self.iteration / max(self.c.explore_iterations, 1))
        imagined = self.imagination.imagine(p, self.actions, {"linear_speed": 0.1})
        if imagined is None or explore:
            a, how = float(self.rng.choice(self.actions)), "explore" if imagined is not None else "no_model"
        else:
            a, how = float(self.actions[imagined.best]), "imagined"
        action = Action(seq=p.seq, stamp=p.stamp, actuators={"angular_speed": a, "linear_speed": 0.1})
        self.memory.add_action(action)
        self.previous = action
        self.frame = self.world.step(action.actuators)
        self.iteration += 1
        record = Record(self.iteration, a, how, fitness)
        self.records.append(record)
        return record

    def catches(self) -> list[int]:
        return [e["iteration"] for e in self.world.events if e["event"] == "catch"]

    def close(self) -> None:
        self.world.close()
        self.memory.ltm.close()
        self._tmp.cleanup()


def _fields(config) -> dict:
    return {f: getattr(config, f) for f in config.__struct_fields__}


def reference_catches(controller: str, seed: int, iterations: int, max_w: float = 0.25) -> list[int]:
    """Catch iterations of a reference controller on the same seeded world: ``oracle``
    (steers with the ground-truth bearing) or ``random``."""
    rng = np.random.default_rng(seed)
    with World(WorldConfig(seed=seed)) as w:
        w.reset(seed)
        for _ in range(iterations):
            if controller == "oracle":
                a = float(np.clip(w.truth.ball_bearing, -max_w, max_w))
            else:
                a = float(rng.uniform(-max_w, max_w))
            w.step({"angular_speed": a})
        return [e["iteration"] for e in w.events if e["event"] == "catch"]


def iterations_to_first_catch(controller, seed: int, cap: int) -> int:
    """Iterations until the first catch of a fresh seeded world's first ball (capped).

    ``controller(world, perception) -> angular speed``; the perception comes from the
    gateway's perception package, as the learner sees it."""
    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    seen: list[Perception] = []
    link = RobotLink("eval", robot, seen.append, lambda a: None, command_timeout_s=0.0)
    with World(WorldConfig(seed=seed)) as w:
        frame = w.reset(seed)
        for i in range(1, cap + 1):
            link.iteration(frame["seq"], frame["time"], frame["camera"]["data"], frame["sensors"])
            frame = w.step({"angular_speed": controller(w, seen[-1])})
            if w.truth.catches:
                return i
            if any(e["event"] == "lost" for e in w.events):
                return cap
    return cap

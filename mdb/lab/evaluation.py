"""Competence: how well the models learned in the first k iterations drive the robot.

The metric (docs/experiment.md):

- Evaluation placements: (distance, bearing) pairs drawn from a placement seed, distance
  uniform in [0.8, 1.5] m, |bearing| uniform in [10, 28] degrees, sides alternating. The
  robot stands at the arena's centre; an episode ends at the first catch, a loss, or
  after 30 iterations (the cap). T is the iterations to the catch (the cap if none).
- Per placement: T_oracle (steering with the true bearing, clipped to the actuator's
  range), T_random (mean of 5 uniform-random controllers with fixed seeds), T_learner
  (the models frozen, driven by the behaviour's own decision code, exploration off).
  Score = (T_random - T_learner) / (T_random - T_oracle), clipped to [-1, 1.5]: 0 is
  random, 1 the oracle. Competence = the mean score; competent means >= 0.8.
- Baselines printed with every figure, valid only while straight < 0.3, wrong sign < 0.1
  and a proportional controller on the perceived angle > 0.85.
- Iterations to competence: the smallest checkpoint k from which competence stays >= 0.8
  at every later checkpoint ("held from"); "first reached" beside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mdb.division import Division
from mdb.messages import Action, BehaviorCurrent, Perception
from mdb.robot_config import RobotConfig
from services.behavior.imagination import Imagination
from services.behavior.models import CurrentModels
from services.behavior.selection import NO_EXPLORATION, ActionSelection
from services.dms.core import DmsConfig, satisfaction
from services.memory.core import make_sample
from services.memory.pairs import Pair
from services.robot_gateway.executor import ReactiveExecutor
from services.robot_gateway.link import RobotLink
from sim.reference import oracle_action
from sim.world import World, WorldConfig

DISTANCE_M = (0.8, 1.5)
BEARING_DEG = (10.0, 28.0)
CAP = 30
RANDOM_CONTROLLERS = 5
COMPETENT = 0.8
SCORE_RANGE = (-1.0, 1.5)
VALIDITY = {"straight": ("<", 0.3), "wrong_sign": ("<", 0.1), "proportional": (">", 0.85)}
PROPORTIONAL_GAIN = 1.0   # rad/s per rad of perceived bearing

Controller = Callable[[World, Perception], float]   # -> angular speed


@dataclass(frozen=True)
class Placement:
    distance: float   # m, camera to ball
    bearing: float    # rad, positive to the left


def placements(seed: int, n: int = 22) -> list[Placement]:
    """The evaluation placements of ``seed``: sides alternate, left first."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        d = float(rng.uniform(*DISTANCE_M))
        b = math.radians(float(rng.uniform(*BEARING_DEG)))
        out.append(Placement(d, b if i % 2 == 0 else -b))
    return out


# --- controllers ---------------------------------------------------------------------------


def oracle(world: World, p: Perception) -> float:
    return oracle_action(world)


def straight(world: World, p: Perception) -> float:
    return 0.0


def _proportional(gain: float) -> Controller:
    def control(world: World, p: Perception) -> float:
        w = world.config.max_angular_speed
        angle = p.sensors.get("ball_angle", 0.0) if p.visible.get("ball") else 0.0
        return float(np.clip(gain * angle, -w, w))
    return control


proportional = _proportional(PROPORTIONAL_GAIN)
wrong_sign = _proportional(-PROPORTIONAL_GAIN)


def random_controller(seed: int) -> Controller:
    rng = np.random.default_rng(seed)

    def control(world: World, p: Perception) -> float:
        w = world.config.max_angular_speed
        return float(rng.uniform(-w, w))
    return control


class TrueSatisfaction(Imagination):
    """Imagination whose satisfaction model is the truth: the DMS's own satisfaction
    function applied to each candidate's predicted perception (the target's visibility
    taken as it is now). With the learned world models it tells whether a set of models
    that drives badly does so because of its satisfaction model or its world models."""

    def __init__(self, division: Division, models: CurrentModels, actuator: str, clamp_to_support: bool,
                 dms: DmsConfig, motivation: str, clamp_predictions: bool = False) -> None:
        super().__init__(division, models, actuator, clamp_to_support, clamp_predictions=clamp_predictions)
        self.dms, self.truth_of = dms, motivation

    def score(self, p: Perception, predicted: dict[str, np.ndarray]) -> np.ndarray:
        n = len(next(iter(predicted.values())))
        return np.array([satisfaction(self.truth_of, Perception(seq=p.seq, stamp=p.stamp, visible=p.visible,
                                                                 sensors={k: float(v[i]) for k, v in predicted.items()}),
                                      self.dms) for i in range(n)])


def frozen_controller(models: dict[str, object], division: Division, actions: np.ndarray,
                      other_actions: dict[str, float], actuator: str = "angular_speed",
                      seed: int = 0, motivation: str = "", support: dict[str, np.ndarray] | None = None,
                      true_satisfaction: DmsConfig | None = None,
                      clamp_satisfaction: frozenset[str] = frozenset(),
                      targets: dict[str, np.ndarray] | None = None) -> Controller:
    """The behaviour's own decision code on frozen models, exploration off; ``motivation``:
    the one the satisfaction model was learned under (it says which inputs it reads);
    ``support``: per world model, the inputs of its newest STM snapshot, to clamp to
    (the behaviour's ``clamp_to_support``; None: unclamped); ``true_satisfaction``: the
    DMS configuration whose satisfaction function, under ``motivation``, replaces the
    learned satisfaction model (:class:`TrueSatisfaction`; None: the learned one);
    ``clamp_satisfaction``: the satisfaction inputs clamped to the range of the satisfaction
    model's snapshot in ``support`` (the behaviour's option of that name); ``targets``: per
    world model, the targets of its newest STM snapshot, to clamp its answers to (the
    behaviour's ``clamp_predictions``; None: unclamped)."""
    frozen = CurrentModels.of(division)
    for model, genome in models.items():
        if genome is not None:
            frozen.slots[model].current = genome
        frozen.slots[model].motivation = motivation
    for model, x in (support or {}).items():
        frozen.slots[model].x = np.asarray(x, np.float32).copy()
    for model, y in (targets or {}).items():
        frozen.slots[model].y = np.asarray(y, np.float32).copy()
    clamp_world = any(division.models[m].kind != "satisfaction" for m in support or {})
    imagination = Imagination(division, frozen, actuator, clamp_world, clamp_satisfaction, targets is not None) \
        if true_satisfaction is None else \
        TrueSatisfaction(division, frozen, actuator, clamp_world, true_satisfaction, motivation, targets is not None)
    selection = ActionSelection(imagination, actions, other_actions, NO_EXPLORATION, np.random.default_rng(seed))
    return lambda world, p: selection.decide(p).value


def model_support(behavior) -> dict[str, np.ndarray] | None:
    """What ``frozen_controller`` clamps a behaviour's models to: the world and internal
    models' newest STM snapshots' inputs, when the behaviour clamps (``clamp_to_support``),
    and the satisfaction model's, when it clamps that (``clamp_satisfaction``)."""
    clamp_world, clamp_satisfaction = behavior.conf.clamp_to_support, bool(behavior.conf.clamp_satisfaction)
    if not (clamp_world or clamp_satisfaction):
        return None
    return {m: s.x for m, s in behavior.models.slots.items() if len(s.x) and
            (clamp_satisfaction if behavior.division.models[m].kind == "satisfaction" else clamp_world)}


def model_targets(behavior) -> dict[str, np.ndarray] | None:
    """What ``frozen_controller`` clamps a behaviour's world and internal models' answers to:
    their newest STM snapshots' targets, when the behaviour clamps them (``clamp_predictions``)."""
    if not behavior.conf.clamp_predictions:
        return None
    return {m: s.y for m, s in behavior.models.slots.items()
            if len(s.y) and behavior.division.models[m].kind != "satisfaction"}


def shipped_controller(behavior: BehaviorCurrent, robot: RobotConfig, actuator: str = "angular_speed") -> Controller:
    """A controller the behaviour shipped, run by the gateway's own reactive executor (as
    on the robot: no command, the controller drives)."""
    executor = ReactiveExecutor(robot.actuator_ranges(), robot.actuator_defaults(), "behavior",
                                set(robot.perception_ranges()))
    executor.set_behavior(behavior)
    return lambda world, p: executor.decide(p, None)[0][actuator]


# --- episodes --------------------------------------------------------------------------------


@dataclass
class FreshData:
    """Pairs seen while evaluating, turned into each world model's samples as the memory would."""

    division: Division
    pairs: list[Pair] = field(default_factory=list)

    def mse(self, models: dict[str, object]) -> dict[str, float]:
        from mdb.genome import mse

        out = {}
        for model, spec in self.division.models.items():
            if spec.kind == "satisfaction" or models.get(model) is None:
                continue
            rows = [s for p in self.pairs if (s := make_sample(self.division, spec, p)[0]) is not None]
            if rows:
                x = np.stack([r[0] for r in rows])
                y = np.stack([r[1] for r in rows]).astype(np.float32)
                out[model] = mse(models[model], x, y)
        return out


class Episodes:
    """Evaluation episodes on one reused world, seen through the gateway's perception."""

    def __init__(self, world: WorldConfig, robot: RobotConfig, cap: int = CAP) -> None:
        self.world = World(world)
        self.robot, self.cap = robot, cap

    def run(self, placement: Placement, controller: Controller, fresh: FreshData | None = None) -> int:
        """Iterations until the first catch; the cap after a loss or without a catch."""
        seen: list[Perception] = []
        link = RobotLink("eval", self.robot, seen.append, lambda a: None)
        frame = self.world.reset(0, placement=(placement.distance, placement.bearing))
        previous: tuple[Perception, Action] | None = None
        for i in range(1, self.cap + 1):
            p = link.sense(frame.seq, frame.time, frame.image, frame.sensors)
            if fresh is not None and previous is not None:
                fresh.pairs.append(Pair(previous[0].seq, previous[0], previous[1], p))
            w = controller(self.world, p)
            applied = {"angular_speed": w, "linear_speed": self.world.config.linear_speed}
            link.applied(applied)
            previous = (p, Action(seq=p.seq, stamp=p.stamp, actuators=applied))
            frame = self.world.step({"angular_speed": w})
            events = {e.kind for e in self.world.events}
            if "catch" in events:
                return i
            if "lost" in events:
                return self.cap
        return self.cap

    def close(self) -> None:
        self.world.close()


@dataclass
class Reference:
    """The oracle's and the random controllers' times on a set of placements."""

    placements: list[Placement]
    oracle: list[int]
    random: list[float]

    @classmethod
    def measure(cls, episodes: Episodes, where: list[Placement]) -> "Reference":
        o = [episodes.run(p, oracle) for p in where]
        r = [float(np.mean([episodes.run(p, random_controller(s)) for s in range(RANDOM_CONTROLLERS)]))
             for p in where]
        return cls(where, o, r)

    def scores(self, times: list[int]) -> list[float]:
        out = []
        for t, o, r in zip(times, self.oracle, self.random):
            span = r - o
            score = (r - t) / span if span > 0 else 0.0
            out.append(float(np.clip(score, *SCORE_RANGE)))
        return out

    def competence(self, episodes: Episodes, controller: Controller, fresh: FreshData | None = None) -> float:
        return float(np.mean(self.scores([episodes.run(p, controller, fresh) for p in self.placements])))

    def baselines_from(self, times: dict[str, list[int]]) -> dict[str, dict]:
        """The three sanity baselines, each with whether it meets its validity condition, from
        their times on :attr:`placements` (in that order; measured by the caller, possibly
        in pieces on several processes)."""
        out = {}
        for name in baseline_controllers():
            value = float(np.mean(self.scores(times[name])))
            op, bound = VALIDITY[name]
            out[name] = {"competence": value, "valid": value < bound if op == "<" else value > bound,
                         "condition": f"{op} {bound}"}
        return out


def baseline_controllers() -> dict[str, Controller]:
    return {"straight": straight, "wrong_sign": wrong_sign, "proportional": proportional}


def held_from(curve: dict[int, float], threshold: float = COMPETENT) -> tuple[int | None, int | None, bool]:
    """(held from, first reached, fell back) of a competence curve {k: competence}."""
    ks = sorted(curve)
    first = next((k for k in ks if curve[k] >= threshold), None)
    held = None
    for i, k in enumerate(ks):
        if all(curve[j] >= threshold for j in ks[i:]):
            held = k
            break
    fell_back = first is not None and held != first
    return held, first, fell_back

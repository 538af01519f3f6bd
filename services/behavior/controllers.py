"""The behaviour service's side of behaviour evolution (pure logic, no bus).

The controllers themselves evolve on controller islands (evolvers of the behaviour id
``b_<actuator>``, :mod:`services.evolver.behaviors`), as many as are started, anywhere on
the LAN. This builds what they evolve in, a :class:`~mdb.messages.BehaviorContext` of the
models current here, and judges what they send back: each candidate is re-scored on the
models current when it arrives (the coherence protocol of the models, applied to
behaviours), and it replaces the shipped controller only if it is better there.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from mdb.config import Config, check_range
from mdb.controllers import ImaginedModel, ImaginedWorld, export, rollout, satisfaction_support
from mdb.division import Division, behavior_id
from mdb.genome import Genome
from mdb.messages import BehaviorContext, ContextModel, Matrix
from services.behavior.models import CurrentModels


class ControllerConfig(Config):
    # Imagined steps a controller is judged over (sent to the islands with each context).
    horizon: int = 5
    # Behaviours in the LTM: whenever the shipped controllers have driven `store_after`
    # iterations in a row under one motivation with a higher mean satisfaction than this
    # service has seen under it, the one driving now is stored (controllers follow each
    # other quickly, each a descendant of the last, so the window spans several). The
    # controller islands recall them at a change of motivation (`[evolver] ltm_seeds`).
    ltm: bool = True
    store_after: int = 10
    # Probation (0: off): a shipped controller that obtains, over its last `probation`
    # driven iterations, less than `withdraw_below` times the mean satisfaction of the
    # `probation` iterations before it was shipped is withdrawn: the behaviour decides
    # directly again (exploring, searching) for `probation` decisions, and the next
    # controller must be imagined better than the withdrawn one. A controller is judged in
    # the models, which it can exploit; one that turns the robot away from its target
    # explores no more, so the data that would correct the models never comes. The window
    # spans about two catches of the paper task (10 iterations each): over 10, the few
    # iterations with the ball out of view after the teacher re-places it were enough to
    # withdraw a controller that served.
    probation: int = 20
    withdraw_below: float = 0.5

    def __post_init__(self) -> None:
        check_range("horizon", self.horizon, 1, 1000)
        check_range("store_after", self.store_after, 1, 1_000_000)
        check_range("probation", self.probation, 0, 1_000_000)
        check_range("withdraw_below", self.withdraw_below, 0.0, 1.0)


class Probation:
    """Whether the shipped controller serves in reality, from the satisfactions obtained
    (taken in ``seq`` order, so the verdict does not depend on the bus's timing)."""

    def __init__(self, window: int, below: float) -> None:
        self.window, self.below = window, below
        self.recent: deque[float] = deque(maxlen=max(window, 1))   # whoever drove
        self.driven: deque[float] = deque(maxlen=max(window, 1))   # since the shipped controller drives
        self.baseline: float | None = None

    def shipped(self) -> None:
        """A new controller drives from now on: the bar is what was obtained before it."""
        full = self.window and len(self.recent) == self.window
        self.baseline = float(np.mean(self.recent)) if full else None
        self.driven.clear()

    def obtained(self, value: float, driving: bool) -> bool:
        """Record one satisfaction; True when the driving controller should be withdrawn."""
        self.recent.append(value)
        if not driving or self.baseline is None:
            return False
        self.driven.append(value)
        return len(self.driven) == self.window and float(np.mean(self.driven)) < self.below * self.baseline

    def withdrawn(self) -> None:
        self.baseline = None
        self.driven.clear()


class Controllers:
    def __init__(self, division: Division, models: CurrentModels, actuator: str, config: ControllerConfig,
                 clamp_to_support: bool = False, clamp_satisfaction: frozenset[str] = frozenset()) -> None:
        self.division, self.models, self.actuator, self.config = division, models, actuator, config
        self.clamp_to_support = clamp_to_support
        self.clamp_satisfaction = frozenset(clamp_satisfaction)
        self.behavior = behavior_id(actuator)
        specs = division.models.values()
        self.satisfaction = next(s for s in specs if s.kind == "satisfaction")
        self.inputs = list(self.satisfaction.inputs)   # a controller reads what satisfaction reads
        self.dynamics = [s for s in specs if s.kind in ("world", "internal") and set(s.outputs) <= set(self.inputs)]

    def ready(self) -> bool:
        """Every model a controller is imagined with has a current network."""
        return all(self.models.get(s.id) is not None for s in [*self.dynamics, self.satisfaction])

    def starts(self) -> np.ndarray | None:
        """Imagined start states: the STM inputs of a world model that reads every input of
        the controller, or else (several sensor groups, e.g. ball and dock, each its own
        models) the satisfaction model's, whose inputs are the controller's."""
        for spec in self.dynamics:
            slot = self.models.slots[spec.id]
            if len(slot.x):
                cols = [spec.inputs.index(n) for n in self.inputs if n in spec.inputs]
                if len(cols) == len(self.inputs):
                    return slot.x[:, cols]
        slot = self.models.slots[self.satisfaction.id]
        if not len(slot.x):
            return None
        folds = self.division.satisfaction_folds
        if folds is None or not folds.any():
            return slot.x
        # Its samples hold the folded inputs' magnitude: start on either side of them.
        return np.concatenate([slot.x, slot.x * np.where(folds, -1.0, 1.0).astype(slot.x.dtype)])

    def support(self, spec) -> tuple[np.ndarray, np.ndarray] | None:
        """The range of each input of world or internal model ``spec`` in its newest STM
        snapshot, when the behaviour clamps to it (None without, or before a snapshot); of
        the satisfaction model, that of the inputs ``clamp_satisfaction`` names."""
        x = self.models.slots[spec.id].x
        if spec.kind == "satisfaction":
            return satisfaction_support(x, spec.inputs, self.clamp_satisfaction)
        if not self.clamp_to_support or not len(x) or x.shape[1] != len(spec.inputs):
            return None
        return x.min(0).astype(np.float32), x.max(0).astype(np.float32)

    def _magnitude(self, spec) -> list[str]:
        """The inputs ``spec`` reads as their magnitude: the satisfaction model's folded ones."""
        folds = self.division.satisfaction_folds
        if spec.kind != "satisfaction" or folds is None:
            return []
        return [n for n, fold in zip(spec.inputs, folds) if fold]

    def world(self) -> ImaginedWorld:
        def model(spec) -> ImaginedModel:
            return ImaginedModel(self.models.get(spec.id), tuple(spec.inputs), tuple(spec.outputs), self.support(spec),
                                 spec.predicts_change, tuple(self._magnitude(spec)))

        return ImaginedWorld(tuple(self.inputs), self.actuator, tuple(model(s) for s in self.dynamics),
                             model(self.satisfaction))

    def context(self, round_: int, starts: np.ndarray, motivation: str = "") -> BehaviorContext:
        """What the islands evolve in: the current models (:meth:`ready` must hold)."""
        def model(spec) -> ContextModel:
            support = self.support(spec)
            low, high = ([float(v) for v in b] for b in support) if support else ([], [])
            return ContextModel(model=spec.id, genome=self.models.get(spec.id), inputs=list(spec.inputs),
                                outputs=list(spec.outputs), stm_version=max(self.models.slots[spec.id].version, 0),
                                low=low, high=high, predicts_change=list(spec.predicts_change),
                                magnitude=self._magnitude(spec))

        return BehaviorContext(behavior=self.behavior, round=round_, actuator=self.actuator, inputs=self.inputs,
                               dynamics=[model(s) for s in self.dynamics], satisfaction=model(self.satisfaction),
                               starts=Matrix.of(starts), horizon=self.config.horizon, motivation=motivation)

    def check(self, genome: Genome) -> None:
        """Raise ``ValueError`` if ``genome`` cannot be a controller here."""
        if genome.n_inputs != len(self.inputs) or genome.n_outputs != 1 or len(genome.layers) < 3:
            raise ValueError(f"ModelBest: network {genome.layers} is not a controller of {self.behavior} "
                             f"({len(self.inputs)} inputs, a hidden layer, 1 output)")
        if (genome.activation, genome.output_activation) != ("tanh", "linear"):
            raise ValueError(f"ModelBest: a controller is tanh with a linear output, got "
                             f"{genome.activation}/{genome.output_activation}")

    def score(self, genomes: list[Genome], starts: np.ndarray) -> np.ndarray:
        """Mean imagined satisfaction of each controller on the models current now."""
        world = self.world()
        out = np.empty(len(genomes))
        for i, g in enumerate(genomes):   # architectures may differ from island to island
            out[i] = rollout(world, g.layers, g.vector()[None, :], starts, self.config.horizon)[0]
        return out

    def export(self, genome: Genome) -> Genome:
        return export(genome, self.inputs, self.actuator, self.division.ranges)

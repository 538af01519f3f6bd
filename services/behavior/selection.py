"""Direct action selection (seed 000, II.B): imagine every candidate action with the current
models, take the one the satisfaction model scores best; explore epsilon-greedily while
the models are young.

This is the product's decision code: the behaviour service runs it on every perception,
and the lab's evaluation runs it with exploration off to measure what the models learned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdb.config import Config, check_choice, check_range
from mdb.messages import Perception
from services.behavior.imagination import Imagination, Imagined


EXPLORATION_MODES = ("random", "novelty")


class ExplorationConfig(Config):
    """Epsilon decays linearly from ``epsilon_start`` to ``epsilon_end`` over the first
    ``explore_iterations`` decisions, and stays at ``epsilon_end``.

    An exploring decision takes a uniformly random candidate (``random``), or (``novelty``)
    the candidate whose imagined perception lies farthest from every sample the
    satisfaction model has in its STM: the robot goes where its satisfaction model has
    no data yet (the other side of the ball, early on), so that model learns its shape
    from a few samples instead of extrapolating one side's slope. Novelty steers only the
    first ``explore_iterations`` decisions; exploring after them is random."""

    explore_iterations: int = 30
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    mode: str = "random"

    def __post_init__(self) -> None:
        check_choice("mode", self.mode, list(EXPLORATION_MODES))
        check_range("explore_iterations", self.explore_iterations, 0)
        check_range("epsilon_start", self.epsilon_start, 0.0, 1.0)
        check_range("epsilon_end", self.epsilon_end, 0.0, 1.0)


NO_EXPLORATION = ExplorationConfig(explore_iterations=0, epsilon_start=0.0, epsilon_end=0.0)


@dataclass
class Decision:
    value: float               # the actuator's value
    why: str                   # imagined | explore | no_model
    imagined: Imagined | None


class ActionSelection:
    def __init__(self, imagination: Imagination, actions: np.ndarray, other_actions: dict[str, float],
                 exploration: ExplorationConfig, rng: np.random.Generator) -> None:
        self.imagination, self.actions, self.other_actions = imagination, actions, other_actions
        self.exploration, self.rng = exploration, rng
        self.decisions = 0
        self.last: Decision | None = None

    def epsilon(self) -> float:
        c = self.exploration
        if self.decisions >= c.explore_iterations:
            return c.epsilon_end
        frac = self.decisions / max(c.explore_iterations, 1)
        return c.epsilon_start + (c.epsilon_end - c.epsilon_start) * frac

    def decide(self, p: Perception) -> Decision:
        """The action for perception ``p``; without a usable imagination (a model missing,
        the satisfaction's target out of view), a uniformly random candidate."""
        imagined = self.imagination.imagine(p, self.actions, self.other_actions)
        explore = self.rng.random() < self.epsilon()
        self.decisions += 1
        if imagined is None:
            decision = Decision(float(self.rng.choice(self.actions)), "no_model", None)
        elif explore:
            decision = Decision(self._exploring(imagined), "explore", imagined)
        else:
            decision = Decision(float(self.actions[imagined.best]), "imagined", imagined)
        self.last = decision
        return decision

    def _exploring(self, imagined: Imagined) -> float:
        # Novelty while the models are young (the schedule's decay); the residual epsilon
        # after it is random, so that a competent robot is not sent to the edges of what it knows.
        if self.exploration.mode == "novelty" and self.decisions <= self.exploration.explore_iterations:
            novelty = self.imagination.novelty(imagined)
            if novelty is not None:
                top = np.flatnonzero(novelty >= novelty.max() - 1e-6)
                return float(self.actions[self.rng.choice(top)])
        return float(self.rng.choice(self.actions))

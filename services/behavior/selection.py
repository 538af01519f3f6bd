"""Direct action selection (seed 000, II.B): imagine every candidate action with the current
models, take the one the satisfaction model scores best; explore epsilon-greedily while
the models are young.

This is the product's decision code: the behaviour service runs it on every perception,
and the lab's evaluation runs it with exploration off to measure what the models learned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mdb.config import Config, check_choice, check_range
from mdb.messages import Perception
from services.behavior.imagination import Imagination, Imagined


EXPLORATION_MODES = ("random", "novelty")
NOVELTY_OF = ("satisfaction", "world", "both")
UNDECIDED_MODES = ("random", "scan")
SEARCH_SIDES = ("last_turn", "centring")


class ExplorationConfig(Config):
    """Epsilon decays linearly from ``epsilon_start`` to ``epsilon_end`` over the first
    ``explore_iterations`` decisions, and stays at ``epsilon_end``.

    An exploring decision takes a uniformly random candidate (``random``), or (``novelty``)
    the candidate whose imagined perception lies farthest from every sample the
    satisfaction model has in its STM: the robot goes where its satisfaction model has
    no data yet (the other side of the ball, early on), so that model learns its shape
    from a few samples instead of extrapolating one side's slope. Novelty steers only the
    first ``explore_iterations`` decisions; exploring after them is random.

    ``novelty_of`` says whose data the novelty is measured against: ``satisfaction`` (the
    above), ``world``: the candidate whose input to the world and internal models (the
    perception now and the candidate action) lies farthest from their STMs' samples, summed
    over the models that can run (the robot tries the action it has not tried in a state
    like this one: a robot that only ever turned at its limits has world models that guess
    every gentler turn), or ``both``: the sum of the two distances.

    ``hold`` > 1 makes exploration temporally extended (as in Dabney et al.'s
    epsilon-z-greedy): an exploring action is kept for ``hold`` decisions while the models
    can decide. Single random turns are a random walk, and a robot whose turn per
    iteration is small against its camera's view keeps the target on the side it started
    on; held turns sweep it across the view.

    ``max_change`` bounds how far an exploring action may be from the action of the decision
    before (actuator units): a legged body still answers its last command, so an exploring
    turn that reverses an imagined one makes a sample that shows the turn before's effect
    under the new turn's name (traced on held-out seed 109 of bench/learning.py). Infinite:
    any candidate."""

    explore_iterations: int = 30
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    mode: str = "random"
    hold: int = 1
    novelty_of: str = "satisfaction"
    max_change: float = math.inf

    def __post_init__(self) -> None:
        check_range("max_change", self.max_change, 0.0)
        check_choice("mode", self.mode, list(EXPLORATION_MODES))
        check_choice("novelty_of", self.novelty_of, list(NOVELTY_OF))
        check_range("explore_iterations", self.explore_iterations, 0)
        check_range("epsilon_start", self.epsilon_start, 0.0, 1.0)
        check_range("epsilon_end", self.epsilon_end, 0.0, 1.0)
        check_range("hold", self.hold, 1, 1000)


NO_EXPLORATION = ExplorationConfig(explore_iterations=0, epsilon_start=0.0, epsilon_end=0.0)


class UndecidedConfig(Config):
    """What the robot does when its models cannot tell the candidate actions apart: the
    satisfaction's target is out of view, or every candidate is imagined within
    ``tolerance`` (satisfaction units) of the best (a target behind the robot is "unchanged"
    whatever it does, so nothing it could do is imagined to help).

    ``random`` takes the gentlest of the tied candidates (with the target out of view, a
    uniformly random one): the robot walks on and finds its target only by chance. ``scan``
    searches: it turns at the actuator's limit, towards the side it last turned to while it
    could still decide (where the target went out of view), and keeps that direction until
    the models can tell the candidates apart again. Without a satisfaction model yet
    (``no_model``) the choice stays uniformly random either way: that is the young robot's
    exploration.

    ``turn_back`` (scan only): after an exploring decision the search turns the other way
    than the exploring turn. An exploring turn moves the target across the view away from
    the side it turns to, so if the target leaves the view, turning back finds it; the
    search needs no knowledge of which way a turn moves the bearing (that is for the world
    models to learn). Without it the side is that of the last imagined decision, and while
    the robot has only explored, a coin's.

    ``side`` (scan only) says where that side comes from. ``last_turn``: as above.
    ``centring``: the world models' answer, at every decision in which they can tell, to
    "which turn brings the target back to the centre": the sign of the candidate whose
    imagined bearing of the satisfaction's target (each ``<target>_angle`` the satisfaction
    model reads and a world model predicts) is nearest 0; the side of before where no world
    model predicts it or that candidate is no turn. A turn that overshoots moves the target
    out of view on the side opposite to the turn, and a young satisfaction model can prefer
    a target on one side and turn it away; searching the side last turned to then turns
    away from it, most of a full turn (traced in the full experiment: 4 of 5 docks lost on
    the way in were searched for that way, 17-33 iterations each, against 4 for the one
    searched towards). ``turn_back`` applies where centring has no answer.

    ``stand_when`` (scan only): a flag sensor of the robot (its ``bump``) on which a search
    turns standing: while it reads set, the search's command also brings every other
    actuator to the value of its range nearest 0 (the walk's speed to its lowest). A search
    walks on while it turns, and pressed against an obstacle it cannot turn: traced in the
    full experiment, a robot that had docked turned at the limit for 20 iterations back on
    play with its body held against the dock and the ball behind it. Standing, it turns off
    the obstacle; only searches stand, so that a robot that sees its target walks away.
    "": searches walk on whatever the sensor says."""

    mode: str = "random"
    tolerance: float = 1e-3
    turn_back: bool = False
    side: str = "last_turn"
    stand_when: str = ""

    def __post_init__(self) -> None:
        check_choice("mode", self.mode, list(UNDECIDED_MODES))
        check_range("tolerance", self.tolerance, 0.0)
        check_choice("side", self.side, list(SEARCH_SIDES))
        if self.stand_when and self.mode != "scan":
            raise ValueError(f"stand_when: {self.stand_when!r} makes a search stand, and only mode = \"scan\" "
                             f"searches (mode is {self.mode!r})")


@dataclass
class Decision:
    value: float               # the actuator's value
    why: str                   # imagined | explore | search | no_model
    imagined: Imagined | None


class ActionSelection:
    def __init__(self, imagination: Imagination, actions: np.ndarray, other_actions: dict[str, float],
                 exploration: ExplorationConfig, rng: np.random.Generator,
                 undecided: UndecidedConfig = UndecidedConfig()) -> None:
        self.imagination, self.actions, self.other_actions = imagination, actions, other_actions
        self.exploration, self.rng, self.undecided = exploration, rng, undecided
        self.decisions = 0
        self.last: Decision | None = None
        self.scan_direction = 0.0    # sign of the last decided turn; the side a search turns to
        self.held: tuple[float, int] | None = None   # an exploring action and the decisions it has left

    def epsilon(self) -> float:
        c = self.exploration
        if self.decisions >= c.explore_iterations:
            return c.epsilon_end
        frac = self.decisions / max(c.explore_iterations, 1)
        return c.epsilon_start + (c.epsilon_end - c.epsilon_start) * frac

    def decide(self, p: Perception) -> Decision:
        """The action for perception ``p``: the best imagined candidate, an exploring one,
        or (see :class:`UndecidedConfig`) what to do when the models cannot tell."""
        imagined = self.imagination.imagine(p, self.actions, self.other_actions)
        explore = self.held is not None or self.rng.random() < self.epsilon()
        self.decisions += 1
        scan = self.undecided.mode == "scan"
        if imagined is None and not (scan and self.imagination.ready()):
            decision = Decision(float(self.rng.choice(self.actions)), "no_model", None)
        elif imagined is None or (scan and self._tied(imagined)):
            decision = Decision(self._scan(), "search", imagined)
        elif explore:
            decision = Decision(self._held_or_exploring(p, imagined), "explore", imagined)
            if not self._centre(imagined) and self.undecided.turn_back and decision.value != 0.0:
                self.scan_direction = -float(np.sign(decision.value))
        else:
            decision = Decision(float(self.actions[imagined.best]), "imagined", imagined)
            if not self._centre(imagined) and decision.value != 0.0:
                self.scan_direction = float(np.sign(decision.value))
        if decision.why != "explore":
            self.held = None     # a lost or undecided target ends a held exploring action
        self.last = decision
        return decision

    def _centre(self, imagined: Imagined) -> bool:
        """With ``side = "centring"``: set the search's side to the turn the world models
        imagine bringing the target nearest the centre; whether they had an answer."""
        if self.undecided.side != "centring":
            return False
        off = [np.abs(imagined.predicted[n]) for n in self.imagination.bearings() if n in imagined.predicted]
        off = [a for a in off if np.ptp(a) > 1e-9]    # a bearing no world model predicted stays as perceived
        if not off:
            return False
        # Ties go to the gentlest turn, as in Imagined.best.
        best = int(np.lexsort((np.abs(imagined.actions), np.sum(off, axis=0)))[0])
        if imagined.actions[best] == 0.0:
            return False
        self.scan_direction = float(np.sign(imagined.actions[best]))
        return True

    def _held_or_exploring(self, p: Perception, imagined: Imagined) -> float:
        if self.held is not None:
            value, left = self.held
        else:
            value, left = self._exploring(p, imagined), self.exploration.hold
        self.held = (value, left - 1) if left > 1 else None
        return value

    def _tied(self, imagined: Imagined) -> bool:
        sat = imagined.satisfaction
        return bool(np.ptp(sat) <= self.undecided.tolerance) if len(sat) else True

    def _scan(self) -> float:
        if self.scan_direction == 0.0:
            self.scan_direction = float(self.rng.choice([-1.0, 1.0]))
        return float(self.actions.max() if self.scan_direction > 0 else self.actions.min())

    def _novelty(self, p: Perception, imagined: Imagined) -> np.ndarray | None:
        of = self.exploration.novelty_of
        parts = [self.imagination.novelty(imagined) if of in ("satisfaction", "both") else None,
                 self.imagination.world_novelty(p, self.actions, self.other_actions)
                 if of in ("world", "both") else None]
        parts = [n for n in parts if n is not None]
        return np.sum(parts, axis=0) if parts else None

    def _exploring(self, p: Perception, imagined: Imagined) -> float:
        within = self._within_change()
        # Novelty while the models are young (the schedule's decay); the residual epsilon
        # after it is random, so that a competent robot is not sent to the edges of what it knows.
        if self.exploration.mode == "novelty" and self.decisions <= self.exploration.explore_iterations:
            novelty = self._novelty(p, imagined)
            if novelty is not None:
                novelty = np.where(within, novelty, -np.inf)
                top = np.flatnonzero(novelty >= novelty.max() - 1e-6)
                return float(self.actions[self.rng.choice(top)])
        return float(self.rng.choice(self.actions[within]))

    def _within_change(self) -> np.ndarray:
        """The candidates an exploring decision may take (``max_change`` from the last one);
        every candidate before the first decision, or where none is that close."""
        limit = self.exploration.max_change
        if self.last is None or not math.isfinite(limit):
            return np.ones(len(self.actions), bool)
        within = np.abs(self.actions - self.last.value) <= limit + 1e-9
        return within if within.any() else np.ones(len(self.actions), bool)

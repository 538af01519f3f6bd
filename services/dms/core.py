"""The decision-making system's logic, without the bus.

Drives are deficits in [0, 1]: ``play`` grows with time and drops when the robot catches
the ball; ``energy`` is 1 - battery. Wellbeing is 1 - the weighted mean of the drives.
The dominant motivation is the motivation of the largest drive, or ``rest`` when every
drive is below ``rest_below``.

Skills (AD architecture): each is tied to a motivation and to an interaction target, and
is ``ready``, ``activated`` or ``blocked`` (its preconditions fail: recharging with a full
battery). Every ``decision_every`` iterations, or at once when the dominant motivation
changes (the active skill is interrupted), object Q-learning updates the executed skill's
value with reward = change of wellbeing since it was chosen, and chooses the next skill by
Boltzmann exploration among the skills that are not blocked.

The active skill's motivation defines the satisfaction published for every iteration, so
a change of motivation changes only the satisfaction signal the MDB's satisfaction model
learns; world and internal models stay.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec
import numpy as np

from mdb.config import Config, check_choice, check_range
from mdb.messages import Action, Perception
from services.dms.qlearning import ObjectQLearning, QConfig

MOTIVATIONS = ("play", "energy", "rest")


@dataclass(frozen=True)
class Skill:
    name: str
    motivation: str
    target: str


SKILLS = (Skill("chase_ball", "play", "ball"), Skill("recharge", "energy", "dock"),
          Skill("rest", "rest", "ball"), Skill("rest", "rest", "dock"))
TARGETS = ("ball", "dock")
ACTIONS = {"ball": ["chase_ball", "rest"], "dock": ["recharge", "rest"]}


class DmsConfig(Config):
    fixed_motivation: str = ""        # paper-faithful: no drives, no learning, only this satisfaction
    play_growth_per_s: float = 0.004  # play drive growth per second of robot time
    play_relief: float = 0.5          # play drive drop per catch
    catch_distance: float = 0.35      # m: the ball this close and in front counts as caught
    catch_angle: float = 0.5          # rad
    weights: dict[str, float] = msgspec.field(default_factory=lambda: {"play": 1.0, "energy": 1.0})
    rest_below: float = 0.2
    decision_every: int = 10          # iterations a chosen skill runs before the next choice
    max_distance: float = 3.0         # m: satisfaction 0 this far or farther
    max_angle: float = 1.5708         # rad: satisfaction 0 at this bearing or more
    seed: int = 0
    q: QConfig = QConfig()
    db_path: str = ""                 # "": dms.sqlite in the run directory

    def __post_init__(self) -> None:
        if self.fixed_motivation:
            check_choice("fixed_motivation", self.fixed_motivation, MOTIVATIONS)
        check_range("decision_every", self.decision_every, 1)
        check_range("rest_below", self.rest_below, 0.0, 1.0)


def satisfaction(motivation: str, p: Perception, last_action: Action | None, c: DmsConfig) -> float:
    """Satisfaction in [0, 1] of perception ``p`` under ``motivation``: near and in front of
    the motivation's target (the paper: minimize distance and angle); 1 for rest."""
    if motivation == "rest":
        # Resting is satisfied whatever the robot perceives: the satisfaction model learns a
        # constant, every imagined action ties, and the gentlest (no turning) is chosen.
        return 1.0
    target = "ball" if motivation == "play" else "dock"
    if not p.visible.get(target, False):
        return 0.0
    d = p.sensors.get(f"{target}_distance", c.max_distance)
    a = abs(p.sensors.get(f"{target}_angle", c.max_angle))
    s = 1.0 - 0.5 * min(d / c.max_distance, 1.0) - 0.5 * min(a / c.max_angle, 1.0)
    return float(min(max(s, 0.0), 1.0))


@dataclass
class Decision:
    skill: Skill
    state: dict[str, int]
    wellbeing: float
    iteration: int


@dataclass
class Dms:
    config: DmsConfig
    q: ObjectQLearning | None = None
    drives: dict[str, float] = field(default_factory=lambda: {"play": 0.5, "energy": 0.0})
    states: dict[str, str] = field(default_factory=dict)   # skill name -> ready | activated | blocked
    active: Decision | None = None
    last_stamp: float | None = None
    iteration: int = 0
    motivation_changes: int = 0
    motivation_at_choice: str = ""    # the dominant motivation when the active skill was chosen

    def __post_init__(self) -> None:
        n_states = {t: len(MOTIVATIONS) * 2 for t in TARGETS}
        n_actions = {t: len(ACTIONS[t]) for t in TARGETS}
        if self.q is None:
            self.q = ObjectQLearning(self.config.q, n_states, n_actions)
        self.rng = np.random.default_rng(self.config.seed)
        self.states = {s.name: "ready" for s in SKILLS}

    # --- drives ---------------------------------------------------------------------

    def wellbeing(self) -> float:
        w = self.config.weights
        total = sum(w.get(k, 1.0) for k in self.drives)
        return float(1.0 - sum(w.get(k, 1.0) * v for k, v in self.drives.items()) / total)

    def dominant(self) -> str:
        if self.config.fixed_motivation:
            return self.config.fixed_motivation
        name, value = max(self.drives.items(), key=lambda kv: kv[1])
        return name if value >= self.config.rest_below else "rest"

    def _update_drives(self, p: Perception) -> bool:
        c = self.config
        dt = 0.0 if self.last_stamp is None else max(0.0, p.stamp - self.last_stamp)
        self.last_stamp = p.stamp
        caught = (p.visible.get("ball", False) and p.sensors.get("ball_distance", 9.0) < c.catch_distance
                  and abs(p.sensors.get("ball_angle", 9.0)) < c.catch_angle)
        play = self.drives["play"] + c.play_growth_per_s * dt - (c.play_relief if caught else 0.0)
        self.drives["play"] = float(min(max(play, 0.0), 1.0))
        if "battery" in p.sensors:
            self.drives["energy"] = float(min(max(1.0 - p.sensors["battery"], 0.0), 1.0))
        return caught

    # --- skills ---------------------------------------------------------------------

    def _state(self, p: Perception, motivation: str) -> dict[str, int]:
        m = MOTIVATIONS.index(motivation)
        return {t: 2 * m + (1 if p.visible.get(t, False) else 0) for t in TARGETS}

    def _blocked(self, p: Perception) -> set[str]:
        blocked = set()
        if p.sensors.get("battery", 0.0) >= 0.99:
            blocked.add("recharge")  # nothing to recharge
        return blocked

    def step(self, p: Perception) -> tuple[Skill, bool]:
        """One iteration: update drives; learn and choose when due. (active skill, changed)."""
        self.iteration += 1
        self._update_drives(p)
        motivation = self.dominant()
        if self.config.fixed_motivation:
            skill = next(s for s in SKILLS if s.motivation == motivation)
            self.states = {s.name: ("activated" if s.name == skill.name else "ready") for s in SKILLS}
            return skill, False
        blocked = self._blocked(p)
        interrupted = self.active is not None and self.motivation_at_choice != motivation
        due = self.active is None or self.iteration - self.active.iteration >= self.config.decision_every
        if not (due or interrupted or (self.active and self.active.skill.name in blocked)):
            return self.active.skill, False
        state = self._state(p, motivation)
        if self.active is not None:
            reward = self.wellbeing() - self.active.wellbeing
            target = self.active.skill.target
            self.q.update(target, ACTIONS[target].index(self.active.skill.name), self.active.state, state, reward)
        allowed = {t: [i for i, name in enumerate(ACTIONS[t]) if name not in blocked] for t in TARGETS}
        target, action = self.q.choose(state, self.rng, allowed)
        name = ACTIONS[target][action]
        skill = next(s for s in SKILLS if s.name == name and s.target == target)
        previous = self.active.skill if self.active else None
        changed = previous is None or previous.motivation != skill.motivation
        if changed and previous is not None:
            self.motivation_changes += 1
        self.active = Decision(skill, state, self.wellbeing(), self.iteration)
        self.motivation_at_choice = motivation
        self.states = {s.name: "blocked" if s.name in blocked else "ready" for s in SKILLS}
        self.states[skill.name] = "activated"
        return skill, changed

    def q_values(self, p: Perception) -> dict[str, dict[str, float]]:
        state = self._state(p, self.dominant())
        return {t: {ACTIONS[t][a]: float(self.q.q[t][state[t], a]) for a in range(len(ACTIONS[t]))}
                for t in TARGETS}


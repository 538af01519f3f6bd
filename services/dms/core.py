"""The decision-making system's logic, without the bus.

The task comes from configuration (defaults: the AIBO's). Drives are deficits in [0, 1],
each raising the motivation of its name: a ``growing`` drive grows with time and drops
when the robot catches its target (``play``: the ball); a ``deficit`` drive is 1 - a
sensor (``energy``: the battery). Wellbeing is 1 - the weighted mean of the drives. The
dominant motivation is that of the largest drive, or ``rest`` when every drive is below
``rest_below``.

Skills (AD architecture): each is tied to a motivation and to an interaction target, and
is ``ready``, ``activated`` or ``blocked`` (its preconditions fail: recharging with a full
battery). When the active skill's working mode ends it (continuous, periodic: every
``decision_every`` iterations, or by events; see :class:`SkillConfig`), when it becomes
blocked, or at once when the dominant motivation changes (the active skill is
interrupted), the policy chooses the next skill among those not blocked. The ``q`` policy
is object Q-learning (seed 001): it first updates the
executed skill's value with reward = change of wellbeing since it was chosen (or, with
``reward_exponent`` > 1, of a convex function of the drives; or, ``reward = "cost"``,
minus the discounted deficits of the iterations it ran, a semi-Markov update; or the
change minus ``deficit_cost`` times those deficits, the change's end discounted as the next
state's value is with ``shaping_discounted``). ``random``
(uniform over skills) and ``oracle`` (the skill of the dominant motivation, or the one
``oracle_skills`` names for it) are the baselines the DMS benchmark compares it with.

The active skill's motivation defines the satisfaction published for every iteration, so
a change of motivation changes only the satisfaction signal the MDB's satisfaction model
learns; world and internal models stay. A scripted ``motivation_schedule`` (iteration ->
motivation) replaces the drives for experiments; ``fixed_motivation`` is its one-entry
form, the paper-faithful mode.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable, Literal, NamedTuple

import msgspec
import numpy as np

from mdb.config import Config, check_choice, check_range
from mdb.messages import Perception
from services.dms.drive_model import REST, DriveModel, DriveModelConfig, RunTrace
from services.dms.qlearning import ObjectQLearning, QConfig

POLICIES = ("q", "random", "oracle")
REWARDS = ("change", "cost", "excess_cost")
Q_TABLES = ("per_target", "one")
VALUES = ("q", "drive_model")
ONE_TABLE = "skills"   # the single table's name (q_tables = "one"): in the store and in q_values
DriveKind = Literal["growing", "deficit"]
SkillState = Literal["ready", "activated", "blocked"]


class DriveConfig(Config):
    name: str                    # the motivation this drive raises
    target: str                  # its interaction target: what satisfies it (and whose catch relieves it)
    kind: DriveKind = "growing"  # growing: with time, relieved by a catch; deficit: 1 - sensor
    sensor: str = ""             # deficit: the sensor it is the deficit of
    growth_per_s: float = 0.004  # growing: per second of robot time
    relief: float = 0.5          # growing: drop per catch
    initial: float = 0.0
    weight: float = 1.0          # in wellbeing

    def __post_init__(self) -> None:
        if self.kind == "deficit" and not self.sensor:
            raise ValueError("sensor: a deficit drive needs the sensor it is the deficit of")
        if self.name == REST:
            raise ValueError(f"name: {REST!r} is the motivation of no drive")
        check_range("initial", self.initial, 0.0, 1.0)
        check_range("weight", self.weight, 0.0)


SKILL_MODES = ("continuous", "periodic", "events")
SKILL_EVENTS = ("caught",)


class SkillConfig(Config):
    """A skill of the AD architecture. Its working mode (seed 001's three) says when it ends
    and the policy chooses again (besides an interruption by a change of the dominant
    motivation, and the skill becoming blocked, which end it in every mode):

    - ``continuous``: never of itself: it runs while it is needed, until it is interrupted
      or blocked, or after ``max_iterations`` (0: no limit). A recharge that runs until the
      battery is full (blocked) or the motivation changes is rewarded for the charge it
      brought, not for the search that came before it within a fixed period;
    - ``periodic``: after ``decision_every`` iterations (the DMS's);
    - ``events``: when one of ``ends_on`` happens (``caught``: its target is caught), or
      after ``max_iterations`` (0: no limit)."""

    name: str
    motivation: str              # a drive's name, or "rest"
    target: str                  # the interaction target whose Q table holds it (seed 001's "user")
    # Blocked while a sensor is at or above its value (recharging with a full battery).
    blocked_above: dict[str, float] = {}
    mode: str = "periodic"
    ends_on: list[str] = []
    max_iterations: int = 0
    # Actuators the skill holds at these values while it is active, instead of the actions
    # the behaviour imagines (resting: standing still, {linear_speed = 0, angular_speed =
    # 0}); told to the behaviour with each iteration's motivation. {}: the behaviour decides.
    actuators: dict[str, float] = {}

    def __post_init__(self) -> None:
        check_choice("mode", self.mode, list(SKILL_MODES))
        check_range("max_iterations", self.max_iterations, 0)
        for name, value in self.actuators.items():
            if not math.isfinite(value):
                raise ValueError(f"actuators.{name}: {value} is not a finite number (skill {self.name!r})")
        for event in self.ends_on:
            check_choice("ends_on", event, list(SKILL_EVENTS))
        if self.ends_on and self.mode != "events":
            raise ValueError(f"ends_on: skill {self.name!r} ends on events only with mode = \"events\"")
        if self.mode == "events" and not self.ends_on:
            # Without an event it would run until interrupted: say so with the mode that means it.
            raise ValueError(f"ends_on: skill {self.name!r} has mode = \"events\" and no event to end "
                             f"on; one of {list(SKILL_EVENTS)}, or mode = \"continuous\" to run until "
                             "interrupted or blocked")


class ScheduleEntry(Config):
    at: int                      # from this iteration (seq) on
    motivation: str


def _default_drives() -> list[DriveConfig]:
    return [DriveConfig(name="play", target="ball", kind="growing", growth_per_s=0.004, relief=0.5, initial=0.5),
            DriveConfig(name="energy", target="dock", kind="deficit", sensor="battery")]


def _default_skills() -> list[SkillConfig]:
    return [SkillConfig(name="chase_ball", motivation="play", target="ball"),
            SkillConfig(name="recharge", motivation="energy", target="dock", blocked_above={"battery": 0.99}),
            SkillConfig(name="rest", motivation=REST, target="ball"),
            SkillConfig(name="rest", motivation=REST, target="dock")]


class DmsConfig(Config):
    drives: list[DriveConfig] = msgspec.field(default_factory=_default_drives)
    skills: list[SkillConfig] = msgspec.field(default_factory=_default_skills)
    policy: str = "q"                 # q: object Q-learning; random, oracle: baselines
    # The oracle's skill per motivation where it is not the motivation's own (e.g. {rest =
    # "chase_ball"}: chase whenever no drive presses); a blocked one gives way to the default.
    oracle_skills: dict[str, str] = {}
    # An experiment, not a policy to ship: under these motivations the q policy takes the
    # oracle's skill once the drive model plans (values = "drive_model"; the Q tables and the
    # model learn on from every run), so that a benchmark run measures what the learner's own
    # choices there gain or cost against agreeing with the oracle. []: none.
    oracle_motivations: list[str] = []
    fixed_motivation: str = ""        # paper-faithful: no drives, no learning, only this satisfaction
    motivation_schedule: list[ScheduleEntry] = []   # scripted motivation by iteration (experiments)
    catch_distance: float = 0.35      # m: a target this close and in front counts as caught
    catch_angle: float = 0.5          # rad
    # True: a catch is an event, counted on the iteration a target comes within the catch
    # distance and angle (it was not on the one before): it relieves its drive once, ends an
    # event skill once, and a robot standing beside the ball is not relieved on every
    # iteration it stays. False: every iteration within them counts a catch, as before.
    # Measured on the full experiment (seeds 0 and 1 traced): the DMS saw 23 and 31 catches
    # where the world counted 22 and 21, 3 and 9 of them seen on two iterations running (the
    # ball first within 0.35 m, then within the teacher's 0.3, before it was placed again),
    # each relieving the play drive twice, and the drive model replayed a rest beside the
    # ball as relieving it on every iteration.
    catch_once: bool = True
    rest_below: float = 0.2
    decision_every: int = 10          # iterations a chosen skill runs before the next choice
    # True: every change of the dominant motivation interrupts the active skill (seed 001),
    # the one to rest too. False: a skill chosen for the motivation it serves runs on when
    # that motivation gives way to rest (its drive relieved below rest_below) until its
    # working mode ends it; another drive's becoming dominant still interrupts it. With
    # interruptions at relief a recharge chosen under energy stops once the battery is back
    # at 1 - rest_below (0.8), not full. Measured (README, "The DMS"), 36 seeds: the oracle
    # policy better on 24 (median wellbeing 0.906 against 0.900), the learned DMS agreeing
    # with it in every visited state on 16 (13), but its own wellbeing worse on 20 (median
    # 0.885 against 0.893). Not shipped.
    relief_interrupts: bool = True
    # The Q state of each target: the dominant motivation and whether the target is in view
    # (True), or the dominant motivation alone (False: half the states, each learned from
    # twice the choices; seed 001's "state reduction").
    state_in_view: bool = True
    # Levels of the dominant motivation's drive in the Q state: these thresholds split each
    # drive's range, so that the state is (motivation, level). [] : the motivation alone
    # (seed 001). Without them a chase under energy leads back to the same state, and its
    # value is "chase once, then recharge", which differs from recharging now by the
    # discount of one run (about 0.045 of the recharge's value, some 0.004) whatever the
    # battery; with a level the chase leads to a deeper state, valued as such. Measured
    # (README, "The DMS"), [0.4]: chasing was greedy in the deep energy state on 13 of the 19
    # seeds that visited it, agreement in every visited state on 7 of 36 (13). Not shipped.
    state_levels: list[float] = msgspec.field(default_factory=list)
    # Thresholds of drives in the rested state (every drive below rest_below): the state
    # says, for each drive named, whether it is at or above its threshold (bit i of the
    # level, drives in name order), so that resting with a full battery and resting with
    # one that is nearly low are two states. {}: one rested state (seed 001). Without it a
    # chase when rested leads back to the same state whatever battery it spent, and the
    # recharge that keeps the battery full is valued as if it bought nothing beyond its run:
    # over 36 seeds the oracle that recharges when rested beat the one that chases then on
    # the squared drives the Q reward is made of too (README, "the benchmark's oracle
    # recharges when rested"), while the learned DMS chased when rested on 22 seeds.
    # Measured (README, "The DMS"), {energy = 0.1}: each rested state learned from half the
    # choices, the lower one still chased, worse on 10 of the 12 tuned seeds. Not shipped.
    rested_levels: dict[str, float] = {}
    # "per_target": seed 001's object Q-learning, a table per target over the skills acting
    # on it, each update adding the collateral change of the other tables' values. "one": a
    # single table over the skills (Q-learning over options), the state the dominant
    # motivation. Without the targets' view every table holds the same states, so the
    # per-target tables are separate estimates of one value: a skill in two of them (rest)
    # is drawn at the better of two noisy estimates, each table's values sit at their own
    # level (held-out seed 202 after 1,000 iterations, rested state: resting -0.026 in the
    # ball's table and +0.022 in the dock's, so chasing, -0.031 and in the ball's alone, lost
    # to both rest and recharge), and the collateral term counts the change of state a
    # second time (V(s') + V(s') - V(s)). Needs state_in_view = false.
    q_tables: str = "per_target"
    max_distance: float = 3.0         # m: satisfaction 0 this far or farther
    max_angle: float = 1.5708         # rad: satisfaction 0 at this bearing or more
    # The Q update's reward is the fall of the weighted mean of the drives raised to this
    # power while the skill ran (homeostatic reinforcement learning, Keramati & Gutkin 2014:
    # a convex drive makes a deficit cost more the deeper it is). 1: the change of wellbeing
    # (seed 001). Wellbeing itself, what the DMS publishes and the benchmark scores, stays the
    # linear 1 - mean drive whatever this is.
    reward_exponent: float = 1.0
    # Drives below this deficit count along the tangent of d ** reward_exponent at the knee
    # (linear), above it as the power, shifted so that a drive at 0 costs 0: a convex cost of
    # deep deficits that ranks small ones as the linear wellbeing does. With the power alone a
    # rested robot (every drive below rest_below) values relieving its play drive of 0.2 at
    # 0.04 against 0.02 for the tenth of the battery a chase spends (linear: 0.2 against 0.1),
    # a fifth of what wellbeing gains, within the noise of a few runs; the benchmark's
    # wellbeing ranks chasing first there, the squared drives' greedy policy on 14 of 36 seeds
    # rest or recharge. Measured (README, "The DMS"), knee 0.2: the rested state wrong on 9,
    # but relieving play then counts more everywhere, and the greedy policy chased under
    # energy on 19 seeds (10); worse on 26 of 36. Not shipped. 0: the power everywhere.
    reward_knee: float = 0.0
    # "change": the reward above, over the skill's run, and the next state's value discounted
    # by gamma per choice (seed 001). "cost": a semi-Markov reward (Bradtke and Duff 1995),
    # minus the deficit (1 - comfort: the weighted mean of the drives raised to
    # reward_exponent) of every iteration the skill ran, discounted by gamma per
    # decision_every iterations and counted in units of decision_every iterations, and the
    # next state's value discounted by gamma to the power of the run's length in those
    # units. With the Q state the motivation alone, a change of drive leaves a state with a
    # deficit worth about what relieving it brings back, which takes back most of the
    # skills' difference there; a cost ranks them by the deficits that follow each.
    # Measured (README, "The DMS"): worse from Q values of 0, which make short runs look cheap.
    # "excess_cost": the same with each iteration's deficit counted above the mean deficit of
    # every iteration so far (as in average-reward semi-Markov learning, Das et al. 1999),
    # so that the values are near 0 and a short run is not cheap for being short.
    reward: str = "change"
    # reward = "change" only: minus this multiple of the deficits of the iterations the skill
    # ran (counted and discounted as the "cost" reward counts them). The change of the drives
    # alone is a shaping term (Ng et al. 1999) of a task with no reward of its own: its
    # discounted sum is about the last comfort minus the first, so a state of lasting deficit
    # (a flat battery, where no skill changes anything) costs once, on the way in, however
    # long the robot stays. The deficit term is the task's own reward, what the benchmark
    # scores (the mean wellbeing over time); the change term still tells at once which run
    # relieved a drive. The next state's value is then discounted by the run's length, as for
    # a cost. 0: seed 001's change alone. Measured (README, "The DMS"): the full experiment
    # ships 0.2, with [dms.q] count_bonus.
    deficit_cost: float = 0.0
    # reward = "change" only. False: the change of comfort as it is, comfort(s') - comfort(s).
    # True: the comfort the run ends at discounted as the next state's value is,
    # gamma^k (comfort(s') - 1) - (comfort(s) - 1) for a run of k periods of decision_every
    # iterations (k = 1, one choice, without deficit_cost): the potential-based shaping of
    # Ng et al. 1999, which leaves the policy the deficit term's. Undiscounted, the change
    # adds (1 - gamma^k) times the deficit the run ends at, a cost of that end state's deficit over the whole run: a run that ends
    # better than it went (a recharge, a chase ending in a catch) is charged as if the robot
    # had been that comfortable all along, one that ends worse (a rest) as if it had been
    # that short of it, and by more the longer it ran.
    shaping_discounted: bool = False
    q: QConfig = QConfig()
    # What the q policy chooses by. "q": the Q tables (seed 001). "drive_model": once every
    # skill has run drive_model.min_runs times (until then, drive_model.until_ready), the
    # values planned at the robot's actual drives with a model of what each skill does to
    # them, learned from its runs under every motivation (services/dms/drive_model.py): a
    # chase when rested is valued by the battery it spends, which the rested Q state, the
    # same whatever the battery, cannot see. The Q tables go on learning beside it.
    values: str = "q"
    drive_model: DriveModelConfig = DriveModelConfig()
    db_path: str = ""                 # "": dms.sqlite in the run directory

    def __post_init__(self) -> None:
        check_choice("policy", self.policy, POLICIES)
        check_choice("reward", self.reward, REWARDS)
        check_choice("q_tables", self.q_tables, list(Q_TABLES))
        check_choice("values", self.values, VALUES)
        if self.values == "drive_model" and self.reward == "excess_cost":
            raise ValueError("values: \"drive_model\" replays runs from other drives, where the mean deficit "
                             "so far that reward = \"excess_cost\" subtracts is not known; use \"change\" or \"cost\"")
        if self.q_tables == "one" and self.state_in_view:
            raise ValueError("q_tables: \"one\" holds the dominant motivation alone as its state; set "
                             "state_in_view = false (each target's view is a per-target table's state)")
        check_range("decision_every", self.decision_every, 1)
        for i, level in enumerate(self.state_levels):
            if not (math.isfinite(level) and 0.0 < level < 1.0):
                raise ValueError(f"state_levels[{i}]: a drive's threshold must be in (0, 1), got {level}")
        if any(b <= a for a, b in zip(self.state_levels, self.state_levels[1:])):
            raise ValueError(f"state_levels: thresholds must increase, got {self.state_levels}")
        check_range("rest_below", self.rest_below, 0.0, 1.0)
        drive_names = [d.name for d in self.drives]
        for name, level in self.rested_levels.items():
            if name not in drive_names:
                raise ValueError(f"rested_levels: {name!r} is no drive (expected one of {drive_names})")
            if not (math.isfinite(level) and 0.0 < level < self.rest_below):
                # At or above rest_below the drive is dominant, never rested: nothing to split.
                raise ValueError(f"rested_levels.{name}: a rested drive's threshold must be in (0, rest_below "
                                 f"= {self.rest_below}), got {level}")
        check_range("reward_exponent", self.reward_exponent, 1.0)
        check_range("reward_knee", self.reward_knee, 0.0, 1.0)
        if self.reward_knee and self.reward_exponent == 1.0:
            raise ValueError("reward_knee: makes the drives below it linear in the reward; with "
                             "reward_exponent = 1 the reward is linear already")
        check_range("deficit_cost", self.deficit_cost, 0.0)
        if self.deficit_cost and self.reward != "change":
            raise ValueError(f"deficit_cost: adds the deficits to the change reward only; reward = "
                             f"{self.reward!r} is made of them already")
        if self.shaping_discounted and self.reward != "change":
            raise ValueError(f"shaping_discounted: discounts the change reward's end comfort; reward = "
                             f"{self.reward!r} has no change term")
        names = [d.name for d in self.drives]
        if len(set(names)) != len(names):
            raise ValueError(f"drives: duplicate names {names}")
        motivations = [*names, REST]
        for i, s in enumerate(self.skills):
            if s.motivation not in motivations:
                raise ValueError(f"skills[{i}].motivation: {s.motivation!r} is no drive's (expected one of "
                                 f"{motivations})")
        if not self.skills:
            raise ValueError("skills: at least one skill is needed")
        missing = [m for m in motivations if m not in {s.motivation for s in self.skills}]
        if missing:
            raise ValueError(f"skills: no skill serves the motivations {missing}")
        for i, e in enumerate(self.motivation_schedule):
            if e.motivation not in motivations:
                raise ValueError(f"motivation_schedule[{i}].motivation: expected one of {motivations}, "
                                 f"got {e.motivation!r}")
        if self.fixed_motivation:
            check_choice("fixed_motivation", self.fixed_motivation, motivations)
        skills = sorted({s.name for s in self.skills})
        for motivation in self.oracle_motivations:
            if motivation not in motivations:
                raise ValueError(f"oracle_motivations: {motivation!r} is no motivation (expected one of "
                                 f"{motivations})")
        if self.oracle_motivations and self.values != "drive_model":
            raise ValueError("oracle_motivations: takes the oracle's skill once the drive model plans; set "
                             "values = \"drive_model\"")
        for motivation, skill in self.oracle_skills.items():
            if motivation not in motivations:
                raise ValueError(f"oracle_skills: {motivation!r} is no motivation (expected one of {motivations})")
            if skill not in skills:
                raise ValueError(f"oracle_skills.{motivation}: {skill!r} is no skill (expected one of {skills})")

    @property
    def motivations(self) -> list[str]:
        return [*(d.name for d in self.drives), REST]

    @property
    def levels(self) -> int:
        """Levels a motivation's Q state has: its drive's (state_levels) or, rested, every
        combination of the rested_levels drives."""
        return max(len(self.state_levels) + 1, 2 ** len(self.rested_levels))

    @property
    def targets(self) -> list[str]:
        return list(dict.fromkeys(s.target for s in self.skills))

    def scripted(self, seq: int) -> str | None:
        """The scripted motivation at iteration ``seq``, or None when the drives decide."""
        if self.fixed_motivation:
            return self.fixed_motivation
        current = None
        for e in sorted(self.motivation_schedule, key=lambda e: e.at):
            if seq >= e.at:
                current = e.motivation
        return current


def drive_cost(d: float, power: float, knee: float = 0.0) -> float:
    """A drive's cost in the Q reward: ``d ** power`` above ``knee``, its tangent there below
    (slope ``power * knee ** (power - 1)``), less the tangent's value at 0 so that 0 costs 0.
    Convex and continuous with its slope; ``knee = 0`` is the power alone."""
    if not knee:
        return d ** power
    offset = (power - 1.0) * knee ** power   # the power at the knee less the tangent's value at 0
    if d >= knee:
        return d ** power + offset
    return power * knee ** (power - 1.0) * d


def satisfaction(motivation: str, p: Perception, c: DmsConfig) -> float:
    """Satisfaction in [0, 1] of perception ``p`` under ``motivation``: near and in front of
    the motivation's target (the paper: minimize distance and angle); 1 for rest."""
    drive = next((d for d in c.drives if d.name == motivation), None)
    if drive is None:
        # Resting is satisfied whatever the robot perceives: the satisfaction model learns a
        # constant, every imagined action ties, and the gentlest (no turning) is chosen.
        return 1.0
    target = drive.target
    if not p.visible.get(target, False):
        return 0.0
    d = p.sensors.get(f"{target}_distance", c.max_distance)
    a = abs(p.sensors.get(f"{target}_angle", c.max_angle))
    s = 1.0 - 0.5 * min(d / c.max_distance, 1.0) - 0.5 * min(a / c.max_angle, 1.0)
    return float(min(max(s, 0.0), 1.0))


@dataclass(frozen=True)
class Skill:
    name: str
    motivation: str
    target: str
    mode: str = "periodic"
    ends_on: tuple[str, ...] = ()
    max_iterations: int = 0
    actuators: tuple[tuple[str, float], ...] = ()   # held while active (SkillConfig.actuators)


@dataclass
class Decision:
    skill: Skill
    state: dict[str, int]
    comfort: float          # :meth:`Dms.comfort` at the choice: what the reward is the change from
    iteration: int
    allowed: dict[str, list[int]] | None = None   # per target, the actions not blocked at the choice
    cost: float = 0.0       # the discounted deficits of the iterations it ran (cost rewards, deficit_cost)
    trace: RunTrace | None = None   # what each iteration of it did (values = "drive_model")


class PlannedChoice(NamedTuple):
    """The drive model's choice in one Q state, over the drives of the iterations spent there."""

    greedy: str          # the skill the planned values choose most often
    oracle: str          # the oracle's most frequent choice at the same drives
    updates: int         # the runs the model holds of ``greedy``
    agreeing: float      # the share of those iterations on which the two choose the same
    # The mean, over those iterations, of the planned value of the planner's choice less
    # that of the oracle's (with the model's count bonus, what the choice ranks by), in the
    # units of the Q update's reward: how much the planner
    # expects to gain by differing (0 where they agree); a small gap is a near tie.
    value_gap: float


@dataclass
class Dms:
    config: DmsConfig
    seed: int = 0
    q: ObjectQLearning | None = None
    drives: dict[str, float] = field(default_factory=dict)
    states: dict[str, SkillState] = field(default_factory=dict)   # skill name -> its state
    active: Decision | None = None
    last_stamp: float | None = None
    iteration: int = 0
    motivation_changes: int = 0
    motivation_at_choice: str = ""    # the dominant motivation when the active skill was chosen
    catches: int = 0
    deficit_sum: float = 0.0          # 1 - comfort, summed over every iteration so far (excess_cost)
    # (motivation at choice, skill) -> [ended runs, sum of their rewards, sum of their
    # iterations]: what each skill earned, under every policy (the Q update's reward).
    outcomes: dict[tuple[str, str], list[float]] = field(default_factory=dict)
    # (skill, why it ended) -> runs, why being its period, an event of its ends_on
    # ("caught"), its max_iterations, its becoming "blocked", or its being "interrupted" by a
    # change of the dominant motivation (see _ending); and (skill, why) of the run that
    # ended on the latest iteration, None when none did.
    endings: Counter = field(default_factory=Counter)
    ended: tuple[str, str] | None = None
    # The choice made on the latest iteration by the learned policy (the drive model once it
    # plans, the Q tables once they exploit), as (skill, the oracle's skill at the same
    # moment); None on every other iteration, exploration's choices included.
    policy_choice: tuple[str, str] | None = None

    def __post_init__(self) -> None:
        c = self.config
        self.skills = [Skill(s.name, s.motivation, s.target, s.mode, tuple(s.ends_on), s.max_iterations,
                             tuple(sorted(s.actuators.items()))) for s in c.skills]
        self.targets = c.targets
        # Per Q table, the names of its actions: the skills acting on each target, or every
        # skill once in the one table.
        if c.q_tables == "one":
            self.actions = {ONE_TABLE: list(dict.fromkeys(s.name for s in self.skills))}
        else:
            self.actions = {t: [s.name for s in self.skills if s.target == t] for t in self.targets}
        if self.q is None:
            self.q = ObjectQLearning(c.q, {t: len(c.motivations) * c.levels * 2
                                           for t in self.actions},
                                     {t: len(a) for t, a in self.actions.items()})
        self.rng = np.random.default_rng(self.seed)
        self.drives = self.drives or {d.name: d.initial for d in c.drives}
        self.states = {s.name: "ready" for s in self.skills}
        self._blocks = {s.name: dict(s.blocked_above) for s in c.skills}
        self.model = DriveModel(c) if c.values == "drive_model" else None
        self._sensors: dict[str, float] = {}   # the deficit drives' sensors at the last iteration
        self.at: tuple[bool, ...] = ()          # per drive model target, whether the robot is at it now
        self.view: tuple[bool, ...] = ()        # per drive model target, whether it is in view now
        # Every target a catch is seen of: the drives', the skills' and the drive model's.
        self._catch_targets = list(dict.fromkeys([*(d.target for d in c.drives), *self.targets,
                                                  *(self.model.targets if self.model is not None else ())]))
        self.at_target: dict[str, bool] = {}    # per target, whether it is within the catch distance and angle
        self.caught_now: dict[str, bool] = {}   # per target, whether it was caught on this iteration

    # --- drives ---------------------------------------------------------------------

    def _drives_met(self, cost) -> float:
        """1 - the weighted mean of ``cost`` of each drive."""
        weights = {d.name: d.weight for d in self.config.drives}
        total = sum(weights.values())
        if total <= 0:
            return 1.0
        return float(1.0 - sum(weights[k] * cost(v) for k, v in self.drives.items()) / total)

    def wellbeing(self) -> float:
        return self._drives_met(lambda d: d)

    def comfort(self) -> float:
        """What the Q update's reward is the change of: the drives raised to
        ``reward_exponent`` (the wellbeing itself at 1), linear below ``reward_knee``."""
        c = self.config
        return self._drives_met(lambda d: drive_cost(d, c.reward_exponent, c.reward_knee))

    def dominant(self, seq: int | None = None) -> str:
        scripted = self.config.scripted(self.iteration if seq is None else seq)
        if scripted is not None:
            return scripted
        name, value = max(self.drives.items(), key=lambda kv: kv[1])
        return name if value >= self.config.rest_below else REST

    def _caught(self, p: Perception, target: str) -> bool:
        c = self.config
        return (p.visible.get(target, False) and p.sensors.get(f"{target}_distance", 1e9) < c.catch_distance
                and abs(p.sensors.get(f"{target}_angle", 1e9)) < c.catch_angle)

    def _see_catches(self, p: Perception) -> None:
        """Which targets the robot is at now (``self.at_target``) and which of them it has
        just caught (``self.caught_now``: at it now and, with ``catch_once``, not at it on the
        iteration before)."""
        before = self.at_target
        self.at_target = {t: self._caught(p, t) for t in self._catch_targets}
        self.caught_now = {t: at and not (self.config.catch_once and before.get(t, False))
                           for t, at in self.at_target.items()}

    def _update_drives(self, p: Perception) -> float:
        """Update the drives from ``p``; the seconds since the last perception."""
        dt = 0.0 if self.last_stamp is None else max(0.0, p.stamp - self.last_stamp)
        self.last_stamp = p.stamp
        for d in self.config.drives:
            if d.kind == "growing":
                caught = self.caught_now[d.target]
                self.catches += caught
                value = self.drives[d.name] + d.growth_per_s * dt - (d.relief if caught else 0.0)
            elif d.sensor in p.sensors:
                value = 1.0 - p.sensors[d.sensor]
            else:
                continue
            self.drives[d.name] = float(min(max(value, 0.0), 1.0))
        return dt

    def _trace(self, p: Perception, dt: float) -> None:
        """Add this iteration to the active run's trace (the drive model learns from it)."""
        model = self.model
        changes = [p.sensors[s] - self._sensors[s] if s in p.sensors and s in self._sensors else 0.0
                   for s in model.sensors]
        self._sensors.update({s: p.sensors[s] for s in model.sensors if s in p.sensors})
        self.at = tuple(self.at_target[t] for t in model.targets)
        self.view = tuple(bool(p.visible.get(t, False)) for t in model.targets)
        if self.active is not None and self.active.trace is not None:
            self.active.trace.add(dt, changes, list(self.at), list(self.view),
                                  [self.caught_now[t] for t in model.targets])

    # --- skills ---------------------------------------------------------------------

    def state(self, p: Perception, motivation: str) -> dict[str, int]:
        """Per Q table: the dominant motivation, its drive's level (``state_levels``) and
        (``state_in_view``, a target's table) whether the target is in view, as ``2 *
        (motivation + level * motivations) + in_view``; without the view the odd states go
        unused, and without levels the level is 0, so that tables and their store keep one
        layout."""
        c = self.config
        m = c.motivations.index(motivation) + len(c.motivations) * self.level(motivation)
        return {t: 2 * m + (1 if c.state_in_view and p.visible.get(t, False) else 0) for t in self.actions}

    def level(self, motivation: str) -> int:
        """How many of ``state_levels`` the drive of ``motivation`` has reached; at rest, bit i
        set for the i-th drive of ``rested_levels`` (by name) at or above its threshold."""
        if motivation == REST:
            return sum(1 << i for i, (name, at) in enumerate(sorted(self.config.rested_levels.items()))
                       if self.drives.get(name, 0.0) >= at)
        drive = self.drives.get(motivation)
        return 0 if drive is None else bisect.bisect_right(self.config.state_levels, drive)

    def state_level(self, state: dict[str, int]) -> int:
        """The drive's level a Q state holds (see :meth:`state`)."""
        return next(iter(state.values())) // 2 // len(self.config.motivations)

    def _blocked(self, p: Perception) -> set[str]:
        return {name for name, limits in self._blocks.items()
                if any(p.sensors.get(sensor, -np.inf) >= v for sensor, v in limits.items())}

    def oracle(self, motivation: str, blocked: set[str] = frozenset()) -> str:
        """The hand-written policy: the skill of the dominant motivation (rest otherwise), or
        the one ``oracle_skills`` names for it."""
        chosen = self.config.oracle_skills.get(motivation)
        if chosen is not None and chosen not in blocked:
            return chosen
        for s in self.skills:
            if s.motivation == motivation and s.name not in blocked:
                return s.name
        return next(s.name for s in self.skills if s.motivation == REST)

    def step(self, p: Perception) -> tuple[Skill, bool]:
        """One iteration: update drives; learn and choose when due. (active skill, changed)."""
        self.iteration += 1
        self._see_catches(p)
        dt = self._update_drives(p)
        if self.model is not None:
            self._trace(p, dt)
        if self._accrues:
            deficit = 1.0 - self.comfort()
            if self.active is not None:
                self._accrue(self.active, deficit)
            self.deficit_sum += deficit
        motivation = self.dominant(p.seq)
        self.ended = None
        self.policy_choice = None
        if self.config.scripted(p.seq) is not None:  # the motivation is given: no choice, no learning
            skill = next(s for s in self.skills if s.motivation == motivation)
            previous = self.active.skill if self.active else None
            changed = previous is not None and previous.motivation != skill.motivation
            self.motivation_changes += changed
            if previous != skill:
                self.active = Decision(skill, self.state(p, motivation), self.comfort(), self.iteration)
            self.states = {s.name: ("activated" if s.name == skill.name else "ready") for s in self.skills}
            return skill, changed
        blocked = self._blocked(p)
        why = None if self.active is None else self._ending(self.active, p, motivation, blocked)
        if self.active is not None and why is None:
            return self.active.skill, False
        state = self.state(p, motivation)
        allowed = self._allowed(blocked)
        if self.active is not None:
            self.ended = (self.active.skill.name, why)
            self.endings[self.ended] += 1
            reward, discount = self._reward(self.active)
            tally = self.outcomes.setdefault((self.motivation_at_choice, self.active.skill.name), [0, 0.0, 0])
            tally[0] += 1
            tally[1] += reward
            tally[2] += self.iteration - self.active.iteration
            if self.model is not None and self.active.trace is not None:
                self.model.add(self.active.skill.name, self.active.trace, self.iteration)
            if self.config.policy == "q":
                table = self._table(self.active.skill)
                self.q.update(table, self.actions[table].index(self.active.skill.name), self.active.state, state,
                              reward, self.active.allowed, allowed, discount)
        learned = self.config.policy == "q" and (self.planning if self.model is not None else self.q.exploiting)
        skill = self._choose(state, motivation, blocked, allowed)
        if learned:
            self.policy_choice = (skill.name, self.oracle(motivation, blocked))
        previous = self.active.skill if self.active else None
        changed = previous is None or previous.motivation != skill.motivation
        if changed and previous is not None:
            self.motivation_changes += 1
        self.active = Decision(skill, state, self.comfort(), self.iteration, allowed,
                               trace=RunTrace(at=self.at, view=self.view) if self.model is not None else None)
        self.motivation_at_choice = motivation
        self.states = {s.name: "blocked" if s.name in blocked else "ready" for s in self.skills}
        self.states[skill.name] = "activated"
        return skill, changed

    def _relieving(self, motivation: str) -> bool:
        """The active skill's motivation gave way to rest while it serves it, and
        ``relief_interrupts`` is off: it runs on."""
        return (not self.config.relief_interrupts and motivation == REST
                and self.active.skill.motivation == self.motivation_at_choice)

    def _periods(self, active: Decision) -> float:
        """How long ``active`` has run, in units of ``decision_every`` iterations."""
        return (self.iteration - active.iteration) / self.config.decision_every

    def _accrue(self, active: Decision, deficit: float) -> None:
        """Add this iteration's deficit, discounted from the choice on, to the run's cost."""
        ran = self._periods(active) - 1.0 / self.config.decision_every   # 0 at the first iteration
        if self.config.reward == "excess_cost" and self.iteration > 1:
            deficit -= self.deficit_sum / (self.iteration - 1)   # the mean of the iterations before
        active.cost += deficit * self.config.q.gamma ** ran / self.config.decision_every

    def _reward(self, active: Decision) -> tuple[float, float | None]:
        """The Q update's reward for the run of ``active`` that ends now, and the discount of
        the next state's value (None: gamma, one choice)."""
        # A reward charged per iteration is discounted per iteration too (the semi-Markov
        # update): discounted per choice, a skill that ends early would see the deficits of
        # the choices after it discounted as if a whole period had passed.
        discount = self.config.q.gamma ** self._periods(active) if self._accrues else None
        if self.config.reward != "change":
            return -active.cost, discount
        end = self.comfort()
        if self.config.shaping_discounted:
            # comfort - 1 is the potential (minus the deficit): a constant shift of a
            # discounted potential is a constant reward per iteration, which no policy
            # changes, and from 0 the values stay near the undiscounted change's.
            end = 1.0 + (self.config.q.gamma if discount is None else discount) * (end - 1.0)
        return end - active.comfort - self.config.deficit_cost * active.cost, discount

    @property
    def _accrues(self) -> bool:
        """Whether the reward counts the deficits of the iterations a skill runs."""
        return self.config.reward != "change" or self.config.deficit_cost > 0

    def _ending(self, active: Decision, p: Perception, motivation: str, blocked: set[str]) -> str | None:
        """Why the active skill's run ends on this iteration (see ``endings``), or None
        while it runs on. Its working mode's own end comes first (it was done anyway), then
        its becoming blocked, then an interruption by a change of the dominant motivation."""
        skill, ran = active.skill, self.iteration - active.iteration
        if skill.mode == "periodic":
            if ran >= self.config.decision_every:
                return "period"
        elif skill.max_iterations and ran >= skill.max_iterations:
            return "max_iterations"
        elif "caught" in skill.ends_on and self.caught_now[skill.target]:
            return "caught"
        if skill.name in blocked:
            return "blocked"
        if self.motivation_at_choice != motivation and not self._relieving(motivation):
            return "interrupted"
        return None

    def _choose(self, state: dict[str, int], motivation: str, blocked: set[str],
                allowed: dict[str, list[int]]) -> Skill:
        policy, dm = self.config.policy, self.config.drive_model
        name = None
        if policy == "oracle":
            name = self.oracle(motivation, blocked)
        elif policy == "random":
            names = sorted({s.name for s in self.skills if s.name not in blocked})
            name = names[int(self.rng.integers(len(names)))]
        elif self.planning:
            if motivation in self.config.oracle_motivations:
                name = self.oracle(motivation, blocked)
            else:
                retried = self.model.unrelieved(motivation, blocked) if dm.retry_unrelieved else None
                name = retried or self.model.best(self.drives, blocked, self.at, self.view, self.iteration)
        elif self.model is not None and dm.until_ready == "fewest_runs":
            name = self.model.short_of_runs(blocked, motivation)   # None: the Q tables choose
        if name is not None:
            return next(s for s in self.skills if s.name == name)
        by_skill = {name: [(t, a) for t in self.actions for a in allowed[t] if self.actions[t][a] == name]
                    for name in dict.fromkeys(s.name for s in self.skills)}
        table, action = self.q.choose(state, self.rng, allowed, list(by_skill.values()))
        name = self.actions[table][action]
        return next(s for s in self.skills if s.name == name and self._table(s) == table)

    @property
    def planning(self) -> bool:
        """Whether the q policy chooses by the drive model's planned values now."""
        return self.config.policy == "q" and self.model is not None and self.model.ready

    def _table(self, skill: Skill) -> str:
        """The Q table that holds ``skill``: its target's, or the one table."""
        return ONE_TABLE if self.config.q_tables == "one" else skill.target

    def _allowed(self, blocked: set[str]) -> dict[str, list[int]]:
        """Per Q table, the indices of its actions that are not blocked."""
        return {t: [i for i, name in enumerate(names) if name not in blocked] for t, names in self.actions.items()}

    def greedy(self, state: dict[str, int], blocked: set[str] = frozenset()) -> str:
        """The skill the Q tables value most in ``state`` (no exploration)."""
        target, action = self.q.greedy(state, self._allowed(set(blocked)))
        return self.actions[target][action]

    def planned(self, visited: Iterable[tuple[dict[str, float], tuple[bool, ...], tuple[bool, ...]]],
                motivation: str) -> PlannedChoice:
        """With the drive model planning: the skill its values choose most often at the
        ``visited`` drives (and the targets the robot was at and saw) of a state, beside the oracle's
        most frequent choice there, each with the skills blocked at those drives (see
        :class:`PlannedChoice`)."""
        planned, oracle = Counter(), Counter()
        same, gap, n = 0, 0.0, 0
        for drives, at, view in visited:
            blocked = self.model.blocked_at(drives)
            mine, values = self.model.ranked(drives, blocked, at, view)
            theirs = self.oracle(motivation, blocked)
            planned[mine] += 1
            oracle[theirs] += 1
            same += mine == theirs
            gap += values[mine] - values[theirs]
            n += 1
        greedy = planned.most_common(1)[0][0]
        return PlannedChoice(greedy, oracle.most_common(1)[0][0], len(self.model.runs[greedy]),
                             same / max(n, 1), gap / max(n, 1))

    def q_value(self, state: dict[str, int], skill: str) -> float:
        """The Q value of ``skill`` in ``state``: the highest over the Q tables that hold it."""
        return max(float(self.q.q[t][state[t], a]) for t in self.actions
                   for a, name in enumerate(self.actions[t]) if name == skill)

    def updates(self, state: dict[str, int], skill: str) -> int:
        """The Q updates ``skill`` has had in ``state``, over every Q table that holds it:
        0 means its value there is still the initial one, never learned."""
        return int(sum(self.q.visits[t][state[t], a] for t in self.actions
                       for a, name in enumerate(self.actions[t]) if name == skill))

    def q_values(self, p: Perception) -> dict[str, dict[str, float]]:
        state = self.state(p, self.dominant(p.seq))
        return {t: {self.actions[t][a]: float(self.q.q[t][state[t], a]) for a in range(len(self.actions[t]))}
                for t in self.actions}

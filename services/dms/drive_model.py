"""A learned model of what each skill does to the drives, and the values planned with it.

Seed 001's Q-learning values a skill in a state (the dominant motivation) by the rewards of
its runs there. With the state the motivation alone, a chase when rested leads back to the
rested state whatever battery it spent, so its cost (the dock search it brings nearer) is
never seen, and a rested state is visited too seldom for the values to separate anyway.

This model keeps, for each skill, the newest runs it made under any motivation and policy,
each as what happened on every iteration of it: the seconds that passed, the change of each
deficit drive's sensor (the battery) and which targets were caught. A run is replayed from
any drives: the growing drives grow with the seconds and drop at each catch of their target,
the deficit drives follow the sensor's changes, and the run ends where the DMS would end it
(its working mode, its becoming blocked, a change of the dominant motivation), its reward
counted as the Q update counts it. Replaying every kept run from every point of a grid over
the drives (and of the places: which targets the robot is at, see ``at_targets``) gives a
semi-Markov decision process on the drives themselves, which value iteration solves: the
value of each skill at the robot's actual drives and place (Dyna's planning with a learned
model, Sutton 1990; the options' model of Sutton, Precup and Singh 1999).
"""

from __future__ import annotations

import itertools
from collections import defaultdict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mdb.config import Config, check_choice, check_range

if TYPE_CHECKING:  # the DMS's configuration; core imports this module
    from services.dms.core import DmsConfig, DriveConfig

REST = "rest"   # the motivation when no drive presses (every drive below rest_below)
MAX_GRID_POINTS = 20_000   # grid ** drives: three drives at 27 points per drive
UNTIL_READY = ("q", "fewest_runs")   # what chooses before the model plans (DriveModelConfig.until_ready)


class DriveModelConfig(Config):
    grid: int = 21          # points per drive on [0, 1]: the drives' grid the values are planned on
    runs_kept: int = 30     # the newest runs kept per skill
    min_runs: int = 3       # every skill this many runs before the planned values choose
    sweeps: int = 60        # value-iteration sweeps after each new run (from the last values)
    # Plan on the drives and the place: which targets the robot is at (caught: near and in
    # front). Resting on the dock charges, resting elsewhere does not, and the drives alone
    # cannot say where the robot is; a recharge ends on the dock, a chase at the ball. A
    # skill is valued at a place from its runs that began there (all its runs while it has
    # fewer than min_runs there), each leading to the drives and the place it ended at. False: the drives
    # alone, every run of a skill counting wherever the robot is. Measured (README, "the DMS
    # plans with a model of its drives"), 36 seeds: on the drives alone a little better than
    # the Q tables (median wellbeing 0.900 against 0.893, better on 21) and agreeing with the
    # oracle no more often, a rest anywhere taken for one beside the ball or on the dock
    # (seed 9 rested under energy for 120 iterations); with the places 0.904, better on 25.
    at_targets: bool = True
    # With at_targets: also tell, of each target the robot is not at, whether it is in view,
    # so that a place per target is out of view, in view or at it. A recharge chosen with the
    # dock in view is a walk to it, one chosen with the dock out of view a search first; and a
    # search cut short by a change of motivation that found the dock leaves the robot where
    # the next recharge is short, which "not at the dock" alone cannot say. A place holding
    # fewer than min_runs runs of a skill values it from the runs of its at-or-not place
    # (those chosen at the same targets, whatever was in view), and only where that too has
    # fewer, from every run. Measured before that back-off (README, "Measured since, not
    # shipped: how near a tie the disagreements are"), seeds 0-11: median wellbeing 0.893
    # against 0.902, every visited state on 2 (3); each of the nine places held too few runs
    # of its own, and valued a skill from every run. With it (README, "Measured since, not
    # shipped: trying again a skill left untried"), seeds 0-11: 0.903 against 0.904, the
    # same runs as without the view on 6 seeds, every visited state on 6 (6).
    in_view: bool = False
    # The choice adds bonus / sqrt(1 + n) to each skill's planned value, n being the kept runs
    # its value at the robot's place comes from (MBIE-EB's bonus, Strehl and Littman 2008,
    # at the choice): a skill judged on a few runs, an unlucky search among them, is tried
    # again rather than left on them for life. It fades as every skill's kept runs fill
    # (runs_kept); 0: none. Measured (the same README entry), 36 seeds at 0.03: mean
    # wellbeing 0.903 against 0.896 but better on 18 and worse on 17 (seed 210 0.913 against
    # 0.787, seed 7 0.859 against 0.901), every visited state on 10 (11).
    bonus: float = 0.0
    # The discount per decision_every iterations the values are planned with; None: the
    # Q-learning's gamma. Seed 001's 0.9 looks some 300 iterations ahead at decision_every
    # 30, while the robot's wellbeing is what it keeps over its life: a battery topped up
    # now pays back over longer than that. The full experiment plans with 0.97, about 1,000
    # iterations ahead (README, "Shipped: the drive model plans a life ahead").
    gamma: float | None = None
    # The choice adds staleness_bonus * sqrt(tau) to each skill's planned value, tau the
    # decision periods (decision_every iterations) since a run of it last ended (Dyna-Q+'s
    # bonus, Sutton 1990, at the choice as in Sutton and Barto's exercise 8.4): what a skill
    # does is not fixed, since the behaviour that runs it learns all life (a dock search
    # that failed on young models may succeed later), and a greedy choice never tries again
    # a skill its old runs undervalue. Unlike ``bonus`` it does not fade: it grows while a
    # skill is left untried, and a run resets it. The summary's greedy rows leave it out
    # (it is exploration, not what the model values). Counted from the
    # DMS's start (a restart counts every skill as just run). 0: none. Measured (README,
    # "Measured since, not shipped: trying again a skill left untried"), 36 seeds at 0.003:
    # better on 19, worse on 17, every visited state on 12 (16); seed 203 recharged or
    # rested under play for 319 iterations (100).
    staleness_bonus: float = 0.0
    # With staleness_bonus: only the skills that serve the dominant motivation (a recharge
    # under energy, a rest when rested) gain it, so that a skill is tried again where it is
    # meant to relieve a drive, not wherever it was left untried longest. Measured (the same
    # README entry), seeds 0-11 at 0.003: better on 6, worse on 6, every visited state on 5 (6).
    staleness_own_motivation: bool = False
    # What the q policy chooses by while some skill has run fewer than min_runs times (the
    # model cannot plan yet). "q": the Q tables' exploration (seed 001's Boltzmann draw).
    # "fewest_runs": each choice is a skill still short of min_runs runs and not blocked,
    # one that serves the dominant motivation first, else the one of fewest runs (the Q
    # tables choose where every short skill is blocked: a recharge with a full battery).
    # The Boltzmann draw of a few updates goes on choosing what one lucky run valued: on
    # seed 103 of bench/dms.py a rest under play that saw a catch made the robot rest under
    # play seven periods running, its play drive rising from 0.2 to 0.87, and the model
    # planned from iteration 489 on.
    until_ready: str = "q"
    # Once the model plans: under a drive whose skill none of the kept runs shows relieving
    # it (no recharge that ever charged, no chase that ever caught), that skill is chosen,
    # tried again, rather than planned around: its runs say only that it has not worked yet,
    # and planned around it the drive can only grow. With min_runs = 2 seed 6 of bench/dms.py
    # kept two recharges, both interrupted before the dock, and from iteration 198 chased or
    # rested under energy and never recharged again, 327 iterations on a flat battery. The summary's
    # greedy rows leave it out (it is exploration, not what the model values).
    retry_unrelieved: bool = False

    def __post_init__(self) -> None:
        check_range("grid", self.grid, 2)
        check_range("runs_kept", self.runs_kept, 1)
        check_range("min_runs", self.min_runs, 1)
        check_range("sweeps", self.sweeps, 1)
        check_range("bonus", self.bonus, 0.0)
        check_range("staleness_bonus", self.staleness_bonus, 0.0)
        check_choice("until_ready", self.until_ready, UNTIL_READY)
        if self.min_runs > self.runs_kept:
            raise ValueError(f"min_runs: {self.min_runs} runs of every skill before the model plans, but only "
                             f"runs_kept = {self.runs_kept} are kept: it would never plan")
        if self.gamma is not None:
            check_range("gamma", self.gamma, 0.0, 1.0)
            if self.gamma >= 1.0:
                raise ValueError(f"gamma: expected a discount below 1 (the values of a life without end "
                                 f"diverge at 1), got {self.gamma!r}")
        if self.in_view and not self.at_targets:
            raise ValueError("drive_model.in_view: the view refines the places of at_targets; set at_targets = true")


@dataclass
class Run:
    """What one skill run did, iteration by iteration (the iteration it ended on last)."""

    seconds: np.ndarray      # (k,) robot time of each iteration
    sensors: np.ndarray      # (k, deficit drives) change of each deficit drive's sensor
    caught: np.ndarray       # (k, targets) bool
    at: tuple[bool, ...] = ()   # per target, whether the robot was at it when the skill was chosen
    # Per target, whether it was in view when the skill was chosen, and (k, targets) on each
    # iteration; () and None for a run recorded without them (a store written before they
    # were kept), read as in view where the robot was at it.
    view: tuple[bool, ...] = ()
    visible: np.ndarray | None = None
    # (k, targets): the catches of each iteration, the iterations a target was caught on
    # (``caught`` says where the robot was: at the target); None for a run recorded before
    # they were kept apart, whose catches are read from ``caught``.
    catches: np.ndarray | None = None

    @property
    def caught_events(self) -> np.ndarray:
        """(k, targets): the iterations each target was caught on (what relieves a drive)."""
        return self.caught if self.catches is None else self.catches


@dataclass
class RunTrace:
    """A run being recorded: one :meth:`add` per iteration after the choice."""

    at: tuple[bool, ...] = ()     # per target, whether the robot was at it at the choice
    view: tuple[bool, ...] = ()   # per target, whether it was in view at the choice
    seconds: list[float] = field(default_factory=list)
    sensors: list[list[float]] = field(default_factory=list)
    caught: list[list[bool]] = field(default_factory=list)
    visible: list[list[bool]] = field(default_factory=list)
    catches: list[list[bool]] = field(default_factory=list)

    def add(self, seconds: float, sensor_changes: list[float], caught: list[bool],
            visible: list[bool] | None = None, catches: list[bool] | None = None) -> None:
        """One iteration: its seconds, the deficit sensors' changes, per target whether the
        robot is at it (``caught``), sees it (None: where it is at it) and has just caught it
        (``catches``; None: wherever it is at it)."""
        self.seconds.append(seconds)
        self.sensors.append(sensor_changes)
        self.caught.append(caught)
        self.visible.append(caught if visible is None else visible)
        self.catches.append(caught if catches is None else catches)

    def run(self, deficits: int, targets: int) -> Run:
        return Run(np.asarray(self.seconds, float), np.asarray(self.sensors, float).reshape(-1, deficits),
                   np.asarray(self.caught, bool).reshape(-1, targets), tuple(self.at), tuple(self.view),
                   np.asarray(self.visible, bool).reshape(-1, targets),
                   np.asarray(self.catches, bool).reshape(-1, targets))


class DriveModel:
    """The kept runs of every skill and the values planned from them (see the module)."""

    def __init__(self, config: "DmsConfig") -> None:
        self.config = config
        c = config.drive_model
        self.names = list(dict.fromkeys(s.name for s in config.skills))
        self.skills = {name: next(s for s in config.skills if s.name == name) for name in self.names}
        self.drives = list(config.drives)
        self.deficits = [d for d in self.drives if d.kind == "deficit"]
        self.sensors = [d.sensor for d in self.deficits]
        self._weights = np.array([d.weight for d in self.drives])
        self.targets = list(dict.fromkeys([*(d.target for d in self.drives), *(s.target for s in config.skills)]))
        n = len(self.drives)
        if c.grid ** n > MAX_GRID_POINTS:
            raise ValueError(f"drive_model.grid: {c.grid} points for each of {n} drives is {c.grid ** n} grid "
                             f"points, more than {MAX_GRID_POINTS}")
        self.gamma = config.q.gamma if c.gamma is None else c.gamma
        self.axis = np.linspace(0.0, 1.0, c.grid)
        self.points = np.array(list(itertools.product(self.axis, repeat=n)), float)   # (P, n)
        self.runs: dict[str, list[Run]] = {name: [] for name in self.names}
        # Per skill, per kept run, replayed from every grid point: (reward, discount, corner
        # indices, corner weights) of the point it ends at.
        self._outcomes: dict[str, list[tuple[np.ndarray, ...]]] = {name: [] for name in self.names}
        # The places planned on: every combination of being at each target (with in_view, of
        # being out of view of it, 0, in view, 1, or at it, 2), or (at_targets off) None, one
        # place for everywhere.
        where = (0, 1, 2) if c.in_view else (False, True)
        self.places: list[tuple | None] = (
            list(itertools.product(where, repeat=len(self.targets))) if c.at_targets else [None])
        # Per skill, per place (``Run.at``; None: every run): the replays stacked for a sweep.
        self._stacked: dict[str, dict[tuple | None, tuple[np.ndarray, ...]]] = {}
        self._stacked_runs: dict[str, dict[tuple | None, int]] = {}   # the same: the runs each stack holds
        self.available = {name: ~self._blocked(name, self.points) for name in self.names}
        self.values = np.zeros((len(self.places), len(self.points)))   # per place, per grid point
        # (skill, place) -> its value at every grid point
        self.q: dict[tuple[str, tuple | None], np.ndarray] = {}
        self.last_ran = {name: 0 for name in self.names}   # the DMS iteration each skill's last run ended on

    # --- learning -------------------------------------------------------------------

    def add(self, skill: str, trace: RunTrace, now: int | None = None) -> None:
        """Keep an ended run of ``skill`` (one iteration at least) and plan again; ``now``:
        the DMS iteration it ended on (the staleness bonus's clock)."""
        if now is not None:
            self.last_ran[skill] = now
        if trace.seconds:
            self.keep(skill, trace.run(len(self.deficits), len(self.targets)))

    def restore(self, runs: list[tuple[str, Run]]) -> None:
        """Keep stored runs, oldest first, and plan once (the DMS's store at a restart)."""
        for skill, run in runs:
            self.keep(skill, run, plan=False)
        if runs:
            self._plan(self.config.drive_model.sweeps * 10)

    def keep(self, skill: str, run: Run, plan: bool = True) -> None:
        kept, outcomes = self.runs[skill], self._outcomes[skill]
        kept.append(run)
        outcomes.append(self._replay(skill, run, self.points))
        if len(kept) > self.config.drive_model.runs_kept:
            del kept[0], outcomes[0]
        self._stacked[skill] = {None: self._stack(outcomes)}
        self._stacked_runs[skill] = {None: len(outcomes)}
        if self.config.drive_model.at_targets:
            # Each run counts at its place and (in_view) at its at-or-not place.
            groups: dict[tuple, list[tuple[np.ndarray, ...]]] = defaultdict(list)
            for r, o in zip(kept, outcomes):
                place = self._place(r.at, r.view)
                groups[place].append(o)
                if self.config.drive_model.in_view:
                    groups[self._coarse(place)].append(o)
            for key, mine in groups.items():
                if len(mine) >= self.config.drive_model.min_runs:
                    self._stacked[skill][key] = self._stack(mine)
                    self._stacked_runs[skill][key] = len(mine)
        if plan:
            self._plan(self.config.drive_model.sweeps)

    def _stack(self, outcomes: list[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, ...]:
        """Q = the runs' mean reward + the sum over (run, corner) of discount * weight / runs
        * V[corner]: the mean reward, and the corners and coefficients, for one gather a sweep."""
        r, d, idx, w = (np.stack(parts) for parts in zip(*outcomes))
        coef = d[:, :, None] * w / len(outcomes)
        return (r.mean(axis=0), idx.transpose(1, 0, 2).reshape(len(self.points), -1),
                coef.transpose(1, 0, 2).reshape(len(self.points), -1))

    def _place(self, at: tuple[bool, ...], view: tuple[bool, ...] = ()) -> tuple | None:
        """The place planned on for the targets ``at`` and those in ``view`` (none known: at
        no target; no view known: in view where at)."""
        c = self.config.drive_model
        if not c.at_targets:
            return None
        n = len(self.targets)
        at = tuple(bool(x) for x in at) if len(at) == n else (False,) * n
        if not c.in_view:
            return at
        view = tuple(bool(x) for x in view) if len(view) == n else at
        return tuple(2 if a else int(v) for a, v in zip(at, view))

    @staticmethod
    def _coarse(place: tuple) -> tuple:
        """With in_view: the stack key of the place's at-or-not place (only which targets the
        robot is at), the one a place of fewer than min_runs runs backs off to."""
        return ("at", *(x == 2 for x in place))

    def _source(self, stacks: dict, place: tuple | None) -> tuple | None:
        """The stack a skill is valued from at ``place``: the place's own, or (in_view) its
        at-or-not place's, or every run's."""
        if place in stacks:
            return place
        if self.config.drive_model.in_view and place is not None and self._coarse(place) in stacks:
            return self._coarse(place)
        return None

    @property
    def ready(self) -> bool:
        return all(len(self.runs[name]) >= self.config.drive_model.min_runs for name in self.names)

    def short_of_runs(self, blocked: set[str], motivation: str) -> str | None:
        """``until_ready = "fewest_runs"``: the skill to run next for the model's sake, of
        those not blocked with fewer than min_runs runs the first serving ``motivation``,
        else the one of fewest runs (the configuration's order breaks ties); None where
        every such skill is blocked."""
        short = [n for n in self.names
                 if len(self.runs[n]) < self.config.drive_model.min_runs and n not in blocked]
        if not short:
            return None
        return min(short, key=lambda n: (self.skills[n].motivation != motivation, len(self.runs[n])))

    def unrelieved(self, motivation: str, blocked: set[str]) -> str | None:
        """``retry_unrelieved``: the skill serving the drive of ``motivation``, not blocked,
        none of whose kept runs relieved that drive on any iteration (a deficit drive's
        sensor rose, a growing drive's target was caught); None where there is none (rest
        has no drive)."""
        drive = self._drive(motivation)
        if drive is None:
            return None
        return next((name for name in self.names
                     if self.skills[name].motivation == motivation and name not in blocked
                     and not any(self._relief(drive, run).any() for run in self.runs[name])), None)

    # --- replaying a run from other drives --------------------------------------------

    def _comfort(self, drives: np.ndarray) -> np.ndarray:
        c = self.config
        weights, total = self._weights, self._weights.sum()
        if total <= 0:
            return np.ones(len(drives))
        power, knee = c.reward_exponent, c.reward_knee
        if knee:
            offset = (power - 1.0) * knee ** power
            cost = np.where(drives >= knee, drives ** power + offset, power * knee ** (power - 1.0) * drives)
        else:
            cost = drives ** power
        return 1.0 - cost @ weights / total

    def _dominant(self, drives: np.ndarray) -> np.ndarray:
        """Index of the dominant drive, or -1 for rest (Dms.dominant: the first largest)."""
        best = np.argmax(drives, axis=1)
        return np.where(drives[np.arange(len(drives)), best] >= self.config.rest_below, best, -1)

    def _blocked(self, skill: str, drives: np.ndarray) -> np.ndarray:
        """Where ``skill`` is blocked: a limit on a deficit drive's sensor (1 - the drive)
        reached; a limit on any other sensor is not known from the drives (never blocked)."""
        blocked = np.zeros(len(drives), bool)
        for sensor, limit in self.skills[skill].blocked_above.items():
            if sensor in self.sensors:
                i = self.drives.index(self.deficits[self.sensors.index(sensor)])
                blocked |= 1.0 - drives[:, i] >= limit
        return blocked

    def _replay(self, skill: str, run: Run, start: np.ndarray) -> tuple[np.ndarray, ...]:
        """``run`` replayed from each row of ``start``: the Q update's reward (Dms._reward),
        the next state's discount, and where it ends (drives and place) as corners of the
        places' grids (place index * grid points + grid point) and their weights."""
        c, s = self.config, self.skills[skill]
        gamma, every = self.gamma, c.decision_every
        drives = start.copy()
        first = self._comfort(drives)
        at_choice = self._dominant(drives)
        names = [d.name for d in self.drives]
        own = names.index(s.motivation) if s.motivation in names else -1
        running = np.ones(len(drives), bool)
        cost = np.zeros(len(drives))
        ran = np.zeros(len(drives))
        end = drives.copy()
        end_place = np.zeros(len(drives), int)
        k = len(run.seconds)
        catches = run.caught_events
        # Where the recorded run ended (blocked, interrupted) and the replay runs on, it goes
        # on as its last iteration went, no catch, up to the length the skill may run, if
        # that iteration relieved the skill's own drive (at the dock: charging): a recharge
        # that filled the battery from 0.75 is not taken to stop a quarter short when
        # replayed from 0.5, as if a second search had to follow. A run that ended still
        # searching ends where it did: what the search would have found is not known.
        length = k
        if self._relieved_last(s, run):
            length = max(k, every if s.mode == "periodic" else s.max_iterations or 4 * k)
        for i in range(length):
            t = min(i, k - 1)
            caught = catches[i] if i < k else np.zeros(len(self.targets), bool)
            for j, d in enumerate(self.drives):
                if d.kind == "growing":
                    relief = d.relief if caught[self.targets.index(d.target)] else 0.0
                    drives[:, j] += d.growth_per_s * run.seconds[t] - relief
                else:
                    drives[:, j] -= run.sensors[t, self.deficits.index(d)]
            np.clip(drives, 0.0, 1.0, out=drives)
            cost += running * (1.0 - self._comfort(drives)) * gamma ** (i / every) / every
            ran += running
            # Dms._ending, in its order: the working mode, blocked, then an interruption.
            n = i + 1
            if s.mode == "periodic":
                ends = np.full(len(drives), n >= every)
            elif s.max_iterations and n >= s.max_iterations:
                ends = np.ones(len(drives), bool)
            elif "caught" in s.ends_on and caught[self.targets.index(s.target)]:
                ends = np.ones(len(drives), bool)
            else:
                ends = np.zeros(len(drives), bool)
            now = self._dominant(drives)
            relieving = (not c.relief_interrupts) & (now == -1) & (at_choice == own)
            ends |= self._blocked(skill, drives) | ((now != at_choice) & ~relieving)
            if i == length - 1:
                ends[:] = True
            stop = running & ends
            end[stop] = drives[stop]
            if self.config.drive_model.at_targets:
                # Carried on past the record, the robot is still where it last was (on the
                # dock), though the catches that relieved a drive are not repeated.
                seen = run.visible[t] if run.visible is not None else ()
                end_place[stop] = self.places.index(self._place(run.caught[t], seen))
            running &= ~stop
            if not running.any():
                break
        accrues = c.reward != "change" or c.deficit_cost > 0
        discount = gamma ** (ran / every) if accrues else np.full(len(drives), gamma)
        last = self._comfort(end)
        if c.reward != "change":
            reward = -cost
        else:
            if c.shaping_discounted:
                last = 1.0 + discount * (last - 1.0)
            reward = last - first - c.deficit_cost * cost
        corners, weights = self._corners(end)
        return reward, discount, corners + end_place[:, None] * len(self.points), weights

    def _relieved_last(self, skill, run: Run) -> bool:
        """Whether the last iteration of ``run`` relieved the drive ``skill`` serves (a deficit
        drive's sensor rose, a growing drive's target was caught); a skill of rest has no drive
        and always goes on."""
        drive = self._drive(skill.motivation)
        return True if drive is None else bool(self._relief(drive, run)[-1])

    def _drive(self, motivation: str) -> "DriveConfig | None":
        """The drive of ``motivation``, None for rest."""
        return next((d for d in self.drives if d.name == motivation), None)

    def _relief(self, drive: "DriveConfig", run: Run) -> np.ndarray:
        """(k,) bool: the iterations of ``run`` that relieved ``drive`` (a deficit drive's
        sensor rose, a growing drive's target was caught)."""
        if drive.kind == "deficit":
            return run.sensors[:, self.deficits.index(drive)] > 0.0
        return run.caught_events[:, self.targets.index(drive.target)]

    def _corners(self, drives: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Multilinear interpolation on the grid: for each row of ``drives`` the indices of
        the 2^n grid points around it and their weights."""
        g = self.config.drive_model.grid
        n = drives.shape[1]
        x = np.clip(drives, 0.0, 1.0) * (g - 1)
        lo = np.minimum(np.floor(x).astype(int), g - 2)
        frac = x - lo
        corners, weights = [], []
        for bits in itertools.product((0, 1), repeat=n):
            b = np.array(bits)
            index = np.zeros(len(drives), int)
            for j in range(n):
                index = index * g + lo[:, j] + b[j]
            corners.append(index)
            weights.append(np.prod(np.where(b, frac, 1.0 - frac), axis=1))
        return np.stack(corners, axis=1), np.stack(weights, axis=1)

    # --- planning -------------------------------------------------------------------

    def _plan(self, sweeps: int) -> None:
        """Value iteration on the grid: at each place, each skill's value is the mean over its
        kept runs from there of the reward plus the discounted value of the drives and the
        place the run ends at; a point's value at a place is its best skill's there, among
        those not blocked."""
        for _ in range(sweeps):
            values = np.zeros_like(self.values)
            flat = self.values.reshape(-1)
            shared: dict[tuple[str, tuple | None], np.ndarray] = {}
            for i, place in enumerate(self.places):
                best = np.full(len(self.points), -np.inf)
                for name, stacks in self._stacked.items():
                    # A place without runs of its own shares the skill's values of a coarser
                    # place (with in_view, the at-or-not place's; else every run's): computed
                    # once a sweep.
                    key = self._source(stacks, place)
                    q = shared.get((name, key))
                    if q is None:
                        reward, idx, coef = stacks[key]
                        q = shared[(name, key)] = reward + (flat[idx] * coef).sum(axis=1)
                    self.q[(name, place)] = q
                    best = np.maximum(best, np.where(self.available[name], q, -np.inf))
                values[i] = np.where(np.isfinite(best), best, 0.0)
            self.values = values

    def skill_values(self, drives: dict[str, float], at: tuple[bool, ...] = (),
                     view: tuple[bool, ...] = ()) -> dict[str, float]:
        """Each skill's planned value at ``drives`` with the robot at the targets ``at`` and
        the targets ``view`` in view (interpolated on the grid); a skill not run yet is worth
        nothing."""
        point = np.array([[drives.get(d.name, 0.0) for d in self.drives]])
        idx, w = self._corners(point)
        place = self._place(at, view)
        out = {}
        for name in self.names:
            q = self.q.get((name, place))
            out[name] = float((q[idx[0]] * w[0]).sum()) if q is not None else -np.inf
        return out

    def choice_values(self, drives: dict[str, float], at: tuple[bool, ...] = (),
                      view: tuple[bool, ...] = (), now: int | None = None) -> dict[str, float]:
        """What the choice ranks the skills by: their planned values plus the count bonus of
        the runs each value comes from at the robot's place (``bonus``) and, given the DMS
        iteration ``now``, the staleness bonus (``staleness_bonus``)."""
        values = self.skill_values(drives, at, view)
        c = self.config.drive_model
        if c.staleness_bonus and now is not None:
            gains = set(values)
            if c.staleness_own_motivation:
                point = np.array([[drives.get(d.name, 0.0) for d in self.drives]])
                i = int(self._dominant(point)[0])
                dominant = self.drives[i].name if i >= 0 else REST
                gains = {name for name in gains if self.skills[name].motivation == dominant}
            for name in gains:
                periods = max(now - self.last_ran[name], 0) / self.config.decision_every
                values[name] += c.staleness_bonus * np.sqrt(periods)
        if c.bonus:
            place = self._place(at, view)
            # a place without a stack of its own is valued from a coarser one's runs, as in _plan
            runs = {name: n[self._source(n, place)] for name, n in self._stacked_runs.items()}
            values = {name: v + c.bonus / np.sqrt(1.0 + runs.get(name, 0)) for name, v in values.items()}
        return values

    def blocked_at(self, drives: dict[str, float]) -> set[str]:
        """The skills blocked at ``drives``, as far as the drives tell (see :meth:`_blocked`)."""
        point = np.array([[drives.get(d.name, 0.0) for d in self.drives]])
        return {name for name in self.names if self._blocked(name, point)[0]}

    def best(self, drives: dict[str, float], blocked: set[str], at: tuple[bool, ...] = (),
             view: tuple[bool, ...] = (), now: int | None = None) -> str:
        """The skill of the highest planned value at ``drives`` (and the targets ``at`` and
        in ``view``) among those not blocked, with the bonuses of :meth:`choice_values`."""
        return self.ranked(drives, blocked, at, view, now)[0]

    def ranked(self, drives: dict[str, float], blocked: set[str], at: tuple[bool, ...] = (),
               view: tuple[bool, ...] = (), now: int | None = None) -> tuple[str, dict[str, float]]:
        """:meth:`best`, with the :meth:`choice_values` it chose by."""
        values = self.choice_values(drives, at, view, now)
        open_ = [n for n in self.names if n not in blocked] or self.names
        return max(open_, key=lambda n: values[n]), values

"""The behaviour process: the current models, action selection by imagination, and (when
configured) behaviour evolution shipped to the gateway's reactive executor: every
``evolve_every`` perceptions it sends its current models to the controller islands
(``BehaviorContext``), and ships the best controller they send back once it beats the
shipped one on the models current then.

Free-running, it answers each perception at once with the models it holds. In a lockstep
run it answers a perception only once the barrier of :mod:`services.behavior.barrier`
holds for it, and reports what it still waits for (status ``waiting_for``, and a warning
every ``stall_report_s``).

Model updates (each evolver's latest best, each model's newest STM snapshot) are buffered
as they arrive and applied between two decisions, in a fixed order (model, then worker),
so a decision never sees half an update and the same messages give the same models.
"""

from __future__ import annotations

import json
import math
from collections import deque

import numpy as np
import rerun as rr

from mdb import keys
from mdb.config import Config, check_choice, check_range, resolve_path
from mdb.digest import Digest
from mdb.division import Division, DivisionConfig, check_division, divide
from mdb.genome import forward
from mdb.messages import (BehaviorContext, BehaviorCurrent, Command, LtmEntry, ModelBest, Motivation, Perception,
                          Satisfaction, StmIngested, StmSnapshot, StmVersion)
from mdb.robot_config import load_robot, nearest_zero, previous_action
from mdb.runtime import Runtime
from mdb.transport import Request
from mdb.contract import Port
from mdb.service import ServiceSpec
from mdb.trace import Tracer
from services.behavior.barrier import LockstepBarrier
from services.behavior.controllers import ControllerConfig, Controllers, Probation
from services.behavior.imagination import Imagination
from services.behavior.models import CurrentModels
from services.behavior.selection import (EXPLORATION_MODES, NOVELTY_OF, ActionSelection, ExplorationConfig,
                                        UndecidedConfig)

NAME = "behavior"
DECISION_KINDS = ("imagined", "explore", "search", "no_model", "controller", "skill")
SATISFACTIONS_HELD = 1024   # evolved: satisfactions received and not yet taken at a decision
MOTIVATIONS_HELD = 1024     # follow_skills: the DMS's motivations not yet taken at a decision


def _drop_oldest(by_seq: dict[int, object], limit: int) -> None:
    """Keep the ``limit`` newest entries of ``by_seq`` (a DMS far ahead of the robot)."""
    while len(by_seq) > limit:
        del by_seq[min(by_seq)]


class BehaviorConfig(Config):
    robot_config: str = "deploy/robots/aibo.toml"
    division: DivisionConfig = DivisionConfig()   # the memory's: one [division] table of the experiment
    actuator: str = "angular_speed"
    candidates: int = 11                          # actions imagined per decision
    # Samples a candidate model is judged on before it becomes current: the newest STM
    # and, beyond its size, the recent snapshots' older samples (0: the newest STM only).
    model_window: int = 0
    selection: str = "direct"                     # direct: command each iteration; evolved: ship controllers
    explore_iterations: int = 30                  # epsilon decays from epsilon_start to epsilon_end over these
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    exploration_mode: str = "random"              # random | novelty: see ExplorationConfig
    exploration_novelty: str = "satisfaction"     # novelty of: satisfaction | world | both (ExplorationConfig.novelty_of)
    explore_hold: int = 1                         # decisions an exploring action is kept for
    explore_max_change: float = math.inf          # an exploring action's largest change from the last (ExplorationConfig.max_change)
    undecided: UndecidedConfig = UndecidedConfig()  # [behavior.undecided]: when the models cannot tell
    controller: ControllerConfig = ControllerConfig()
    # evolved: perceptions between two contexts sent to the controller islands (each
    # island then evolves its configured generations on the models current at that perception)
    evolve_every: int = 5
    # Command the actuators the DMS's active skill holds (a skill's `actuators`: resting
    # stands still) instead of imagining, on the iterations it holds them. In lockstep each
    # decision then waits for the DMS's motivation of its iteration.
    follow_skills: bool = False
    # Ask the world and internal models only within the range each sensor input spans in
    # the model's newest STM snapshot, clamping the rest (services/behavior/imagination.py):
    # in direct decisions, and in the contexts the controller islands of selection =
    # "evolved" imagine controllers in (each model's range travels with it).
    clamp_to_support: bool = False
    # The same for the satisfaction model, on the inputs named here (satisfaction inputs of
    # the division): each is clamped to the range it spans in the satisfaction model's newest
    # STM snapshot (services/behavior/imagination.py), in direct decisions and in the
    # controller islands' contexts. []: the satisfaction model is asked as it is.
    clamp_satisfaction: list[str] = []
    # The world and internal models' answers clamped to the range of the targets in each
    # model's newest STM snapshot (the changes it has seen, where it predicts the change), in
    # direct decisions: a model fitted on one sample and its mirror image had predicted a
    # turn moving the ball by 0.4 m in one iteration. Not with selection = "evolved" (the
    # controller islands' contexts carry no target ranges).
    clamp_predictions: bool = False
    query_timeout_s: float = 2.0
    stall_report_s: float = 5.0                   # lockstep: say what a decision waits for this often

    def __post_init__(self) -> None:
        check_choice("selection", self.selection, ["direct", "evolved"])
        check_range("candidates", self.candidates, 2, 1001)
        check_range("model_window", self.model_window, 0, 100_000)
        check_choice("exploration_mode", self.exploration_mode, list(EXPLORATION_MODES))
        check_choice("exploration_novelty", self.exploration_novelty, list(NOVELTY_OF))
        check_range("explore_iterations", self.explore_iterations, 0)
        check_range("explore_hold", self.explore_hold, 1, 1000)
        check_range("explore_max_change", self.explore_max_change, 0.0)
        check_range("stall_report_s", self.stall_report_s, 0.01)
        check_range("evolve_every", self.evolve_every, 1, 100_000)
        if self.selection == "evolved" and self.clamp_predictions:
            raise ValueError("clamp_predictions: not available with selection = \"evolved\" (the controller "
                             "islands imagine with the world models' answers as they are)")
        if self.selection == "evolved" and self.division.satisfaction_inputs_by_motivation:
            # Controller islands imagine with the satisfaction model on every input.
            raise ValueError("division.satisfaction_inputs_by_motivation: not available with selection = "
                             "\"evolved\" (controllers are evolved on every satisfaction input)")

    @property
    def exploration(self) -> ExplorationConfig:
        return ExplorationConfig(explore_iterations=self.explore_iterations, epsilon_start=self.epsilon_start,
                                 epsilon_end=self.epsilon_end, mode=self.exploration_mode, hold=self.explore_hold,
                                 novelty_of=self.exploration_novelty, max_change=self.explore_max_change)


class Behavior:
    def __init__(self, rt: Runtime, conf: BehaviorConfig) -> None:
        self.rt, self.conf = rt, conf
        robot = load_robot(resolve_path(conf.robot_config))
        self.division = divide(robot, conf.division)
        check_clamp_satisfaction(self.division, conf.clamp_satisfaction)
        self.actuator_ranges = robot.actuator_ranges()
        if conf.actuator not in self.actuator_ranges:
            raise ValueError(f"actuator: {conf.actuator!r} is not an actuator of the robot")
        lo, hi = self.actuator_ranges[conf.actuator]
        # The previous actions only where a model reads them: a gateway older than them
        # does not send them, and the behaviour of a division without them does not need them.
        read = {n for spec in self.division.models.values() for n in spec.inputs}
        previous = {previous_action(a) for a in self.actuator_ranges}
        self.required = set(robot.perception_ranges()) - (previous - read)
        self.models = CurrentModels.of(self.division, conf.model_window,
                                       frozenset(m for m, s in self.division.models.items() if s.kind == "satisfaction"))
        others = {k: v for k, v in robot.actuator_defaults().items() if k != conf.actuator}
        stand_when = conf.undecided.stand_when
        if stand_when and stand_when not in robot.perception_ranges():
            raise ValueError(f"undecided.stand_when: {stand_when!r} is not a sensor of the robot (expected one of "
                             f"{sorted(robot.perception_ranges())})")
        # What a search standing commands beside its turn: each other actuator nearest 0.
        self.standing = nearest_zero({k: r for k, r in self.actuator_ranges.items() if k != conf.actuator})
        self.selection = ActionSelection(Imagination(self.division, self.models, conf.actuator,
                                                     conf.clamp_to_support, frozenset(conf.clamp_satisfaction),
                                                     conf.clamp_predictions),
                                         np.linspace(lo, hi, conf.candidates), others, conf.exploration,
                                         np.random.default_rng(rt.context.seed_for(NAME, rt.instance)),
                                         conf.undecided)
        self.lockstep = rt.context.lockstep
        evolved = conf.selection == "evolved"
        self.controllers = Controllers(self.division, self.models, conf.actuator, conf.controller,
                                       conf.clamp_to_support, frozenset(conf.clamp_satisfaction)) if evolved else None
        self.barrier = LockstepBarrier(sorted(self.division.models), needs_satisfaction=evolved,
                                       behavior=self.controllers.behavior if evolved else "",
                                       needs_motivation=conf.follow_skills)
        self.pending_bests: dict[str, dict[str, ModelBest]] = {m: {} for m in self.division.models}
        # Per model and island: bests received and adopted, so a user sees which islands
        # (e.g. one started later on another host) actually feed the current models.
        self.islands: dict[str, dict[str, dict[str, int]]] = {m: {} for m in self.division.models}
        if evolved:
            self.islands[self.controllers.behavior] = {}
        self.snapshots: dict[str, StmSnapshot] = {}
        self.waiting: Perception | None = None
        self.waiting_since = 0.0
        self.digest = Digest()
        self.tracer = Tracer(rt.recording(f"{NAME}-{rt.instance}"))
        r = rt.robot
        self.command_pub = rt.publisher(keys.command(r), express=True)
        rt.subscribe(keys.model_best(r, "*", "*"), ModelBest, self._on_best)
        rt.subscribe(keys.stm_version(r, "*"), StmVersion, self._on_version)
        if self.lockstep:
            rt.subscribe(keys.stm_ingested(r), StmIngested, self._on_ingested)
            rt.subscribe_liveliness(keys.island(r, "*"), self._island_joined, self._island_left)
            rt.every(conf.stall_report_s, self._report_stall)
        elif evolved:   # which controller islands are up (the status shows them; none: a warning)
            rt.subscribe_liveliness(keys.island(r, self.controllers.behavior), self._island_joined,
                                    self._island_left)
        # Evolved selection still decides directly (exploring, imagining) until the
        # exploration schedule is over and a controller has been shipped.
        rt.subscribe(keys.perception(r), Perception, self._on_perception)
        # follow_skills: per seq, the actuators the DMS's active skill holds ({}: none).
        self.holds: dict[int, dict[str, float]] = {}
        if conf.follow_skills:
            rt.subscribe(keys.motivation(r), Motivation, self._on_motivation)
        if conf.selection == "evolved":
            self._setup_evolution()
        for model in self.division.models:  # the memory may already hold data
            rt.call_soon(self._fetch, model)

    # --- models ---------------------------------------------------------------------

    def _on_best(self, best: ModelBest, key: str) -> None:
        if self.controllers is not None and best.model == self.controllers.behavior:
            self._on_controller(best, key)
            return
        if best.model not in self.models.slots:
            return  # another division's model (e.g. an experiment with more targets)
        try:
            self.models.check(best.model, best.genome)
        except ValueError as exc:
            self.rt.reject(key, str(exc))
            return
        self.pending_bests[best.model][best.worker] = best
        self._tally(best.model, best.worker, "bests")
        self.barrier.on_best(best.model, best.worker, best.stm_version)
        self._try_decide()

    def _on_version(self, v: StmVersion, key: str) -> None:
        if v.model in self.models.slots and v.version > self._known_version(v.model):
            self._fetch(v.model)

    def _known_version(self, model: str) -> int:
        snap = self.snapshots.get(model)
        return snap.version if snap is not None else self.models.slots[model].version

    def _fetch(self, model: str) -> None:
        selector = keys.stm(self.rt.robot, model)
        for snap in self.rt.query(selector, StmSnapshot, self.conf.query_timeout_s):
            spec = self.division.models[model]
            if (snap.inputs.cols, snap.targets.cols) != (spec.n_inputs, spec.n_outputs):
                self.rt.reject(selector, f"StmSnapshot: {snap.inputs.cols} inputs -> {snap.targets.cols} targets, "
                                         f"model {model} has {spec.n_inputs} -> {spec.n_outputs}")
                continue
            if snap.version > self._known_version(model):
                self.snapshots[model] = snap
                self.barrier.on_snapshot(model, snap.version)
        self._try_decide()

    def _apply_updates(self) -> None:
        """Between two decisions: newest snapshots first, then the bests re-scored on them."""
        for model in sorted(self.models.slots):
            snap = self.snapshots.pop(model, None)
            if snap is not None:
                self.models.new_snapshot(model, snap.version, snap.inputs.array(), snap.targets.array(),
                                         snap.motivation, snap.huber_delta)
                self._trace_fig3(model, snap.version)
            for worker in sorted(self.pending_bests[model]):
                if self.models.offer(model, self.pending_bests[model][worker].genome):
                    self.rt.count("model_swaps")
                    self._tally(model, worker, "adopted")
            self.pending_bests[model].clear()
        self.rt.set_status(**self._models_record())

    def _models_record(self) -> dict:
        """Each model's version, score and swaps, and each island's tally (copies)."""
        return {"models": {m: {"version": s.version, "score": s.score if np.isfinite(s.score) else None,
                               "swaps": s.swaps} for m, s in sorted(self.models.slots.items())},
                "islands": {m: {w: dict(c) for w, c in ws.items()} for m, ws in self.islands.items()}}

    def _tally(self, model: str, worker: str, what: str) -> None:
        counts = self.islands[model].setdefault(worker, {"bests": 0, "adopted": 0})
        counts[what] += 1

    def _trace_fig3(self, model: str, version: int) -> None:
        """The paper's Fig. 3: the STM's targets against the current model's outputs."""
        slot = self.models.slots[model]
        if slot.current is None or not self.tracer.enabled:
            return
        idx = np.arange(len(slot.y), dtype=np.float32)
        outputs = self.division.models[model].outputs
        predicted = forward(slot.current, slot.x)
        # One plot per output: a group model's sensors each get theirs.
        paths = {name: f"behavior/stm_vs_model/{model}" + (f"/{name}" if len(outputs) > 1 else "") for name in outputs}
        strips = {name: (np.column_stack([idx, slot.y[:, j]]), np.column_stack([idx, predicted[:, j]]))
                  for j, name in enumerate(outputs)}

        def log(rec: rr.RecordingStream) -> None:
            rec.set_time("stm_version", sequence=version)
            for name, (stm, pred) in strips.items():
                rec.log(paths[name], rr.LineStrips2D(
                    [stm, pred], colors=[(200, 200, 200), (40, 40, 40)], labels=["STM", "model"]))

        self.tracer.submit(log)

    # --- the lockstep barrier ------------------------------------------------------------

    def _on_ingested(self, msg: StmIngested, key: str) -> None:
        self.barrier.on_ingested(msg)
        for model, version in msg.versions.items():
            if model in self.models.slots and version > self._known_version(model):
                self._fetch(model)  # the version announcement may still be on its way
        self._try_decide()

    def _island_joined(self, key: str) -> None:
        self.barrier.island_joined(*keys.parse_island(key))

    def _island_left(self, key: str) -> None:
        model, worker = keys.parse_island(key)
        self.barrier.island_left(model, worker)
        if self.controllers is not None and model == self.controllers.behavior:
            self.pending_controllers.pop(worker, None)
        self._try_decide()

    def _report_stall(self) -> None:
        if self.waiting is None:
            return
        missing = self.barrier.missing(self.waiting.seq)
        waited = self.rt.clock.monotonic() - self.waiting_since
        self.rt.set_status(waiting_for=missing, waiting_seq=self.waiting.seq)
        if waited >= self.conf.stall_report_s and missing:
            self.rt.log.warning("lockstep: iteration %d has waited %.0f s for: %s", self.waiting.seq, waited,
                                "; ".join(missing))
            for model in self.models.slots:
                if any(m.startswith(f"memory: snapshot of {model} ") for m in missing):
                    self._fetch(model)  # a lost reply: ask again
            if self.controllers is not None and self.context is not None and \
                    any(m.startswith(f"evolver {self.controllers.behavior}/") for m in missing):
                self.context_pub.put(self.context)   # an island that joined after it went out

    # --- skills that hold actuators -----------------------------------------------------

    def _on_motivation(self, m: Motivation, key: str) -> None:
        hold = dict(m.actuators)
        problem = self._hold_problem(hold)
        if problem:
            # Rejected, and the iteration is imagined as usual: the robot keeps going.
            self.rt.reject(key, f"Motivation of seq {m.seq} (skill {m.skill!r}): {problem}")
            hold = {}
        self.holds[m.seq] = hold
        _drop_oldest(self.holds, MOTIVATIONS_HELD)
        if self.lockstep:
            self.barrier.on_motivation(m.seq)
            self._try_decide()

    def _hold_problem(self, hold: dict[str, float]) -> str:
        for name, value in sorted(hold.items()):
            if name not in self.actuator_ranges:
                return f"actuators.{name}: not an actuator of the robot ({sorted(self.actuator_ranges)})"
            lo, hi = self.actuator_ranges[name]
            if not lo <= value <= hi:
                return f"actuators.{name}: {value} outside the robot's range [{lo}, {hi}]"
        return ""

    def _take_hold(self, seq: int) -> dict[str, float]:
        """The actuators held on ``seq``: its own motivation's (lockstep waits for it), or
        free-running the newest received before it."""
        seqs = [k for k in self.holds if k <= seq]
        if not seqs:
            return {}
        newest = max(seqs)
        for k in seqs:
            if k != newest:
                del self.holds[k]
        return self.holds[newest]

    # --- direct action selection -----------------------------------------------------

    def _on_perception(self, p: Perception, key: str) -> None:
        missing = sorted(self.required - set(p.sensors))
        if missing:
            self.rt.reject(key, f"Perception: missing sensors {missing}")
            return  # no command: the gateway's reactive executor acts on its own
        if not self.lockstep:
            self._decide(p)
            return
        self.waiting, self.waiting_since = p, self.rt.clock.monotonic()
        self._try_decide()

    def _try_decide(self) -> None:
        p = self.waiting
        if p is None or self.barrier.missing(p.seq):
            return
        self.waiting = None
        self.rt.set_status(waiting_for=[], waiting_seq=None)
        self._decide(p)

    def _decide(self, p: Perception) -> None:
        self._apply_updates()
        evolved = self.conf.selection == "evolved"
        if evolved:
            self._take_satisfactions(p.seq)
        hold = self._take_hold(p.seq) if self.conf.follow_skills else {}
        if hold:
            # A command wins over a shipped controller at the gateway (in lockstep in place
            # of the go-ahead it waits for).
            self._command_hold(p, hold)
            if evolved:
                self.held.append(p.seq)
                self._after_decision()
            return
        if evolved and self.shipped is not None:
            # The gateway's reactive executor runs the shipped controller on this frame.
            self.rt.count("decisions.controller")
            self.digest.add([p.seq, None, "controller", self._scores()])
            self.rt.log.debug("decision %s", self.digest.last[-1])
            # A controller judged better now drives this very frame: the go-ahead names it,
            # so the gateway acts with no other (it may hold a newer one than the go-ahead's).
            self._after_decision()
            if self.lockstep:   # the go-ahead, naming the controller the gateway must have installed
                self.command_pub.put(Command(seq=p.seq, actuators={}, stamp=p.stamp, by="controller",
                                             behavior_version=self.version))
            version, fitness = self.version, self.shipped_message.fitness

            def log_driven(rec: rr.RecordingStream) -> None:
                rec.set_time("iteration", sequence=p.seq)
                rec.log("behavior/decision", rr.TextLog("controller"))
                rec.log("behavior/controller_version", rr.Scalars(version))
                rec.log("behavior/controller_fitness", rr.Scalars(fitness))

            self.tracer.submit(log_driven)
            return
        decision = self.selection.decide(p)
        value, why = decision.value, decision.why
        self.rt.count(f"decisions.{why}")
        n = self.selection.decisions
        if n % 50 == 0:
            self.rt.log.info("%d decisions: %s", n,
                             {k: self.rt.counter(f"decisions.{k}") for k in DECISION_KINDS})
        actuators = {self.conf.actuator: value}
        stand_when = self.conf.undecided.stand_when
        if why == "search" and stand_when and p.sensors.get(stand_when, 0.0) > 0.5:
            actuators.update(self.standing)   # pressed against an obstacle, it turns standing
            self.rt.count("searches_standing")
        # The command before any controller this perception ships: on the iteration of the
        # first shipment the gateway is still waiting for a command, and takes it.
        self.command_pub.put(Command(seq=p.seq, actuators=actuators, stamp=p.stamp, by=why))
        self.digest.add([p.seq, value, why, self._scores()])
        self.rt.log.debug("decision %s", self.digest.last[-1])
        sat = None if decision.imagined is None else decision.imagined.satisfaction.copy()

        def log(rec: rr.RecordingStream) -> None:
            rec.set_time("iteration", sequence=p.seq)
            rec.log("behavior/command", rr.Scalars(value))
            rec.log("behavior/decision", rr.TextLog(why))
            if sat is not None:
                rec.log("behavior/candidates", rr.BarChart(sat))
                rec.log("behavior/predicted_satisfaction", rr.Scalars(float(sat.max())))

        self.tracer.submit(log)
        if evolved:
            self._after_decision()

    def _command_hold(self, p: Perception, hold: dict[str, float]) -> None:
        """The active skill holds these actuators: commanded as they are, nothing imagined
        (and the exploration schedule, which is the models', does not advance)."""
        self.rt.count("decisions.skill")
        self.command_pub.put(Command(seq=p.seq, actuators=hold, stamp=p.stamp, by="skill"))
        value = hold.get(self.conf.actuator)
        self.digest.add([p.seq, value, "skill", self._scores()])
        self.rt.log.debug("decision %s", self.digest.last[-1])

        def log(rec: rr.RecordingStream) -> None:
            rec.set_time("iteration", sequence=p.seq)
            rec.log("behavior/decision", rr.TextLog("skill"))
            if value is not None:
                rec.log("behavior/command", rr.Scalars(value))

        self.tracer.submit(log)

    def _scores(self) -> dict[str, float]:
        return {m: float(s.score) for m, s in sorted(self.models.slots.items()) if np.isfinite(s.score)}

    # --- behaviour evolution -----------------------------------------------------------

    def _setup_evolution(self) -> None:
        c = self.controllers
        self.controller_inputs = c.inputs
        self.shipped = None                      # the shipped controller (normalized genome)
        self.shipped_message: BehaviorCurrent | None = None
        self.version = 0
        self.perceptions = 0
        # The contexts sent to the controller islands; their bests not yet judged, by island.
        self.round = 0
        self.context: BehaviorContext | None = None
        self.pending_controllers: dict[str, ModelBest] = {}
        self.warned_no_island = False
        cc = self.conf.controller
        self.probation = Probation(cc.probation, cc.withdraw_below)
        self.withdrawn = None                    # the last withdrawn controller: the bar for the next
        self.cooldown = 0                        # direct decisions left before the next shipment
        r = self.rt.robot
        self.context_pub = self.rt.publisher(keys.behavior_context(r, c.behavior))
        # Islands that start later ask for the newest context instead of waiting for the next.
        self.rt.queryable(keys.behavior_context(r, c.behavior), self._answer_context)
        # Express like the commands, so that a controller is not held in a batch behind
        # the command that follows it.
        self.behavior_pub = self.rt.publisher(keys.behavior_current(r), express=True)
        # The LTM of behaviours (see ControllerConfig): the satisfactions obtained while
        # shipped controllers drove under the current motivation, and the best mean stored
        # under each motivation.
        self.motivation = ""
        self.driving: deque[float] = deque(maxlen=self.conf.controller.store_after)
        self.best_stored: dict[str, float] = {}
        self.ltm_pub = self.rt.publisher(keys.ltm_store(r, c.behavior))
        # Satisfactions are taken in seq order at the decisions (the lockstep barrier waits
        # for each), not as they arrive: which controller a satisfaction is credited to,
        # and so what the LTM keeps, must not depend on the bus's timing.
        self.satisfactions: dict[int, Satisfaction] = {}
        self.held: deque[int] = deque(maxlen=SATISFACTIONS_HELD)   # seqs a skill's actuators were held on
        self.rt.subscribe(keys.satisfaction(r), Satisfaction, self._on_satisfaction)

    def _answer_context(self, request: Request) -> BehaviorContext | None:
        return self.context   # None before the models a controller needs are all current: no reply

    def _on_controller(self, best: ModelBest, key: str) -> None:
        try:
            self.controllers.check(best.genome)
        except ValueError as exc:
            self.rt.reject(key, str(exc))
            return
        self.pending_controllers[best.worker] = best
        self._tally(best.model, best.worker, "bests")
        self.barrier.on_best(best.model, best.worker, best.stm_version)
        self._try_decide()

    def _after_decision(self) -> None:
        """Evolved selection, at each decision: judge the controllers the islands sent, then,
        when due, send the next context.
        Counted in perceptions, not seconds, so that a lockstep run evolves the same
        controllers on the same models whatever the machine's speed."""
        self._judge_controllers()
        self.perceptions += 1
        if self.perceptions % self.conf.evolve_every == 0:
            self._send_context()

    def _send_context(self) -> None:
        starts = self.controllers.starts()
        if starts is None or not self.controllers.ready():
            return
        islands = sorted(self.barrier.islands.get(self.controllers.behavior, ()))
        if not islands and not self.warned_no_island:
            self.warned_no_island = True
            self.rt.log.warning("selection = evolved, but no controller island is up (`mdb run evolver --model %s`): "
                                "until one is, nothing evolves controllers and the robot stays on direct selection",
                                self.controllers.behavior)
        self.round += 1
        self.context = self.controllers.context(self.round, starts, self.motivation)
        self.context_pub.put(self.context)
        self.barrier.on_round(self.round)
        self.rt.count("contexts")
        self.rt.set_status(context_round=self.round, controller_islands=islands)

    def _judge_controllers(self) -> None:
        """Ship the best controller received, if it beats the shipped one on the models
        current now; none before the exploration schedule is over (a controller that
        drives would end the exploring decisions)."""
        pending = [self.pending_controllers[w] for w in sorted(self.pending_controllers)]
        self.pending_controllers.clear()
        if self.cooldown:
            self.cooldown -= 1
            return
        starts = self.controllers.starts()
        if not pending or starts is None or not self.controllers.ready() or \
                self.selection.decisions < self.conf.explore_iterations:
            return
        bar = self.shipped if self.shipped is not None else self.withdrawn
        genomes = [b.genome for b in pending] + ([bar] if bar is not None else [])
        scores = self.controllers.score(genomes, starts)
        best = int(np.argmax(scores[:len(pending)]))
        shipped_now = scores[-1] if bar is not None else -np.inf
        if not scores[best] > shipped_now:
            return
        genome, fitness = pending[best].genome, float(scores[best])
        self.shipped, self.withdrawn = genome, None
        self.probation.shipped()
        self.version += 1
        self.shipped_message = BehaviorCurrent(
            genome=self.controllers.export(genome), inputs=self.controller_inputs, outputs=[self.conf.actuator],
            fitness=fitness, version=self.version, drives=True,
            models={m: s.version for m, s in self.models.slots.items()})
        self.behavior_pub.put(self.shipped_message)
        self.rt.count("behaviors_shipped")
        self._tally(pending[best].model, pending[best].worker, "adopted")
        self.rt.set_status(behavior_version=self.version, behavior_fitness=fitness,
                           behavior_from=pending[best].worker)

    def _on_satisfaction(self, s: Satisfaction, key: str) -> None:
        self.satisfactions[s.seq] = s
        _drop_oldest(self.satisfactions, SATISFACTIONS_HELD)
        if self.lockstep:
            self.barrier.on_satisfaction(s.seq)
            self._try_decide()

    def _take_satisfactions(self, seq: int) -> None:
        """The satisfactions up to ``seq``, in order: what the controllers obtained."""
        for n in sorted(k for k in self.satisfactions if k <= seq):
            self._credit(self.satisfactions.pop(n))

    def _credit(self, s: Satisfaction) -> None:
        if s.motivation != self.motivation:
            self.motivation = s.motivation
            self.driving.clear()
        if s.seq - 1 in self.held:
            return   # what a held skill's action led to: neither a controller's doing nor the decisions'
        if self.probation.obtained(s.value, driving=self.shipped is not None):
            self._withdraw()
        if self.shipped is None:
            return
        self.driving.append(s.value)
        if len(self.driving) == self.driving.maxlen:
            self._store_if_best()

    def _withdraw(self) -> None:
        """Probation failed: the robot goes back to direct decisions (see ControllerConfig)."""
        p = self.probation
        self.rt.log.warning("controller v%d withdrawn: it obtained %.2f over %d iterations, %.2f before it drove",
                            self.version, float(np.mean(p.driven)), len(p.driven), p.baseline)
        self.withdrawn, self.shipped = self.shipped, None
        p.withdrawn()
        self.driving.clear()
        self.cooldown = self.conf.controller.probation
        self.version += 1
        # The gateway stops driving with it (it stays only as a fallback if one is configured).
        self.shipped_message = None
        self.behavior_pub.put(BehaviorCurrent(
            genome=self.controllers.export(self.withdrawn), inputs=self.controller_inputs,
            outputs=[self.conf.actuator], fitness=0.0, version=self.version, drives=False))
        self.rt.count("behaviors_withdrawn")
        self.rt.set_status(behavior_version=self.version, behavior_withdrawn=self.version - 1)

    def _store_if_best(self) -> None:
        """Store the driving controller if the last window of driven iterations obtained
        the highest mean satisfaction yet under this motivation."""
        mean = float(np.mean(self.driving))
        if not self.conf.controller.ltm or mean <= self.best_stored.get(self.motivation, -np.inf):
            return
        self.best_stored[self.motivation] = mean
        n = len(self.driving)
        self.driving.clear()   # the next store needs a window of its own
        # The normalized genome (the evolvers' search space), not the exported one: a
        # recalled controller rejoins a population.
        self.ltm_pub.put(LtmEntry(model=self.controllers.behavior, genome=self.shipped, fitness=-mean,
                                  motivation=self.motivation,
                                  stm_summary={"iterations": float(n), "mean_satisfaction": mean}))
        self.rt.count("behaviors_stored")
        self.rt.log.info("LTM: stored behaviour v%d for %r (mean satisfaction %.3f over %d iterations)",
                         self.version, self.motivation, mean, n)

    # --- the run's record ------------------------------------------------------------

    def summary(self) -> dict:
        return {"decisions": {k: self.rt.counter(f"decisions.{k}") for k in DECISION_KINDS},
                **{k: self.rt.counter(k) for k in ("behaviors_shipped", "behaviors_withdrawn", "behaviors_stored", "contexts")},
                "digest": self.digest.summary(),
                **self._models_record()}

    def close(self) -> None:
        self.tracer.close()
        if self.rt.context.run_dir is not None:
            path = self.rt.context.run_dir / f"{self.rt.instance}-summary.json"
            path.write_text(json.dumps(self.summary(), indent=2))


def check_behavior(conf: BehaviorConfig) -> Division:
    """What the behaviour checks before it opens the bus: the division of its robot and the
    satisfaction inputs it clamps (``ValueError`` naming the key)."""
    division = check_division(conf.robot_config, conf.division)
    check_clamp_satisfaction(division, conf.clamp_satisfaction)
    return division


def check_clamp_satisfaction(division: Division, names: list[str]) -> None:
    """``ValueError`` naming a ``clamp_satisfaction`` entry the satisfaction model does not read."""
    satisfaction = next((s for s in division.models.values() if s.kind == "satisfaction"), None)
    reads = list(satisfaction.inputs) if satisfaction else []
    unknown = sorted(set(names) - set(reads))
    if unknown:
        raise ValueError(f"clamp_satisfaction: {unknown} are not inputs of the satisfaction model (it reads {reads})")


def setup(rt: Runtime, conf: BehaviorConfig) -> Behavior:
    return Behavior(rt, conf)


PORTS = (
    Port("subscribes", keys.model_best, "ModelBest"),
    Port("subscribes", keys.stm_version, "StmVersion"),
    Port("subscribes", keys.perception, "Perception"),
    Port("subscribes", keys.stm_ingested, "StmIngested", lockstep_only=True),
    Port("watches", keys.island, lockstep_only=True),
    Port("watches", keys.island, note="its controller islands", when="evolved"),
    Port("asks", keys.stm, "StmSnapshot"),
    Port("publishes", keys.command, "Command"),
    Port("publishes", keys.behavior_current, "BehaviorCurrent"),
    Port("subscribes", keys.satisfaction, "Satisfaction", note="what a shipped controller obtains", when="evolved"),
    Port("subscribes", keys.motivation, "Motivation", note="the actuators the active skill holds",
         when="follow_skills"),
    Port("publishes", keys.ltm_store, "LtmEntry", note="a behaviour that earned its place", when="evolved"),
    Port("publishes", keys.behavior_context, "BehaviorContext",
         note="every evolve_every perceptions: the current models, start states, motivation", when="evolved"),
    Port("answers", keys.behavior_context, "BehaviorContext", note="the newest context", when="evolved"),
)

SPEC = ServiceSpec(ports=PORTS, name=NAME, summary="current models, action selection by imagination, behaviour evolution",
                   config=BehaviorConfig, setup=setup, shared=("division",),
                   check=check_behavior, nice=0)

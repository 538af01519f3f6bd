"""The memory's logic without the bus: pairs -> samples -> one STM per model, and the LTM."""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import msgpack
import numpy as np

from mdb.config import Config, check_range
from mdb.division import Division, DivisionConfig, ModelSpec, check_division, divide
from mdb.genome import Genome, forward, mse
from mdb.messages import Action, LtmEntry, LtmReply, Matrix, ModelBest, Perception, Satisfaction, StmSnapshot
from mdb.robot_config import RobotConfig, previous_action
from services.memory.criterion import StoreCriterion, Tracker
from services.memory.ltm import Entry, Ltm
from services.memory.pairs import Joiner, Pair
from services.memory.stm import Stm, StmConfig

log = logging.getLogger("mdb.memory")
VERSION_BLOCK = 1000   # STM versions reserved per database write (unique across restarts)


class RelevanceConfig(Config):
    """A sample's initial relevance, the saliency STM's relevance term (in [0, 1]): samples
    just after a change of motivation and samples near a success (a high satisfaction at
    t+1, e.g. the ball caught) are rare and informative, so a saliency STM keeps them
    longer. FIFO STMs ignore it."""

    base: float = 0.5
    after_change: float = 1.0          # within change_window iterations after a change of motivation
    change_window: int = 10
    satisfied: float = 1.0             # satisfaction at t+1 at least satisfied_above
    satisfied_above: float = 0.8

    def __post_init__(self) -> None:
        for name in ("base", "after_change", "satisfied"):
            check_range(name, getattr(self, name), 0.0, 1.0)
        check_range("change_window", self.change_window, 0)


class MemoryConfig(Config):
    robot_config: str = "deploy/robots/aibo.toml"
    division: DivisionConfig = DivisionConfig()
    stm: StmConfig = StmConfig()
    stm_models: dict[str, StmConfig] = {}   # per model id: its own STM and strategy
    relevance: RelevanceConfig = RelevanceConfig()
    ltm_path: str = ""                      # "": memory.sqlite in the run directory
    ltm_max_per_model: int = 20
    store: StoreCriterion = StoreCriterion()
    join_timeout_s: float = 5.0
    stm_flush_s: float = 0.5                # STM journal write-behind period
    max_snapshot_samples: int = 100_000
    # Satisfaction inputs whose sign the satisfaction does not depend on (a bilaterally
    # symmetric robot and task: the target's bearing): each satisfaction sample is also
    # stored as its mirror image, these inputs negated, so that a few samples on one side
    # of the target show the model the other side too. Their ranges must be symmetric.
    satisfaction_mirror: list[str] = []
    # The same for the world and internal models: sensors and actions whose sign flips in
    # the mirror image of the robot's world (the target's bearing and the turn, for a robot
    # that turns alike both ways). Each sample of a model reading one of them is also stored
    # mirrored, so that what a turn does on one side is known on the other.
    world_mirror: list[str] = []
    # A target seen off-centre at t and gone at t+1 left the camera's view on that side:
    # the bearing model then gets the sample "it went at least to the edge" (the edge's
    # bearing as target). Without it a young model that turns each new ball out of view
    # gets no sample that says so, and keeps doing it.
    view_exit_samples: bool = False
    # Per action the world models read, the largest change of its command from the one
    # applied the iteration before (real units) that a world or internal sample may carry.
    # A legged body still answers its last command: where the turn is reversed, the body
    # keeps turning the old way for part of the iteration, and the sample shows the turn
    # before's effect under the new turn's name (traced on held-out seed 109 of
    # bench/learning.py: 4 of the 5 samples its bearing model took in between k = 15 and
    # k = 20 were reversals, each with the ball moving the wrong way for its turn, and the
    # model stopped telling the turns apart). Such a sample is kept out of those STMs
    # (counted as ``unsettled.<model>``); the satisfaction sample of the iteration counts.
    max_action_change: dict[str, float] = {}
    # A young model needs samples more than it needs clean ones: an unsettled sample is kept
    # out only once the model's STM holds at least this many samples (mirror images
    # included), so the first iterations' samples all count. 0: from the first sample. With
    # the limit from the first sample, 8 of held-out seed 109's first 20 samples stayed out
    # and the young models came later (README, "Learning").
    max_action_change_after: int = 0

    def __post_init__(self) -> None:
        for name, limit in self.max_action_change.items():
            if not math.isfinite(limit):
                raise ValueError(f"max_action_change.{name}: expected a finite value, got {limit!r}")
            check_range(f"max_action_change.{name}", limit, 0.0)
        check_range("max_action_change_after", self.max_action_change_after, 0)
        check_range("ltm_max_per_model", self.ltm_max_per_model, 1)
        check_range("join_timeout_s", self.join_timeout_s, 0.01)
        check_range("stm_flush_s", self.stm_flush_s, 0.01)


def check_memory(conf: MemoryConfig) -> None:
    """What the memory checks before it opens the bus: the division of its robot and the
    satisfaction inputs it mirrors (``ValueError`` naming the key)."""
    division = check_division(conf.robot_config, conf.division)
    if conf.satisfaction_mirror:
        division.mirror_signs(conf.satisfaction_mirror)
    if conf.world_mirror:
        division.world_mirror_signs(conf.world_mirror)
    check_action_change(division, conf.max_action_change)


def check_action_change(division: Division, limits: dict[str, float]) -> None:
    """``ValueError`` naming an action in ``max_action_change`` that no model reads."""
    unknown = sorted(set(limits) - set(division.actions))
    if unknown:
        raise ValueError(f"max_action_change: unknown actions {unknown} (the models read {list(division.actions)})")


class MemoryInputError(ValueError):
    """A request or message the memory cannot take; the text says why."""


@dataclass
class Ingest:
    """What one part changed: models whose STM has a new version, iterations now complete."""

    changed: set[str]
    completed: list[int]


@dataclass(frozen=True)
class View:
    """Where the camera sees: its pan sensor and half its horizontal field of view (rad)."""

    pan_sensor: str
    half_fov: float

    def exit_side(self, spec: ModelSpec, pair: Pair) -> float:
        """+1 or -1 when ``spec`` is a world model of one target's bearing, that target was
        seen in the outer half of the view at t (on the left: +1) and not at t+1 (it left
        the view on that side); 0 otherwise. A target near the centre that vanishes did not
        leave sideways (the teacher took it, or it went under the camera)."""
        if spec.kind != "world" or len(spec.outputs) != 1 or len(spec.needs_visible_t1) != 1:
            return 0.0
        target = spec.needs_visible_t1[0]
        if spec.outputs[0] != f"{target}_angle" or not pair.before.visible.get(target, False) or \
                pair.after.visible.get(target, False):
            return 0.0
        off = pair.before.sensors[spec.outputs[0]] - pair.before.sensors.get(self.pan_sensor, 0.0)
        return float(np.sign(off)) if abs(off) >= self.half_fov / 2 else 0.0


def make_sample(d: Division, spec: ModelSpec, pair: Pair,
                view: View | None = None) -> tuple[tuple[np.ndarray, np.ndarray] | None, str]:
    """A model's sample (normalized inputs, targets: one per output) from one pair, or (None, why not):
    ``invalid`` when a target it needs was not seen, ``implausible`` when a sensor the world
    model reads or predicts changed more than one iteration can change it (``max_change``:
    the teacher moved the ball). The whole transition is then not the action's doing: a
    re-placed ball's new bearing is as arbitrary as its new distance, and one such sample
    in a 20-sample STM bends the bearing model. With ``view``, a target that left the view
    sideways gives its bearing model the edge of the view as target (:meth:`View.exit_side`).
    Raises ``KeyError`` naming a sensor or actuator the pair does not have."""
    exit_side = 0.0 if view is None else view.exit_side(spec, pair)
    if not exit_side and (not all(pair.before.visible.get(t, False) for t in spec.needs_visible_t) or
                          not all(pair.after.visible.get(t, False) for t in spec.needs_visible_t1)):
        return None, "invalid"
    source_x = pair.after.sensors if spec.kind == "satisfaction" else pair.before.sensors
    xs = [d.normalize(n, pair.action.actuators[n] if n in d.actions else source_x[n]) for n in spec.inputs]
    if exit_side:
        # The bearing went at least to the edge: a bound, taken as the value (the sample
        # teaches which way the turn moved it, not how far). No max_change: t+1 has no reading.
        edge = pair.before.sensors.get(view.pan_sensor, 0.0) + exit_side * view.half_fov
        return (np.array(xs, np.float32), np.array([_target(d, spec, spec.outputs[0], pair, edge)], np.float32)), ""
    if spec.kind == "satisfaction":
        y = [d.normalize(spec.target, pair.satisfaction.value)]
    else:
        for name in (*spec.outputs, *spec.inputs):
            limit = d.max_change.get(name)
            before, after = pair.before.sensors.get(name), pair.after.sensors.get(name)
            if limit is not None and before is not None and after is not None and abs(after - before) > limit:
                return None, "implausible"
        y = [_target(d, spec, name, pair, pair.after.sensors[name]) for name in spec.outputs]
    return (np.array(xs, np.float32), np.array(y, np.float32)), ""


def _target(d: Division, spec: ModelSpec, name: str, pair: Pair, after: float) -> float:
    """What a world or internal model learns of sensor ``name`` reading ``after`` at t+1:
    the value (normalized), or its change since t where the model predicts the change."""
    value = d.normalize(name, after)
    return value - d.normalize(name, pair.before.sensors[name]) if name in spec.predicts_change else value


@dataclass
class Memory:
    config: MemoryConfig
    robot: RobotConfig
    ltm: Ltm
    division: Division = field(init=False)
    stms: dict[str, Stm] = field(init=False)
    joiner: Joiner = field(init=False)
    counters: Counter = field(default_factory=Counter)
    motivation: str = ""
    motivation_changed_at: int | None = None   # seq of the last change of motivation
    changed: set[str] = field(default_factory=set)
    dirty: bool = False
    # Lockstep: slots are never dropped for age, since every part is known to come.
    join_timeout_s: float | None = None
    clock: Callable[[], float] = time.monotonic
    _announced: int = field(default=-1, init=False)

    def __post_init__(self) -> None:
        self.division = divide(self.robot, self.config.division)
        self.defaults = self.robot.actuator_defaults()
        self.mirror = (self.division.mirror_signs(self.config.satisfaction_mirror)
                       if self.config.satisfaction_mirror else None)
        self.world_mirror = (self.division.world_mirror_signs(self.config.world_mirror)
                             if self.config.world_mirror else {})
        camera = self.robot.camera
        self.view = View(camera.pan_sensor, math.radians(camera.hfov_deg) / 2) if self.config.view_exit_samples else None
        self.stms = {m: Stm(self.config.stm_models.get(m, self.config.stm), spec.n_inputs, spec.n_outputs)
                     for m, spec in self.division.models.items()}
        unknown = sorted(set(self.config.stm_models) - set(self.stms))
        if unknown:
            raise ValueError(f"stm_models: unknown model ids {unknown} (models: {sorted(self.stms)})")
        check_action_change(self.division, self.config.max_action_change)
        timeout = self.config.join_timeout_s if self.join_timeout_s is None else self.join_timeout_s
        self.joiner = Joiner(self._on_pair, timeout_s=timeout, clock=self.clock)
        self.trackers = {m: Tracker(self.config.store) for m in self.stms}
        self._restore()

    @property
    def models(self) -> dict[str, ModelSpec]:
        return self.division.models

    # --- parts in ------------------------------------------------------------------------

    def add_perception(self, p: Perception) -> Ingest:
        self.joiner.add_perception(p)
        return self._ingest(p.seq)

    def add_action(self, a: Action) -> Ingest:
        self.joiner.add_action(a)
        return self._ingest(a.seq)

    def add_satisfaction(self, s: Satisfaction) -> Ingest:
        lo, hi = self.division.ranges["satisfaction"]
        if not lo <= s.value <= hi:
            raise MemoryInputError(f"Satisfaction: value {s.value} outside the configured range [{lo}, {hi}]")
        if s.motivation and self.motivation and s.motivation != self.motivation:
            self.motivation_changed_at = s.seq
        self.motivation = s.motivation or self.motivation
        self.joiner.add_satisfaction(s)
        return self._ingest(s.seq)

    def _ingest(self, seq: int) -> Ingest:
        changed, self.changed = self.changed, set()
        # A part of seq can complete iteration seq, or seq + 1 (a late action of seq).
        completed = [t for t in (seq, seq + 1) if t > self._announced and self._complete(t)]
        if completed:
            self._announced = max(completed)
        return Ingest(changed, completed)

    def _complete(self, seq: int) -> bool:
        """Iteration ``seq`` is fully taken in: its perception and satisfaction are here,
        and the pair that ends at it (from ``seq - 1``) went into the STMs, if there is one."""
        slot = self.joiner.slots.get(seq)
        if slot is None or slot.perception is None or slot.satisfaction is None:
            return False
        before = self.joiner.slots.get(seq - 1)
        if before is None or before.perception is None:
            return True
        return before.emitted_pair and before.emitted_satisfaction

    def versions(self) -> dict[str, int]:
        return {m: s.version for m, s in self.stms.items()}

    def _on_pair(self, pair: Pair, with_satisfaction: bool) -> None:
        self.counters["pairs_satisfaction" if with_satisfaction else "pairs"] += 1
        unmodelled = self._unmodelled(pair)
        unsettled = self._unsettled(pair)
        for model_id, spec in self.models.items():
            if (spec.kind == "satisfaction") != with_satisfaction:
                continue
            if unmodelled and spec.kind != "satisfaction":
                self.counters[f"unmodelled_action.{model_id}"] += 1
                continue
            if unsettled and spec.kind != "satisfaction" \
                    and self.stms[model_id].size >= self.config.max_action_change_after:
                self.counters[f"unsettled.{model_id}"] += 1
                continue
            sample = self._sample(spec, pair)
            if sample is None:
                continue
            x, y = sample
            rows = [(x, y)]
            if spec.kind == "satisfaction":
                mirrored = None if self.mirror is None else \
                    self.division.satisfaction_input((x * self.mirror).astype(x.dtype), self.motivation)
                x = self.division.satisfaction_input(x, self.motivation)
                rows = [(x, y)] if mirrored is None or np.array_equal(mirrored, x) else [(x, y), (mirrored, y)]
            elif model_id in self.world_mirror:
                signs_in, signs_out = self.world_mirror[model_id]
                mirrored = ((x * signs_in).astype(x.dtype), (y * signs_out).astype(y.dtype))
                if not (np.array_equal(mirrored[0], x) and np.array_equal(mirrored[1], y)):
                    rows.append(mirrored)
            relevance = self.relevance(pair)
            for row, target in rows:
                if self.stms[model_id].add(row, target, pair.seq, relevance=relevance, context=self.motivation):
                    self.changed.add(model_id)
                    self.dirty = True
                    self.counters[f"stored.{model_id}"] += 1
                    if self.stms[model_id].version >= self._reserved[model_id]:
                        self._reserve(model_id, self.stms[model_id].version)

    def _unmodelled(self, pair: Pair) -> list[str]:
        """The actuators the world and internal models do not read that were away from
        their default in ``pair`` (the robot standing still while it rests, where the
        models assume it walks at the default linear speed): such a transition is not what
        the models model, and a sample of it would teach them that turning does nothing."""
        return [name for name, default in self.defaults.items()
                if name not in self.division.actions
                and abs(pair.action.actuators.get(name, default) - default) > 1e-9]

    def _unsettled(self, pair: Pair) -> bool:
        """Whether a command of ``pair`` changed more than ``max_action_change`` allows from
        the one applied the iteration before (the gateway's ``previous_<actuator>`` in the
        perception at t; without it, as on the first iteration, the pair counts)."""
        for name, limit in self.config.max_action_change.items():
            before = pair.before.sensors.get(previous_action(name))
            now = pair.action.actuators.get(name)
            if before is not None and now is not None and abs(now - before) > limit:
                return True
        return False

    def relevance(self, pair: Pair) -> float:
        """The initial relevance of ``pair``'s samples (RelevanceConfig)."""
        c = self.config.relevance
        value = c.base
        changed = self.motivation_changed_at
        if changed is not None and 0 <= pair.seq + 1 - changed <= c.change_window:
            value = max(value, c.after_change)
        if pair.satisfaction is not None and pair.satisfaction.value >= c.satisfied_above:
            value = max(value, c.satisfied)
        return value

    def _sample(self, spec: ModelSpec, pair: Pair) -> tuple[np.ndarray, float] | None:
        try:
            sample, why = make_sample(self.division, spec, pair, self.view)
        except KeyError as exc:
            self.counters["missing_sensor"] += 1
            raise MemoryInputError(f"seq {pair.seq}: model {spec.id} needs {exc.args[0]!r}, "
                               "which the perception or action does not have") from None
        if sample is None:
            self.counters[f"{why}.{spec.id}"] += 1
        return sample

    # --- STM out -------------------------------------------------------------------------

    def snapshot(self, model: str, max_samples: int | None = None) -> StmSnapshot:
        spec = self._spec(model)
        snap = self.stms[model].snapshot()
        x, y = snap.inputs, snap.targets
        if max_samples is not None:
            x, y = x[-max_samples:], y[-max_samples:]
        targets = [f"{o}(t+1)-{o}(t)" if o in spec.predicts_change else f"{o}(t+1)" for o in spec.outputs]
        return StmSnapshot(model=model, version=snap.version, inputs=Matrix.of(x), targets=Matrix.of(y),
                           input_names=list(spec.inputs), target_names=targets,
                           huber_delta=self.stms[model].config.huber_delta,
                           motivation=self.stms[model].context)

    def _spec(self, model: str) -> ModelSpec:
        spec = self.models.get(model)
        if spec is None:
            raise MemoryInputError(f"unknown model {model!r}; models are {sorted(self.models)}")
        return spec

    # --- models, LTM ---------------------------------------------------------------------

    def _shape(self, model: str) -> tuple[int, int]:
        """(inputs, outputs) of a model's or a behaviour's network."""
        if model in self.models:
            spec = self.models[model]
            return spec.n_inputs, spec.n_outputs
        behaviors = self.division.behaviors()
        if model not in behaviors:
            raise MemoryInputError(f"unknown model {model!r}; models are {sorted(self.models)}, "
                                   f"behaviours {sorted(behaviors)}")
        return behaviors[model]

    def check_genome(self, model: str, genome: Genome, what: str) -> None:
        n_in, n_out = self._shape(model)
        if genome.n_inputs != n_in or genome.n_outputs != n_out:
            what_it_is = "model" if model in self.models else "behaviour"
            raise MemoryInputError(f"{what}: network {genome.layers} does not fit {what_it_is} {model} "
                                   f"({n_in} inputs -> {n_out} output{'s' if n_out != 1 else ''})")

    def on_model_best(self, best: ModelBest) -> bool:
        """Use an island's best for saliency's complexity, and store it if it earned it."""
        self._spec(best.model)   # a model's, not a behaviour's
        self.check_genome(best.model, best.genome, "ModelBest")
        genome = best.genome
        self.stms[best.model].predictor = lambda x, g=genome: forward(g, x)
        tracker = self.trackers[best.model]
        if tracker.observe(best.stm_version, best.fitness, self.motivation, self._errors_now(best.model, genome)):
            self.store(Entry(model=best.model, genome=genome, fitness=best.fitness,
                             motivation=self.motivation,
                             fitness_history=tuple(f for _, f in tracker.history),
                             stm_summary=self.stm_summary(best.model)))
            tracker.stored_genome = genome
            return True
        return False

    def _errors_now(self, model: str, genome: Genome) -> tuple[float, float] | None:
        """``genome``'s and the last stored model's errors on the current STM (None when
        either cannot be scored there)."""
        stored = self.trackers[model].stored_genome
        stm = self.stms[model]
        if stored is None or not stm.size:
            return None
        snap = stm.snapshot()
        delta = stm.config.huber_delta
        errors = (mse(genome, snap.inputs, snap.targets, delta), mse(stored, snap.inputs, snap.targets, delta))
        return errors if all(np.isfinite(errors)) else None

    def store(self, entry: Entry) -> int:
        self.check_genome(entry.model, entry.genome, "LtmEntry")
        entry_id = self.ltm.store(entry)
        self.counters["ltm_stored"] += 1
        return entry_id

    def store_message(self, msg: LtmEntry) -> int:
        summary = msg.stm_summary or (self.stm_summary(msg.model) if msg.model in self.models else {})
        return self.store(Entry(model=msg.model, genome=msg.genome, fitness=msg.fitness,
                                motivation=msg.motivation or self.motivation,
                                fitness_history=tuple(msg.fitness_history),
                                stm_summary=summary, created=msg.stamp or time.time()))

    def ltm_best(self, model: str, k: int, motivation: str = "") -> LtmReply:
        """The ``k`` stored models to seed ``model`` with: those stored under ``motivation``
        first (when given), each group by its error on the current STM. A behaviour has no
        STM: its entries go by their stored fitness (lower is better: the behaviour
        service stores minus the mean satisfaction the behaviour obtained)."""
        self._shape(model)
        if model not in self.models:
            entries = sorted(self.ltm.entries(model), key=lambda e: e.fitness)
            entries = self.ltm.by_context(entries, motivation)[:k]
        else:
            snap = self.stms[model].snapshot()
            entries = self.ltm.best(model, k, snap.inputs, snap.targets, motivation) if len(snap.inputs) else \
                self.ltm.by_context(self.ltm.entries(model), motivation)[:k]
        return LtmReply(model=model, entries=[
            LtmEntry(model=e.model, genome=e.genome, fitness=e.score if e.score is not None and np.isfinite(e.score)
                     else e.fitness, motivation=e.motivation, fitness_history=list(e.fitness_history),
                     stm_summary={k2: float(v) for k2, v in (e.stm_summary or {}).items()},
                     stamp=e.created, entry_id=e.entry_id)
            for e in entries])

    def stm_summary(self, model: str) -> dict[str, float]:
        snap = self.stms[model].snapshot()
        if not len(snap.inputs):
            return {"size": 0.0, "version": float(snap.version)}
        return {"size": float(len(snap.inputs)), "version": float(snap.version),
                "target_mean": float(snap.targets.mean()), "target_std": float(snap.targets.std()),
                **{f"input{i}_mean": float(v) for i, v in enumerate(snap.inputs.mean(0))}}

    # --- the STM journal -----------------------------------------------------------------

    def flush(self) -> None:
        if self.dirty:
            self.ltm.save_stm({m: msgpack.packb(s.state(), use_bin_type=True) for m, s in self.stms.items()})
            self.dirty = False

    def close(self) -> None:
        """A clean shutdown: the journal holds every announced version, so a restart goes on
        from it without a jump; then the LTM closes."""
        self.flush()
        for model, stm in self.stms.items():
            self.ltm.reserve_versions(model, stm.version)
        self.ltm.close()

    def _restore(self) -> None:
        # The store rule ("again only when improve_factor better than the last stored") must
        # survive a restart, or a restarted memory fills the LTM with worse duplicates.
        for model, tracker in self.trackers.items():
            entries = self.ltm.entries(model)
            if entries:
                last = max(entries, key=lambda e: (e.created, e.entry_id or 0))
                tracker.stored_fitness, tracker.stored_motivation = last.fitness, last.motivation
                tracker.stored_genome = last.genome
        for model, blob in self.ltm.load_stm().items():
            stm = self.stms.get(model)
            if stm is None:
                continue  # a model of an older division
            try:
                stm.restore(msgpack.unpackb(blob, raw=False))
            except (ValueError, KeyError) as exc:
                log.warning("STM of %s not restored (%s): starting it empty", model, exc)
                continue
            log.info("STM of %s restored: %d samples, version %d", model, stm.size, stm.version)
        # A version names one STM content, across restarts too: the journal may be older than
        # the last version announced before a crash, so numbering goes on from the block of
        # versions reserved in the database (one write per VERSION_BLOCK versions).
        reserved = self.ltm.reserved_versions()
        self._reserved: dict[str, int] = {}
        for model, stm in self.stms.items():
            if reserved.get(model, 0) > stm.version:
                log.info("STM of %s: versions go on from %d (announced before a restart)", model, reserved[model])
                stm.version = reserved[model]
            self._reserve(model, stm.version)

    def _reserve(self, model: str, version: int) -> None:
        self._reserved[model] = version + VERSION_BLOCK
        self.ltm.reserve_versions(model, self._reserved[model])

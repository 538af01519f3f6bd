"""The memory's logic without the bus: pairs -> samples -> one STM per model, and the LTM."""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field

import msgpack
import numpy as np

from mdb.config import Config, check_range
from mdb.division import Division, DivisionConfig, ModelSpec, divide
from mdb.genome import Genome, forward
from mdb.messages import Action, LtmEntry, LtmReply, Matrix, ModelBest, Perception, Satisfaction, StmSnapshot
from mdb.robot_config import RobotConfig
from services.memory.criterion import StoreCriterion, Tracker
from services.memory.ltm import Entry, Ltm
from services.memory.pairs import Joiner, Pair
from services.memory.stm import Stm, StmConfig

log = logging.getLogger("mdb.memory")


class MemoryConfig(Config):
    robot_config: str = "deploy/robots/aibo.toml"
    division: DivisionConfig = DivisionConfig()
    stm: StmConfig = StmConfig()
    stm_models: dict[str, StmConfig] = {}   # per model id: its own STM and strategy
    ltm_path: str = ""                      # "": memory.sqlite in the run directory
    ltm_max_per_model: int = 20
    store: StoreCriterion = StoreCriterion()
    join_timeout_s: float = 5.0
    stm_flush_s: float = 0.5                # STM journal write-behind period
    max_snapshot_samples: int = 100_000

    def __post_init__(self) -> None:
        check_range("ltm_max_per_model", self.ltm_max_per_model, 1)
        check_range("join_timeout_s", self.join_timeout_s, 0.01)
        check_range("stm_flush_s", self.stm_flush_s, 0.01)


class MemoryError_(ValueError):
    """A request or message the memory cannot take; the text says why."""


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
    changed: set[str] = field(default_factory=set)
    dirty: bool = False

    def __post_init__(self) -> None:
        self.division = divide(self.robot, self.config.division)
        self.stms = {m: Stm(self.config.stm_models.get(m, self.config.stm), spec.n_inputs)
                     for m, spec in self.division.models.items()}
        unknown = sorted(set(self.config.stm_models) - set(self.stms))
        if unknown:
            raise ValueError(f"stm_models: unknown model ids {unknown} (models: {sorted(self.stms)})")
        self.joiner = Joiner(self._on_pair, timeout_s=self.config.join_timeout_s)
        self.trackers = {m: Tracker(self.config.store) for m in self.stms}
        self._restore()

    @property
    def models(self) -> dict[str, ModelSpec]:
        return self.division.models

    # --- parts in ------------------------------------------------------------------------

    def add_perception(self, p: Perception) -> set[str]:
        self.joiner.add_perception(p)
        return self._take_changed()

    def add_action(self, a: Action) -> set[str]:
        self.joiner.add_action(a)
        return self._take_changed()

    def add_satisfaction(self, s: Satisfaction) -> set[str]:
        lo, hi = self.division.ranges["satisfaction"]
        if not lo <= s.value <= hi:
            raise MemoryError_(f"Satisfaction: value {s.value} outside the configured range [{lo}, {hi}]")
        self.joiner.add_satisfaction(s)
        return self._take_changed()

    def _take_changed(self) -> set[str]:
        changed, self.changed = self.changed, set()
        return changed

    def _on_pair(self, pair: Pair, with_satisfaction: bool) -> None:
        self.counters["pairs_satisfaction" if with_satisfaction else "pairs"] += 1
        for model_id, spec in self.models.items():
            if (spec.kind == "satisfaction") != with_satisfaction:
                continue
            sample = self._sample(spec, pair)
            if sample is None:
                continue
            x, y = sample
            if self.stms[model_id].add(x, y, pair.seq):
                self.changed.add(model_id)
                self.dirty = True
                self.counters[f"stored.{model_id}"] += 1

    def _sample(self, spec: ModelSpec, pair: Pair) -> tuple[np.ndarray, float] | None:
        if not all(pair.before.visible.get(t, False) for t in spec.needs_visible_t) or \
                not all(pair.after.visible.get(t, False) for t in spec.needs_visible_t1):
            self.counters[f"invalid.{spec.id}"] += 1  # target not seen: not a valid sample
            return None
        d = self.division
        source_x = pair.after.sensors if spec.kind == "satisfaction" else pair.before.sensors
        try:
            xs = [d.normalize(n, pair.action.actuators[n] if n in d.actions else source_x[n])
                  for n in spec.inputs]
            if spec.kind == "satisfaction":
                y = d.normalize(spec.target, pair.satisfaction.value)
            else:
                limit = d.max_change.get(spec.target)
                before, after = pair.before.sensors.get(spec.target), pair.after.sensors[spec.target]
                if limit is not None and before is not None and abs(after - before) > limit:
                    self.counters[f"implausible.{spec.id}"] += 1  # not the action's doing
                    return None
                y = d.normalize(spec.target, after)
        except KeyError as exc:
            self.counters["missing_sensor"] += 1
            raise MemoryError_(f"seq {pair.seq}: model {spec.id} needs {exc.args[0]!r}, "
                               "which the perception or action does not have") from None
        return np.array(xs, np.float32), y

    # --- STM out -------------------------------------------------------------------------

    def snapshot(self, model: str, max_samples: int | None = None) -> StmSnapshot:
        spec = self._spec(model)
        snap = self.stms[model].snapshot()
        x, y = snap.inputs, snap.targets
        if max_samples is not None:
            x, y = x[-max_samples:], y[-max_samples:]
        return StmSnapshot(model=model, version=snap.version, inputs=Matrix.of(x), targets=Matrix.of(y),
                           input_names=list(spec.inputs), target_names=[f"{spec.target}(t+1)"])

    def _spec(self, model: str) -> ModelSpec:
        spec = self.models.get(model)
        if spec is None:
            raise MemoryError_(f"unknown model {model!r}; models are {sorted(self.models)}")
        return spec

    # --- models, LTM ---------------------------------------------------------------------

    def check_genome(self, model: str, genome: Genome, what: str) -> None:
        spec = self._spec(model)
        if genome.n_inputs != spec.n_inputs or genome.n_outputs != 1:
            raise MemoryError_(f"{what}: network {genome.layers} does not fit model {model} "
                               f"({spec.n_inputs} inputs -> 1 output)")

    def on_model_best(self, best: ModelBest) -> bool:
        """Use an island's best for saliency's complexity, and store it if it earned it."""
        self.check_genome(best.model, best.genome, "ModelBest")
        genome = best.genome
        self.stms[best.model].predictor = lambda x, g=genome: forward(g, x)
        if self.trackers[best.model].observe(best.stm_version, best.fitness, self.motivation):
            self.store(Entry(model=best.model, genome=genome, fitness=best.fitness,
                             motivation=self.motivation,
                             fitness_history=tuple(f for _, f in self.trackers[best.model].history),
                             stm_summary=self.stm_summary(best.model)))
            return True
        return False

    def store(self, entry: Entry) -> int | None:
        self.check_genome(entry.model, entry.genome, "LtmEntry")
        entry_id = self.ltm.store(entry)
        self.counters["ltm_stored" if entry_id is not None else "ltm_refused"] += 1
        return entry_id

    def store_message(self, msg: LtmEntry) -> int | None:
        return self.store(Entry(model=msg.model, genome=msg.genome, fitness=msg.fitness,
                                motivation=msg.motivation or self.motivation,
                                fitness_history=tuple(msg.fitness_history),
                                stm_summary=msg.stm_summary or self.stm_summary(msg.model),
                                created=msg.stamp or time.time()))

    def ltm_best(self, model: str, k: int) -> LtmReply:
        self._spec(model)
        snap = self.stms[model].snapshot()
        entries = self.ltm.best(model, k, snap.inputs, snap.targets) if len(snap.inputs) else \
            self.ltm.entries(model)[:k]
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

    def _restore(self) -> None:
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

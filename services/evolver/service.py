"""The evolver process: one island evolving one model, wherever there is a processor.

It pulls its model's STM snapshot when a new version is announced, evolves (a configured
few generations per version with ``pace = "per_version"``, without end with
``"continuous"``), publishes its best with the STM version it was scored on, exchanges
migrants with the sibling islands of the same model (found by liveliness, no
coordinator), seeds from the LTM when the data change sharply or the STM's context (the
motivation its samples were taken under) changes, and checkpoints so that a restarted
worker resumes where it was.

An evolver of a behaviour id (``b_<actuator>``) is a controller island: instead of an STM
it takes the behaviour service's contexts (its current models and imagined start states,
:class:`~mdb.messages.BehaviorContext`), evolves controllers inside them and publishes its
best with the context's round; siblings exchange migrants and recall behaviours from the
LTM at a change of motivation just as model islands do.

In a lockstep run every island paces itself per version: the robot's next iteration
waits for each island's best on the newest version, or round (see the behaviour service);
and siblings exchange migrants at version boundaries only (:mod:`services.evolver.exchange`).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import msgspec
import numpy as np

from mdb import keys
from mdb.config import Config, check_choice, check_range
from mdb.division import is_behavior_id
from mdb.messages import BehaviorContext, LtmReply, Migrants, ModelBest, StmSnapshot, StmVersion
from mdb.runtime import Runtime
from mdb.contract import Port
from mdb.service import ServiceSpec
from mdb.trace import Tracer
from services.evolver.behaviors import BehaviorIslandConfig, ControllerIsland
from services.evolver.exchange import LockstepExchange
from services.evolver.island import Island, IslandConfig
from mdb.evolution.population import configure_threads

NAME = "evolver"
CHUNK_S = 0.02  # evolve in slices this long (wall time), so bus messages are handled in between
PACES = ("per_version", "continuous")


class EvolverConfig(Config):
    model: str = ""                   # the model id this island evolves (required)
    island: IslandConfig = IslandConfig()
    # Per model id, an island configuration of its own in place of ``island`` (one
    # experiment file serves every evolver; the satisfaction model may be fitted otherwise).
    island_models: dict[str, IslandConfig] = {}
    # per_version: generations_per_version per STM version (gradual learning, the paper's
    # way); continuous: never stop. A lockstep run always paces per version.
    pace: str = "per_version"
    generations_per_version: int = 20
    checkpoint_dir: str = ""          # "": <run dir>/checkpoints, or ./checkpoints
    checkpoint_every: int = 50        # generations
    device: str = "cpu"               # "cuda" where a GPU is configured
    threads: int = 1
    ltm_seeds: int = 3
    seed_on_collapse: bool = True
    seed_on_motivation: bool = True
    # Seed again once this fraction of the STM has arrived since the change of motivation:
    # at the change the STM still holds the old motivation's samples, on which the new
    # motivation's models score badly and are soon replaced. 0: only at the change.
    reseed_at_turnover: float = 0.5
    query_timeout_s: float = 5.0
    # An evolver of a behaviour id: its island, generations per context and start states
    # (``island_models`` can still name the behaviour id to override the island).
    behaviors: BehaviorIslandConfig = BehaviorIslandConfig()

    def __post_init__(self) -> None:
        if not self.model:
            raise ValueError("model: the model id to evolve is required (e.g. w_ball_angle)")
        keys.check_segment(self.model, "model")
        for model in self.island_models:
            keys.check_segment(model, "island_models")
        check_choice("pace", self.pace, PACES)
        check_range("generations_per_version", self.generations_per_version, 1)
        check_range("checkpoint_every", self.checkpoint_every, 1)
        check_range("threads", self.threads, 1, 256)
        check_range("reseed_at_turnover", self.reseed_at_turnover, 0.0, 1.0)

    @property
    def model_island(self) -> IslandConfig:
        """The island configuration of this evolver's model (or behaviour)."""
        default = self.behaviors.island if is_behavior_id(self.model) else self.island
        return self.island_models.get(self.model, default)

    @property
    def generations(self) -> int:
        """Generations per STM version, or per context for a behaviour."""
        return self.behaviors.generations if is_behavior_id(self.model) else self.generations_per_version


class Evolver:
    def __init__(self, rt: Runtime, conf: EvolverConfig) -> None:
        self.rt, self.conf = rt, conf
        configure_threads(conf.threads)
        self.worker = rt.instance
        self.continuous = conf.pace == "continuous"
        if self.continuous and rt.context.lockstep:
            rt.log.warning("pace = continuous ignored: a lockstep run evolves per STM version")
            self.continuous = False
        # Each island its own stream: the run seed, the model and the worker, and the
        # configured seed as an offset.
        self.island_config = msgspec.structs.replace(
            conf.model_island, seed=rt.context.seed_for(NAME, conf.model, self.worker, conf.model_island.seed))
        self.island: Island | None = None
        self.budget = 0
        self.siblings: set[str] = set()
        self.context: str | None = None
        self.versions_in_context = 0      # STM versions since the motivation changed
        self.reseed_due = False
        self.last_checkpoint = 0
        self.resumed_budget = 0
        self.last_published = (-1, -1)
        self.scheduled = False
        # Lockstep: migrants exchanged between versions; a start held until they are in.
        self.exchange = LockstepExchange(self.island_config.migrate_every) \
            if rt.context.lockstep and self.island_config.migrants else None
        self.held_start: bool | None = None   # the held start's `resumed`
        self.waiting_for: list[str] = []
        r, m = rt.robot, conf.model
        self.ckpt_path = self._checkpoint_path()
        self.best_pub = rt.publisher(keys.model_best(r, m, self.worker))
        self.migrant_pub = rt.publisher(keys.model_migrants(r, m, self.worker))
        rt.declare_token(keys.island(r, m, self.worker))
        self.tracer = Tracer(rt.recording(f"{NAME}-{m}-{self.worker}"))
        rt.subscribe_liveliness(keys.island(r, m), self._sibling_joined, self._sibling_left)
        rt.subscribe(keys.model_migrants(r, m, "*"), Migrants, self._on_migrants)
        self.behavior = is_behavior_id(m)
        if self.behavior:
            rt.subscribe(keys.behavior_context(r, m), BehaviorContext, self._on_context)
            rt.call_soon(self._fetch_context)   # the behaviour may already have sent one
        else:
            rt.subscribe(keys.stm_version(r, m), StmVersion, self._on_version)
            rt.call_soon(self._fetch_stm)      # the memory may already hold data
        rt.set_status(model=m, pace="continuous" if self.continuous else "per_version")

    # --- STM ------------------------------------------------------------------------

    def _checkpoint_path(self) -> Path:
        base = Path(self.conf.checkpoint_dir) if self.conf.checkpoint_dir else \
            self.rt.context.path("checkpoints", "checkpoints")
        return base / f"{self.conf.model}-{self.worker}.ckpt"

    def _on_version(self, v: StmVersion, key: str) -> None:
        if v.model != self.conf.model:
            self.rt.reject(key, f"StmVersion: model {v.model!r} on {self.conf.model}'s key")
            return
        if self.island is None or v.version != self.island.stm_version:
            self._fetch_stm()

    def _fetch_stm(self) -> None:
        for snap in self.rt.query(keys.stm(self.rt.robot, self.conf.model), StmSnapshot,
                                  self.conf.query_timeout_s):
            self._take(snap)
            return

    def _take(self, snap: StmSnapshot) -> None:
        where = keys.stm(self.rt.robot, self.conf.model)
        if snap.model != self.conf.model:
            self.rt.reject(where, f"StmSnapshot: model {snap.model!r}, expected {self.conf.model!r}")
            return
        if snap.targets.cols < 1 or snap.inputs.cols < 1:
            self.rt.reject(where, f"StmSnapshot: {snap.inputs.cols} inputs -> {snap.targets.cols} targets; "
                                  "a model needs at least one of each")
            return
        if self.island is None:
            # One output per target column: a group model's networks predict its sensors together.
            self.island = Island(self.island_config, snap.inputs.cols, snap.targets.cols, self.conf.device)
            self._restore()
        elif (snap.inputs.cols, snap.targets.cols) != (self.island.layers[0], self.island.layers[-1]):
            self.rt.reject(where, f"StmSnapshot: {snap.inputs.cols} inputs -> {snap.targets.cols} targets, the "
                                  f"island's networks are {self.island.layers[0]} -> {self.island.layers[-1]}")
            return
        if snap.inputs.rows == 0:
            return
        if snap.version == self.island.stm_version and self.island.ready:
            return
        resumed = snap.version == self.island.stm_version  # a checkpoint of this very version
        weights = snap.weights.array() if snap.weights is not None else None
        self.island.set_stm(snap.version, snap.inputs.array(), snap.targets.array(), weights, snap.huber_delta)
        self.rt.count("stm_versions")
        changed_context = self.context is not None and snap.motivation != self.context
        self.context = snap.motivation
        self.versions_in_context = 0 if changed_context else self.versions_in_context + 1
        if changed_context and self.conf.seed_on_motivation and self.island.state is not None:
            self.rt.log.info("the STM's motivation changed to %r: seeding from the LTM", snap.motivation)
            self._seed_from_ltm("motivation")
            self.reseed_due = self.conf.reseed_at_turnover > 0
        elif self.reseed_due and self.versions_in_context >= self.conf.reseed_at_turnover * snap.inputs.rows:
            # About one sample per version: this share of the STM is now the new context's.
            self.reseed_due = False
            self.rt.log.info("the STM holds %d versions of motivation %r: seeding from the LTM again",
                             self.versions_in_context, snap.motivation)
            self._seed_from_ltm("turnover")
        self._start_budget(resumed)

    def _start_budget(self, resumed: bool) -> None:
        if self.exchange is not None:
            self.held_start = resumed
            self._start_when_migrants_in()
            return
        self._begin(resumed)

    def _start_when_migrants_in(self) -> None:
        """Lockstep: start the held version once every live sibling's migrants of the
        version this island finished last are in, and take them in first."""
        if self.held_start is None:
            return
        waiting = self.exchange.waiting_for(self.siblings)
        if waiting != self.waiting_for:   # a stalled lockstep run shows who it waits for
            self.waiting_for = waiting
            self.rt.set_status(waiting_for_migrants=waiting)
        if waiting:
            return
        for m in self.exchange.take():
            self._take_in(m)
        resumed, self.held_start = self.held_start, None
        self._begin(resumed)

    def _begin(self, resumed: bool) -> None:
        # A checkpoint of this very version resumes the generations it had left.
        self.budget = self.resumed_budget if resumed else self.conf.generations
        if self.budget <= 0 and not self.continuous:
            self._publish()
            self._version_done()
            return
        self._schedule()

    # --- behaviour contexts (controller islands) ----------------------------------------

    def _fetch_context(self) -> None:
        for ctx in self.rt.query(keys.behavior_context(self.rt.robot, self.conf.model), BehaviorContext,
                                 self.conf.query_timeout_s):
            self._on_context(ctx, keys.behavior_context(self.rt.robot, self.conf.model))
            return

    def _on_context(self, ctx: BehaviorContext, key: str) -> None:
        if ctx.behavior != self.conf.model:
            self.rt.reject(key, f"BehaviorContext: behaviour {ctx.behavior!r} on {self.conf.model}'s key")
            return
        if self.island is None:
            self.island = ControllerIsland(self.island_config, len(ctx.inputs), self.conf.behaviors.starts)
            self._restore()
        elif len(ctx.inputs) != self.island.layers[0]:
            self.rt.reject(key, f"BehaviorContext: {len(ctx.inputs)} inputs, the island's controllers read "
                                f"{self.island.layers[0]}")
            return
        if ctx.round == self.island.stm_version and self.island.ready:
            return   # this one again (the query and the publication both brought it)
        resumed = ctx.round == self.island.stm_version
        self.island.set_context(ctx)
        self.rt.count("contexts")
        first = self.context is None
        changed = ctx.motivation != self.context
        self.context = ctx.motivation
        # Behaviours are recalled under their own motivation, also at the first context (an
        # LTM kept from an earlier run holds what served then).
        if changed and ctx.motivation and self.conf.seed_on_motivation:
            self.rt.log.info("context motivation %r%s: recalling behaviours from the LTM", ctx.motivation,
                             "" if first else " (changed)")
            self._seed_from_ltm("motivation")
        self._start_budget(resumed)

    # --- evolution ------------------------------------------------------------------

    def _schedule(self) -> None:
        if not self.scheduled:
            self.scheduled = True
            self.rt.call_soon(self._evolve)

    def _evolve(self) -> None:
        self.scheduled = False
        island = self.island
        if island is None or not island.ready or self.held_start is not None:
            return   # (held: the version starts once its migrants are in)
        free = self.continuous
        deadline = time.monotonic() + CHUNK_S
        while free or self.budget > 0:   # at least one generation a slice, however short
            step = island.step()
            self.budget -= 1
            self.rt.count("generations")
            if step.refined:
                self.rt.count("refinements")     # the local search improved the best
            if step.collapsed and self.conf.seed_on_collapse:
                self.rt.log.info("best fitness collapsed on STM v%d (%.3g): seeding from the LTM",
                                 island.stm_version, step.best_fitness)
                self._seed_from_ltm("collapse")
            c = self.island_config
            if self.exchange is None and c.migrants and self.siblings and step.generation % c.migrate_every == 0:
                self._emigrate(c.migrants)
            if step.generation - self.last_checkpoint >= self.conf.checkpoint_every:
                self.checkpoint()
            if free and step.improved:
                self._publish()
            if time.monotonic() >= deadline:
                break
        if not free and self.budget <= 0:
            self._publish()
            self._version_done()
        self.rt.set_status(generation=island.generation)  # also when nothing better was found
        if free or self.budget > 0:
            self._schedule()

    def _emigrate(self, k: int) -> None:
        island = self.island
        genomes, fitness = island.emigrants(k) if k else ([], [])
        self.migrant_pub.put(Migrants(model=self.conf.model, worker=self.worker, generation=island.generation,
                                      genomes=genomes, fitness=fitness, stm_version=island.stm_version))
        self.rt.count("migrants_out", len(genomes))

    def _version_done(self) -> None:
        """Lockstep: this version's migrants (none when not due), which also tell the
        siblings that it is finished."""
        x = self.exchange
        if x is None or self.island.stm_version <= x.finished:
            return
        due = bool(self.siblings) and x.due(self.island.generation)
        if self.siblings:   # alone, nobody waits for it
            self._emigrate(self.island_config.migrants if due else 0)
        x.sent(self.island.stm_version, self.island.generation, due)

    def _publish(self) -> None:
        island = self.island
        if (island.stm_version, island.generation) == self.last_published:
            return
        genome, fitness = island.best()
        if not np.isfinite(fitness):
            self.rt.count("nonfinite_best")
            return
        self.best_pub.put(ModelBest(model=self.conf.model, worker=self.worker, genome=genome,
                                    fitness=fitness, stm_version=island.stm_version,
                                    generation=island.generation, stamp=self.rt.clock.time()))
        self.last_published = (island.stm_version, island.generation)
        self.rt.count("bests")
        entity, version, generation = f"evolver/{self.conf.model}/{self.worker}", island.stm_version, island.generation

        def log(rec) -> None:
            import rerun as rr

            rec.set_time("stm_version", sequence=version)
            rec.set_time("generation", sequence=generation)
            rec.log(f"{entity}/best_fitness", rr.Scalars(fitness))

        self.tracer.submit(log)
        self.rt.set_status(generation=island.generation, best_fitness=fitness, stm_version=island.stm_version,
                           siblings=sorted(self.siblings))

    # --- islands, LTM ---------------------------------------------------------------

    def _sibling_joined(self, key: str) -> None:
        _, worker = keys.parse_island(key)
        if worker != self.worker:
            self.siblings.add(worker)
            self.rt.log.info("island %s joined", worker)

    def _sibling_left(self, key: str) -> None:
        _, worker = keys.parse_island(key)
        if worker in self.siblings:
            self.siblings.discard(worker)
            self.rt.log.info("island %s left", worker)
            if self.exchange is not None:
                self.exchange.sibling_left(worker)
                self._start_when_migrants_in()

    def _on_migrants(self, m: Migrants, key: str) -> None:
        if m.worker == self.worker:
            return
        if (m.model, m.worker) != keys.parse_model_migrants(key):
            self.rt.reject(key, f"Migrants: model {m.model!r} from {m.worker!r} on {key}")
            return
        if self.exchange is not None:
            self.exchange.receive(m)      # taken in when this island's next version starts
            self._start_when_migrants_in()
            return
        self._take_in(m, key)

    def _take_in(self, m: Migrants, key: str = "") -> None:
        if self.island is None or self.island.state is None:
            return  # nothing to replace yet
        key = key or keys.model_migrants(self.rt.robot, m.model, m.worker)
        problems = [p for g in m.genomes if (p := self.island.incompatibility(g))]
        if problems:
            self.rt.reject(key, f"Migrants: {problems[0]}")
        fits = [g for g in m.genomes if self.island.incompatibility(g) is None]
        self.rt.count("migrants_in", self.island.replace_worst(fits))

    def _seed_from_ltm(self, why: str) -> None:
        # The STM's context asks for the models learned under the same motivation first.
        context = f";motivation={self.context}" if self.context else ""
        selector = f"{keys.ltm(self.rt.robot, self.conf.model)}?k={self.conf.ltm_seeds}{context}"
        genomes = []
        for ltm in self.rt.query(selector, LtmReply, self.conf.query_timeout_s):
            for entry in ltm.entries:
                if self.behavior and entry.motivation != self.context:
                    continue   # another motivation's behaviour: not what this one needs
                problem = self.island.incompatibility(entry.genome)
                if problem:
                    self.rt.reject(selector, f"LtmEntry {entry.entry_id}: {problem}")
                else:
                    genomes.append(entry.genome)
        n = self.island.seed(genomes)
        self.rt.count(f"ltm_seedings.{why}")
        self.rt.count(f"ltm_seeded.{why}", len(genomes))
        self.rt.log.info("seeded %d LTM models and %d random immigrants", len(genomes), n - len(genomes))

    # --- checkpoints -----------------------------------------------------------------

    def _restore(self) -> None:
        if not self.ckpt_path.exists():
            return
        try:
            extra = self.island.restore(self.ckpt_path.read_bytes())
        except (ValueError, KeyError) as exc:
            self.rt.log.warning("checkpoint %s not used: %s", self.ckpt_path, exc)
            return
        self.last_checkpoint = self.island.generation
        self.resumed_budget = int(extra.get("budget", 0))
        self.rt.log.info("resumed from %s at generation %d", self.ckpt_path, self.island.generation)
        self.rt.set_status(resumed_generation=self.island.generation)

    def checkpoint(self) -> None:
        if self.island is None or self.island.state is None:
            return
        self.ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.ckpt_path.with_suffix(".tmp")
        tmp.write_bytes(self.island.checkpoint(budget=max(self.budget, 0)))
        os.replace(tmp, self.ckpt_path)  # atomic: a crash never leaves half a checkpoint
        self.last_checkpoint = self.island.generation
        self.rt.count("checkpoints")

    def close(self) -> None:
        self.checkpoint()
        self.tracer.close()


def setup(rt: Runtime, conf: EvolverConfig) -> Evolver:
    return Evolver(rt, conf)


PORTS = (
    Port("subscribes", keys.stm_version, "StmVersion", when="a model"),
    Port("asks", keys.stm, "StmSnapshot", when="a model"),
    Port("subscribes", keys.behavior_context, "BehaviorContext", when="a behaviour",
         note="the current models and start states controllers evolve in"),
    Port("asks", keys.behavior_context, "BehaviorContext", when="a behaviour"),
    Port("asks", keys.ltm, "LtmReply"),
    Port("publishes", keys.model_best, "ModelBest"),
    Port("publishes", keys.model_migrants, "Migrants", note="to the sibling islands of the model"),
    Port("subscribes", keys.model_migrants, "Migrants"),
    Port("announces", keys.island, note="sibling islands of a model find each other"),
    Port("watches", keys.island),
)

SPEC = ServiceSpec(ports=PORTS, name=NAME, summary="one island evolving one model from its STM, or controllers inside the current models", config=EvolverConfig,
                   setup=setup, nice=10, sched="idle")

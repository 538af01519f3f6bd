"""The memory process: perceptions, actions and satisfactions in; STM versions and the
iterations taken in out; STM snapshots and LTM entries served by queryables."""

from __future__ import annotations

import math

from mdb import keys
from mdb.config import resolve_path
from mdb.division import is_behavior_id
from mdb.messages import Action, LtmEntry, ModelBest, Perception, Satisfaction, StmIngested, StmVersion, encode
from mdb.robot_config import load_robot
from mdb.runtime import QueryError, Runtime, run_path
from mdb.contract import Port
from mdb.service import ServiceSpec
from mdb.trace import Tracer
from mdb.transport import Request
from services.memory.core import Ingest, Memory, MemoryConfig, MemoryInputError, check_memory
from services.memory.ltm import Ltm

NAME = "memory"


def parameters(request: Request, allowed: dict[str, tuple[int, int]],
               names: tuple[str, ...] = ()) -> dict[str, int | str]:
    """Selector parameters: integers, each within its (low, high), and the ``names`` (text
    of letters, digits, ``_`` and ``-``); anything else is an error."""
    out: dict[str, int | str] = {}
    for name, value in request.parameters.items():
        if name in names:
            if not 0 < len(value) <= 64 or not value.replace("_", "").replace("-", "").isalnum():
                raise QueryError(f"parameter {name}={value!r}: expected a name (letters, digits, _ or -)")
            out[name] = value
            continue
        if name not in allowed:
            raise QueryError(f"unknown parameter {name!r}; allowed: {sorted([*allowed, *names])}")
        try:
            number = int(value)
        except ValueError:
            raise QueryError(f"parameter {name}={value!r}: expected an integer") from None
        low, high = allowed[name]
        if not low <= number <= high:
            raise QueryError(f"parameter {name}={number}: expected {low}..{high}")
        out[name] = number
    return out


class MemoryService:
    def __init__(self, rt: Runtime, conf: MemoryConfig) -> None:
        self.rt = rt
        robot = load_robot(resolve_path(conf.robot_config))
        self.ltm = Ltm(run_path(rt, conf.ltm_path, "memory.sqlite", f"memory-{rt.robot}.sqlite"),
                       conf.ltm_max_per_model)
        try:
            self.memory = Memory(conf, robot, self.ltm, join_timeout_s=math.inf if rt.context.lockstep else None,
                                 clock=rt.clock.monotonic)
        except ValueError:
            self.ltm.close()
            raise
        self.tracer = Tracer(rt.recording(f"{NAME}-{rt.instance}"))
        r = rt.robot
        self.version_pubs = {m: rt.publisher(keys.stm_version(r, m)) for m in self.memory.models}
        self.ingested_pub = rt.publisher(keys.stm_ingested(r))
        rt.subscribe(keys.perception(r), Perception, self._part(self.memory.add_perception))
        rt.subscribe(keys.action(r), Action, self._part(self.memory.add_action))
        rt.subscribe(keys.satisfaction(r), Satisfaction, self._part(self.memory.add_satisfaction))
        rt.subscribe(keys.model_best(r, "*", "*"), ModelBest, self._on_best)
        rt.subscribe(keys.ltm_store(r, "*"), LtmEntry, self._on_store)
        # Each model's latest snapshot, encoded once per STM version: the bus thread answers
        # a plain snapshot query with it at once. Entries are replaced whole (never changed
        # in place), so reading them from that thread is safe.
        self.encoded: dict[str, bytes] = {}
        rt.queryable(keys.stm(r, "*"), self._on_stm_query, ready=self._ready_snapshot)
        rt.queryable(keys.ltm(r, "*"), self._on_ltm_query)
        rt.every(1.0, self._tick)
        rt.every(conf.stm_flush_s, self.memory.flush)
        rt.set_status(models=sorted(self.memory.models), ltm=self.ltm.path)
        rt.log.info("models: %s", ", ".join(f"{m.id}({', '.join(m.inputs)} -> {', '.join(m.outputs)})"
                                            for m in self.memory.models.values()))

    def _part(self, add):
        def handler(message, key: str) -> None:
            try:
                ingest: Ingest = add(message)
            except MemoryInputError as exc:
                self.rt.reject(key, str(exc))
                return
            for model in sorted(ingest.changed):
                stm = self.memory.stms[model]
                if not self.rt.answers_inline:  # before anyone hears of it; unused in the lab
                    self.encoded[model] = encode(self.memory.snapshot(model))
                self.version_pubs[model].put(StmVersion(model=model, version=stm.version, size=stm.size,
                                                        motivation=stm.context))
            for seq in ingest.completed:
                self.ingested_pub.put(StmIngested(
                    seq=seq, versions=self.memory.versions(), motivation=self.memory.motivation,
                    sizes={m: s.size for m, s in self.memory.stms.items()}))
        return handler

    def _on_best(self, best: ModelBest, key: str) -> None:
        if is_behavior_id(best.model):
            return   # a controller island's: the behaviour service stores behaviours that served
        if (best.model, best.worker) != keys.parse_model_best(key):
            self.rt.reject(key, f"ModelBest: model {best.model!r} of worker {best.worker!r} on another's key")
            return
        try:
            if self.memory.on_model_best(best):
                self.rt.log.info("LTM: stored %s (fitness %.3g, motivation %r)", best.model, best.fitness,
                                 self.memory.motivation)
        except MemoryInputError as exc:
            self.rt.reject(key, str(exc))

    def _on_store(self, entry: LtmEntry, key: str) -> None:
        try:
            if entry.model != keys.parse_ltm_store(key):
                raise MemoryInputError(f"LtmEntry: model {entry.model!r} sent to another model's key")
            self.memory.store_message(entry)
        except MemoryInputError as exc:
            self.rt.reject(key, str(exc))

    def _on_stm_query(self, request: Request):
        params = parameters(request, {"max": (1, self.memory.config.max_snapshot_samples)})
        try:
            return self.memory.snapshot(keys.parse_stm(request.key), params.get("max"))
        except (MemoryInputError, keys.KeySegmentError) as exc:
            raise QueryError(str(exc)) from None

    def _ready_snapshot(self, request: Request) -> bytes | None:
        """The latest snapshot, already encoded, for a query without parameters."""
        if request.parameters:
            return None
        try:
            return self.encoded.get(keys.parse_stm(request.key))
        except keys.KeySegmentError:
            return None   # the work loop gives the error reply

    def _on_ltm_query(self, request: Request):
        params = parameters(request, {"k": (1, 1000)}, names=("motivation",))
        try:
            return self.memory.ltm_best(keys.parse_ltm(request.key), int(params.get("k", 5)),
                                        str(params.get("motivation", "")))
        except (MemoryInputError, keys.KeySegmentError) as exc:
            raise QueryError(str(exc)) from None

    def _tick(self) -> None:
        m = self.memory
        m.joiner.expire()
        for reason, n in m.joiner.dropped.items():
            self.rt.set_status(**{f"dropped_{reason}": n})
        ltm_entries = self.ltm.count()
        self.rt.set_status(
            stm={k: {"size": s.size, "version": s.version, "strategy": s.config.strategy}
                 for k, s in m.stms.items()},
            counters=dict(m.counters), ltm_entries=ltm_entries, motivation=m.motivation)
        sizes = {k: (s.size, s.version) for k, s in m.stms.items()}
        pairs = m.counters["pairs"]

        def log(rec) -> None:
            import rerun as rr

            rec.set_time("pairs", sequence=pairs)
            for model, (size, version) in sizes.items():
                rec.log(f"memory/stm/{model}/size", rr.Scalars(size))
                rec.log(f"memory/stm/{model}/version", rr.Scalars(version))
            rec.log("memory/ltm/entries", rr.Scalars(ltm_entries))

        self.tracer.submit(log)

    def close(self) -> None:
        self.memory.close()
        self.tracer.close()


def setup(rt: Runtime, conf: MemoryConfig) -> MemoryService:
    return MemoryService(rt, conf)


PORTS = (
    Port("subscribes", keys.perception, "Perception"),
    Port("subscribes", keys.action, "Action"),
    Port("subscribes", keys.satisfaction, "Satisfaction"),
    Port("subscribes", keys.model_best, "ModelBest", note="genome, fitness, generation, the STM version it was scored on"),
    Port("subscribes", keys.ltm_store, "LtmEntry", note="a model or behaviour (b_<actuator>) handed to the LTM: the behaviour service's evolved controllers"),
    Port("publishes", keys.stm_version, "StmVersion", note="new STM content"),
    Port("publishes", keys.stm_ingested, "StmIngested", note="the STM versions that include an iteration"),
    Port("answers", keys.stm, "StmSnapshot", parameters="max=N", note="version, inputs, targets (a column per output), motivation, huber_delta"),
    Port("answers", keys.ltm, "LtmReply", parameters="k=K;motivation=M",
         note="the best K stored models: those stored under motivation M first, each group by its error on the current STM (behaviours: by stored fitness)"),
)

SPEC = ServiceSpec(name=NAME, summary="action-perception pairs, one STM per model, LTM in SQLite", ports=PORTS,
                   config=MemoryConfig, setup=setup, shared=("division",),
                   check=check_memory, nice=5)

"""The lockstep barrier: when the behaviour may decide iteration ``seq``.

In a lockstep run the robot's next iteration waits until

1. the DMS has published the satisfaction of ``seq`` and the memory has taken the
   iteration in, announcing the STM versions that include it (``StmIngested``);
2. the behaviour holds each model's snapshot of that version;
3. every live island of every model with data has published its best scored on that
   version (its configured generations are done);
4. with evolved selection, the behaviour itself holds the satisfaction of ``seq`` (what
   the shipped controllers obtained decides what goes to the LTM, in ``seq`` order), and
   every live controller island has published its best on the newest context the
   behaviour sent (its round);
5. when the behaviour follows the DMS's skills, it holds the DMS's motivation of ``seq``
   (whether the active skill holds actuators on it);

and then the behaviour commands, which the gateway waits for. Everything is decided by
``seq`` and STM versions seen on the bus, never by time; what is still missing is named,
service by service, so a stalled run says who it waits for.
"""

from __future__ import annotations

from collections import defaultdict

from mdb.messages import StmIngested

KEEP = 64  # ingested iterations remembered (only the newest matters in lockstep)


def _newest(seqs: set[int]) -> set[int]:
    """The ``KEEP`` newest of ``seqs`` (what was received, bounded)."""
    return seqs if len(seqs) <= KEEP else set(sorted(seqs)[-KEEP:])


class LockstepBarrier:
    def __init__(self, models: list[str], needs_satisfaction: bool = False, behavior: str = "",
                 needs_motivation: bool = False) -> None:
        """``behavior``: the behaviour id whose controller islands must answer each context."""
        self.models = list(models)
        self.needs_satisfaction = needs_satisfaction
        self.needs_motivation = needs_motivation
        self.motivated: set[int] = set()
        self.behavior = behavior
        self.round = 0            # the newest context sent to the controller islands
        self.satisfied: set[int] = set()
        self.islands: dict[str, set[str]] = defaultdict(set)
        self.best_version: dict[tuple[str, str], int] = {}
        self.snapshot_version: dict[str, int] = {}
        self.ingested: dict[int, StmIngested] = {}

    # --- what the bus says ------------------------------------------------------------

    def island_joined(self, model: str, worker: str) -> None:
        self.islands[model].add(worker)

    def island_left(self, model: str, worker: str) -> None:
        self.islands[model].discard(worker)
        self.best_version.pop((model, worker), None)

    def on_ingested(self, msg: StmIngested) -> None:
        self.ingested[msg.seq] = msg
        for seq in sorted(self.ingested)[:-KEEP]:
            del self.ingested[seq]

    def on_satisfaction(self, seq: int) -> None:
        self.satisfied = _newest(self.satisfied | {seq})

    def on_motivation(self, seq: int) -> None:
        self.motivated = _newest(self.motivated | {seq})

    def on_best(self, model: str, worker: str, stm_version: int) -> None:
        key = (model, worker)
        self.best_version[key] = max(stm_version, self.best_version.get(key, -1))

    def on_round(self, round_: int) -> None:
        self.round = max(round_, self.round)

    def on_snapshot(self, model: str, version: int) -> None:
        self.snapshot_version[model] = max(version, self.snapshot_version.get(model, -1))

    # --- the condition ------------------------------------------------------------------

    def missing(self, seq: int) -> list[str]:
        """What iteration ``seq`` still waits for, each naming its service; [] when ready."""
        ingested = self.ingested.get(seq)
        if ingested is None:
            return [f"memory: iteration {seq} not yet taken in (its satisfaction from the dms, "
                    "or its perception or the action before it)"]
        out = []
        if self.needs_satisfaction and seq not in self.satisfied:
            out.append(f"dms: satisfaction of iteration {seq} not yet received")
        if self.needs_motivation and seq not in self.motivated:
            out.append(f"dms: motivation of iteration {seq} not yet received")
        for model in self.models:
            version = ingested.versions.get(model)
            if version is None or ingested.sizes.get(model, 1) == 0:
                continue  # no data yet: nothing to evolve on
            if self.snapshot_version.get(model, -1) < version:
                out.append(f"memory: snapshot of {model} v{version} not yet fetched")
            for worker in sorted(self.islands.get(model, ())):
                if self.best_version.get((model, worker), -1) < version:
                    out.append(f"evolver {model}/{worker}: no best on STM v{version} yet")
        if self.behavior and self.round:
            for worker in sorted(self.islands.get(self.behavior, ())):
                if self.best_version.get((self.behavior, worker), -1) < self.round:
                    out.append(f"evolver {self.behavior}/{worker}: no controller on context {self.round} yet")
        return out

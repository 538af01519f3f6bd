"""The current world, internal and satisfaction models, under the coherence protocol.

Evolvers publish their bests scored on whatever STM version they had. This keeps its own
copy of each model's newest STM snapshot and re-scores every candidate on it: a candidate
replaces the current model only if it is better on that same, newest data, so a model
scored on stale data never displaces a better one. When a new snapshot arrives, the
current model and the recent candidates are all re-scored on it and the best is kept.
Swaps happen on the service's one work thread, between two decisions, never during one.

The data a candidate is judged on can reach further back than the STM: with a ``window``
larger than the STM, the distinct samples of the recent snapshots are kept, up to
``window`` of them, so that a model that fits only the newest few samples (the robot
turned in place for a while) does not displace one that also fits what came before. A
model whose data depend on the motivation (the satisfaction model) keeps only the
samples taken under the newest snapshot's motivation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mdb.division import Division
from mdb.genome import Genome, mse

POOL = 4  # recent candidates kept per model, re-scored on every new snapshot


@dataclass
class Slot:
    current: Genome | None = None
    score: float = float("inf")       # of current, on the judging data
    version: int = -1                 # of the newest snapshot
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))   # the newest snapshot
    y: np.ndarray = field(default_factory=lambda: np.zeros((0, 1), np.float32))
    motivation: str = ""              # of the newest snapshot
    huber_delta: float = 0.0          # the loss the newest snapshot asks models to be fitted with
    judge_x: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))   # window of samples
    judge_y: np.ndarray = field(default_factory=lambda: np.zeros((0, 1), np.float32))
    pool: list[Genome] = field(default_factory=list)
    swaps: int = 0


class CurrentModels:
    def __init__(self, n_inputs: dict[str, int], window: int = 0, contextual: frozenset[str] = frozenset(),
                 n_outputs: dict[str, int] | None = None) -> None:
        """``window``: samples candidates are judged on (0 or at most the STM's size: the
        newest snapshot alone). ``contextual``: models whose window holds one motivation.
        ``n_outputs``: per model, its outputs (default 1; a group model has several)."""
        self.n_inputs = n_inputs
        self.n_outputs = {m: (n_outputs or {}).get(m, 1) for m in n_inputs}
        self.window, self.contextual = window, contextual
        self.slots = {m: Slot() for m in n_inputs}

    @classmethod
    def of(cls, division: Division, window: int = 0, contextual: frozenset[str] = frozenset()) -> "CurrentModels":
        """One slot per model of ``division``, shaped as its networks must be."""
        return cls({m: s.n_inputs for m, s in division.models.items()}, window, contextual,
                   {m: s.n_outputs for m, s in division.models.items()})

    def check(self, model: str, genome: Genome) -> None:
        if model not in self.slots:
            raise ValueError(f"ModelBest: unknown model {model!r}")
        n_in, n_out = self.n_inputs[model], self.n_outputs[model]
        if genome.n_inputs != n_in or genome.n_outputs != n_out:
            raise ValueError(f"ModelBest: network {genome.layers} does not fit model {model} "
                             f"({n_in} inputs -> {n_out} output{'s' if n_out != 1 else ''})")

    def offer(self, model: str, genome: Genome) -> bool:
        """A candidate from an evolver; True when it became the current model."""
        self.check(model, genome)
        slot = self.slots[model]
        slot.pool = [*slot.pool[-(POOL - 1):], genome]
        if slot.version < 0:  # no data of our own yet: nothing to compare on, take it
            if slot.current is None:
                slot.current = genome
                return True
            return False
        score = mse(genome, slot.judge_x, slot.judge_y, slot.huber_delta)
        if score < slot.score:
            slot.current, slot.score = genome, score
            slot.swaps += 1
            return True
        return False

    def new_snapshot(self, model: str, version: int, x: np.ndarray, y: np.ndarray, motivation: str = "",
                     huber_delta: float = 0.0) -> None:
        slot = self.slots[model]
        self._judge_on(slot, model, x, y, motivation)
        slot.version, slot.x, slot.y, slot.motivation = version, x, y, motivation
        slot.huber_delta = huber_delta
        candidates = [g for g in [slot.current, *slot.pool] if g is not None]
        if not candidates:
            return
        scores = [mse(g, slot.judge_x, slot.judge_y, slot.huber_delta) for g in candidates]
        best = int(np.argmin(scores))
        if candidates[best] is not slot.current:
            slot.swaps += 1
        slot.current, slot.score = candidates[best], scores[best]

    def _judge_on(self, slot: Slot, model: str, x: np.ndarray, y: np.ndarray, motivation: str) -> None:
        """The window: the snapshot's samples, then the older distinct ones, newest first."""
        if self.window <= len(x) or not len(slot.judge_x) \
                or (model in self.contextual and motivation != slot.motivation):
            slot.judge_x, slot.judge_y = x, y
            return
        seen = {r.tobytes() for r in np.hstack([x, y])}
        older = [i for i, r in enumerate(np.hstack([slot.judge_x, slot.judge_y])) if r.tobytes() not in seen]
        keep = older[-(self.window - len(x)):]   # the window's newest older samples sit at its end
        slot.judge_x = np.concatenate([slot.judge_x[keep], x]).astype(np.float32, copy=False)
        slot.judge_y = np.concatenate([slot.judge_y[keep], y]).astype(np.float32, copy=False)

    def get(self, model: str) -> Genome | None:
        return self.slots[model].current

"""The current world, internal and satisfaction models, under the coherence protocol.

Evolvers publish their bests scored on whatever STM version they had. This keeps its own
copy of each model's newest STM snapshot and re-scores every candidate on it: a candidate
replaces the current model only if it is better on that same, newest data, so a model
scored on stale data never displaces a better one. When a new snapshot arrives, the
current model and the recent candidates are all re-scored on it and the best is kept.
Swaps happen on the service's one work thread, between two decisions, never during one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mdb.genome import Genome, mse

POOL = 4  # recent candidates kept per model, re-scored on every new snapshot


@dataclass
class Slot:
    current: Genome | None = None
    score: float = float("inf")       # of current, on the newest snapshot
    version: int = -1                 # of the newest snapshot
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    y: np.ndarray = field(default_factory=lambda: np.zeros((0, 1), np.float32))
    pool: list[Genome] = field(default_factory=list)
    swaps: int = 0


class CurrentModels:
    def __init__(self, n_inputs: dict[str, int]) -> None:
        self.n_inputs = n_inputs
        self.slots = {m: Slot() for m in n_inputs}

    def check(self, model: str, genome: Genome) -> None:
        if model not in self.slots:
            raise ValueError(f"ModelBest: unknown model {model!r}")
        if genome.n_inputs != self.n_inputs[model] or genome.n_outputs != 1:
            raise ValueError(f"ModelBest: network {genome.layers} does not fit model {model} "
                             f"({self.n_inputs[model]} inputs -> 1 output)")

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
        score = mse(genome, slot.x, slot.y)
        if score < slot.score:
            slot.current, slot.score = genome, score
            slot.swaps += 1
            return True
        return False

    def new_snapshot(self, model: str, version: int, x: np.ndarray, y: np.ndarray) -> None:
        slot = self.slots[model]
        slot.version, slot.x, slot.y = version, x, y
        candidates = [g for g in [slot.current, *slot.pool] if g is not None]
        if not candidates:
            return
        scores = [mse(g, x, y) for g in candidates]
        best = int(np.argmin(scores))
        if candidates[best] is not slot.current:
            slot.swaps += 1
        slot.current, slot.score = candidates[best], scores[best]

    def get(self, model: str) -> Genome | None:
        return self.slots[model].current

"""When a model goes to the LTM: successful (low error) and stable (over several STM
versions), and only again once it is clearly better or the motivation changed.

"Clearly better" is judged on the data the STM holds now, not against the fitness the
stored model had when it was stored: that fitness was measured on another STM. A young
model fitted to a handful of alike samples (the ball out of view, satisfaction 0) reached
an error of 3e-4 there, and no later model, fitted to richer data, ever beat that number,
so the LTM kept the young one alone; scored on the samples the robot later saw while
playing it was 500 times worse than the robot's current model (bench/ltm_recovery.py,
seed 0: an error of 4.1 against 0.009)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from mdb.config import Config, check_range
from mdb.genome import Genome


class StoreCriterion(Config):
    success_mse: float = 0.01      # fitness (MSE on the normalized STM) at most this
    stable_versions: int = 5       # ... for this many consecutive STM versions
    stability: float = 0.5         # and (max - min) / max of those fitnesses at most this
    improve_factor: float = 0.7    # store again only when fitness <= this x the stored one

    def __post_init__(self) -> None:
        check_range("stable_versions", self.stable_versions, 1)
        check_range("stability", self.stability, 0.0)
        check_range("improve_factor", self.improve_factor, 0.0, 1.0)


@dataclass
class Tracker:
    criterion: StoreCriterion
    history: deque = field(default_factory=deque)   # (stm_version, fitness), one per version
    stored_fitness: float | None = None
    stored_motivation: str | None = None
    stored_genome: Genome | None = None    # the model stored last, to re-score on new data

    def observe(self, stm_version: int, fitness: float, motivation: str,
                now: tuple[float, float] | None = None) -> bool:
        """A model's best on ``stm_version``; True when it should be stored now.

        ``now``: the candidate's and the last stored model's errors on the current STM; the
        candidate is clearly better when its error there is at most ``improve_factor`` times
        the stored one's. Without them (no data, no stored genome) the stored fitness is
        the reference."""
        c = self.criterion
        if self.history and self.history[-1][0] == stm_version:
            self.history[-1] = (stm_version, min(fitness, self.history[-1][1]))
        else:
            self.history.append((stm_version, fitness))
        while len(self.history) > c.stable_versions:
            self.history.popleft()
        if len(self.history) < c.stable_versions:
            return False
        values = [f for _, f in self.history]
        worst = max(values)
        if worst > c.success_mse or (worst > 0 and (worst - min(values)) / worst > c.stability):
            return False
        if self.stored_fitness is not None and motivation == self.stored_motivation:
            candidate, stored = now if now is not None else (fitness, self.stored_fitness)
            if candidate > c.improve_factor * stored:
                return False
        self.stored_fitness, self.stored_motivation = fitness, motivation
        return True

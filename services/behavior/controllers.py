"""Behaviour evolution: ANN controllers (perception -> action) evolved inside the current
models, by multi-step rollouts, with the evolvers' ask/tell engine.

A controller reads the normalized sensors of its inputs and gives a normalized action in
[-1, 1]. Its fitness is the mean satisfaction the models predict over ``horizon`` imagined
steps from start states taken from the STM. The exported genome takes raw sensor values
and gives the actuator's value in its own units (the normalization is folded into the
first and last layers), so the gateway's reactive executor runs it as is.
"""

from __future__ import annotations

import numpy as np

from mdb.config import Config, check_range
from mdb.division import Division
from mdb.genome import Genome, forward, n_weights, unpack
from services.behavior.models import CurrentModels
from mdb.evolution.algorithms import AlgorithmConfig, make


class ControllerConfig(Config):
    hidden: int = 4
    population: int = 20
    horizon: int = 5
    generations: int = 5          # per update of the models
    starts: int = 32              # imagined start states per evaluation
    # Behaviours in the LTM: whenever the shipped controllers have driven `store_after`
    # iterations in a row under one motivation with a higher mean satisfaction than this
    # service has seen under it, the one driving now is stored (controllers follow each
    # other quickly, each a descendant of the last, so the window spans several); at a
    # change of motivation the `recall` best stored under the new one join the population.
    ltm: bool = True
    store_after: int = 10
    recall: int = 3

    def __post_init__(self) -> None:
        check_range("hidden", self.hidden, 1, 1000)
        check_range("population", self.population, 4, 10_000)
        check_range("horizon", self.horizon, 1, 1000)
        check_range("generations", self.generations, 1, 100_000)
        check_range("starts", self.starts, 1, 100_000)
        check_range("store_after", self.store_after, 1, 1_000_000)
        check_range("recall", self.recall, 0, 1000)


class ControllerEvolver:
    def __init__(self, division: Division, models: CurrentModels, actuator: str, inputs: list[str],
                 config: ControllerConfig, seed: int = 0) -> None:
        self.division, self.models, self.actuator, self.inputs, self.config = division, models, actuator, inputs, config
        self.layers = [len(inputs), config.hidden, 1]
        self.algo = make(AlgorithmConfig(name="jade", population=config.population, bound=3.0))
        self.rng = np.random.default_rng(seed)
        self.state = None
        self.pending: list[np.ndarray] = []     # LTM controllers for the first population
        specs = division.models.values()
        self.dynamics = [s for s in specs if s.kind in ("world", "internal") and set(s.outputs) <= set(inputs)]
        self.satisfaction = next(s for s in specs if s.kind == "satisfaction")

    def _rollout(self, population: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """Mean predicted satisfaction (normalized) of each controller over the horizon."""
        p, s = len(population), len(starts)
        z = np.tile(starts, (p, 1))                       # (P*S, n_in), normalized
        total = np.zeros(p * s)
        for _ in range(self.config.horizon):
            actions = np.concatenate([
                np.clip(forward(Genome.from_vector(self.layers, population[i]), z[i * s:(i + 1) * s])[:, 0], -1, 1)
                for i in range(p)])
            nxt = z.copy()
            for spec in self.dynamics:
                cols = [actions if n == self.actuator else z[:, self.inputs.index(n)] for n in spec.inputs]
                y = np.clip(forward(self.models.get(spec.id), np.stack(cols, 1).astype(np.float32)), -1, 1)
                for j, name in enumerate(spec.outputs):
                    nxt[:, self.inputs.index(name)] = y[:, j]
            z = nxt
            x = np.stack([z[:, self.inputs.index(n)] for n in self.satisfaction.inputs], 1).astype(np.float32)
            total += forward(self.models.get(self.satisfaction.id), x)[:, 0]
        return (total / self.config.horizon).reshape(p, s).mean(1)

    def ready(self) -> bool:
        needed = [s.id for s in self.dynamics] + [self.satisfaction.id]
        return all(self.models.get(m) is not None for m in needed) and \
            all(n in self.inputs for n in self.satisfaction.inputs)

    def seed(self, genomes: list[Genome]) -> int:
        """Put stored controllers (from the LTM) in place of the population's worst; they
        are scored with the parents at the next round, on the models current then. The
        number put in (those whose shape fits)."""
        vectors = [g.vector().astype(np.float32) for g in genomes if list(g.layers) == self.layers]
        vectors = vectors[:self.config.population]
        if not vectors:
            return 0
        if self.state is None:
            self.pending = vectors
        else:
            worst = np.argsort(self.state.fitness)[::-1][:len(vectors)]   # the engine minimizes
            self.state.population[worst] = np.stack(vectors)
        return len(vectors)

    def evolve(self, starts: np.ndarray) -> tuple[Genome, float]:
        """A few generations on the current models; the best (normalized genome, fitness)."""
        starts = starts[self.rng.choice(len(starts), min(self.config.starts, len(starts)), replace=False)]
        fitness = lambda pop: -self._rollout(pop, starts)  # noqa: E731 (the engine minimizes)
        if self.state is None:
            pop = self.rng.uniform(-1, 1, (self.config.population, n_weights(self.layers))).astype(np.float32)
            if self.pending:
                pop[:len(self.pending)] = np.stack(self.pending)
                self.pending = []
            self.state = self.algo.init(pop, fitness(pop))
        else:  # the models changed: re-score the parents
            self.state.fitness = fitness(self.state.population)
        for _ in range(self.config.generations):
            trials, self.state = self.algo.ask(self.state, self.rng)
            self.state = self.algo.tell(self.state, trials, fitness(trials))
        i = self.state.best_index
        return Genome.from_vector(self.layers, self.state.population[i]), -float(self.state.fitness[i])

    def score(self, genome: Genome, starts: np.ndarray) -> float:
        return float(self._rollout(genome.vector()[None, :].astype(np.float32), starts)[0])

    def export(self, genome: Genome) -> Genome:
        """The same controller on raw sensors, giving the actuator's real value."""
        (w1, b1), (w2, b2) = [(w.astype(np.float64), b.astype(np.float64)) for w, b in unpack(genome.layers, genome.vector())]
        lo = np.array([self.division.ranges[n][0] for n in self.inputs])
        hi = np.array([self.division.ranges[n][1] for n in self.inputs])
        a, c = 2.0 / (hi - lo), -2.0 * lo / (hi - lo) - 1.0      # x_n = a x + c
        w1r, b1r = a[:, None] * w1, b1 + c @ w1
        alo, ahi = self.division.ranges[self.actuator]
        scale, mid = (ahi - alo) / 2, (ahi + alo) / 2
        w2r, b2r = w2 * scale, b2 * scale + mid
        vec = np.concatenate([w1r.ravel(), b1r, w2r.ravel(), b2r]).astype(np.float32)
        return Genome.from_vector(genome.layers, vec)

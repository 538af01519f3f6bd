"""One island: a persistent population evolving one model on its STM (no bus here).

The population is kept between STM versions (the MDB's gradual learning): a new snapshot
only marks the parents' fitness stale, and the next generation re-scores them in the same
batch as its trials. When the new data make the best fitness collapse (it gets many times
worse), the caller is told so it can seed from the LTM. Migrants come and go as genomes:
incoming ones replace the worst individuals after being scored on this island's STM.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mdb.config import Config, check_range
from mdb.genome import Genome, n_weights
from mdb.evolution.algorithms import AlgorithmConfig, State, dump, load, make, rng_from, rng_state
from mdb.evolution.local_search import refine
from mdb.evolution.population import BatchedMLP


class IslandConfig(Config):
    hidden: tuple[int, ...] = (8,)
    activation: str = "tanh"
    output_activation: str = "linear"
    algorithm: AlgorithmConfig = AlgorithmConfig()
    init_scale: float = 1.0            # initial genes uniform in [-init_scale, init_scale]
    migrants: int = 2                  # k individuals sent every migrate_every generations
    migrate_every: int = 10
    collapse_factor: float = 3.0       # new-STM best > factor x previous best: a sharp change
    random_immigrants: int = 2         # with LTM seeds, this many fresh random individuals
    # Every refine_every generations (0: never) the best individual takes refine_iterations
    # L-BFGS steps on the STM and, if that improved it, replaces the worst
    # (mdb/evolution/local_search.py).
    refine_every: int = 0
    refine_iterations: int = 30
    seed: int = 0

    def __post_init__(self) -> None:
        check_range("migrants", self.migrants, 0)
        check_range("migrate_every", self.migrate_every, 1)
        check_range("collapse_factor", self.collapse_factor, 1.0)
        check_range("random_immigrants", self.random_immigrants, 0)
        check_range("refine_every", self.refine_every, 0)
        check_range("refine_iterations", self.refine_iterations, 1)


@dataclass
class Step:
    generation: int
    best_fitness: float
    improved: bool
    collapsed: bool = False
    refined: bool = False              # the local search improved the best this generation


class Island:
    def __init__(self, config: IslandConfig, n_inputs: int, n_outputs: int = 1, device: str = "cpu",
                 net=None) -> None:
        """``net``: what scores the population (``fitness(population)``, ``n_samples``);
        by default the batched MLP on the STM that :meth:`set_stm` gives it."""
        self.config = config
        self.layers = [n_inputs, *config.hidden, n_outputs]
        self.n_weights = n_weights(self.layers)
        self.net = net if net is not None else BatchedMLP(self.layers, config.activation, config.output_activation,
                                                          device)
        self.algorithm = make(config.algorithm)
        self.rng = np.random.default_rng(config.seed)
        self.state: State | None = None
        self.stm_version = -1
        self._stale = False
        self._best_before = np.inf

    # --- data --------------------------------------------------------------------------

    def set_stm(self, version: int, inputs: np.ndarray, targets: np.ndarray,
                weights: np.ndarray | None = None, huber_delta: float = 0.0) -> None:
        self.net.set_data(inputs, targets, weights, huber_delta)
        self._data_changed(version)

    def _data_changed(self, version: int) -> None:
        """The data the fitness is computed on changed: a first population, or stale parents."""
        self.stm_version = version
        if self.state is None:
            c = self.config
            pop = self.rng.uniform(-c.init_scale, c.init_scale,
                                   (c.algorithm.population, self.n_weights)).astype(np.float32)
            self.state = self.algorithm.init(pop, self.net.fitness(pop))
            self._best_before = float(self.state.fitness.min())
        else:
            self._best_before = float(self.state.fitness.min())
            self._stale = True

    @property
    def ready(self) -> bool:
        return self.state is not None and self.net.n_samples > 0

    @property
    def generation(self) -> int:
        return 0 if self.state is None else self.state.generation

    # --- evolution ---------------------------------------------------------------------

    def step(self) -> Step:
        """One generation (re-scoring the parents first if the STM changed)."""
        before = float(self.state.fitness.min())
        trials, state = self.algorithm.ask(self.state, self.rng)
        collapsed = False
        if self._stale:
            p = len(state.population)
            scores = self.net.fitness(np.concatenate([state.population, trials]))
            state = dataclasses.replace(state, fitness=scores[:p])
            trial_scores = scores[p:]
            new_best = float(scores[:p].min())
            collapsed = np.isfinite(self._best_before) and self._best_before > 0 and \
                new_best > self.config.collapse_factor * self._best_before
            before = new_best
            self._stale = False
        else:
            trial_scores = self.net.fitness(trials)
        self.state = self.algorithm.tell(state, trials, trial_scores)
        refined = self._refine() if self.config.refine_every and \
            self.state.generation % self.config.refine_every == 0 else False
        best = float(self.state.fitness.min())
        return Step(self.state.generation, best, best < before, bool(collapsed), refined)

    def _refine(self) -> bool:
        """Local search from the best; the result, if better, in place of the worst (the
        best stays too, so the population keeps what evolution found)."""
        i = self.state.best_index
        vector, fitness = refine(self.net, self.state.population[i], self.config.refine_iterations,
                                 self.config.algorithm.bound)
        if not fitness < self.state.fitness[i]:
            return False
        pop, fit = self.state.population.copy(), self.state.fitness.copy()
        worst = int(np.argmax(fit))
        pop[worst], fit[worst] = vector, fitness
        self.state = dataclasses.replace(self.state, population=pop, fitness=fit)
        return True

    def best(self) -> tuple[Genome, float]:
        i = self.state.best_index
        return self._genome(self.state.population[i]), float(self.state.fitness[i])

    def _genome(self, vector: np.ndarray) -> Genome:
        c = self.config
        return Genome.from_vector(self.layers, vector, c.activation, c.output_activation)

    def incompatibility(self, genome: Genome) -> str | None:
        """Why ``genome`` cannot join this island, or None when it can."""
        c = self.config
        if (genome.layers, genome.activation, genome.output_activation) != \
                (self.layers, c.activation, c.output_activation):
            return (f"architecture {genome.layers}/{genome.activation}/{genome.output_activation} "
                    f"differs from this island's {self.layers}/{c.activation}/{c.output_activation}")
        return None

    # --- migration and seeding ---------------------------------------------------------

    def emigrants(self, k: int) -> tuple[list[Genome], list[float]]:
        order = np.argsort(self.state.fitness, kind="stable")[:k]
        return [self._genome(self.state.population[i]) for i in order], [float(self.state.fitness[i]) for i in order]

    def replace_worst(self, genomes: list[Genome]) -> int:
        """Score ``genomes`` here and put them in place of the worst; how many went in."""
        if not genomes or self.state is None:
            return 0
        bound = self.config.algorithm.bound
        vectors = np.clip(np.stack([g.vector() for g in genomes]), -bound, bound).astype(np.float32)
        scores = self.net.fitness(vectors)
        pop, fit = self.state.population.copy(), self.state.fitness.copy()
        worst = np.argsort(fit, kind="stable")[::-1][:len(genomes)]
        pop[worst], fit[worst] = vectors[:len(worst)], scores[:len(worst)]
        self.state = dataclasses.replace(self.state, population=pop, fitness=fit)
        return len(worst)

    def seed(self, genomes: list[Genome]) -> int:
        """LTM seeds in place of the worst, plus a few random immigrants."""
        c = self.config
        fresh = [self._genome(self.rng.uniform(-c.init_scale, c.init_scale, self.n_weights))
                 for _ in range(c.random_immigrants)]
        return self.replace_worst([*genomes, *fresh][:len(self.state.population) - 1])

    # --- checkpoints -------------------------------------------------------------------

    def checkpoint(self, **extra: object) -> bytes:
        """Population, algorithm state and generator as bytes, with the caller's ``extra``."""
        return dump(self.state, rng=rng_state(self.rng), stm_version=self.stm_version, layers=self.layers,
                    extra=extra)

    def restore(self, data: bytes) -> dict:
        """Resume from :meth:`checkpoint`'s bytes; returns the ``extra`` stored with them."""
        state, saved = load(data)
        if saved["layers"] != self.layers or state.population.shape[1] != self.n_weights:
            raise ValueError(f"checkpoint: layers {saved['layers']} differ from this island's {self.layers}")
        self.state, self.rng = state, rng_from(saved["rng"])
        self.stm_version = int(saved["stm_version"])
        self._stale = True  # the STM is fetched again: score the parents on it
        return dict(saved.get("extra") or {})

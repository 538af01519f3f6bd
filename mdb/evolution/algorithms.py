"""Evolutionary algorithms as pure ask/tell objects; their state is a value.

``init(population, fitness) -> state``; ``ask(state, rng) -> (trials, state)``;
``tell(state, trials, trial_fitness) -> state``. Minimization. Nothing is evaluated here:
the caller scores trials (and, when the data changed, the parents too, in the same batch)
and may overwrite ``state.fitness`` between generations. States are dataclasses of numpy
arrays and numbers, serialized with :func:`dump` / :func:`load` (MessagePack, no pickle),
so a checkpoint holds the population and the algorithm's adaptation together.

- ``de``: DE/rand/1/bin (Storn & Price 1997) with fixed F and CR.
- ``jade``: current-to-pbest/1 with an archive of replaced parents and self-adapting F
  (Cauchy around mu_F, Lehmer mean of successes) and CR (normal around mu_CR); Zhang &
  Sanderson 2009. It suits the MDB's small populations and drifting STMs.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Protocol

import msgpack
import numpy as np

from mdb.config import Config, check_choice, check_range


class AlgorithmConfig(Config):
    name: str = "jade"
    population: int = 40
    bound: float = 5.0            # genes are kept in [-bound, bound]
    f: float = 0.5                # DE: differential weight
    cr: float = 0.9               # DE: crossover rate
    p_best: float = 0.1           # JADE: top fraction for pbest
    c: float = 0.1                # JADE: adaptation rate of mu_F, mu_CR
    mu_f: float = 0.5             # JADE: initial mu_F
    mu_cr: float = 0.5            # JADE: initial mu_CR

    def __post_init__(self) -> None:
        check_choice("name", self.name, REGISTRY)
        check_range("population", self.population, 4, 100_000)
        check_range("bound", self.bound, 1e-6)
        check_range("f", self.f, 0.0, 2.0)
        check_range("cr", self.cr, 0.0, 1.0)
        check_range("p_best", self.p_best, 0.0, 1.0)


@dataclass
class State:
    population: np.ndarray         # (P, D) float32
    fitness: np.ndarray            # (P,) float64
    generation: int = 0
    # JADE's adaptation (unused by DE).
    mu_f: float = 0.5
    mu_cr: float = 0.5
    archive: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    trial_f: np.ndarray = field(default_factory=lambda: np.zeros(0))
    trial_cr: np.ndarray = field(default_factory=lambda: np.zeros(0))
    archive_keys: np.ndarray = field(default_factory=lambda: np.zeros(0))  # which members stay

    @property
    def best_index(self) -> int:
        return int(np.argmin(self.fitness))


class Algorithm(Protocol):
    config: AlgorithmConfig

    def init(self, population: np.ndarray, fitness: np.ndarray) -> State: ...

    def ask(self, state: State, rng: np.random.Generator) -> tuple[np.ndarray, State]: ...

    def tell(self, state: State, trials: np.ndarray, trial_fitness: np.ndarray) -> State: ...


def _others(u: np.ndarray, n: int) -> np.ndarray:
    """Indices, distinct within each row and none equal to the row, from uniforms ``u``
    of shape ``(n, k)`` (k <= 3).

    Sequential sampling without replacement, vectorized: the j-th index is drawn from the
    n - 1 - j values left and shifted past those already taken (ascending) and past the
    row itself. Taking the uniforms from one draw shared with crossover saves a generator
    call per pick; sorting an n x n matrix of random keys, the usual way, cost several
    times more per generation.
    """
    k = u.shape[1]
    v = (u * (n - 1 - np.arange(k))).astype(np.int64)   # column j in [0, n-1-j)
    if k >= 2:
        v[:, 1] += v[:, 1] >= v[:, 0]
    if k == 3:
        lo, hi = np.minimum(v[:, 0], v[:, 1]), np.maximum(v[:, 0], v[:, 1])
        v[:, 2] += v[:, 2] >= lo
        v[:, 2] += v[:, 2] >= hi
    v += v >= np.arange(n)[:, None]
    return v


def _binomial(u: np.ndarray, target: np.ndarray, mutant: np.ndarray, cr: np.ndarray) -> np.ndarray:
    """Binomial crossover from uniforms ``u`` of shape ``(n, d + 1)``; the last column
    picks the gene that always comes from the mutant."""
    n, d = target.shape
    cross = u[:, :d] < cr.reshape(-1, 1)
    cross[np.arange(n), (u[:, d] * d).astype(np.int64)] = True
    return np.where(cross, mutant, target)


def _select(state: State, trials: np.ndarray, trial_fitness: np.ndarray) -> tuple[np.ndarray, State]:
    better = trial_fitness <= state.fitness
    new = copy.copy(state)  # a new value; the arrays below are new too (dataclasses.replace costs more)
    new.population = np.where(better[:, None], trials, state.population).astype(np.float32, copy=False)
    new.fitness = np.where(better, trial_fitness, state.fitness)
    new.generation = state.generation + 1
    return better, new


class DE:
    """DE/rand/1/bin."""

    def __init__(self, config: AlgorithmConfig) -> None:
        self.config = config

    def init(self, population: np.ndarray, fitness: np.ndarray) -> State:
        return State(np.asarray(population, np.float32), np.asarray(fitness, np.float64))

    def ask(self, state: State, rng: np.random.Generator) -> tuple[np.ndarray, State]:
        c, x = self.config, state.population
        n, d = x.shape
        u = rng.random((n, d + 4), dtype=np.float32)  # one draw: crossover, j_rand, 3 indices
        r = _others(u[:, d + 1:], n)
        mutant = x[r[:, 0]] + c.f * (x[r[:, 1]] - x[r[:, 2]])
        trials = _binomial(u[:, :d + 1], x, mutant, np.full(n, c.cr, np.float32))
        return np.clip(trials, -c.bound, c.bound, out=trials).astype(np.float32, copy=False), state

    def tell(self, state: State, trials: np.ndarray, trial_fitness: np.ndarray) -> State:
        return _select(state, trials, trial_fitness)[1]


class JADE:
    """current-to-pbest/1/bin with archive and adaptive F, CR."""

    def __init__(self, config: AlgorithmConfig) -> None:
        self.config = config

    def init(self, population: np.ndarray, fitness: np.ndarray) -> State:
        pop = np.asarray(population, np.float32)
        return State(pop, np.asarray(fitness, np.float64), mu_f=self.config.mu_f, mu_cr=self.config.mu_cr,
                     archive=np.zeros((0, pop.shape[1]), np.float32))

    def ask(self, state: State, rng: np.random.Generator) -> tuple[np.ndarray, State]:
        c, x = self.config, state.population
        n, d = x.shape
        f = state.mu_f + 0.1 * rng.standard_cauchy(n)
        while (bad := f <= 0).any():                 # regenerate non-positive F
            f[bad] = state.mu_f + 0.1 * rng.standard_cauchy(int(bad.sum()))
        f = np.minimum(f, 1.0)
        cr = np.clip(rng.normal(state.mu_cr, 0.1, n), 0.0, 1.0)
        n_best = max(2, int(round(c.p_best * n)))
        order = np.argsort(state.fitness, kind="stable")
        pbest = x[order[rng.integers(0, n_best, n)]]
        union = np.concatenate([x, state.archive]) if len(state.archive) else x
        u = rng.random((n, d + 3), dtype=np.float32)  # crossover, j_rand, r1, r2
        r1 = _others(u[:, d + 1:d + 2], n)[:, 0]
        r2 = (u[:, d + 2] * len(union)).astype(np.int64)
        clash = (r2 == r1) | (r2 == np.arange(n))
        r2[clash] = (r2[clash] + 1 + rng.integers(0, max(len(union) - 2, 1), int(clash.sum()))) % len(union)
        mutant = x + f[:, None] * (pbest - x) + f[:, None] * (x[r1] - union[r2])
        trials = _binomial(u[:, :d + 1], x, mutant, cr)
        # Out-of-bound genes go halfway back to the parent (the JADE paper's repair).
        low, high = -c.bound, c.bound
        trials = np.where(trials < low, (low + x) / 2, trials)
        trials = np.where(trials > high, (high + x) / 2, trials)
        keys = rng.random(len(state.archive) + n)  # drawn here: tell takes no generator
        return trials.astype(np.float32), dataclasses.replace(state, trial_f=f, trial_cr=cr, archive_keys=keys)

    def tell(self, state: State, trials: np.ndarray, trial_fitness: np.ndarray) -> State:
        c = self.config
        strictly = trial_fitness < state.fitness
        replaced = state.population[strictly]
        _, new = _select(state, trials, trial_fitness)
        archive = np.concatenate([state.archive, replaced]) if len(replaced) else state.archive
        if len(archive) > len(state.population):  # drop random members down to P
            keys = state.archive_keys[:len(archive)] if len(state.archive_keys) >= len(archive) \
                else np.arange(len(archive), dtype=float)
            archive = archive[np.sort(np.argsort(keys, kind="stable")[:len(state.population)])]
        mu_f, mu_cr = state.mu_f, state.mu_cr
        if strictly.any() and len(state.trial_f) == len(strictly):
            sf, scr = state.trial_f[strictly], state.trial_cr[strictly]
            mu_cr = (1 - c.c) * mu_cr + c.c * float(scr.mean())
            mu_f = (1 - c.c) * mu_f + c.c * float((sf ** 2).sum() / sf.sum())
        return dataclasses.replace(new, archive=archive.astype(np.float32), mu_f=mu_f, mu_cr=mu_cr)


REGISTRY: dict[str, type] = {"de": DE, "jade": JADE}


def make(config: AlgorithmConfig) -> Algorithm:
    return REGISTRY[config.name](config)


# --- state as a value on disk --------------------------------------------------------------

def _pack(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return {"__nd__": [obj.dtype.str, list(obj.shape), obj.tobytes()]}
    return obj


def _unpack(obj: dict) -> Any:
    if "__nd__" in obj:
        dtype, shape, data = obj["__nd__"]
        return np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape).copy()
    return obj


def dump(state: State, **extra: Any) -> bytes:
    return msgpack.packb({"state": dataclasses.asdict(state), **extra}, default=_pack, use_bin_type=True)


def load(data: bytes) -> tuple[State, dict]:
    raw = msgpack.unpackb(data, object_hook=_unpack, raw=False, strict_map_key=False)
    return State(**raw.pop("state")), raw


def rng_state(rng: np.random.Generator) -> str:
    """A generator's state as text (its 128-bit integers do not fit MessagePack)."""
    import json

    return json.dumps(rng.bit_generator.state)


def rng_from(state: str) -> np.random.Generator:
    import json

    rng = np.random.default_rng()
    rng.bit_generator.state = json.loads(state)
    return rng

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

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Protocol

import msgpack
import numpy as np

from mdb.config import Config, check_choice, check_range
from mdb.evolution import kernels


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


def _next(state: State, population: np.ndarray, fitness: np.ndarray) -> State:
    """The next generation's state, a new value. Built field by field: at the MDB's sizes a
    generation costs tens of microseconds, and ``copy.copy`` (2.7 us) or
    ``dataclasses.replace`` cost more than this constructor (0.5 us)."""
    s = state
    return State(population, fitness, s.generation + 1, s.mu_f, s.mu_cr, s.archive, s.trial_f, s.trial_cr,
                 s.archive_keys)


def _select(state: State, trials: np.ndarray, trial_fitness: np.ndarray) -> State:
    pop, fit, _ = kernels.select(state.population, state.fitness, trials, np.asarray(trial_fitness, np.float64))
    return _next(state, pop, fit)


class DE:
    """DE/rand/1/bin."""

    def __init__(self, config: AlgorithmConfig) -> None:
        self.config = config

    def init(self, population: np.ndarray, fitness: np.ndarray) -> State:
        return State(np.asarray(population, np.float32), np.asarray(fitness, np.float64))

    def ask(self, state: State, rng: np.random.Generator) -> tuple[np.ndarray, State]:
        c, x = self.config, state.population
        n, d = x.shape
        u = rng.random((n, d + 4), dtype=np.float32)  # one draw: crossover, j_rand, 3 donors
        return kernels.de_trials(x, u, c.f, c.cr, c.bound), state

    def tell(self, state: State, trials: np.ndarray, trial_fitness: np.ndarray) -> State:
        return _select(state, trials, trial_fitness)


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
        # One draw for the whole generation (kernels.jade_trials names the columns); the
        # last two columns are the keys tell uses to thin the archive (it takes no generator).
        u = rng.random((n, d + 10), dtype=np.float32)
        trials, f, cr, keys = kernels.jade_trials(x, state.fitness, _archive(state), u, state.mu_f,
                                                  state.mu_cr, c.p_best, c.bound)
        s = state
        return trials, State(x, s.fitness, s.generation, s.mu_f, s.mu_cr, s.archive, f, cr, keys)

    def tell(self, state: State, trials: np.ndarray, trial_fitness: np.ndarray) -> State:
        # Trial F/CR of another length (an old checkpoint's): the kernel does not adapt.
        pop, fit, archive, mu_f, mu_cr = kernels.jade_tell(
            state.population, state.fitness, trials, np.asarray(trial_fitness, np.float64),
            _archive(state), np.asarray(state.archive_keys, np.float32), np.asarray(state.trial_f, np.float64),
            np.asarray(state.trial_cr, np.float64), float(state.mu_f), float(state.mu_cr), self.config.c)
        return State(pop, fit, state.generation + 1, mu_f, mu_cr, archive, state.trial_f, state.trial_cr,
                     state.archive_keys)


def _archive(state: State) -> np.ndarray:
    """The archive as (k, D) float32 (a DE state's, or an old checkpoint's, may be empty)."""
    a = state.archive
    if a.ndim != 2 or a.shape[1] != state.population.shape[1]:
        return np.zeros((0, state.population.shape[1]), np.float32)
    return a if a.dtype == np.float32 else a.astype(np.float32)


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

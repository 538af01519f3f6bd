"""Ask/tell algorithms on standard functions against a fixed budget; state as a value."""

from __future__ import annotations

import numpy as np
import pytest

from mdb.evolution.algorithms import REGISTRY, AlgorithmConfig, dump, load, make, rng_from, rng_state


def sphere(x):
    return (x ** 2).sum(1)


def rosenbrock(x):
    return (100 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1 - x[:, :-1]) ** 2).sum(1)


def rastrigin(x):
    return 10 * x.shape[1] + (x ** 2 - 10 * np.cos(2 * np.pi * x)).sum(1)


# (function, dimension, generations, bound, what each algorithm must reach)
PROBLEMS = {
    "sphere": (sphere, 10, 300, 5.0, {"de": 1e-9, "jade": 1e-12}),
    "rosenbrock": (rosenbrock, 5, 600, 5.0, {"de": 2.0, "jade": 1e-6}),
    "rastrigin": (rastrigin, 5, 600, 5.12, {"de": 1.0, "jade": 1.0}),
}


def run(name, fn, dim, generations, bound, seed=0):
    algo = make(AlgorithmConfig(name=name, population=40, bound=bound))
    rng = np.random.default_rng(seed)
    pop = rng.uniform(-bound, bound, (40, dim)).astype(np.float32)
    state = algo.init(pop, fn(pop.astype(np.float64)))
    for _ in range(generations):
        trials, state = algo.ask(state, rng)
        state = algo.tell(state, trials, fn(trials.astype(np.float64)))
    return state


@pytest.mark.parametrize("problem", PROBLEMS)
@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_reaches_the_target_within_the_budget(name, problem):
    fn, dim, generations, bound, targets = PROBLEMS[problem]
    state = run(name, fn, dim, generations, bound)
    assert state.fitness.min() < targets[name], state.fitness.min()
    assert np.abs(state.population).max() <= bound + 1e-6
    assert state.generation == generations


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_selection_never_loses_the_best(name):
    algo = make(AlgorithmConfig(name=name, population=10))
    rng = np.random.default_rng(1)
    pop = rng.uniform(-1, 1, (10, 3)).astype(np.float32)
    state = algo.init(pop, sphere(pop))
    best = state.fitness.min()
    for _ in range(30):
        trials, state = algo.ask(state, rng)
        state = algo.tell(state, trials, sphere(trials))
        assert state.fitness.min() <= best
        best = state.fitness.min()


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_saved_state_continues_identically(name):
    algo = make(AlgorithmConfig(name=name, population=12))
    rng = np.random.default_rng(2)
    pop = rng.uniform(-1, 1, (12, 4)).astype(np.float32)
    state = algo.init(pop, sphere(pop))
    for _ in range(5):
        trials, state = algo.ask(state, rng)
        state = algo.tell(state, trials, sphere(trials))
    blob = dump(state, rng=rng_state(rng))
    restored, extra = load(blob)
    rng2 = rng_from(extra["rng"])
    for _ in range(5):
        t1, state = algo.ask(state, rng)
        state = algo.tell(state, t1, sphere(t1))
        t2, restored = algo.ask(restored, rng2)
        restored = algo.tell(restored, t2, sphere(t2))
    np.testing.assert_array_equal(state.population, restored.population)
    assert (state.mu_f, state.mu_cr, state.generation) == (restored.mu_f, restored.mu_cr, restored.generation)


def test_unknown_algorithm_is_a_config_error():
    with pytest.raises(ValueError, match="name: expected one of 'de', 'jade'"):
        AlgorithmConfig(name="pso")

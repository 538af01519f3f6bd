"""The island: persistent population, re-scoring on new data, migrants, seeds, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest

from mdb.genome import Genome, forward
from mdb.evolution.algorithms import AlgorithmConfig
from services.evolver.island import Island, IslandConfig


def stm(seed=0, n=60, shift=0.0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    y = (0.5 * x[:, :1] - 0.3 * x[:, 2:3] + shift).astype(np.float32)
    return x, y


def island(seed=0, **kw) -> Island:
    return Island(IslandConfig(seed=seed, algorithm=AlgorithmConfig(name="jade", population=20), **kw), 3)


def test_learns_and_keeps_its_population_between_versions():
    isl = island()
    isl.set_stm(1, *stm())
    for _ in range(300):
        isl.step()
    genome, fitness = isl.best()
    assert fitness < 1e-3
    population = isl.state.population.copy()
    isl.set_stm(2, *stm(seed=1))               # new data: same population, parents re-scored
    np.testing.assert_array_equal(isl.state.population, population)
    step = isl.step()
    assert step.best_fitness < 5e-3 and not step.collapsed
    x, y = stm(seed=1)
    assert isl.best()[1] == pytest.approx(float(np.mean((forward(isl.best()[0], x) - y) ** 2)), rel=1e-4)


def test_a_sharp_change_is_reported_as_a_collapse():
    isl = island()
    isl.set_stm(1, *stm())
    for _ in range(150):
        isl.step()
    isl.set_stm(2, *stm(shift=0.8))
    assert isl.step().collapsed


def test_migrants_replace_the_worst_and_foreign_architectures_are_told_apart():
    isl = island()
    isl.set_stm(1, *stm())
    perfect = Genome.from_vector([3, 8, 1], np.zeros(41))
    worst_before = isl.state.fitness.max()
    assert isl.replace_worst([perfect]) == 1
    assert isl.state.fitness.max() <= worst_before
    assert "differs" in isl.incompatibility(Genome.random([3, 4, 1], np.random.default_rng(0)))
    assert isl.incompatibility(perfect) is None


def test_seeding_injects_ltm_models_and_random_immigrants():
    isl = island(random_immigrants=3)
    isl.set_stm(1, *stm())
    seeds = [Genome.from_vector([3, 8, 1], np.full(41, 0.01 * i)) for i in range(2)]
    assert isl.seed(seeds) == 5


def test_same_seed_gives_the_same_sequence_of_bests():
    runs = []
    for _ in range(2):
        isl = island(seed=7)
        bests = []
        for version in range(3):
            isl.set_stm(version, *stm(seed=version))
            for _ in range(20):
                isl.step()
            bests.append(isl.best()[1])
        runs.append(bests)
    assert runs[0] == runs[1]


def test_checkpoint_resumes_identically():
    a = island(seed=3)
    a.set_stm(1, *stm())
    for _ in range(30):
        a.step()
    blob = a.checkpoint()
    b = island(seed=99)
    b.restore(blob)
    b.set_stm(1, *stm())
    a.set_stm(1, *stm())  # both re-score their parents on the same data
    for _ in range(20):
        a.step()
        b.step()
    np.testing.assert_array_equal(a.state.population, b.state.population)
    assert a.generation == b.generation == 50
    with pytest.raises(ValueError, match="layers"):
        Island(IslandConfig(hidden=(4,)), 3).restore(blob)

"""The local search: its loss is the evolvers' fitness, it only ever improves, and an
island that uses it fits a bent surface that evolution alone reaches much later."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mdb.config import ConfigError
from mdb.evolution.algorithms import AlgorithmConfig
from mdb.evolution.local_search import refine
from mdb.evolution.population import BatchedMLP
from mdb.genome import n_weights
from services.evolver.island import Island, IslandConfig


def v_shaped(n=20, seed=0):
    """A satisfaction-like target: falls with distance and with the bearing's magnitude."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    y = (0.6 - 0.4 * x[:, :1] - 0.8 * np.abs(x[:, 1:2])).astype(np.float32)
    return x, y


@pytest.mark.parametrize("huber_delta", [0.0, 0.05])
@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("layers", [[2, 4, 1], [3, 5, 2]])
def test_the_differentiable_loss_is_the_kernels_fitness(huber_delta, weighted, layers):
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (17, layers[0])).astype(np.float32)
    y = rng.uniform(-1, 1, (17, layers[-1])).astype(np.float32)
    net = BatchedMLP(layers)
    net.set_data(x, y, rng.uniform(0.1, 1, 17) if weighted else None, huber_delta)
    pop = rng.uniform(-1, 1, (6, n_weights(layers))).astype(np.float32)
    np.testing.assert_allclose(net.loss(torch.from_numpy(pop)).detach().numpy(), net.fitness(pop), rtol=1e-4)


def test_refining_lowers_the_fitness_and_reports_the_kernels_score():
    x, y = v_shaped()
    net = BatchedMLP([2, 4, 1])
    net.set_data(x, y, huber_delta=0.05)
    start = np.random.default_rng(2).uniform(-1, 1, n_weights([2, 4, 1])).astype(np.float32)
    before = float(net.fitness(start[None])[0])
    vector, after = refine(net, start, 30, bound=10.0)
    assert after < before / 5
    assert after == pytest.approx(float(net.fitness(vector[None])[0]))
    assert np.all(np.abs(vector) <= 10.0)


def test_refining_never_returns_something_worse():
    x, y = v_shaped()
    net = BatchedMLP([2, 4, 1])
    net.set_data(x, y)
    start = np.random.default_rng(3).uniform(-1, 1, n_weights([2, 4, 1])).astype(np.float32)
    vector, after = refine(net, start, 30, bound=1e-3)      # the clip undoes every step
    assert after <= float(net.fitness(start[None])[0])
    nan = np.full_like(start, np.nan)
    vector, after = refine(net, nan, 30, bound=10.0)          # nothing to start from
    assert np.isnan(vector).all() and after == float("inf")


def _run(refine_every: int, generations: int, seed: int = 0) -> tuple[list[float], int]:
    isl = Island(IslandConfig(hidden=(4,), algorithm=AlgorithmConfig(name="jade", population=20),
                              refine_every=refine_every, seed=seed), 2)
    isl.set_stm(1, *v_shaped(), huber_delta=0.05)
    bests, refined = [], 0
    for _ in range(generations):
        step = isl.step()
        bests.append(step.best_fitness)
        refined += step.refined
    return bests, refined


def test_an_island_that_refines_fits_much_better_in_the_same_generations():
    plain, _ = _run(0, 100)
    local, refined = _run(20, 100)
    assert refined >= 1
    assert local[-1] < plain[-1] / 3
    assert all(b <= a for a, b in zip(local, local[1:]))     # the best is never lost


def test_an_island_that_refines_is_deterministic():
    assert _run(20, 60, seed=4) == _run(20, 60, seed=4)


@pytest.mark.parametrize("field, value", [("refine_every", -1), ("refine_iterations", 0)])
def test_bad_local_search_settings_are_rejected_by_name(field, value):
    with pytest.raises((ConfigError, ValueError), match=field):
        IslandConfig(**{field: value})

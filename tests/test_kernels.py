"""The compiled generation kernels against plain numpy and torch, and the distributions
of JADE's F and CR (fixed seeds, so every assertion here is deterministic)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mdb.evolution import kernels
from mdb.evolution.algorithms import AlgorithmConfig, make
from mdb.evolution.population import BatchedMLP
from mdb.genome import n_weights


def test_rational_tanh_is_within_float32_noise_of_numpy():
    x = np.linspace(-20, 20, 400_001).astype(np.float32)
    err = np.abs(kernels.tanh32(x).astype(np.float64) - np.tanh(x.astype(np.float64)))
    assert err.max() < 5e-7


@pytest.mark.parametrize("layers, act, out, weighted, delta", [
    ([3, 8, 1], "tanh", "linear", False, 0.0), ([3, 8, 1], "tanh", "linear", True, 0.0),
    ([2, 5, 4, 2], "sigmoid", "tanh", True, 0.0), ([4, 1], "relu", "linear", False, 0.0),
    ([3, 16, 3], "relu", "sigmoid", False, 0.0), ([3, 8, 1], "tanh", "linear", False, 0.05),
    ([2, 5, 4, 2], "sigmoid", "tanh", True, 0.2),
])
def test_compiled_mse_matches_the_torch_evaluation(layers, act, out, weighted, delta):
    rng = np.random.default_rng(1)
    pop = rng.normal(0, 1, (13, n_weights(layers))).astype(np.float32)
    x = rng.uniform(-1, 1, (37, layers[0])).astype(np.float32)
    y = rng.uniform(-1, 1, (37, layers[-1])).astype(np.float32)
    w = rng.uniform(0, 1, 37) if weighted else None
    net = BatchedMLP(layers, act, out)
    net.set_data(x, y, w, huber_delta=delta)
    compiled = net.fitness(pop)
    reference = net.fitness(torch.from_numpy(pop))  # a tensor takes the torch path
    np.testing.assert_allclose(compiled, reference, rtol=2e-5)


def test_de_donors_are_distinct_and_never_the_target():
    rng = np.random.default_rng(2)
    n, d = 7, 3
    x = np.arange(n, dtype=np.float32)[:, None].repeat(d, 1)   # row i holds i
    u = rng.random((20_000, d + 4), dtype=np.float32)
    seen = set()
    # Whole blocks only: the kernel reads one row of u per row of x, unchecked (a short
    # last block made it read past the array and, once, segfault).
    for block in range(0, len(u) - n + 1, n):
        # f = 1, cr = 1: every gene is x[r0] + x[r1] - x[r2]; with rows equal to their
        # index the three donors are recovered from one trial by brute force below.
        t = kernels.de_trials(x, u[block:block + n], 1.0, 1.0, 100.0)
        for i in range(n):
            ok = [(a, b, c) for a in range(n) for b in range(n) for c in range(n)
                  if len({a, b, c, i}) == 4 and a + b - c == t[i, 0]]
            assert ok, f"row {i}: no distinct donors give {t[i, 0]}"
            seen.add(t[i, 0])
    assert len(seen) > 5


def test_jade_f_is_positive_at_most_one_and_cr_is_normal_around_mu_cr():
    rng = np.random.default_rng(3)
    n, d = 4000, 5
    x = rng.uniform(-1, 1, (n, d)).astype(np.float32)
    _, f, cr, _ = kernels.jade_trials(x, rng.random(n), np.zeros((0, d), np.float32),
                                      rng.random((n, d + 10), dtype=np.float32), 0.3, 0.6, 0.1, 5.0)
    assert (f > 0).all() and (f <= 1).all()
    # The median of Cauchy(0.3, 0.1) conditioned on F > 0: the CDF's midpoint above F = 0.
    below = 0.5 + np.arctan(-0.3 / 0.1) / np.pi
    assert np.median(f) == pytest.approx(0.3 + 0.1 * np.tan(np.pi * (below + (1 - below) / 2 - 0.5)), abs=0.01)
    assert cr.mean() == pytest.approx(0.6, abs=0.01) and cr.std() == pytest.approx(0.1, abs=0.01)


def test_jade_archive_stays_bounded_and_holds_only_replaced_parents():
    algo = make(AlgorithmConfig(name="jade", population=10))
    rng = np.random.default_rng(4)
    pop = rng.uniform(-1, 1, (10, 4)).astype(np.float32)
    state = algo.init(pop, (pop.astype(np.float64) ** 2).sum(1))
    parents = {tuple(p) for p in pop}
    for _ in range(30):
        trials, state = algo.ask(state, rng)
        parents |= {tuple(t) for t in trials}
        state = algo.tell(state, trials, (trials.astype(np.float64) ** 2).sum(1))
        assert len(state.archive) <= 10
        assert all(tuple(a) in parents for a in state.archive)
    assert len(state.archive) == 10

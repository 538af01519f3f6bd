"""The batched torch population against the core's numpy forward pass."""

from __future__ import annotations

import numpy as np
import pytest

from mdb.genome import Genome, forward, mse, n_weights
from mdb.evolution.population import BatchedMLP


@pytest.mark.parametrize("layers, act, out", [
    ([3, 8, 1], "tanh", "linear"), ([2, 5, 4, 2], "sigmoid", "tanh"), ([4, 1], "relu", "linear"),
])
def test_torch_and_numpy_forward_passes_agree(layers, act, out):
    rng = np.random.default_rng(0)
    pop = rng.normal(0, 1, (7, n_weights(layers))).astype(np.float32)
    x = rng.uniform(-1, 1, (25, layers[0])).astype(np.float32)
    net = BatchedMLP(layers, act, out)
    net.set_data(x, np.zeros((25, layers[-1]), np.float32))
    batched = net.forward(pop).numpy()
    for i in range(len(pop)):
        single = forward(Genome.from_vector(layers, pop[i], act, out), x)
        np.testing.assert_allclose(batched[i], single, rtol=1e-5, atol=1e-6)


def test_fitness_is_mse_weighted_when_asked_and_inf_when_not_finite():
    layers = [1, 1]
    net = BatchedMLP(layers, "tanh", "linear")
    x = np.array([[0.0], [1.0]], np.float32)
    y = np.array([[1.0], [3.0]], np.float32)
    pop = np.array([[2.0, 1.0],            # y = 2x + 1: perfect
                    [0.0, 0.0],            # y = 0: errors 1 and 3
                    [np.inf, 0.0]], np.float32)
    net.set_data(x, y)
    f = net.fitness(pop)
    assert f[0] == 0.0 and f[1] == pytest.approx(5.0) and f[2] == np.inf
    net.set_data(x, y, weights=np.array([3.0, 1.0]))
    assert net.fitness(pop)[1] == pytest.approx(0.75 * 1 + 0.25 * 9)


def test_shapes_are_checked():
    net = BatchedMLP([3, 2, 1])
    with pytest.raises(ValueError, match="the network takes 3 inputs"):
        net.set_data(np.zeros((4, 2), np.float32), np.zeros((4, 1), np.float32))
    net.set_data(np.zeros((4, 3), np.float32), np.zeros((4, 1), np.float32))
    with pytest.raises(ValueError, match=r"expected \(P, 11\)"):
        net.fitness(np.zeros((2, 5), np.float32))


def test_empty_stm_gives_worst_fitness():
    assert (BatchedMLP([3, 1]).fitness(np.zeros((2, 4), np.float32)) == np.inf).all()


def test_the_huber_fitness_weighs_an_outlier_by_its_error_not_its_square():
    net = BatchedMLP([1, 1], "tanh", "linear")
    x = np.array([[0.0], [0.5], [1.0]], np.float32)
    y = np.array([[0.0], [0.0], [1.0]], np.float32)      # one sample far off the line y = 0
    pop = np.array([[0.0, 0.0], [1.0, 0.0]], np.float32)  # y = 0 (errors 0, 0, 1); y = x (0, 0.5, 0)
    net.set_data(x, y)
    plain = net.fitness(pop)
    assert plain[0] == pytest.approx(1 / 3) and plain[1] == pytest.approx(0.25 / 3)
    net.set_data(x, y, huber_delta=0.1)
    robust = net.fitness(pop)
    assert robust[0] == pytest.approx(0.1 * (2 * 1 - 0.1) / 3) and robust[1] == pytest.approx(0.1 * (1 - 0.1) / 3)
    for i in range(2):      # the core's loss, which the behaviour judges models by, is the same
        g = Genome.from_vector([1, 1], pop[i], "tanh", "linear")
        assert mse(g, x, y, huber_delta=0.1) == pytest.approx(robust[i], rel=1e-6)
    with pytest.raises(ValueError, match="huber_delta: must be a finite number >= 0"):
        net.set_data(x, y, huber_delta=float("nan"))

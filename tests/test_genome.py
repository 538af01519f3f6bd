"""The genome format and its numpy forward pass."""

from __future__ import annotations

import numpy as np
import pytest

from mdb.genome import Genome, forward, n_weights, unpack


def test_weight_count():
    assert n_weights([3, 8, 1]) == 41  # the paper-sized 3-8-1 MLP: 4*8 + 9*1


def test_layout_is_matrix_then_bias_per_layer():
    layers = [2, 3, 1]
    vec = np.arange(n_weights(layers), dtype=np.float32)
    (w1, b1), (w2, b2) = unpack(layers, vec)
    assert w1.tolist() == [[0, 1, 2], [3, 4, 5]] and b1.tolist() == [6, 7, 8]
    assert w2.tolist() == [[9], [10], [11]] and b2.tolist() == [12]


def test_forward_matches_hand_computation():
    rng = np.random.default_rng(1)
    g = Genome.random([3, 5, 2], rng)
    x = rng.normal(size=(7, 3)).astype(np.float32)
    (w1, b1), (w2, b2) = unpack(g.layers, g.vector())
    expected = np.tanh(x @ w1 + b1) @ w2 + b2
    np.testing.assert_allclose(forward(g, x), expected, rtol=1e-6)
    np.testing.assert_allclose(forward(g, x[0]), expected[0], rtol=1e-6)


def test_output_activation():
    g = Genome.from_vector([1, 1], np.array([100.0, 0.0]), output_activation="sigmoid")
    assert forward(g, np.array([1.0]))[0] == pytest.approx(1.0)


@pytest.mark.parametrize("kwargs, message", [
    (dict(layers=[3], weights=b""), "at least input and output"),
    (dict(layers=[3, 0, 1], weights=b""), "layers[1]"),
    (dict(layers=[1, 1], weights=b"\x00" * 8, activation="swish"), "unknown activation 'swish'"),
    (dict(layers=[1, 1], weights=b"\x00" * 4), "expected 8"),
    (dict(layers=[1, 1], weights=np.array([np.inf, 0], "<f4").tobytes()), "NaN or infinity"),
])
def test_invalid_genomes(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        Genome(**kwargs)


def test_wrong_input_size():
    g = Genome.random([3, 1], np.random.default_rng(0))
    with pytest.raises(ValueError, match="network expects 3"):
        forward(g, np.zeros(2))

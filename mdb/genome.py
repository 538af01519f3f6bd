"""The genome format of every neural network on the bus, and its numpy forward pass.

A genome is an MLP described by its layer sizes (``layers = [n_in, h1, ..., n_out]``), the
hidden and output activations, and one flat float32 vector of weights. The weights of
layer ``l`` (``n = layers[l]`` inputs, ``m = layers[l+1]`` outputs) are stored as the
``n x m`` matrix in row-major order followed by its ``m`` biases, layer after layer, so
that ``y = act(x @ W + b)``. The evolver's batched torch engine uses the same layout; a
test checks that both forward passes agree.
"""

from __future__ import annotations

from typing import Callable, Sequence

import msgspec
import numpy as np

ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "tanh": np.tanh,
    "sigmoid": lambda x: 1.0 / (1.0 + np.exp(-x)),
    "relu": lambda x: np.maximum(x, 0.0),
    "linear": lambda x: x,
}

MAX_LAYER_WIDTH = 4096


def n_weights(layers: Sequence[int]) -> int:
    """Number of float32 weights (matrices and biases) of an MLP with these layer sizes."""
    return sum((a + 1) * b for a, b in zip(layers[:-1], layers[1:]))


def check_architecture(layers: Sequence[int], activation: str, output_activation: str) -> None:
    """Raise ``ValueError`` naming the field if the architecture is not usable."""
    if len(layers) < 2:
        raise ValueError(f"layers: need at least input and output sizes, got {list(layers)}")
    for i, size in enumerate(layers):
        if not isinstance(size, int) or not 1 <= size <= MAX_LAYER_WIDTH:
            raise ValueError(f"layers[{i}]: must be an integer in 1..{MAX_LAYER_WIDTH}, got {size!r}")
    for field, name in (("activation", activation), ("output_activation", output_activation)):
        if name not in ACTIVATIONS:
            raise ValueError(f"{field}: unknown activation {name!r}, expected one of {sorted(ACTIVATIONS)}")


class Genome(msgspec.Struct, kw_only=True, frozen=True):
    """One network: architecture plus flat little-endian float32 weights (wire form too)."""

    layers: list[int]
    weights: bytes
    activation: str = "tanh"
    output_activation: str = "linear"

    def __post_init__(self) -> None:
        check_architecture(self.layers, self.activation, self.output_activation)
        expected = n_weights(self.layers) * 4
        if len(self.weights) != expected:
            raise ValueError(
                f"weights: {len(self.weights)} bytes for layers {self.layers}, "
                f"expected {expected} ({expected // 4} float32)"
            )
        if not np.isfinite(self.vector()).all():
            raise ValueError("weights: contain NaN or infinity")

    @classmethod
    def from_vector(
        cls,
        layers: Sequence[int],
        vector: np.ndarray,
        activation: str = "tanh",
        output_activation: str = "linear",
    ) -> "Genome":
        data = np.ascontiguousarray(vector, dtype="<f4").tobytes()
        return cls(layers=list(layers), weights=data, activation=activation,
                   output_activation=output_activation)

    @classmethod
    def random(cls, layers: Sequence[int], rng: np.random.Generator, scale: float = 1.0,
               activation: str = "tanh", output_activation: str = "linear") -> "Genome":
        vec = rng.uniform(-scale, scale, n_weights(layers)).astype(np.float32)
        return cls.from_vector(layers, vec, activation, output_activation)

    def vector(self) -> np.ndarray:
        """The weights as a read-only float32 vector (no copy)."""
        return np.frombuffer(self.weights, dtype="<f4")

    @property
    def n_inputs(self) -> int:
        return self.layers[0]

    @property
    def n_outputs(self) -> int:
        return self.layers[-1]


def unpack(layers: Sequence[int], vector: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Split a flat weight vector into ``[(W, b), ...]`` views, per the layout above."""
    out, pos = [], 0
    for a, b in zip(layers[:-1], layers[1:]):
        w = vector[pos:pos + a * b].reshape(a, b)
        pos += a * b
        out.append((w, vector[pos:pos + b]))
        pos += b
    return out


def forward(genome: Genome, x: np.ndarray) -> np.ndarray:
    """Outputs of one network for inputs ``x`` of shape ``(n_in,)`` or ``(n_samples, n_in)``."""
    x = np.asarray(x, dtype=np.float32)
    single = x.ndim == 1
    h = x[None, :] if single else x
    if h.shape[-1] != genome.n_inputs:
        raise ValueError(f"inputs: {h.shape[-1]} values, network expects {genome.n_inputs}")
    params = unpack(genome.layers, genome.vector())
    hidden, output = ACTIVATIONS[genome.activation], ACTIVATIONS[genome.output_activation]
    for i, (w, b) in enumerate(params):
        h = h @ w + b
        h = output(h) if i == len(params) - 1 else hidden(h)
    return h[0] if single else h


def mse(genome: Genome, inputs: np.ndarray, targets: np.ndarray, huber_delta: float = 0.0) -> float:
    """Mean squared error of ``genome`` on a data set; ``inf`` for no data or non-finite
    outputs. With ``huber_delta`` > 0, the mean Huber loss the evolvers then minimize: the
    squared error up to ``huber_delta``, linear beyond (``delta * (2|e| - delta)``), so a
    few samples of another regime (the robot pushing the ball) weigh by their error, not
    its square."""
    if len(inputs) == 0:
        return float("inf")
    with np.errstate(all="ignore"):
        err = forward(genome, inputs) - targets
        if huber_delta > 0:
            a = np.abs(err)
            value = float(np.mean(np.where(a > huber_delta, huber_delta * (2 * a - huber_delta), err * err)))
        else:
            value = float(np.mean(err * err))
    return value if np.isfinite(value) else float("inf")


"""A whole population of MLPs evaluated at once in torch.

Every individual is one row of a ``(P, n_weights)`` float32 matrix in the genome layout of
``mdb.genome`` (per layer the ``n_in x n_out`` matrix row-major, then its biases). The
forward pass of the whole population is one batched matmul per layer: the row views are
reshaped to ``(P, n_in, n_out)`` without copying, and the STM's inputs ``(N, n_in)``
broadcast against them. Fitness is the (optionally sample-weighted) MSE; an individual
whose outputs are not finite gets ``inf``, the worst fitness, never an exception.

Buffers for the population and the STM are reused across generations: allocating the
large temporaries anew each call doubled the time per generation (measured).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from mdb.evolution import kernels
from mdb.genome import n_weights

ACTIVATIONS = ("tanh", "sigmoid", "relu", "linear")


def configure_threads(threads: int = 1) -> None:
    """One CPU thread per evolver process by default: islands scale by processes."""
    torch.set_num_threads(threads)


class BatchedMLP:
    def __init__(self, layers: Sequence[int], activation: str = "tanh", output_activation: str = "linear",
                 device: str = "cpu") -> None:
        self.layers = list(layers)
        self.n_weights = n_weights(layers)
        for name in (activation, output_activation):
            if name not in ACTIVATIONS:
                raise ValueError(f"activation: unknown {name!r}, expected one of {list(ACTIVATIONS)}")
        self.activation, self.output_activation = activation, output_activation
        self.device = torch.device(device)
        # Genome positions of each layer's W^T (row-major (out, in)) and biases.
        self._index, pos = [], 0
        for a, b in zip(self.layers[:-1], self.layers[1:]):
            w_idx = (pos + np.arange(a * b).reshape(a, b).T).reshape(-1)
            self._index.append((w_idx, np.arange(pos + a * b, pos + a * b + b), a, b))
            pos += a * b + b
        self._index_t = [(torch.as_tensor(w, device=self.device), torch.as_tensor(bi, device=self.device), a, b)
                         for w, bi, a, b in self._index]
        self._x = self._xt = self._yt = self._w = None
        self.huber_delta = 0.0
        self._codes = np.array(self.layers, np.int64), ACTIVATIONS.index(activation), ACTIVATIONS.index(output_activation)
        self._np_data: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._buffers: dict[int, list] = {}
        self._tensors: dict[int, list] = {}

    def set_data(self, inputs: np.ndarray, targets: np.ndarray, weights: np.ndarray | None = None,
                 huber_delta: float = 0.0) -> None:
        """The STM snapshot every evaluation uses until the next call; with ``huber_delta``
        > 0 the fitness is the mean Huber loss (:func:`mdb.genome.loss`), not the MSE."""
        if not (np.isfinite(huber_delta) and huber_delta >= 0):
            raise ValueError(f"huber_delta: must be a finite number >= 0, got {huber_delta}")
        self.huber_delta = float(huber_delta)
        if inputs.ndim != 2 or inputs.shape[1] != self.layers[0]:
            raise ValueError(f"inputs: shape {inputs.shape}, the network takes {self.layers[0]} inputs")
        if targets.shape != (inputs.shape[0], self.layers[-1]):
            raise ValueError(f"targets: shape {targets.shape}, expected ({inputs.shape[0]}, {self.layers[-1]})")
        # A copy: snapshots are read-only views of the message's bytes.
        self._x = torch.as_tensor(np.array(inputs, np.float32), device=self.device)
        self._xt = self._x.T.contiguous()                         # (n_in, N)
        self._yt = torch.as_tensor(np.array(targets.T, np.float32, order="C"), device=self.device).unsqueeze(0)
        if weights is None:
            self._w = None
            w = np.zeros(0, np.float32)
        else:
            w = np.asarray(weights, np.float32).reshape(-1)
            w = w / w.sum() if w.sum() > 0 else w
            self._w = torch.as_tensor(w, device=self.device)
        # The compiled CPU kernel's copies: (n_in, N), (n_out, N), (N,) or empty.
        self._np_data = (np.ascontiguousarray(inputs.T, np.float32), np.ascontiguousarray(targets.T, np.float32),
                         np.ascontiguousarray(w, np.float32))

    @property
    def n_samples(self) -> int:
        return 0 if self._x is None else int(self._x.shape[0])

    def forward(self, population: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Outputs ``(P, N, n_out)`` of every individual on the current inputs.

        Activations are laid out individual-major, ``(P, features, N)``: the first layer,
        whose input is shared by the whole population, is then one GEMM
        ``(P * h, n_in) @ (n_in, N)``, and every later layer one batched GEMM with a
        well-shaped ``(h_out, h_in) @ (h_in, N)`` per individual. (With samples first, the
        output layer's batched GEMM of 1-column matrices cost 8x more.) The genome's
        matrices are gathered into that layout with one precomputed index per layer, and
        activations run in place: at these sizes each extra tensor op costs as much as
        the arithmetic.
        """
        return self._hidden_out(population).transpose(1, 2)

    def _gather(self, population: np.ndarray | torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer (W^T as (P, out, in), bias as (P, out, 1)), gathered from the genomes."""
        if isinstance(population, torch.Tensor):
            pop = population.to(self.device, torch.float32)
            return [(pop[:, w_idx].view(pop.shape[0], b, a), pop[:, b_idx].view(pop.shape[0], b, 1))
                    for (w_idx, b_idx, a, b) in self._index_t]
        p = np.asarray(population, dtype=np.float32)
        if p.ndim != 2 or p.shape[1] != self.n_weights:
            raise ValueError(f"population: shape {p.shape}, expected (P, {self.n_weights})")
        if self.device.type != "cpu":
            out = []
            for w_idx, b_idx, a, b in self._index:
                w = torch.from_numpy(np.take(p, w_idx, axis=1).reshape(len(p), b, a))
                bias = torch.from_numpy(np.take(p, b_idx, axis=1).reshape(len(p), b, 1))
                out.append((w.to(self.device), bias.to(self.device)))
            return out
        # CPU: gather into buffers that stay allocated, each shared with a torch tensor,
        # so a generation allocates nothing for the parameters.
        buffers = self._buffers.get(len(p))
        if buffers is None:
            buffers = self._buffers[len(p)] = [
                (np.empty((len(p), b, a), np.float32), np.empty((len(p), b, 1), np.float32)) for _, _, a, b in self._index]
            self._tensors[len(p)] = [(torch.from_numpy(w), torch.from_numpy(bi)) for w, bi in buffers]
        for (w_idx, b_idx, a, b), (w, bi) in zip(self._index, buffers):
            np.take(p, w_idx, axis=1, out=w.reshape(len(p), b * a), mode="clip")
            np.take(p, b_idx, axis=1, out=bi.reshape(len(p), b), mode="clip")
        return self._tensors[len(p)]

    def _hidden_out(self, population: np.ndarray | torch.Tensor) -> torch.Tensor:
        params = self._gather(population)
        (w, bias) = params[0]
        p, b, a = w.shape
        h = torch.addmm(bias.view(p * b, 1), w.view(p * b, a), self._xt).view(p, b, -1)  # (P, b, N)
        last = len(params) - 1
        self._activate(h, last == 0)
        for i in range(1, len(params)):
            w, bias = params[i]
            h = torch.baddbmm(bias, w, h)                                    # (P, b, N)
            self._activate(h, i == last)
        return h

    def _activate(self, h: torch.Tensor, output: bool) -> None:
        name = self.output_activation if output else self.activation
        if name == "tanh":
            h.tanh_()
        elif name == "sigmoid":
            h.sigmoid_()
        elif name == "relu":
            h.relu_()

    def fitness(self, population: np.ndarray | torch.Tensor) -> np.ndarray:
        """MSE of every individual (``inf`` where an output is not finite).

        On the CPU a numpy population is scored by one compiled kernel
        (:func:`mdb.evolution.kernels.mlp_mse`); torch serves other devices."""
        if self.n_samples == 0:
            return np.full(len(population), np.inf)
        if self.device.type == "cpu" and not isinstance(population, torch.Tensor):
            p = np.asarray(population, dtype=np.float32)
            if p.ndim != 2 or p.shape[1] != self.n_weights:
                raise ValueError(f"population: shape {p.shape}, expected (P, {self.n_weights})")
            layers, hidden, output = self._codes
            return kernels.mlp_mse(np.ascontiguousarray(p), *self._np_data, layers, hidden, output,
                                   np.float32(self.huber_delta))
        with torch.no_grad():
            mse = self.loss(population)
        mse = torch.nan_to_num_(mse, nan=float("inf"), posinf=float("inf"), neginf=float("inf"))
        return mse.cpu().numpy().astype(np.float64)

    def loss(self, population: np.ndarray | torch.Tensor) -> torch.Tensor:
        """The fitness as a tensor ``(P,)``: differentiable in a torch ``population`` that
        requires grad (the local search's gradient), the same loss as the kernel's."""
        err = self._hidden_out(population) - self._yt   # (P, n_out, N)
        if self.huber_delta > 0:
            a, d = err.abs(), self.huber_delta
            err = torch.where(a > d, d * (2 * a - d), err * err)
        else:
            err = err * err
        sq = err.mean(dim=1) if err.shape[1] > 1 else err.squeeze(1)             # (P, N)
        return (sq @ self._w) if self._w is not None else sq.mean(dim=1)

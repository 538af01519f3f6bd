"""Local search for one individual: a few L-BFGS steps down the gradient of its fitness.

Evolution finds the basin; on a small network and a small STM it is slow to reach the
bottom. Measured on a satisfaction model's 18-sample STM at iteration 30 (seed 6 of the
paper experiment): the evolved best had a Huber loss of 0.0047 and was monotone in the
ball's bearing, so the robot turned away from the ball; 30 L-BFGS iterations from it
(23 ms) reached 0.0002 and the peak at the centre that the data show. A fresh JADE island
needed 300-1,000 generations for the same. The refined individual goes back into the
population (Lamarckian), so evolution goes on from it.
"""

from __future__ import annotations

import numpy as np
import torch

from mdb.evolution.population import BatchedMLP


def refine(net: BatchedMLP, vector: np.ndarray, iterations: int, bound: float) -> tuple[np.ndarray, float]:
    """``vector`` after at most ``iterations`` L-BFGS iterations on ``net``'s data and loss,
    clipped to ``[-bound, bound]``, and its fitness as the evolvers score it; the input
    itself when the search made it no better (or not finite)."""
    start = np.asarray(vector, np.float32).reshape(1, -1)
    before = float(net.fitness(start)[0])
    if iterations <= 0 or not np.isfinite(before):
        return start[0], before
    v = torch.tensor(start, requires_grad=True)
    opt = torch.optim.LBFGS([v], lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = net.loss(v).sum()
        loss.backward()
        return loss

    try:
        opt.step(closure)
    except RuntimeError:  # a non-finite step inside the line search
        return start[0], before
    out = np.clip(v.detach().numpy(), -bound, bound).astype(np.float32)
    after = float(net.fitness(out)[0])      # the kernel's score: the one selection uses
    if not after < before:
        return start[0], before
    return out[0], after

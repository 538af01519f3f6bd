"""Reference controllers on the same seeded world: the oracle (steers with the ground-truth
bearing) and a random one; iterations per catch for comparison with a learner."""

from __future__ import annotations

import numpy as np

from sim.world import World, WorldConfig


def catches(controller: str, seed: int, iterations: int, max_w: float = 0.25) -> list[int]:
    rng = np.random.default_rng(seed)
    with World(WorldConfig(seed=seed)) as w:
        w.reset(seed)
        for _ in range(iterations):
            if controller == "oracle":
                a = float(np.clip(1.0 * w.truth.ball_bearing, -max_w, max_w))
            else:
                a = float(rng.uniform(-max_w, max_w))
            w.step({"angular_speed": a})
        return [e["iteration"] for e in w.events if e["event"] == "catch"]


def iterations_per_catch(catch_iterations: list[int], start: int, end: int) -> float:
    n = sum(1 for i in catch_iterations if start <= i < end)
    return (end - start) / n if n else float("inf")

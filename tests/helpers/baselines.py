"""Reference controllers for comparisons with a learner, on the same seeded world."""

from __future__ import annotations

from sim.reference import oracle_catches, random_catches
from sim.world import WorldConfig


def catches(controller: str, seed: int, iterations: int) -> list[int]:
    """Catch iterations of ``oracle`` (steers with the true bearing) or ``random`` on a fresh
    world of ``seed`` with the default world configuration."""
    if controller == "oracle":
        return oracle_catches(WorldConfig(), seed, iterations)
    if controller == "random":
        return random_catches(WorldConfig(), seed, iterations, controller_seed=seed)
    raise ValueError(f"controller: expected oracle or random, got {controller!r}")


def iterations_per_catch(catch_iterations: list[int], start: int, end: int) -> float:
    n = sum(1 for i in catch_iterations if start <= i < end)
    return (end - start) / n if n else float("inf")

"""Reference controllers for comparisons with a learner (see services/lockstep.py)."""

from __future__ import annotations

from services.lockstep import reference_catches as catches  # noqa: F401


def iterations_per_catch(catch_iterations: list[int], start: int, end: int) -> float:
    n = sum(1 for i in catch_iterations if start <= i < end)
    return (end - start) / n if n else float("inf")

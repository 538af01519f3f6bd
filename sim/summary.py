"""What a simulated run shows was learned, for the run's summary: iterations per catch in
the first and the last third of the run, the learner's and (when measured) the oracle's on
the same seeded world. The launcher prints ``report`` and keeps ``learned`` without
knowing what a catch is."""

from __future__ import annotations

from typing import Any


def per_catch(catches: list[int], start: int, end: int) -> float | None:
    n = sum(start <= i < end for i in catches)
    return round((end - start) / n, 2) if n else None


def learned(iterations: int, catches: list[int], oracle: list[int] | None) -> dict[str, Any]:
    thirds = {"first_third": (0, iterations // 3), "last_third": (iterations - iterations // 3, iterations)}
    who = {"learner": catches, **({"oracle": oracle} if oracle is not None else {})}
    return {"iterations_per_catch": {name: {k: per_catch(c, *span) for k, span in thirds.items()}
                                     for name, c in who.items()}}


def report(summary: dict[str, Any]) -> list[str]:
    lines = [f"robot: {summary['iterations']} iterations, {summary['catches']} catches, {summary['lost']} lost, "
             f"{summary['iterations_per_s']} it/s, battery {summary['battery']}"]
    ipc = summary.get("learned", {}).get("iterations_per_catch", {})
    if ipc and summary["iterations"] >= 3:
        fmt = lambda v: "no catch" if v is None else f"{v:.1f}"  # noqa: E731
        lines.append("iterations per catch, first third -> last third: " + "; ".join(
            f"{who} {fmt(v['first_third'])} -> {fmt(v['last_third'])}" for who, v in ipc.items()))
    return lines

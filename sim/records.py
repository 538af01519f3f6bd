"""What the simulated world hands out: the robot's sensor frame of each iteration, and the
ground-truth events kept for evaluation (never seen by the robot)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

EventKind = Literal["catch", "lost", "robot_moved", "ball_placed"]


@dataclass(frozen=True)
class SensorFrame:
    """One iteration's raw sensing: what the robot protocol's ``sensors`` frame carries."""

    seq: int
    time: float
    width: int
    height: int
    image: bytes                       # row-major RGB, 8 bits per channel
    sensors: dict[str, float]

    def message(self) -> dict[str, Any]:
        """The robot protocol's ``sensors`` frame."""
        return {"type": "sensors", "seq": self.seq, "time": self.time,
                "camera": {"width": self.width, "height": self.height, "encoding": "rgb8", "data": self.image},
                "sensors": dict(self.sensors)}


@dataclass(frozen=True)
class Event:
    """Something the world did: a catch, a loss, the robot or the ball moved by the teacher."""

    kind: EventKind
    iteration: int
    time: float
    reason: str = ""                   # ball_placed: caught | lost | placement | start
    at: tuple[float, ...] = field(default_factory=tuple)   # ball_placed: (x, y); robot_moved: (x, y, heading)

    def as_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items() if v not in ("", ())}


def iterations_of(events: list[Event], kind: EventKind) -> list[int]:
    return [e.iteration for e in events if e.kind == kind]

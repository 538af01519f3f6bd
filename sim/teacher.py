"""The scripted teacher of the paper's experiment: it places the pink ball near the robot,
and places it again when the robot catches it or loses it."""

from __future__ import annotations

import math

import numpy as np

from mdb.config import Config, check_range


class TeacherConfig(Config):
    catch_distance: float = 0.3      # m, camera to ball centre
    catch_bearing_deg: float = 30.0  # the ball must be in front, not beside
    lost_after: int = 5              # iterations out of view before it counts as lost
    max_iterations: int = 60         # per placement, then the teacher places it again
    place_min: float = 0.7           # m
    place_max: float = 1.6           # m
    place_bearing_deg: float = 25.0  # within the camera's view

    def __post_init__(self) -> None:
        check_range("catch_distance", self.catch_distance, 0.05, 2.0)
        check_range("lost_after", self.lost_after, 1)
        check_range("max_iterations", self.max_iterations, 1)
        if not 0 < self.place_min <= self.place_max:
            raise ValueError(f"place_min: must be > 0 and <= place_max, got {self.place_min}")


class Teacher:
    def __init__(self, config: TeacherConfig = TeacherConfig()) -> None:
        self.config = config
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.unseen = 0
        self.age = 0

    def judge(self, distance: float, bearing: float, visible: bool) -> str | None:
        """After an iteration: 'caught', 'lost' or None."""
        cfg = self.config
        self.age += 1
        self.unseen = 0 if visible else self.unseen + 1
        if distance < cfg.catch_distance and abs(bearing) < math.radians(cfg.catch_bearing_deg):
            return "caught"
        if self.unseen >= cfg.lost_after or self.age >= cfg.max_iterations:
            return "lost"
        return None

    def place(self, x: float, y: float, yaw: float, bound: float, tries: int = 50,
              spread_deg: float | None = None,
              clear_of: tuple[float, float, float] | None = None) -> tuple[float, float] | None:
        """A spot in front of the robot (within ``place_bearing_deg``, or ``spread_deg`` of
        its heading) inside ``|x|, |y| <= bound``, or None. With ``clear_of`` (x, y, radius)
        the robot's straight way to the spot keeps that far from the circle's centre, once
        it leaves where it stands: a ball behind the dock pinned the robot against it."""
        cfg = self.config
        spread = cfg.place_bearing_deg if spread_deg is None else spread_deg
        self.unseen, self.age = 0, 0
        for _ in range(tries):
            d = self.rng.uniform(cfg.place_min, cfg.place_max)
            b = yaw + math.radians(self.rng.uniform(-spread, spread))
            bx, by = x + d * math.cos(b), y + d * math.sin(b)
            if abs(bx) > bound or abs(by) > bound:
                continue
            if clear_of is not None and _blocked(x, y, bx, by, clear_of):
                continue
            return float(bx), float(by)
        return None


def _blocked(x: float, y: float, bx: float, by: float, circle: tuple[float, float, float]) -> bool:
    """Whether the segment (x, y) -> (bx, by) comes within the circle's radius of its centre
    beyond its start (a robot already near the obstacle may still walk away from it)."""
    cx, cy, r = circle
    dx, dy = bx - x, by - y
    t = ((cx - x) * dx + (cy - y) * dy) / max(dx * dx + dy * dy, 1e-12)
    if t <= 0.0:
        return False
    t = min(t, 1.0)
    return math.hypot(x + t * dx - cx, y + t * dy - cy) < r

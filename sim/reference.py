"""Reference controllers that only a simulator can run: they steer with the ground truth.

The oracle turns toward the ball's true bearing, clipped to the actuator's range: the best
this gait can do, and the scale against which a learner's catching is measured.
"""

from __future__ import annotations

import numpy as np

from sim.records import iterations_of
from sim.world import World, WorldConfig


def oracle_action(world: World) -> float:
    """Angular speed toward the ball's true bearing, clipped to the actuator's range."""
    w = world.config.max_angular_speed
    return float(np.clip(world.truth.ball_bearing, -w, w))


def oracle_catches(config: WorldConfig, seed: int, iterations: int) -> list[int]:
    """The iterations at which the oracle catches the ball on a fresh world of ``seed``."""
    with World(config) as world:
        world.reset(seed)
        for _ in range(iterations):
            world.step({"angular_speed": oracle_action(world)})
        return iterations_of(world.events, "catch")


def random_catches(config: WorldConfig, seed: int, iterations: int, controller_seed: int = 0) -> list[int]:
    """The same for a controller that turns at uniformly random speeds."""
    rng = np.random.default_rng(controller_seed)
    w = config.max_angular_speed
    with World(config) as world:
        world.reset(seed)
        for _ in range(iterations):
            world.step({"angular_speed": float(rng.uniform(-w, w))})
        return iterations_of(world.events, "catch")

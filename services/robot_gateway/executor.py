"""The reactive executor: what the robot does this iteration, on time, whatever the
deliberative side is doing.

With a command for this iteration, it applies the command. Without one by the deadline
(or with one that names no actuator) it falls back to the configured policy: ``hold`` the last applied action, ``stop``, or
run the current ``behavior`` network (shipped by the behaviour service) on the
perception; a ``behavior`` fallback with no network yet holds.
"""

from __future__ import annotations

import numpy as np

from mdb.genome import forward
from mdb.messages import BehaviorCurrent, Command, Perception
from mdb.robot_config import nearest_zero


class ReactiveExecutor:
    def __init__(self, ranges: dict[str, tuple[float, float]], defaults: dict[str, float],
                 fallback: str, sensor_names: set[str]) -> None:
        self.ranges, self.defaults, self.fallback = ranges, dict(defaults), fallback
        self.sensor_names = sensor_names
        self.last: dict[str, float] = dict(defaults)
        self.behavior: BehaviorCurrent | None = None

    def check_command(self, command: Command) -> None:
        """Raise ``ValueError`` naming the actuator if the command cannot be applied."""
        for name, value in command.actuators.items():
            if name not in self.ranges:
                raise ValueError(f"Command: unknown actuator {name!r}, expected one of {sorted(self.ranges)}")
            low, high = self.ranges[name]
            if not low <= value <= high:
                raise ValueError(f"Command: actuators[{name!r}] = {value} outside the range [{low}, {high}]")

    def set_behavior(self, behavior: BehaviorCurrent) -> None:
        unknown_in = [n for n in behavior.inputs if n not in self.sensor_names]
        unknown_out = [n for n in behavior.outputs if n not in self.ranges]
        if unknown_in or unknown_out:
            raise ValueError(f"BehaviorCurrent: unknown inputs {unknown_in} / outputs {unknown_out}")
        self.behavior = behavior

    @property
    def driven(self) -> bool:
        """A shipped controller drives the robot: no command is waited for."""
        return self.behavior is not None and self.behavior.drives

    def decide(self, perception: Perception, command: Command | None) -> tuple[dict[str, float], str]:
        """The actuator values to apply and where they came from. A command naming no
        actuator leaves the choice to the executor (lockstep's go-ahead while a shipped
        controller drives)."""
        if command is not None and command.actuators:
            action, source = {**self.defaults, **command.actuators}, "command"
        elif self.fallback == "stop":
            action = nearest_zero(self.ranges)
            source = "stop"
        elif self.behavior is not None and (self.fallback == "behavior" or self.behavior.drives):
            action, source = self._run_behavior(perception), "behavior"
        else:
            action, source = dict(self.last), "hold"
        self.last = action
        return action, source

    def _run_behavior(self, perception: Perception) -> dict[str, float]:
        b = self.behavior
        x = np.array([perception.sensors.get(n, 0.0) for n in b.inputs], dtype=np.float32)
        y = forward(b.genome, x)
        action = dict(self.last)
        for name, value in zip(b.outputs, y.tolist()):
            low, high = self.ranges[name]
            action[name] = float(min(max(value, low), high)) if np.isfinite(value) else self.defaults[name]
        return action

"""One robot's iteration on the gateway: sensor frame -> perception -> command or fallback
-> action. Bus-agnostic: the service gives it the functions that publish."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mdb.messages import Action, Perception
from mdb.robot_config import RobotConfig
from services.robot_gateway.executor import ReactiveExecutor
from services.robot_gateway.mailbox import CommandMailbox
from services.robot_gateway.perception import Camera, TargetReading, perceive


@dataclass
class LinkStats:
    iterations: int = 0
    commanded: int = 0
    fallbacks: dict[str, int] = field(default_factory=dict)
    connected: bool = False
    last_seq: int = -1


class RobotLink:
    """Per robot, alive for the whole gateway run (executor state survives reconnects)."""

    def __init__(self, robot: str, config: RobotConfig,
                 publish_perception: Callable[[Perception], None],
                 publish_action: Callable[[Action], None],
                 trace: Callable[[str, np.ndarray, dict[str, TargetReading], Perception, Action], None] | None = None,
                 command_timeout_s: float | None = None) -> None:
        self.robot, self.config = robot, config
        self.camera = Camera(config.camera)
        self.mailbox = CommandMailbox()
        self.executor = ReactiveExecutor(config.actuator_ranges(), config.actuator_defaults(),
                                         config.gateway.fallback, set(config.perception_ranges()))
        self.timeout_s = config.gateway.command_timeout_ms / 1000 if command_timeout_s is None else command_timeout_s
        self._publish_perception, self._publish_action, self._trace = publish_perception, publish_action, trace
        self._unseen = {t.name: 0 for t in config.targets}
        self.stats = LinkStats()
        self._lock = threading.Lock()

    def attach(self) -> "RobotLink":
        self.stats.connected = True
        return self

    def detach(self) -> None:
        self.stats.connected = False

    def iteration(self, seq: int, stamp: float, image: bytes,
                  sensors: dict[str, float]) -> tuple[dict[str, float], str]:
        cam = self.config.camera
        rgb = np.frombuffer(image, dtype=np.uint8).reshape(cam.height, cam.width, 3)
        readings = perceive(rgb, self.camera, self.config.targets, sensors)
        values, visible = dict(sensors), {}
        for name, r in readings.items():
            self._unseen[name] = 0 if r.visible else self._unseen[name] + 1
            values[f"{name}_distance"] = r.distance
            values[f"{name}_angle"] = r.angle
            values[f"{name}_visible"] = 1.0 if r.visible else 0.0
            values[f"{name}_unseen"] = float(min(self._unseen[name], 1000))
            visible[name] = r.visible
        perception = Perception(seq=seq, stamp=stamp, sensors=values, visible=visible)
        self._publish_perception(perception)
        command = self.mailbox.take(seq, self.timeout_s)
        with self._lock:
            actuators, source = self.executor.decide(perception, command)
            s = self.stats
            s.iterations += 1
            s.last_seq = seq
            if source == "command":
                s.commanded += 1
            else:
                s.fallbacks[source] = s.fallbacks.get(source, 0) + 1
        action = Action(seq=seq, stamp=stamp, actuators=actuators, source=source)
        self._publish_action(action)
        if self._trace is not None:
            self._trace(self.robot, rgb, readings, perception, action)
        return actuators, source

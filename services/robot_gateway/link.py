"""One robot's iteration on the gateway: sensor frame -> perception -> command or fallback
-> action. Bus-agnostic: the service gives it the functions that publish.

An iteration has two halves: :meth:`RobotLink.sense` (the perception package, then the
perception goes out) and :meth:`RobotLink.act` (the command for that ``seq``, or the
reactive executor's fallback at the deadline, then the action goes out). The TCP server
runs both in one connection thread (:meth:`RobotLink.iteration`), and hands it a ``send``
so that a command arriving in time is answered to the robot straight from the bus
callback; the in-process lab runs them around its own bus.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mdb.messages import Action, BehaviorCurrent, Command, Perception
from mdb.robot_config import RobotConfig, previous_action
from services.robot_gateway.executor import ReactiveExecutor
from services.robot_gateway.mailbox import ANSWERED, CommandMailbox
from services.robot_gateway.perception import Camera, TargetReading, perceive

log = logging.getLogger("mdb.gateway.link")
HELD_MAX = 64   # go-aheads held for controllers that never came: the oldest are forgotten

Send = Callable[[dict[str, float], str], None]
Trace = Callable[[str, np.ndarray, dict[str, TargetReading], Perception, Action], None]


@dataclass
class LinkStats:
    iterations: int = 0
    commanded: int = 0
    fallbacks: dict[str, int] = field(default_factory=dict)
    connected: bool = False
    last_seq: int = -1


class RobotLink:
    """Per robot, alive for the whole gateway run (executor state survives reconnects).

    ``command_timeout_s``: how long :meth:`act` waits for the command before the executor
    decides (None: the robot file's ``command_timeout_ms``). With ``lockstep`` it waits
    until the command comes, telling ``on_wait(seq, waited_s)`` now and then, even when a
    shipped controller drives (the brain then sends a command naming no actuator).
    """

    def __init__(self, robot: str, config: RobotConfig,
                 publish_perception: Callable[[Perception], None],
                 publish_action: Callable[[Action], None],
                 trace: Trace | None = None,
                 command_timeout_s: float | None = None,
                 lockstep: bool = False,
                 on_wait: Callable[[int, float], None] | None = None,
                 abort: threading.Event | None = None) -> None:
        self.robot, self.config = robot, config
        self.camera = Camera(config.camera)
        self.mailbox = CommandMailbox()
        self.executor = ReactiveExecutor(config.actuator_ranges(), config.actuator_defaults(),
                                         config.gateway.fallback, set(config.perception_ranges()))
        timeout = config.gateway.command_timeout_ms / 1000 if command_timeout_s is None else command_timeout_s
        self.timeout_s: float | None = None if lockstep else timeout
        self._publish_perception, self._publish_action, self._trace = publish_perception, publish_action, trace
        self._on_wait, self._abort = on_wait, abort
        self._unseen = {t.name: 0 for t in config.targets}
        # What the robot was told to do in the iteration before: the perception reports it
        # (previous_<actuator>), since a legged body still answers its last command.
        self._applied = config.actuator_defaults()
        self._sensed: tuple[Perception, np.ndarray, dict[str, TargetReading]] | None = None
        self.stats = LinkStats()
        self._lock = threading.Lock()
        self._installed_version = 0          # of the last controller that arrived
        self._held: list[Command] = []       # go-aheads waiting for their controller

    def attach(self) -> "RobotLink":
        with self._lock:
            self.stats.connected = True
        return self

    def detach(self) -> None:
        with self._lock:
            self.stats.connected = False

    def put_command(self, command: Command) -> None:
        """A command from the bus (its callback thread): checked (``ValueError`` names what
        is wrong), then handed to the waiting iteration. A go-ahead for a controller not
        yet installed is held until it is (see :meth:`set_behavior`)."""
        self.executor.check_command(command)
        with self._lock:
            if not command.actuators and command.behavior_version > self._installed_version:
                self._held = [*self._held, command][-HELD_MAX:]
                return
        self.mailbox.put(command)

    def set_behavior(self, behavior: BehaviorCurrent) -> None:
        """Install a shipped behaviour network (from the bus thread; the executor reads it
        on the connection thread); ``ValueError`` if it does not fit the robot. Either way
        its version has arrived: go-aheads held for it go on."""
        try:
            with self._lock:
                self.executor.set_behavior(behavior)
        finally:
            with self._lock:
                self._installed_version = behavior.version
                ready = [c for c in self._held if c.behavior_version <= behavior.version]
                self._held = [c for c in self._held if c.behavior_version > behavior.version]
            for command in ready:
                self.mailbox.put(command)

    def snapshot(self) -> dict:
        """The link's statistics, consistent with each other, for status."""
        with self._lock:
            s = self.stats
            return {"iterations": s.iterations, "commanded": s.commanded, "fallbacks": dict(s.fallbacks),
                    "connected": s.connected, "last_seq": s.last_seq, "stale_commands": self.mailbox.stale}

    def sense(self, seq: int, stamp: float, image: bytes, sensors: dict[str, float]) -> Perception:
        """The perception package on one frame; the perception is published."""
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
        with self._lock:
            values.update({previous_action(a): v for a, v in self._applied.items()})
        perception = Perception(seq=seq, stamp=stamp, sensors=values, visible=visible)
        self._sensed = (perception, rgb, readings)
        self._publish_perception(perception)
        return perception

    def act(self, seq: int, send: Send | None = None) -> tuple[dict[str, float], str]:
        """The action for the sensed ``seq``: its command, or the executor's fallback.

        ``send(actuators, source)`` writes the action to the robot. With it, a command that
        comes while this waits is answered on the bus's callback thread (the mailbox's
        inline answer), and the action is sent before it is published or traced."""
        if self._sensed is None or self._sensed[0].seq != seq:
            raise RuntimeError(f"act({seq}): sense that iteration first")
        on_wait = None if self._on_wait is None else (lambda waited: self._on_wait(seq, waited))
        with self._lock:
            driven = self.executor.driven
        answered: list[tuple[dict[str, float], str]] = []

        def answer(command: Command) -> None:
            # On the bus's callback thread: decide and send, nothing that publishes (a
            # blocking put inside a Zenoh callback can stall the session); the waiting
            # thread publishes and traces once it wakes.
            answered.append(self._decide_and_send(seq, command, send))

        # Driven by a shipped controller, take a command only if one is already here; in
        # lockstep still wait for the brain's go-ahead (a command naming no actuator), so
        # the robot keeps the brain's pace.
        wait = 0.0 if driven and self.timeout_s is not None else self.timeout_s
        command = self.mailbox.take(seq, wait, abort=self._abort, on_wait=on_wait,
                                    answer=answer if send is not None else None)
        if command is not ANSWERED:
            answered.append(self._decide_and_send(seq, command, send))
        actuators, source = answered[0]
        log.debug("act %d: %s by %s", seq, actuators, source)
        self._publish(seq, actuators, source)
        return actuators, source

    def _decide_and_send(self, seq: int, command: Command | None,
                         send: Send | None) -> tuple[dict[str, float], str]:
        perception = self._sensed[0]
        with self._lock:
            actuators, source = self.executor.decide(perception, command)
            self._note_applied(actuators)
            s = self.stats
            s.iterations += 1
            s.last_seq = seq
            if source == "command":
                s.commanded += 1
            else:
                s.fallbacks[source] = s.fallbacks.get(source, 0) + 1
        if send is not None:
            send(actuators, source)   # the robot first: publishing and tracing are off its path
        return actuators, source

    def applied(self, actuators: dict[str, float]) -> None:
        """The robot was driven with ``actuators`` by something other than :meth:`act` (an
        evaluation's controller): the next perception reports them as the previous action."""
        with self._lock:
            self._note_applied(actuators)

    def _note_applied(self, actuators: dict[str, float]) -> None:
        # Under the lock; an actuator left out keeps its value.
        self._applied = {a: float(actuators.get(a, v)) for a, v in self._applied.items()}

    def _publish(self, seq: int, actuators: dict[str, float], source: str) -> None:
        perception, rgb, readings = self._sensed
        action = Action(seq=seq, stamp=perception.stamp, actuators=actuators, source=source)
        self._publish_action(action)
        if self._trace is not None:
            self._trace(self.robot, rgb, readings, perception, action)

    def iteration(self, seq: int, stamp: float, image: bytes, sensors: dict[str, float],
                  send: Send | None = None) -> tuple[dict[str, float], str]:
        self.sense(seq, stamp, image, sensors)
        return self.act(seq, send)

"""The robot gateway process: robots over TCP in, perceptions and actions on the bus out,
commands and behaviour networks from the bus in."""

from __future__ import annotations

import threading
from typing import ClassVar

import msgspec
import numpy as np
import rerun as rr

from mdb import keys
from mdb.config import Config, check_choice, check_range, resolve_path
from mdb.messages import Action, BehaviorCurrent, Command, Perception
from mdb.robot_config import FALLBACKS, RobotConfig, load_robot
from mdb.runtime import Runtime
from mdb.contract import Port
from mdb.service import ServiceSpec
from mdb.trace import Tracer
from services.robot_gateway import protocol as proto
from services.robot_gateway.link import RobotLink
from services.robot_gateway.perception import TargetReading
from services.robot_gateway.server import GatewayServer

NAME = "robot_gateway"
BLOB_COLOURS = [(255, 60, 200), (40, 120, 255), (60, 220, 60), (250, 200, 0)]


class GatewayConfig(Config):
    robot_config: str = "deploy/robots/aibo.toml"
    port: int = -1                  # -1: the robot configuration's port; 0: any free port
    bind: str = ""                  # "": the robot configuration's address
    fallback: str = ""              # "": the robot configuration's policy
    command_timeout_ms: float = -1  # < 0: the robot configuration's deadline
    trace_image_every: int = 1      # log every n-th camera image to Rerun
    trace_image_scale: int = 1      # ... keeping every n-th pixel of every n-th row

    FLAG_HELP: ClassVar[dict[str, str]] = {
        "robot_config": "the robot file (robots, camera, targets, sensors, actuators, [gateway])",
        "port": "TCP port for robots; -1: the robot file's [gateway] port (7600), 0: any free port",
        "bind": "address to listen on; '': the robot file's [gateway] bind (127.0.0.1)",
        "fallback": "hold | stop | behavior when no command comes in time; '': the robot file's",
        "command_timeout_ms": "reactive deadline; < 0: the robot file's command_timeout_ms (50)",
        "trace_image_every": "log every n-th camera image to Rerun (the recording's largest part)",
        "trace_image_scale": "log camera images at 1/n of their width and height",
    }

    def __post_init__(self) -> None:
        if self.fallback:
            check_choice("fallback", self.fallback, FALLBACKS)
        check_range("trace_image_every", self.trace_image_every, 1)
        check_range("trace_image_scale", self.trace_image_scale, 1)


def robot_config(conf: GatewayConfig) -> RobotConfig:
    robot = load_robot(resolve_path(conf.robot_config))
    g = robot.gateway
    g = msgspec.structs.replace(
        g,
        port=g.port if conf.port < 0 else conf.port,
        bind=conf.bind or g.bind,
        fallback=conf.fallback or g.fallback,
        command_timeout_ms=g.command_timeout_ms if conf.command_timeout_ms < 0 else conf.command_timeout_ms)
    return msgspec.structs.replace(robot, gateway=g)


class Gateway:
    """``serve_tcp=False`` leaves the robots' TCP server out: the in-process lab drives the
    links itself."""

    def __init__(self, rt: Runtime, conf: GatewayConfig, serve_tcp: bool = True) -> None:
        self.rt, self.conf = rt, conf
        self.robot = robot_config(conf)
        self.tracer = Tracer(rt.recording(f"{NAME}-{rt.instance}"))
        self.stopping = threading.Event()
        self.links: dict[str, RobotLink] = {}
        for entry in self.robot.robots:
            self._add_robot(entry.id)
        self.server = None
        if serve_tcp:
            self.server = GatewayServer(self.robot, self._attach, self._on_protocol_error,
                                        on_accept_error=self._on_accept_error).start()
            rt.set_status(address=f"{self.server.address[0]}:{self.server.address[1]}")
        rt.status_provider(self._status)

    def _add_robot(self, robot: str) -> None:
        rt = self.rt
        keys.check_segment(robot, "robot id")
        perception = rt.publisher(keys.perception(robot), express=True)
        action = rt.publisher(keys.action(robot), express=True)

        def publish_perception(p: Perception) -> None:
            perception.put(p)
            rt.count("perceptions")

        def publish_action(a: Action) -> None:
            action.put(a)
            rt.count(f"actions.{a.source}")

        def on_wait(seq: int, waited: float) -> None:
            rt.log.warning("lockstep: robot %s, iteration %d has waited %.0f s for the behaviour's command "
                           "(see the behaviour's status: waiting_for)", robot, seq, waited)
            rt.count("lockstep_waits")

        link = RobotLink(robot, self.robot, publish_perception, publish_action,
                         trace=self._trace if self.tracer.enabled else None,
                         lockstep=rt.context.lockstep, on_wait=on_wait, abort=self.stopping)
        self.links[robot] = link

        def on_command(cmd: Command, key: str) -> None:
            link.put_command(cmd)  # ValueError: rejected, the executor falls back

        def on_behavior(b: BehaviorCurrent, key: str) -> None:
            link.set_behavior(b)  # ValueError: rejected, the installed one stays
            rt.log.info("robot %s: behaviour v%d installed (fitness %.4g)", robot, b.version, b.fitness)

        rt.subscribe(keys.command(robot), Command, on_command, inline=True)
        # Inline like the commands: a go-ahead waits for its controller's version, which
        # another callback thread installs (nothing orders deliveries across two keys).
        rt.subscribe(keys.behavior_current(robot), BehaviorCurrent, on_behavior, inline=True)

    def _attach(self, robot: str) -> RobotLink:
        return self.links[robot].attach()

    def _on_protocol_error(self, who: str, err: proto.ProtocolError) -> None:
        self.rt.count(f"protocol.{err.code}")
        self.rt.reject(f"robot:{who}", err.message)

    def _on_accept_error(self, exc: Exception) -> None:
        self.rt.count("accept_errors")
        self.rt.set_status(last_accept_error=f"{type(exc).__name__}: {exc}")

    def _status(self) -> dict:
        """Asked for on every status query: each robot's figures are taken together under
        its link's lock, so they agree with each other and with its connection state."""
        extra = {"robots": {robot: link.snapshot() for robot, link in self.links.items()},
                 "trace_dropped": self.tracer.dropped}
        if self.server is not None:
            extra["connections"], extra["handshaking"] = self.server.open_connections
        return extra

    def _trace(self, robot: str, rgb: np.ndarray, readings: dict[str, TargetReading],
               perception: Perception, action: Action) -> None:
        every, scale = self.conf.trace_image_every, self.conf.trace_image_scale
        image = rgb[::scale, ::scale].copy() if perception.seq % every == 0 else None

        def log(rec: rr.RecordingStream) -> None:
            base = f"gateway/{robot}"
            rec.set_time("iteration", sequence=perception.seq)
            rec.set_time("sim_time", duration=perception.stamp)
            if image is not None:
                rec.log(f"{base}/camera", rr.Image(image))
                blobs = [(n, r.blob) for n, r in readings.items() if r.blob is not None]
                rec.log(f"{base}/camera/blobs", rr.Boxes2D(
                    mins=[(b.box[0] / scale, b.box[1] / scale) for _, b in blobs] or np.zeros((0, 2)),
                    sizes=[((b.box[2] - b.box[0] + 1) / scale, (b.box[3] - b.box[1] + 1) / scale)
                           for _, b in blobs] or np.zeros((0, 2)),
                    labels=[f"{n} {readings[n].distance:.2f} m {np.degrees(readings[n].angle):+.0f}°" for n, _ in blobs],
                    colors=[BLOB_COLOURS[i % len(BLOB_COLOURS)] for i in range(len(blobs))]))
            for name, value in perception.sensors.items():
                rec.log(f"{base}/perception/{name}", rr.Scalars(value))
            for name, value in action.actuators.items():
                rec.log(f"{base}/action/{name}", rr.Scalars(value))
            rec.log(f"{base}/action/source", rr.TextLog(action.source))

        self.tracer.submit(log)

    def close(self) -> None:
        self.stopping.set()
        if self.server is not None:
            self.server.close()
        self.tracer.close()


def setup(rt: Runtime, conf: GatewayConfig) -> Gateway:
    return Gateway(rt, conf)


PORTS = (
    Port("publishes", keys.perception, "Perception", note="every iteration: seq, sensors by name, visible per target"),
    Port("publishes", keys.action, "Action",
         note="the action applied for seq, with its source: command, hold, stop, behavior"),
    Port("subscribes", keys.command, "Command", note="the action chosen for seq; late or out-of-range ones are rejected"),
    Port("subscribes", keys.behavior_current, "BehaviorCurrent", note="ANN controller for the reactive executor"),
)

SPEC = ServiceSpec(name=NAME, summary="TCP server for robots: perception, reactive executor, bus I/O", ports=PORTS,
                   config=GatewayConfig, setup=setup)

"""The robot description: what a robot senses and does, and how the gateway talks to it.

One TOML file per robot model (``deploy/robots/*.toml``), read by the gateway (TCP server,
perception, ranges), and by the deliberative services (model division, normalization).
The sensor names on the bus are the raw sensors of the robot plus, for every coloured
target, the perception package's ``<target>_distance``, ``<target>_angle`` and
``<target>_visible`` (1 or 0), and ``<target>_unseen`` (iterations since last seen), and
for every actuator the gateway's ``previous_<actuator>``: the value it applied in the
iteration before (the actuator's default before the first).
"""

from __future__ import annotations

import math
from pathlib import Path

from mdb.config import Config, check_choice, check_range, load

CHANNELS = {"r": 0, "g": 1, "b": 2}


def previous_action(actuator: str) -> str:
    """The perception's name for the value ``actuator`` had in the iteration before."""
    return f"previous_{actuator}"


class Ratio(Config):
    """Pixel rule ``a > k * b`` between two channels."""

    a: str
    k: float
    b: str

    def __post_init__(self) -> None:
        check_choice("a", self.a, CHANNELS)
        check_choice("b", self.b, CHANNELS)


class TargetConfig(Config):
    name: str
    shape: str = "sphere"          # sphere | cylinder
    radius: float = 0.08           # m
    height: float = 0.0            # m, cylinders only
    channel: str = "r"
    min_value: int = 90
    ratios: list[Ratio] = []
    min_pixels: int = 4
    max_distance: float = 6.0      # m, sensor range (and normalization bound)

    def __post_init__(self) -> None:
        check_choice("shape", self.shape, ["sphere", "cylinder"])
        check_choice("channel", self.channel, CHANNELS)
        check_range("radius", self.radius, 1e-3, 10.0)
        if self.shape == "cylinder":
            check_range("height", self.height, 1e-3, 10.0)
        check_range("min_pixels", self.min_pixels, 1)


class CameraConfig(Config):
    width: int = 160
    height: int = 120
    hfov_deg: float = 60.0
    mount_height: float = 0.25     # m, lens above the floor
    pitch_deg: float = 15.0        # looking down by this much
    # Sensors that orient the camera: the head's pan joint, and the body's attitude from
    # an IMU (a trotting body rocks a few degrees, which would bias the bearing). "" = none.
    pan_sensor: str = "head_angle"
    roll_sensor: str = ""
    pitch_sensor: str = ""

    def __post_init__(self) -> None:
        check_range("width", self.width, 8, 4096)
        check_range("height", self.height, 8, 4096)
        check_range("hfov_deg", self.hfov_deg, 5.0, 170.0)


class SensorConfig(Config):
    name: str
    min: float
    max: float
    unit: str = ""
    internal: bool = False     # internal perception (battery): internal models, not world models

    def __post_init__(self) -> None:
        if not self.min < self.max:
            raise ValueError(f"min: must be below max ({self.max}), got {self.min}")


class ActuatorConfig(Config):
    name: str
    min: float
    max: float
    default: float = 0.0
    unit: str = ""

    def __post_init__(self) -> None:
        if not self.min < self.max:
            raise ValueError(f"min: must be below max ({self.max}), got {self.min}")
        check_range("default", self.default, self.min, self.max)


class RobotEntry(Config):
    id: str
    token: str = ""            # shared secret the robot must send in its hello ("" = none)


FALLBACKS = ("hold", "stop", "behavior")


class GatewaySettings(Config):
    bind: str = "127.0.0.1"
    port: int = 7600
    max_frame_bytes: int = 262_144
    heartbeat_s: float = 1.0           # a silent robot is dropped after 3 of these
    stall_timeout_s: float = 2.0       # a frame started but not finished within this
    handshake_timeout_s: float = 5.0   # a connection must say hello within this
    max_connections: int = 64          # connections held at once; more are refused with `busy`
    max_handshaking: int = 16          # of which still before their hello
    command_timeout_ms: float = 50.0   # reactive deadline: act without a command after it
    fallback: str = "hold"             # what the reactive executor does without a command

    def __post_init__(self) -> None:
        check_range("port", self.port, 0, 65535)
        check_range("max_frame_bytes", self.max_frame_bytes, 64, 64 << 20)
        check_range("heartbeat_s", self.heartbeat_s, 0.01, 3600)
        check_range("stall_timeout_s", self.stall_timeout_s, 0.01, 3600)
        check_range("handshake_timeout_s", self.handshake_timeout_s, 0.01, 3600)
        check_range("max_connections", self.max_connections, 1, 100_000)
        check_range("max_handshaking", self.max_handshaking, 1, 100_000)
        check_range("command_timeout_ms", self.command_timeout_ms, 0.0, 3_600_000)
        check_choice("fallback", self.fallback, FALLBACKS)


class RobotConfig(Config):
    robots: list[RobotEntry]
    camera: CameraConfig = CameraConfig()
    targets: list[TargetConfig] = []
    sensors: list[SensorConfig] = []
    actuators: list[ActuatorConfig] = []
    gateway: GatewaySettings = GatewaySettings()

    def __post_init__(self) -> None:
        for field, items in (("robots", [r.id for r in self.robots]), ("targets", [t.name for t in self.targets]),
                             ("sensors", [s.name for s in self.sensors]),
                             ("actuators", [a.name for a in self.actuators])):
            dupes = sorted({n for n in items if items.count(n) > 1})
            if dupes:
                raise ValueError(f"{field}: duplicate names {dupes}")
        if not self.robots:
            raise ValueError("robots: at least one robot id is needed")
        if not self.actuators:
            raise ValueError("actuators: at least one actuator is needed")
        clash = sorted(set(self._derived_ranges()) & {s.name for s in self.sensors})
        if clash:
            raise ValueError(f"sensors: {clash} are names the gateway gives its perception's own values")

    def raw_ranges(self) -> dict[str, tuple[float, float]]:
        """Ranges of the sensors a robot sends in its frames."""
        return {s.name: (s.min, s.max) for s in self.sensors}

    def perception_ranges(self) -> dict[str, tuple[float, float]]:
        """Every sensor name published in ``Perception.sensors``, with its range."""
        return {**self.raw_ranges(), **self._derived_ranges()}

    def _derived_ranges(self) -> dict[str, tuple[float, float]]:
        """The values the gateway adds to the robot's own sensors, with their ranges."""
        out: dict[str, tuple[float, float]] = {}
        for t in self.targets:
            out[f"{t.name}_distance"] = (0.0, t.max_distance)
            out[f"{t.name}_angle"] = (-math.pi, math.pi)
            out[f"{t.name}_visible"] = (0.0, 1.0)
            out[f"{t.name}_unseen"] = (0.0, 1000.0)
        for a in self.actuators:
            out[previous_action(a.name)] = (a.min, a.max)
        return out

    def internal_sensors(self) -> list[str]:
        return [s.name for s in self.sensors if s.internal]

    def actuator_ranges(self) -> dict[str, tuple[float, float]]:
        return {a.name: (a.min, a.max) for a in self.actuators}

    def actuator_defaults(self) -> dict[str, float]:
        return {a.name: a.default for a in self.actuators}


def nearest_zero(ranges: dict[str, tuple[float, float]]) -> dict[str, float]:
    """Each actuator at the value of its range nearest 0: for speeds, standing still."""
    return {name: float(min(max(0.0, low), high)) for name, (low, high) in ranges.items()}


def load_robot(path: str | Path) -> RobotConfig:
    return load(path, RobotConfig)

"""The robot protocol: length-prefixed MessagePack frames over TCP (see the README).

A frame is a 4-byte big-endian unsigned length ``N`` followed by ``N`` bytes holding one
MessagePack map with a string ``type``. This module is pure (no sockets): the decoder is
fed bytes as they arrive and returns whole frames, and raises :class:`ProtocolError`
with a code that goes into the error frame the gateway sends before closing.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import msgpack

PROTOCOL_VERSION = 1
HEADER = struct.Struct(">I")
DEFAULT_MAX_FRAME = 1 << 20

# Error codes of the error frame.
BAD_FRAME = "bad_frame"
FRAME_TOO_LARGE = "frame_too_large"
BAD_VERSION = "bad_version"
UNKNOWN_ROBOT = "unknown_robot"
DUPLICATE_ROBOT = "duplicate_robot"
BAD_TOKEN = "bad_token"
HANDSHAKE_REQUIRED = "handshake_required"
BAD_MESSAGE = "bad_message"
OUT_OF_RANGE = "out_of_range"
TIMEOUT = "timeout"
BUSY = "busy"            # refused: the gateway holds as many connections as it is configured for

ROBOT_TYPES = ("hello", "sensors", "heartbeat", "bye")


class ProtocolError(Exception):
    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def encode_frame(message: dict[str, Any]) -> bytes:
    body = msgpack.packb(message, use_bin_type=True)
    return HEADER.pack(len(body)) + body


class FrameDecoder:
    """Incremental decoder: ``feed(data)`` returns the whole frames completed by ``data``."""

    def __init__(self, max_frame: int = DEFAULT_MAX_FRAME) -> None:
        self.max_frame = max_frame
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes of an incomplete frame waiting for the rest (a stall shows here)."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[dict[str, Any]]:
        self._buf += data
        frames = []
        while len(self._buf) >= HEADER.size:
            (length,) = HEADER.unpack_from(self._buf)
            if length > self.max_frame:
                raise ProtocolError(FRAME_TOO_LARGE,
                                    f"frame of {length} bytes exceeds the limit of {self.max_frame}")
            if length == 0:
                raise ProtocolError(BAD_FRAME, "empty frame")
            if len(self._buf) < HEADER.size + length:
                break
            body = bytes(self._buf[HEADER.size:HEADER.size + length])
            del self._buf[:HEADER.size + length]
            frames.append(parse_body(body))
        return frames


def parse_body(body: bytes) -> dict[str, Any]:
    try:
        message = msgpack.unpackb(body, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for bad input
        raise ProtocolError(BAD_FRAME, f"not MessagePack ({type(exc).__name__}: {exc})") from None
    if not isinstance(message, dict):
        raise ProtocolError(BAD_FRAME, f"a frame must hold a map, got {type(message).__name__}")
    kind = message.get("type")
    if kind not in ROBOT_TYPES:
        raise ProtocolError(BAD_MESSAGE, f"unknown frame type {kind!r}, expected one of {list(ROBOT_TYPES)}")
    return message


def _number(message: dict, field: str) -> float:
    value = message.get(field)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(BAD_MESSAGE, f"{message['type']}.{field}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ProtocolError(BAD_MESSAGE, f"{message['type']}.{field}: must be finite, got {value}")
    return float(value)


def check_hello(message: dict) -> tuple[str, int, str]:
    """(robot id, protocol version, token) of a hello frame."""
    if message.get("type") != "hello":
        raise ProtocolError(HANDSHAKE_REQUIRED, f"the first frame must be hello, got {message.get('type')!r}")
    robot = message.get("robot")
    if not isinstance(robot, str) or not robot:
        raise ProtocolError(BAD_MESSAGE, f"hello.robot: expected a robot id string, got {robot!r}")
    version = message.get("protocol")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(BAD_VERSION, f"protocol version {version!r} not supported, this gateway speaks {PROTOCOL_VERSION}")
    token = message.get("token", "")
    if not isinstance(token, str):
        raise ProtocolError(BAD_MESSAGE, "hello.token: expected a string")
    return robot, version, token


def check_sensors(message: dict, width: int, height: int,
                  ranges: dict[str, tuple[float, float]]) -> tuple[int, float, bytes, dict[str, float]]:
    """(seq, time, rgb bytes, sensor values) of a sensors frame, checked against the config."""
    seq = message.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise ProtocolError(BAD_MESSAGE, f"sensors.seq: expected an integer >= 0, got {seq!r}")
    stamp = _number(message, "time")
    camera = message.get("camera")
    if not isinstance(camera, dict):
        raise ProtocolError(BAD_MESSAGE, "sensors.camera: expected a map with width, height, encoding, data")
    if camera.get("encoding") != "rgb8":
        raise ProtocolError(BAD_MESSAGE, f"sensors.camera.encoding: expected 'rgb8', got {camera.get('encoding')!r}")
    if (camera.get("width"), camera.get("height")) != (width, height):
        raise ProtocolError(BAD_MESSAGE, f"sensors.camera: {camera.get('width')}x{camera.get('height')} image, "
                                         f"the robot configuration says {width}x{height}")
    data = camera.get("data")
    if not isinstance(data, bytes) or len(data) != width * height * 3:
        size = len(data) if isinstance(data, (bytes, str)) else type(data).__name__
        raise ProtocolError(BAD_MESSAGE, f"sensors.camera.data: expected {width * height * 3} bytes, got {size}")
    raw = message.get("sensors")
    if not isinstance(raw, dict):
        raise ProtocolError(BAD_MESSAGE, "sensors.sensors: expected a map of sensor name -> number")
    values: dict[str, float] = {}
    for name, (low, high) in ranges.items():
        if name not in raw:
            raise ProtocolError(BAD_MESSAGE, f"sensors.sensors: missing sensor {name!r}")
        v = raw[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ProtocolError(BAD_MESSAGE, f"sensors.sensors.{name}: expected a finite number, got {v!r}")
        if not low <= v <= high:
            raise ProtocolError(OUT_OF_RANGE, f"sensors.sensors.{name}: {v} outside the configured range [{low}, {high}]")
        values[name] = float(v)
    # Keys may be text, bytes or numbers in one map: sort by repr so the message never fails.
    unknown = sorted((k for k in raw if k not in ranges), key=repr)
    if unknown:
        raise ProtocolError(BAD_MESSAGE, f"sensors.sensors: unknown sensors {unknown}")
    return seq, stamp, data, values

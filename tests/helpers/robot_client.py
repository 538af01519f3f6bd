"""A raw robot-protocol client for gateway tests (the frames a robot would send)."""

from __future__ import annotations

import socket
import struct

import msgpack

from services.robot_gateway.protocol import encode_frame


class RawRobot:
    def __init__(self, port: int, timeout: float = 10.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)

    def send(self, message: dict) -> None:
        self.sock.sendall(encode_frame(message))

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def receive(self) -> dict | None:
        """The next frame, or None when the gateway closed the connection."""
        header = self._exactly(4)
        if header is None:
            return None
        body = self._exactly(struct.unpack(">I", header)[0])
        return None if body is None else msgpack.unpackb(body, raw=False)

    def _exactly(self, n: int) -> bytes | None:
        data = b""
        while len(data) < n:
            try:
                chunk = self.sock.recv(n - len(data))
            except ConnectionResetError:
                return None
            if not chunk:
                return None
            data += chunk
        return data

    def closed(self) -> bool:
        """True once the gateway has closed its side."""
        try:
            return self.sock.recv(1) == b""
        except ConnectionResetError:
            return True

    def hello(self, robot: str = "aibo", token: str = "", protocol: int = 1) -> dict | None:
        self.send({"type": "hello", "robot": robot, "protocol": protocol, "token": token})
        return self.receive()

    def close(self) -> None:
        self.sock.close()


def sensors_frame(seq: int, width: int, height: int, **sensors: float) -> dict:
    values = {"head_angle": 0.0, "battery": 0.5, "bump": 0.0}
    values.update(sensors)
    return {"type": "sensors", "seq": seq, "time": seq * 0.8,
            "camera": {"width": width, "height": height, "encoding": "rgb8", "data": bytes(width * height * 3)},
            "sensors": values}

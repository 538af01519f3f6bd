"""The robots' TCP server on real sockets, without the bus: what a hostile or broken peer
can hold is bounded, and the accept loop outlives the operating system's errors."""

from __future__ import annotations

import errno
import socket
import struct
import threading

import msgspec
import pytest

from mdb.config import resolve_path
from mdb.robot_config import load_robot
from services.robot_gateway import protocol as proto
from services.robot_gateway import server as srv
from tests.helpers.robot_client import RawRobot


class _Link:
    def iteration(self, seq, stamp, image, sensors, send=None):
        return {"angular_speed": 0.0, "linear_speed": 0.1}, "command"

    def detach(self) -> None:
        pass


@pytest.fixture
def serve():
    started: list[srv.GatewayServer] = []

    def make(**settings) -> tuple[srv.GatewayServer, list[tuple[str, proto.ProtocolError]], list[Exception]]:
        robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
        robot = msgspec.structs.replace(robot, gateway=msgspec.structs.replace(robot.gateway, **settings))
        errors: list[tuple[str, proto.ProtocolError]] = []
        accept_errors: list[Exception] = []
        s = srv.GatewayServer(robot, lambda r: _Link(), lambda who, e: errors.append((who, e)), port=0,
                              on_accept_error=accept_errors.append).start()
        started.append(s)
        return s, errors, accept_errors

    yield make
    for s in started:
        s.close()


def test_a_frame_trickled_a_byte_at_a_time_times_out_from_its_first_byte(serve):
    server, errors, _ = serve(stall_timeout_s=0.5, heartbeat_s=30.0)
    robot = RawRobot(server.address[1])
    assert robot.hello()["type"] == "welcome"
    robot.send_raw(struct.pack(">I", 200))
    closed = threading.Event()

    def trickle():   # one byte every 0.1 s: each resets the silence timer, none completes the frame
        while not closed.wait(0.1):
            try:
                robot.send_raw(b"\x00")
            except OSError:
                return

    threading.Thread(target=trickle, daemon=True).start()
    try:
        reply = robot.receive()
    finally:
        closed.set()
    assert reply["type"] == "error" and reply["code"] == proto.TIMEOUT and "stall_timeout_s" in reply["message"]
    assert robot.receive() is None


def test_a_connection_that_never_says_hello_is_closed_after_the_handshake_timeout(serve):
    server, errors, _ = serve(handshake_timeout_s=0.3, heartbeat_s=30.0)
    robot = RawRobot(server.address[1])
    reply = robot.receive()
    assert reply["code"] == proto.TIMEOUT and "no hello" in reply["message"]
    assert robot.receive() is None and server.open_connections == (0, 0) or _settled(server)


def _settled(server: srv.GatewayServer) -> bool:
    # The count drops when the serving thread has finished; the peer may see the close first.
    # (Joining the server's thread list raced with the accept thread adding to it: CI once
    # found the count at 1 after the join.) The bound only ends a broken test.
    return server.wait_open_connections(0, 0, timeout_s=60)


def test_connections_beyond_the_caps_are_refused_with_busy(serve):
    server, errors, _ = serve(max_connections=2, max_handshaking=1, heartbeat_s=30.0, handshake_timeout_s=30.0)
    port = server.address[1]
    silent = RawRobot(port)                       # holds the one pre-hello slot
    second = RawRobot(port)
    reply = second.receive()
    assert reply["code"] == proto.BUSY and "max_handshaking = 1" in reply["message"]
    assert silent.hello()["type"] == "welcome"    # welcomed: the pre-hello slot is free again
    other = RawRobot(port)                        # the second of two connections
    third = RawRobot(port)
    assert third.receive()["code"] == proto.BUSY
    other.close()
    silent.close()
    assert _settled(server)
    again = RawRobot(port)                        # freed slots serve new robots
    assert again.hello()["type"] == "welcome"
    assert sum(e.code == proto.BUSY for _, e in errors) == 2


class _FlakyListener:
    """The real listening socket, whose accept first fails as a process out of descriptors does."""

    def __init__(self, sock: socket.socket, failures: int) -> None:
        self.sock, self.failures = sock, failures
        self.exhausted = threading.Event()

    def accept(self):
        if self.failures:
            self.failures -= 1
            raise OSError(errno.EMFILE, "Too many open files")
        self.exhausted.set()
        return self.sock.accept()

    def close(self) -> None:
        self.sock.close()


def test_the_accept_loop_survives_os_errors_and_still_welcomes_robots(serve):
    server, _, accept_errors = serve()
    server._sock = flaky = _FlakyListener(server._sock, failures=3)
    assert flaky.exhausted.wait(60)
    robot = RawRobot(server.address[1])
    assert robot.hello()["type"] == "welcome"
    assert [e.errno for e in accept_errors] == [errno.EMFILE] * 3


def test_a_thread_that_cannot_start_refuses_that_robot_and_serves_the_next(serve, monkeypatch):
    server, _, accept_errors = serve()
    real = threading.Thread
    calls = {"n": 0}

    class OnceFailing(real):
        def start(self):
            calls["n"] += 1
            if calls["n"] == 1:
                raise RuntimeError("can't start new thread")
            super().start()

    monkeypatch.setattr(srv.threading, "Thread", OnceFailing)
    first = RawRobot(server.address[1])
    assert first.receive()["code"] == proto.BUSY
    second = RawRobot(server.address[1])
    assert second.hello()["type"] == "welcome"
    assert isinstance(accept_errors[0], RuntimeError) and server.open_connections[0] == 1


class _CountingLink(_Link):
    def __init__(self) -> None:
        self.seqs: list[int] = []

    def iteration(self, seq, stamp, image, sensors, send=None):
        self.seqs.append(seq)
        return {"angular_speed": 0.01 * seq, "linear_speed": 0.1}, "command"


def _frame(seq: int) -> dict:
    from tests.helpers.robot_client import sensors_frame

    return sensors_frame(seq, 160, 120, body_roll=0.0, body_pitch=0.0)


def test_seq_increases_per_robot_across_reconnects_and_a_resent_frame_gets_the_same_answer():
    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    link = _CountingLink()
    errors: list = []
    server = srv.GatewayServer(robot, lambda r: link, lambda who, e: errors.append(e), port=0).start()
    try:
        port = server.address[1]
        first = RawRobot(port)
        assert first.hello()["next_seq"] == 0
        for seq in (1, 2, 3):
            first.send(_frame(seq))
            assert first.receive()["seq"] == seq
        first.close()                              # the connection breaks while it waits on 3
        assert _settled(server)
        again = RawRobot(port)
        assert again.hello()["next_seq"] == 4     # where a robot that lost count goes on
        again.send(_frame(3))                      # resends the frame it was waiting on
        reply = again.receive()
        assert reply["seq"] == 3 and reply["actuators"]["angular_speed"] == pytest.approx(0.03)
        again.send(_frame(4))
        assert again.receive()["seq"] == 4
        assert link.seqs == [1, 2, 3, 4]           # the resent frame was not sensed twice
        again.close()
        assert _settled(server)
        restarted = RawRobot(port)                 # a robot that starts over at 1 is refused
        assert restarted.hello()["type"] == "welcome"
        restarted.send(_frame(1))
        reply = restarted.receive()
        assert reply["code"] == proto.BAD_MESSAGE and "1 after 4 (its previous session's last)" in reply["message"]
    finally:
        server.close()


def _packed(obj) -> bytes:
    import msgpack

    body = msgpack.packb(obj)
    return struct.pack(">I", len(body)) + body


def _nan_sensors() -> dict:
    return _frame(0) | {"sensors": {**_frame(0)["sensors"], "body_roll": float("nan")}}


HELLO = {"type": "hello", "robot": "aibo", "protocol": 1, "token": ""}


# The table of docs/robot-protocol.md: each violation and the error code it gets.
@pytest.mark.parametrize("after_hello, data, code", [
    (True, lambda: _packed(_nan_sensors()), proto.BAD_MESSAGE),                 # a NaN sensor
    (True, lambda: _packed({"seq": 1}), proto.BAD_MESSAGE),                     # a frame without type
    (True, lambda: _packed({"type": "dance"}), proto.BAD_MESSAGE),              # an unknown type
    (True, lambda: struct.pack(">I", 0), proto.BAD_FRAME),                      # an empty frame
    (False, lambda: _packed({"type": "heartbeat", "time": 0.0}), proto.HANDSHAKE_REQUIRED),
    (False, lambda: _packed(_frame(0)), proto.HANDSHAKE_REQUIRED),             # sensors before hello
    (True, lambda: _packed(HELLO), proto.BAD_MESSAGE),                          # a second hello
    (False, lambda: b"GET / HTTP/1.1\r\n\r\n", proto.FRAME_TOO_LARGE),         # unframed bytes
    (False, lambda: _packed({**HELLO, "protocol": 9}), proto.BAD_VERSION),
    (False, lambda: struct.pack(">I", 3) + b"\xc1\xc1\xc1", proto.BAD_FRAME),   # not MessagePack
    (False, lambda: _packed([1, 2]), proto.BAD_FRAME),                          # not a map
    (False, lambda: _packed({**HELLO, "robot": "rex"}), proto.UNKNOWN_ROBOT),
], ids=["nan-sensor", "no-type", "unknown-type", "empty-frame", "heartbeat-before-hello", "sensors-before-hello",
        "second-hello", "unframed-bytes", "bad-version", "not-msgpack", "not-a-map", "unknown-robot"])
def test_each_violation_gets_its_documented_code(serve, after_hello, data, code):
    server, errors, _ = serve()
    robot = RawRobot(server.address[1])
    if after_hello:
        assert robot.hello()["type"] == "welcome"
    robot.send_raw(data())
    reply = robot.receive()
    assert reply["type"] == "error" and reply["code"] == code, reply
    assert robot.receive() is None                      # then the connection is closed
    assert [e.code for _, e in errors] == [code]        # and counted


def test_a_hello_without_token_is_welcomed_when_the_robot_has_none_and_bye_ends_the_session(serve):
    server, errors, _ = serve()
    robot = RawRobot(server.address[1])
    robot.send({"type": "hello", "robot": "aibo", "protocol": 1})
    welcome = robot.receive()
    assert welcome["type"] == "welcome" and welcome["sensors"] == sorted(welcome["sensors"])
    robot.send({"type": "heartbeat", "time": 1.0})
    assert robot.receive()["type"] == "heartbeat"
    robot.send({"type": "bye"})
    assert robot.receive() is None and errors == []


class _SlowLink(_Link):
    """A brain that takes longer than the robot's silence bound to answer (a lockstep
    iteration on a busy machine)."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s

    def iteration(self, seq, stamp, image, sensors, send=None):
        threading.Event().wait(self.delay_s)
        return super().iteration(seq, stamp, image, sensors, send)


def test_a_robot_waiting_for_a_slow_action_is_not_dropped_as_silent():
    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    robot = msgspec.structs.replace(robot, gateway=msgspec.structs.replace(robot.gateway, heartbeat_s=0.5))
    errors: list = []
    server = srv.GatewayServer(robot, lambda r: _SlowLink(2.0), lambda who, e: errors.append(e), port=0).start()
    try:
        client = RawRobot(server.address[1])
        assert client.hello()["type"] == "welcome"
        for seq in (0, 1):   # each answer takes 4 heartbeats, more than the silence bound of 3
            client.send(_frame(seq))
            assert client.receive()["seq"] == seq
            threading.Event().wait(0.2)   # the robot steps its world: a few of the server's polls
        assert errors == []
        # Silence after an answer is still the robot's: it is dropped 3 heartbeats after it.
        reply = client.receive()
        assert reply["type"] == "error" and reply["code"] == proto.TIMEOUT and "silent" in reply["message"]
    finally:
        server.close()

"""The robot gateway as a real process on a real router: robots over TCP, bad input,
commands and behaviours from the bus."""

from __future__ import annotations

import struct
import time

import msgpack
import numpy as np
import pytest

from mdb import keys
from mdb.genome import Genome
from mdb.messages import Action, BehaviorCurrent, Command, Perception, decode, encode
from tests.helpers.bus import (AliveWatch, Inbox, free_port, publisher, query_status, spawn, terminate,
                               wait_status)
from tests.helpers.robot_client import RawRobot, sensors_frame

pytestmark = pytest.mark.integration

W, H = 16, 12

ROBOT_TOML = f"""
[[robots]]
id = "aibo"
[[robots]]
id = "spot"
token = "s3cret"

[gateway]
max_frame_bytes = 4096
heartbeat_s = 2.0
stall_timeout_s = 0.3
command_timeout_ms = 20

[camera]
width = {W}
height = {H}

[[targets]]
name = "ball"
channel = "r"
min_value = 90
ratios = [{{ a = "r", k = 1.5, b = "g" }}]

[[sensors]]
name = "head_angle"
min = -1.6
max = 1.6
[[sensors]]
name = "battery"
min = 0.0
max = 1.0
internal = true
[[sensors]]
name = "bump"
min = 0.0
max = 1.0

[[actuators]]
name = "angular_speed"
min = -0.25
max = 0.25
[[actuators]]
name = "linear_speed"
min = 0.0
max = 0.15
default = 0.1
"""




def start_gateway(router, tmp_path, *extra):
    path = tmp_path / "robot.toml"
    path.write_text(ROBOT_TOML)
    port = free_port()
    proc = spawn(["run", "robot_gateway", "--robot-config", str(path), "--port", str(port), *extra], router)
    return proc, port


@pytest.fixture
def gateway(router, session, tmp_path):
    watch = AliveWatch(session, keys.alive("aibo"))
    proc, port = start_gateway(router, tmp_path)
    try:
        watch.wait_join("robot_gateway")
        yield proc, port
    finally:
        terminate(proc)
        watch.close()


def test_iteration_without_command_acts_on_time_with_the_fallback(session, gateway):
    _, port = gateway
    perceptions = Inbox(session, keys.perception("aibo"), Perception)
    actions = Inbox(session, keys.action("aibo"), Action)
    robot = RawRobot(port)
    welcome = robot.hello()
    assert welcome["type"] == "welcome" and welcome["robot"] == "aibo"
    t0 = time.monotonic()
    robot.send(sensors_frame(0, W, H))
    reply = robot.receive()
    elapsed = time.monotonic() - t0
    assert reply == {"type": "action", "seq": 0, "source": "hold",
                     "actuators": {"angular_speed": 0.0, "linear_speed": 0.1}}
    # It waited for the 20 ms deadline, then acted without a command: the upper bound only
    # tells "acted on time" from "waited for a command that never comes" on a loaded machine.
    assert 0.015 < elapsed < 5.0
    # The test's subscriptions may reach the gateway after its first publications (a loaded
    # machine): more frames, each an exchange, until both inboxes have one.
    seq = 0
    while not (perceptions.wait_len(1, timeout=0.5) and actions.wait_len(1, timeout=0.5)):
        seq += 1
        assert seq < 40, "no perception or action reached the test's subscribers"
        robot.send(sensors_frame(seq, W, H))
        assert robot.receive()["seq"] == seq
    p = perceptions.items[0]
    assert p.visible == {"ball": False}
    assert set(p.sensors) == {"head_angle", "battery", "bump", "ball_distance", "ball_angle",
                              "ball_visible", "ball_unseen", "previous_angular_speed", "previous_linear_speed"}
    # Before the first action the previous one is the actuators' defaults.
    assert (p.sensors["previous_angular_speed"], p.sensors["previous_linear_speed"]) == (0.0, 0.1)
    assert actions.items[0].source == "hold"
    robot.close()


def test_commands_from_the_bus_are_applied(router, session, tmp_path):
    # A deadline far above any scheduling delay: what is tested is that commands are applied,
    # not how fast a busy machine runs the test's callback (that is bench/loop_latency.py's).
    watch = AliveWatch(session, keys.alive("aibo"))
    gw_proc, port = start_gateway(router, tmp_path, "--command-timeout-ms", "3000")
    try:
        watch.wait_join("robot_gateway")
        # Commands may only flow once the gateway's command subscriber sees our publisher.
        pub = publisher(session, keys.command("aibo"))

        def on_perception(sample) -> None:  # a steering controller on the bus
            p = decode(Perception, sample.payload.to_bytes())
            pub.put(encode(Command(seq=p.seq, actuators={"angular_speed": 0.01 * p.seq})))

        sub = session.declare_subscriber(keys.perception("aibo"), on_perception)
        robot = RawRobot(port)
        robot.hello()
        # Our perception subscription may reach the gateway after its first publications:
        # frames, each an exchange, until the first command is applied; from then on, all are.
        seq, reply = 0, {"source": None}
        while reply["source"] != "command":
            assert seq < 40, "no command from the bus was ever applied"
            robot.send(sensors_frame(seq, W, H))
            reply = robot.receive()
            seq += 1
        for seq in range(seq, seq + 20):
            robot.send(sensors_frame(seq, W, H))
            reply = robot.receive()
            assert reply["source"] == "command", (seq, reply)
            assert reply["actuators"]["angular_speed"] == pytest.approx(0.01 * seq)
        robot.close()
        sub.undeclare()
        assert gw_proc.poll() is None
    finally:
        terminate(gw_proc)
        watch.close()


def _error_of(robot: RawRobot) -> dict | None:
    frame = robot.receive()
    while frame is not None and frame.get("type") != "error":
        frame = robot.receive()
    return frame


@pytest.mark.parametrize("case, code", [
    ("garbage", "bad_frame"),
    ("oversized", "frame_too_large"),
    ("wrong_version", "bad_version"),
    ("unknown_robot", "unknown_robot"),
    ("wrong_token", "bad_token"),
    ("no_hello", "handshake_required"),
    ("stall", "timeout"),
    ("out_of_range", "out_of_range"),
    ("wrong_image_size", "bad_message"),
    ("seq_not_increasing", "bad_message"),
])
def test_bad_input_gets_an_error_frame_and_is_counted_and_others_still_served(session, gateway, case, code):
    _, port = gateway
    robot = RawRobot(port)
    if case == "garbage":
        robot.send_raw(struct.pack(">I", 5) + b"\xc1\xc1\xc1\xc1\xc1")
    elif case == "oversized":
        robot.send_raw(struct.pack(">I", 10_000))
    elif case == "wrong_version":
        robot.send({"type": "hello", "robot": "aibo", "protocol": 99})
    elif case == "unknown_robot":
        robot.send({"type": "hello", "robot": "r2d2", "protocol": 1})
    elif case == "wrong_token":
        robot.send({"type": "hello", "robot": "spot", "protocol": 1, "token": "guess"})
    elif case == "no_hello":
        robot.send(sensors_frame(0, W, H))
    elif case == "stall":
        robot.hello()
        robot.send_raw(struct.pack(">I", 200) + b"\x81")  # a frame started, never finished
    elif case == "out_of_range":
        robot.hello()
        robot.send(sensors_frame(0, W, H, battery=1.7))
    elif case == "wrong_image_size":
        robot.hello()
        robot.send(sensors_frame(0, W + 1, H))
    elif case == "seq_not_increasing":
        robot.hello()
        robot.send(sensors_frame(3, W, H))
        assert robot.receive()["type"] == "action"
        robot.send(sensors_frame(3, W, H))
    error = _error_of(robot)
    assert error is not None and error["code"] == code, error
    assert robot.closed()
    robot.close()
    st = wait_status(session, "aibo", "robot_gateway", lambda s: s.counters.get(f"protocol.{code}", 0) >= 1)
    assert st.counters["rejected"] >= 1
    # The server goes on serving robots.
    other = RawRobot(port)
    assert other.hello(robot="spot", token="s3cret")["type"] == "welcome"
    other.send(sensors_frame(0, W, H))
    assert other.receive()["type"] == "action"
    other.close()


def test_truncated_frame_then_close_is_counted(session, gateway):
    _, port = gateway
    robot = RawRobot(port)
    robot.hello()
    robot.send_raw(encode_truncated())
    robot.close()
    wait_status(session, "aibo", "robot_gateway", lambda s: s.counters.get("protocol.bad_frame", 0) >= 1)


def encode_truncated() -> bytes:
    body = msgpack.packb(sensors_frame(0, W, H))
    return struct.pack(">I", len(body)) + body[: len(body) // 2]


def test_duplicate_robot_id_is_refused_while_the_first_stays(session, gateway):
    _, port = gateway
    first = RawRobot(port)
    assert first.hello()["type"] == "welcome"
    second = RawRobot(port)
    second.send({"type": "hello", "robot": "aibo", "protocol": 1})
    assert _error_of(second)["code"] == "duplicate_robot"
    first.send(sensors_frame(0, W, H))
    assert first.receive()["type"] == "action"
    first.close()
    second.close()


def test_bad_commands_are_rejected_and_the_executor_falls_back(session, gateway):
    _, port = gateway
    pub = publisher(session, keys.command("aibo"))

    def on_perception(sample) -> None:
        p = decode(Perception, sample.payload.to_bytes())
        pub.put(encode(Command(seq=p.seq, actuators={"angular_speed": 3.0})))  # out of range
        pub.put(b"\x00garbage")

    sub = session.declare_subscriber(keys.perception("aibo"), on_perception)
    robot = RawRobot(port)
    robot.hello()
    # Our perception subscription may reach the gateway after its first publications (CI
    # lost the only frame so): frames, each an exchange, until both bad commands are counted.
    st = None
    for seq in range(40):
        robot.send(sensors_frame(seq, W, H))
        assert robot.receive()["source"] == "hold"
        st = next((s for s in query_status(session, "aibo", "robot_gateway")
                   if s.rejected.get(keys.command("aibo"), 0) >= 2), None)
        if st is not None:
            break
    assert st is not None, "the gateway never counted the bad commands"
    assert "outside the range" in st.last_error or "Command" in st.last_error
    robot.close()
    sub.undeclare()


def test_behaviour_network_drives_the_reactive_executor(router, session, tmp_path):
    watch = AliveWatch(session, keys.alive("aibo"))
    proc, port = start_gateway(router, tmp_path, "--fallback", "behavior")
    try:
        watch.wait_join("robot_gateway")
        actions = Inbox(session, keys.action("aibo"), Action)
        pub = publisher(session, keys.behavior_current("aibo"))
        g = Genome.from_vector([1, 1], np.array([0.0, 0.2]), output_activation="linear")  # constant 0.2
        pub.put(encode(BehaviorCurrent(genome=g, inputs=["ball_angle"], outputs=["angular_speed"],
                                       fitness=1.0, version=1)))
        wait_status(session, "aibo", "robot_gateway", lambda s: s.counters.get("in.BehaviorCurrent", 0) >= 1)
        robot = RawRobot(port)
        robot.hello()
        robot.send(sensors_frame(0, W, H))
        reply = robot.receive()
        assert reply["source"] == "behavior"
        assert reply["actuators"]["angular_speed"] == pytest.approx(0.2, abs=1e-6)
        assert actions.wait_for(lambda xs: xs and xs[-1].source == "behavior")
        robot.close()
    finally:
        terminate(proc)
        watch.close()


def test_robot_status_is_current_and_consistent_when_asked(session, gateway):
    _, port = gateway
    robot = RawRobot(port)
    assert robot.hello()["type"] == "welcome"
    for seq in range(3):
        robot.send(sensors_frame(seq, W, H))
        assert robot.receive()["type"] == "action"
    # Asked right after the third action: no refresh period to wait for, figures agree.
    (st,) = query_status(session, "aibo", "robot_gateway")
    aibo = st.extra["robots"]["aibo"]
    assert aibo["connected"] and aibo["iterations"] == 3 and aibo["last_seq"] == 2
    assert aibo["commanded"] + sum(aibo["fallbacks"].values()) == aibo["iterations"]
    assert st.extra["connections"] == 1 and st.extra["handshaking"] == 0
    robot.send({"type": "bye"})
    assert robot.receive() is None                    # the gateway closed: the link is detached
    (st,) = query_status(session, "aibo", "robot_gateway")
    assert not st.extra["robots"]["aibo"]["connected"]

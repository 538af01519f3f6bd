"""The whole robot side through a real router: the sim robot over TCP, the real gateway, and a
test-side steering controller that reads perceptions from the bus and publishes commands."""

from __future__ import annotations

import json

import pytest
import zenoh

from mdb import keys
from mdb.bus import MSGPACK
from mdb.messages import Command, Perception, decode, encode
from tests.helpers.bus import AliveWatch, free_port, spawn, terminate

pytestmark = pytest.mark.integration


def steer(perception: Perception) -> float:
    """Turn toward the ball when it is seen; search by turning left when it is not."""
    if perception.visible.get("ball"):
        return max(-0.25, min(0.25, 1.0 * perception.sensors["ball_angle"]))
    return 0.25


def test_steering_controller_on_the_bus_makes_the_robot_catch_the_ball_repeatedly(router, session, tmp_path):
    port = free_port()
    watch = AliveWatch(session, keys.alive("aibo"))
    gateway = spawn(["run", "robot_gateway", "--port", str(port), "--command-timeout-ms", "2000"], router)
    pub = session.declare_publisher(keys.command("aibo"), encoding=MSGPACK,
                                    congestion_control=zenoh.CongestionControl.BLOCK)

    def on_perception(sample) -> None:
        p = decode(Perception, sample.payload.to_bytes())
        pub.put(encode(Command(seq=p.seq, actuators={"angular_speed": steer(p)})))

    sub = session.declare_subscriber(keys.perception("aibo"), on_perception)
    summary = tmp_path / "summary.json"
    try:
        watch.wait_join("robot_gateway")
        robot = spawn(["sim", "--port", str(port), "--iterations", "150", "--summary", str(summary)], None)
        assert robot.wait(timeout=240) == 0
    finally:
        sub.undeclare()
        terminate(gateway)
        watch.close()
    result = json.loads(summary.read_text())
    assert result["iterations"] == 150
    assert result["action_sources"] == {"command": 150}  # every iteration steered from the bus
    assert result["catches"] >= 6, result["catches"]

"""Malformed messages on every key a service subscribes to, and a fuzzed robot connection:
rejected, counted per key, nothing corrupted, every service still working."""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest

from mdb import keys
from mdb.messages import StmSnapshot, decode
from tests.helpers.bus import AliveWatch, free_port, publisher, spawn, terminate, wait_status
from tests.helpers.robot_client import RawRobot, sensors_frame

pytestmark = pytest.mark.integration

R = "aibo"
GARBAGE_KEYS = {
    "perception": keys.perception(R), "action": keys.action(R), "command": keys.command(R),
    "behavior": keys.behavior_current(R), "satisfaction": keys.satisfaction(R),
    "version": keys.stm_version(R, "w_ball_angle"), "best": keys.model_best(R, "w_ball_angle", "x"),
    "migrants": keys.model_migrants(R, "w_ball_angle", "x"), "store": keys.ltm_store(R, "w_ball_angle"),
    "motivation": keys.motivation(R),
}
SUBSCRIBED = {  # service -> the keys above it listens on
    "robot_gateway": ["command", "behavior"],
    "memory": ["perception", "action", "satisfaction", "best", "store"],
    "evolver": ["version", "migrants"],
    "dms": ["perception"],
    "behavior": ["best", "version", "perception", "motivation"],   # follow_skills below
}


def test_garbage_on_every_subscribed_key_is_rejected_per_key_and_services_go_on(router, session, tmp_path):
    conf = tmp_path / "exp.toml"
    conf.write_text(f'[memory]\nltm_path = "{tmp_path}/m.sqlite"\n[memory.division]\naction_inputs = ["angular_speed"]\n'
                    'targets = ["ball"]\ninternal = false\n'
                    f'[evolver]\nmodel = "w_ball_angle"\ncheckpoint_dir = "{tmp_path}"\n'
                    f'[dms]\ndb_path = "{tmp_path}/q.sqlite"\n'
                    '[behavior]\nfollow_skills = true\n[behavior.division]\naction_inputs = ["angular_speed"]\ntargets = ["ball"]\ninternal = false\n')
    port = free_port()
    watch = AliveWatch(session, keys.alive(R))
    procs = [spawn(["run", "robot_gateway", "--port", str(port)], router)]
    procs += [spawn(["run", name, "--config", str(conf)], router) for name in ("memory", "evolver", "dms", "behavior")]
    try:
        for name in SUBSCRIBED:
            watch.wait_join(name)
        listened = {k for ks in SUBSCRIBED.values() for k in ks}
        pubs = {k: publisher(session, key) for k, key in GARBAGE_KEYS.items() if k in listened}
        for k, pub in pubs.items():
            pub.put(b"\xc1 not msgpack")
            pub.put(msgpack.packb({"seq": "NaN", "value": float("nan")}))
        for service, subscribed in SUBSCRIBED.items():
            expected = {GARBAGE_KEYS[k] for k in subscribed}
            st = wait_status(session, R, service,
                             lambda st, e=expected: all(st.rejected.get(k, 0) >= 2 for k in e))
            for key in expected:
                assert st.rejected[key] == 2, (service, key, st.rejected)
        # Nothing corrupted, everything still works: the robot is served, the memory answers.
        robot = RawRobot(port)
        assert robot.hello()["type"] == "welcome"
        robot.send(sensors_frame(0, 160, 120, body_roll=0.0, body_pitch=0.0))
        assert robot.receive()["type"] == "action"
        robot.close()
        (reply,) = list(session.get(keys.stm(R, "w_ball_angle"), timeout=30))
        assert decode(StmSnapshot, reply.ok.payload.to_bytes()).inputs.rows == 0
        assert all(p.poll() is None for p in procs)
    finally:
        for p in procs:
            terminate(p)
        watch.close()


def test_a_fuzzed_robot_connection_never_stops_the_gateway(router, session):
    port = free_port()
    watch = AliveWatch(session, keys.alive(R))
    gw = spawn(["run", "robot_gateway", "--port", str(port), "--command-timeout-ms", "1"], router)
    rng = np.random.default_rng(7)
    try:
        watch.wait_join("robot_gateway")
        good = sensors_frame(0, 160, 120, body_roll=0.0, body_pitch=0.0)
        for i in range(150):  # bounded: 150 hostile connections
            robot = RawRobot(port, timeout=30)
            kind = i % 5
            if kind == 0:
                robot.send_raw(rng.bytes(int(rng.integers(1, 300))))
            elif kind == 1:  # a valid header, then noise
                robot.send_raw(struct.pack(">I", int(rng.integers(1, 2000))) + rng.bytes(int(rng.integers(0, 100))))
            elif kind == 2:  # random maps as frames
                robot.send({str(rng.integers(9)): int(rng.integers(-9, 9)), "type": str(rng.choice(["hello", "sensors", "x"]))})
            elif kind == 3:  # a good hello, then a mangled sensors frame
                robot.hello()
                frame = msgpack.packb(good)
                cut = bytearray(frame)
                for _ in range(5):
                    cut[int(rng.integers(len(cut)))] = int(rng.integers(256))
                robot.send_raw(struct.pack(">I", len(cut)) + bytes(cut))
            else:  # hello with random fields
                robot.send({"type": "hello", "robot": str(rng.choice(["aibo", "", "x"])), "protocol": int(rng.integers(0, 3))})
            robot.close()
        # Until the gateway has seen every hostile connection close, one that said hello as
        # "aibo" still holds the name, and a new "aibo" is refused as a duplicate.
        st = wait_status(session, R, "robot_gateway", lambda st: st.counters.get("rejected", 0) >= 100
                         and st.extra.get("connections") == 0)
        assert sum(v for k, v in st.counters.items() if k.startswith("protocol.")) >= 100
        robot = RawRobot(port)  # and a well-behaved robot is still served
        assert robot.hello()["type"] == "welcome"
        robot.send(good)
        assert robot.receive()["type"] == "action"
        robot.close()
        assert gw.poll() is None
    finally:
        terminate(gw)
        watch.close()

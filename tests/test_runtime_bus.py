"""The service runtime on a real router, across real processes."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time

import msgpack
import pytest

from mdb import keys
from mdb.messages import Action, Perception, encode
from tests.helpers.bus import REPO, AliveWatch, Inbox, child_env, publisher, spawn, terminate, wait_status

pytestmark = pytest.mark.integration

RELAY = "tests.helpers.relay:SPEC"
COUNTER = "tests.helpers.counter:SPEC"




def _perception(seq: int, angle: float = 0.1) -> Perception:
    return Perception(seq=seq, stamp=time.time(), sensors={"ball_angle": angle, "ball_distance": 1.0},
                      visible={"ball": True})


@pytest.fixture
def relay(router, session):
    watch = AliveWatch(session, keys.alive("aibo"))
    proc = spawn(["run", RELAY, "--gain", "2"], router)
    try:
        watch.wait_join("relay")
        yield proc, watch
    finally:
        terminate(proc)
        watch.close()


def test_pub_sub_between_two_services(router, session, relay):
    watch = relay[1]
    counter = spawn(["run", COUNTER], router)
    try:
        watch.wait_join("counter")
        pub = publisher(session, keys.perception("aibo"))
        actions = Inbox(session, keys.action("aibo"), Action)
        for seq in range(200):
            pub.put(encode(_perception(seq, angle=0.25)))
        assert actions.wait_len(200)
        assert [a.seq for a in actions.items] == list(range(200))
        assert all(math.isclose(a.actuators["turn"], 0.5) for a in actions.items)
        st = wait_status(session, "aibo", "counter", lambda s: s.extra.get("actions") == 200)
        assert st.extra["in_order"] is True
    finally:
        terminate(counter)


def test_status_query_answered(router, session, relay):
    proc = relay[0]
    st = wait_status(session, "aibo", "relay", lambda s: True)
    assert (st.service, st.robot, st.pid) == ("relay", "aibo", proc.pid)
    assert st.uptime_s >= 0 and st.counters.get("rejected", 0) == 0


def test_liveliness_token_leaves_with_the_closed_link_of_a_sigkilled_service(router, session, relay):
    proc, watch = relay
    key = watch.wait_join("relay")
    t0 = time.monotonic()
    proc.send_signal(signal.SIGKILL)
    assert watch.wait(lambda w: key not in w.present, timeout=30.0)
    # The router drops the token when the killed process's TCP link closes (well under a
    # second on an idle machine), not when Zenoh's 10 s lease expires. Half the lease tells
    # the two apart however loaded the machine is; the latency itself is not a test's to time.
    assert watch.left[key] - t0 < 5.0


def test_sigterm_stops_cleanly(router, session, relay):
    proc, watch = relay
    key = watch.wait_join("relay")
    assert terminate(proc) == 0
    assert watch.wait(lambda w: key not in w.present, timeout=30.0)


def test_malformed_messages_rejected_counted_and_valid_ones_still_flow(router, session, relay):
    pub = publisher(session, keys.perception("aibo"))
    actions = Inbox(session, keys.action("aibo"), Action)
    good = msgpack.packb({"seq": 1, "stamp": 1.0, "sensors": {"ball_angle": 0.1}})
    bad = [
        b"\xc1\xc1\xc1 not msgpack",                                                  # malformed
        msgpack.packb({"seq": "one", "stamp": 1.0, "sensors": {}}),                   # wrong type
        msgpack.packb({"stamp": 1.0, "sensors": {}}),                                 # missing field
        msgpack.packb({"seq": 2, "stamp": 1.0, "sensors": {"ball_angle": float("nan")}}),  # NaN
        msgpack.packb({"seq": 3, "stamp": 1.0, "sensors": {"x": 0.0}, "pad": "x" * 70_000}),  # oversized
        msgpack.packb([1, 2, 3]),                                                     # wrong shape
    ]
    pub.put(good)
    for payload in bad:
        pub.put(payload)
    for seq in range(10, 20):
        pub.put(encode(_perception(seq)))
    assert actions.wait_len(11)
    assert [a.seq for a in actions.items] == [1, *range(10, 20)]
    st = wait_status(session, "aibo", "relay", lambda s: s.counters.get("rejected", 0) >= len(bad))
    assert st.counters["rejected"] == len(bad)
    assert st.rejected == {keys.perception("aibo"): len(bad)}
    assert st.counters["in.Perception"] == 11
    assert "Perception" in st.last_error
    assert relay[0].poll() is None  # still running


def test_mdb_status_lists_live_services(router, session, relay):
    out = subprocess.run([sys.executable, "-m", "mdb", "status", "--connect", router.endpoint],
                         cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].split()[:3] == ["ROBOT", "SERVICE", "INSTANCE"]
    assert any(line.split()[:2] == ["aibo", "relay"] for line in lines[1:])


def test_mdb_status_without_router_fails_clearly(tmp_path):
    from tests.helpers.bus import free_port

    out = subprocess.run([sys.executable, "-m", "mdb", "status", "--connect",
                          f"tcp/127.0.0.1:{free_port()}"],
                         cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "cannot open the bus" in out.stderr and "Traceback" not in out.stderr

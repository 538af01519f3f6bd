"""The memory service as a real process: parts on the bus -> STMs -> snapshots queried by
another process; bad input rejected; STM and LTM survive a restart and a SIGKILL."""

from __future__ import annotations

import signal
import threading

import msgspec
import numpy as np
import pytest

from mdb import keys
from mdb.genome import Genome
from mdb.messages import (
    Action,
    ErrorReply,
    LtmEntry,
    LtmReply,
    ModelBest,
    Perception,
    Satisfaction,
    StmSnapshot,
    StmVersion,
    decode,
    encode,
)
from tests.helpers.bus import AliveWatch, publisher, spawn, terminate, wait_status

pytestmark = pytest.mark.integration

MEMORY_TOML = """
[memory]
ltm_path = "{db}"
stm_flush_s = 0.05
[memory.division]
action_inputs = ["angular_speed"]
targets = ["ball"]
internal = false
[memory.stm]
capacity = 50
strategy = "fifo"
[memory.stm_models.s_satisfaction]
capacity = 10
strategy = "saliency"
"""


def start_memory(router, session, tmp_path):
    conf = tmp_path / "memory.toml"
    conf.write_text(MEMORY_TOML.format(db=tmp_path / "memory.sqlite"))
    watch = AliveWatch(session, keys.alive("aibo"))
    proc = spawn(["run", "memory", "--config", str(conf), "--instance", "m1"], router)
    watch.wait_join("memory")
    return proc, watch


@pytest.fixture
def memory(router, session, tmp_path):
    proc, watch = start_memory(router, session, tmp_path)
    try:
        yield proc, watch
    finally:
        terminate(proc)
        watch.close()


def pub(session, key):
    return publisher(session, key)


def perception(seq):
    d, a = 1.5 - 0.01 * seq, float(0.2 * np.sin(seq / 5))
    return Perception(seq=seq, stamp=seq * 0.8, visible={"ball": True, "dock": False},
                      sensors={"ball_distance": d, "ball_angle": a, "dock_distance": 0.0, "dock_angle": 0.0,
                               "battery": 0.9, "head_angle": 0.0, "body_roll": 0.0, "body_pitch": 0.0,
                               "bump": 0.0})


def feed(session, n, start=0):
    p, a, s = (pub(session, keys.perception("aibo")), pub(session, keys.action("aibo")),
               pub(session, keys.satisfaction("aibo")))
    for seq in range(start, start + n):
        p.put(encode(perception(seq)))
        a.put(encode(Action(seq=seq, stamp=seq * 0.8, actuators={"angular_speed": 0.1, "linear_speed": 0.1})))
        s.put(encode(Satisfaction(seq=seq, value=0.5 + 0.002 * seq, motivation="play")))


def query(session, selector, schema=StmSnapshot):
    # The bound only ends a test that failed: a memory just restarted on a loaded 2-core
    # machine, reading 1,000 LTM entries, has taken longer than 5 s to answer.
    replies = list(session.get(selector, timeout=30.0))
    assert len(replies) == 1, replies
    r = replies[0]
    if r.ok is not None:
        return decode(schema, r.ok.payload.to_bytes())
    return decode(ErrorReply, r.err.payload.to_bytes())


def wait_version(session, model, version):
    cv, seen = threading.Condition(), {}

    def on(sample):
        v = decode(StmVersion, sample.payload.to_bytes())
        with cv:
            seen["v"] = v.version
            cv.notify_all()

    sub = session.declare_subscriber(keys.stm_version("aibo", model), on)
    return sub, cv, seen


def test_parts_on_the_bus_become_stm_snapshots_with_the_right_content(session, memory):
    sub, cv, seen = wait_version(session, "w_ball_angle", 0)
    feed(session, 31)
    with cv:
        assert cv.wait_for(lambda: seen.get("v") == 30, timeout=20)  # 30 pairs from 31 iterations
    snap = query(session, keys.stm("aibo", "w_ball_angle"))
    assert (snap.version, snap.inputs.rows) == (30, 30)
    assert snap.input_names == ["ball_distance", "ball_angle", "angular_speed"]
    x, y = snap.inputs.array(), snap.targets.array()
    for t in range(30):  # perception t and action t -> target perception t+1, normalized
        p0, p1 = perception(t), perception(t + 1)
        np.testing.assert_allclose(x[t], [2 * p0.sensors["ball_distance"] / 6 - 1,
                                          p0.sensors["ball_angle"] / np.pi, 0.1 / 0.25], rtol=1e-5)
        np.testing.assert_allclose(y[t, 0], p1.sensors["ball_angle"] / np.pi, rtol=1e-5, atol=1e-7)
    sat = query(session, keys.stm("aibo", "s_satisfaction"))
    assert sat.inputs.rows == 10  # its own STM, capacity 10
    limited = query(session, keys.stm("aibo", "w_ball_angle") + "?max=5")
    assert limited.inputs.rows == 5 and limited.inputs.array()[-1].tolist() == x[-1].tolist()
    sub.undeclare()


@pytest.mark.parametrize("selector, fragment", [
    ("stm/w_sonar", "unknown model 'w_sonar'"),
    ("stm/w_ball_angle?max=zero", "expected an integer"),
    ("stm/w_ball_angle?max=0", "expected 1.."),
    ("stm/w_ball_angle?since=3", "unknown parameter 'since'"),
    ("ltm/w_sonar", "unknown model 'w_sonar'"),
    ("ltm/w_ball_angle?k=2;motivation=pl@y", "parameter motivation='pl@y': expected a name"),
    ("ltm/w_ball_angle?motive=play", "unknown parameter 'motive'; allowed: ['k', 'motivation']"),
])
def test_bad_queries_get_clear_error_replies(session, memory, selector, fragment):
    reply = query(session, f"mdb/aibo/{selector}")
    assert isinstance(reply, ErrorReply) and fragment in reply.error


def test_bad_parts_are_rejected_counted_and_nothing_is_stored(session, memory):
    p = pub(session, keys.perception("aibo"))
    a = pub(session, keys.action("aibo"))
    s = pub(session, keys.satisfaction("aibo"))
    p.put(b"\x93\x01\x02")                                                     # wrong shape
    p.put(msgspec.msgpack.encode({"seq": 0, "stamp": 0.0, "sensors": {"ball_distance": float("nan")}}))
    p.put(encode(Perception(seq=0, stamp=0.0, visible={"ball": True}, sensors={"ball_distance": 1.0})))
    a.put(encode(Action(seq=0, stamp=0.0, actuators={"angular_speed": 0.0})))
    p.put(encode(perception(1)))                                               # pair 0 lacks ball_angle
    s.put(encode(Satisfaction(seq=1, value=3.0, motivation="play")))           # out of range
    st = wait_status(session, "aibo", "memory", lambda st: st.counters.get("rejected", 0) >= 4)
    # The pair lacking ball_angle is refused on whichever of its parts completed it.
    assert st.rejected[keys.perception("aibo")] + st.rejected.get(keys.action("aibo"), 0) == 3
    assert st.rejected[keys.satisfaction("aibo")] == 1 and st.counters["rejected"] == 4
    assert query(session, keys.stm("aibo", "w_ball_angle")).inputs.rows == 0


def test_models_that_do_not_fit_are_refused(session, memory):
    wrong = Genome.random([2, 3, 1], np.random.default_rng(0))
    pub(session, keys.model_best("aibo", "w_ball_angle", "x")).put(encode(ModelBest(
        model="w_ball_angle", worker="x", genome=wrong, fitness=0.0, stm_version=1, generation=1)))
    pub(session, keys.ltm_store("aibo", "w_ball_angle")).put(encode(LtmEntry(
        model="w_ball_angle", genome=wrong, fitness=0.0)))
    pub(session, keys.ltm_store("aibo", "w_ball_angle")).put(encode(LtmEntry(
        model="w_ball_distance", genome=Genome.random([3, 1], np.random.default_rng(0)), fitness=0.0)))
    st = wait_status(session, "aibo", "memory", lambda st: st.counters.get("rejected", 0) >= 3)
    assert "does not fit model w_ball_angle" in str(st.last_error) or "another model" in st.last_error
    assert query(session, keys.ltm("aibo", "w_ball_angle"), LtmReply).entries == []


def test_stm_survives_a_restart(router, session, tmp_path):
    proc, watch = start_memory(router, session, tmp_path)
    sub, cv, seen = wait_version(session, "w_ball_distance", 0)
    feed(session, 21)
    with cv:
        assert cv.wait_for(lambda: seen.get("v") == 20, timeout=20)
    before = query(session, keys.stm("aibo", "w_ball_distance"))
    key = watch.wait_join("memory")
    assert terminate(proc) == 0
    assert watch.wait(lambda w: key not in w.present, timeout=10)
    proc, watch2 = start_memory(router, session, tmp_path)
    try:
        after = query(session, keys.stm("aibo", "w_ball_distance"))
        assert (after.version, after.inputs, after.targets) == (before.version, before.inputs, before.targets)
    finally:
        sub.undeclare()
        terminate(proc)
        watch.close()
        watch2.close()


def test_ltm_entries_committed_before_a_sigkill_are_intact_after_restart(router, session, tmp_path):
    proc, watch = start_memory(router, session, tmp_path)
    store = pub(session, keys.ltm_store("aibo", "w_ball_angle"))
    rng = np.random.default_rng(3)
    sent = {}
    stop = threading.Event()

    def keep_storing():
        i = 0
        while not stop.is_set() and i < 5000:
            g = Genome.random([3, 4, 1], rng)
            fitness = 1e-3 * (i + 1)
            sent[round(fitness, 9)] = g
            store.put(encode(LtmEntry(model="w_ball_angle", genome=g, fitness=fitness, motivation="play")))
            i += 1

    writer = threading.Thread(target=keep_storing)
    writer.start()
    try:
        st = wait_status(session, "aibo", "memory", lambda st: st.extra.get("ltm_entries", 0) >= 20)
        committed = st.extra["ltm_entries"]       # counted only after their transaction committed
        key = watch.wait_join("memory")
        proc.send_signal(signal.SIGKILL)          # while it is still storing
        proc.wait(10)
        # Until the router has seen the killed session go, its liveliness token stands: a
        # new watch would take it for the restarted memory and query before that one
        # answers (an empty reply, seen on a loaded machine).
        assert watch.wait(lambda w: key not in w.present, timeout=30)
    finally:
        stop.set()
        writer.join()
        watch.close()
    proc, watch = start_memory(router, session, tmp_path)
    try:
        reply = query(session, keys.ltm("aibo", "w_ball_angle") + "?k=1000", LtmReply)
        assert len(reply.entries) >= committed
        for entry in reply.entries:  # every entry intact, bit for bit
            assert entry.genome == sent[round(entry.fitness, 9)]
        # The LTM is bounded (its oldest entries make room): every entry it holds is one
        # that was sent, whole.
        for e in reply.entries:
            assert e.genome == sent[round(e.fitness, 9)]
    finally:
        terminate(proc)
        watch.close()

"""Two evolver islands on a real bus, learning a known function from a real memory service:
the best MSE falls, migrants flow, a SIGKILLed island's sibling goes on, and the killed one
resumes from its checkpoint."""

from __future__ import annotations

from mdb.service import load_spec

import signal
import threading

import msgspec
import numpy as np
import pytest

from mdb import keys
from mdb.bus import MSGPACK
from mdb.messages import Action, Migrants, ModelBest, Perception, StmVersion, decode, encode
from tests.helpers.bus import AliveWatch, publisher, spawn, stm_version_reached, terminate, wait_status

pytestmark = pytest.mark.integration

MEMORY_TOML = """
[memory]
ltm_path = "{db}"
[memory.division]
action_inputs = ["angular_speed"]
targets = ["ball"]
internal = false
[memory.stm]
capacity = 80
"""

EVOLVER_TOML = """
[evolver]
model = "w_ball_angle"
pace = "continuous"
checkpoint_dir = "{ckpt}"
checkpoint_every = 20
[evolver.island]
migrants = 2
migrate_every = 5
[evolver.island.algorithm]
name = "jade"
population = 24
"""


def known_world(n: int, seed: int = 0):
    """ball_angle(t+1) = 0.8 ball_angle(t) - 0.4 angular_speed(t): a function to learn."""
    rng = np.random.default_rng(seed)
    angle, out = 0.3, []
    for seq in range(n):
        w = float(rng.uniform(-0.25, 0.25))
        out.append((Perception(seq=seq, stamp=seq * 0.8, visible={"ball": True, "dock": False},
                               sensors={"ball_distance": 1.5, "ball_angle": angle, "dock_distance": 0.0,
                                        "dock_angle": 0.0, "battery": 0.9, "head_angle": 0.0, "bump": 0.0}),
                    Action(seq=seq, stamp=seq * 0.8, actuators={"angular_speed": w, "linear_speed": 0.1})))
        angle = float(np.clip(0.8 * angle - 0.4 * w + rng.normal(0, 0.01), -0.6, 0.6))
    return out


class Bests:
    def __init__(self, session) -> None:
        self.by_worker: dict[str, list[ModelBest]] = {}
        self.migrants: dict[str, int] = {}
        self._cv = threading.Condition()
        self._subs = [session.declare_subscriber(keys.model_best("aibo", "w_ball_angle", "*"), self._best),
                      session.declare_subscriber(keys.model_migrants("aibo", "w_ball_angle", "*"), self._mig)]

    def _best(self, sample) -> None:
        b = decode(ModelBest, sample.payload.to_bytes())
        with self._cv:
            self.by_worker.setdefault(b.worker, []).append(b)
            self._cv.notify_all()

    def _mig(self, sample) -> None:
        m = decode(Migrants, sample.payload.to_bytes())
        with self._cv:
            self.migrants[m.worker] = self.migrants.get(m.worker, 0) + len(m.genomes)
            self._cv.notify_all()

    def wait(self, predicate, timeout=60.0) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: predicate(self), timeout)


def test_two_islands_learn_migrate_survive_a_kill_and_resume(router, session, tmp_path):
    (tmp_path / "memory.toml").write_text(MEMORY_TOML.format(db=tmp_path / "m.sqlite"))
    (tmp_path / "evolver.toml").write_text(EVOLVER_TOML.format(ckpt=tmp_path / "ckpt"))
    watch = AliveWatch(session, keys.alive("aibo"))
    memory = spawn(["run", "memory", "--config", str(tmp_path / "memory.toml")], router)
    procs = [memory]
    try:
        watch.wait_join("memory")
        pubs = [publisher(session, k)
                for k in (keys.perception("aibo"), keys.action("aibo"))]
        with stm_version_reached(session, "w_ball_angle", 80) as reached:
            for p, a in known_world(81):
                pubs[0].put(encode(p))
                pubs[1].put(encode(a))
            assert reached.wait(30)

        bests = Bests(session)
        a = spawn(["run", "evolver", "--config", str(tmp_path / "evolver.toml"), "--instance", "a"], router)
        b = spawn(["run", "evolver", "--config", str(tmp_path / "evolver.toml"), "--instance", "b",
                   "--log-level", "INFO"], router)
        procs += [a, b]
        # Learning: both islands' best MSE (normalized units; targets' variance ~ 4e-3) falls below 1e-4.
        assert bests.wait(lambda s: all(w in s.by_worker and s.by_worker[w][-1].fitness < 1e-4 for w in "ab"))
        for best in bests.by_worker["a"][-1:]:
            assert best.stm_version == 80 and best.genome.layers == [3, 8, 1]
        # Migration between the siblings.
        assert bests.wait(lambda s: s.migrants.get("a", 0) > 0 and s.migrants.get("b", 0) > 0)
        st = wait_status(session, "aibo", "evolver", lambda st: st.counters.get("migrants_in", 0) > 0)
        assert st.counters["migrants_in"] > 0
        # A checkpoint of a exists, then a is killed; b keeps publishing.
        wait_status(session, "aibo", "evolver", lambda st: st.instance == "a" and st.counters.get("checkpoints", 0) > 0)
        assert (tmp_path / "ckpt" / "w_ball_angle-a.ckpt").exists()
        a.send_signal(signal.SIGKILL)
        a.wait(60)
        before = len(bests.by_worker["b"])
        last_b = bests.by_worker["b"][-1].generation
        assert bests.wait(lambda s: len(s.by_worker["b"]) > before or s.by_worker["b"][-1].generation > last_b)
        st_b = wait_status(session, "aibo", "evolver", lambda st: st.instance == "b"
                           and st.extra.get("generation", 0) > last_b)
        assert st_b.extra["generation"] > last_b
        # a comes back and resumes from its checkpoint generation.
        a2 = spawn(["run", "evolver", "--config", str(tmp_path / "evolver.toml"), "--instance", "a"], router)
        procs.append(a2)
        st_a = wait_status(session, "aibo", "evolver", lambda st: st.instance == "a" and "resumed_generation" in st.extra)
        assert st_a.extra["resumed_generation"] >= 20
        resumed = st_a.extra["resumed_generation"]
        wait_status(session, "aibo", "evolver", lambda st: st.instance == "a" and st.extra.get("generation", 0) > resumed)
    finally:
        for p in reversed(procs):
            terminate(p)
        watch.close()


def test_bad_snapshots_migrants_and_ltm_entries_are_rejected_and_the_island_goes_on(router, session, tmp_path):
    import os

    import msgpack

    from mdb.genome import Genome
    from mdb.messages import LtmEntry, LtmReply, Matrix, StmSnapshot

    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (40, 3)).astype(np.float32)
    good = StmSnapshot(model="w_x", version=1, inputs=Matrix.of(x), targets=Matrix.of(0.5 * x[:, :1]),
                       motivation="play")
    # The same samples under another motivation: a change of context asks the LTM for seeds.
    recontext = msgspec.structs.replace(good, version=2, motivation="energy")
    bad = StmSnapshot(model="w_x", version=3, inputs=Matrix.of(x[:, :2]), targets=Matrix.of(0.5 * x[:, :1]))
    wrong = Genome.random([3, 4, 1], rng)
    current = {"snap": good}

    def on_stm(query):  # the test plays a memory that turns bad
        query.reply(keys.stm("aibo", "w_x"), encode(current["snap"]), encoding=MSGPACK)
        query.drop()

    def on_ltm(query):
        query.reply(keys.ltm("aibo", "w_x"), encode(LtmReply(model="w_x", entries=[
            LtmEntry(model="w_x", genome=wrong, fitness=0.1, entry_id=7)])), encoding=MSGPACK)
        query.drop()

    q1 = session.declare_queryable(keys.stm("aibo", "w_x"), on_stm)
    q2 = session.declare_queryable(keys.ltm("aibo", "w_x"), on_ltm)
    conf = tmp_path / "e.toml"
    conf.write_text(f'[evolver]\nmodel = "w_x"\npace = "continuous"\ncheckpoint_dir = "{tmp_path}"\n')
    watch = AliveWatch(session, keys.alive("aibo"))
    # The scheduling class on a process of its own: an idle-class evolver gets no CPU while
    # anything else runs, and the checks below need it to evolve on a busy machine.
    idle = spawn(["run", "evolver", "--config", str(conf), "--instance", "idle", "--sched", "idle"], router)
    try:
        watch.wait_join("evolver")
        assert os.getpriority(os.PRIO_PROCESS, idle.pid) == 10   # deliberative: nice 10
        assert os.sched_getscheduler(idle.pid) == os.SCHED_IDLE  # and only on otherwise idle cores
    finally:
        terminate(idle)
    assert load_spec("evolver").sched == "idle"                  # by default (tests run with MDB_SCHED=normal)
    proc = spawn(["run", "evolver", "--config", str(conf), "--instance", "e"], router)
    try:
        watch.wait_join("evolver")
        wait_status(session, "aibo", "evolver", lambda st: st.counters.get("bests", 0) > 0)
        pub = lambda k: publisher(session, k)  # noqa: E731
        versions = pub(keys.stm_version("aibo", "w_x"))
        current["snap"] = recontext
        versions.put(encode(StmVersion(model="w_x", version=2, size=40, motivation="energy")))
        wait_status(session, "aibo", "evolver", lambda st: st.counters.get("rejected", 0) >= 1)  # the LTM's misfit
        current["snap"] = bad
        versions.put(encode(StmVersion(model="w_x", version=3, size=40)))
        mig = pub(keys.model_migrants("aibo", "w_x", "intruder"))
        mig.put(encode(Migrants(model="w_x", worker="intruder", generation=1, genomes=[wrong], fitness=[0.1])))
        raw = msgpack.unpackb(encode(Migrants(model="w_x", worker="intruder", generation=1,
                                              genomes=[Genome.random([3, 8, 1], rng)], fitness=[0.1])))
        raw["genomes"][0]["weights"] = np.full(41, np.nan, "<f4").tobytes()
        mig.put(msgpack.packb(raw))
        st = wait_status(session, "aibo", "evolver", lambda st: st.counters.get("rejected", 0) >= 4)
        assert st.rejected[keys.stm("aibo", "w_x")] == 1
        assert st.rejected[keys.model_migrants("aibo", "w_x", "intruder")] == 2
        assert any(k.startswith(keys.ltm("aibo", "w_x")) for k in st.rejected)
        generation = st.extra["generation"]
        wait_status(session, "aibo", "evolver", lambda st: st.extra.get("generation", 0) > generation)
        assert proc.poll() is None
    finally:
        terminate(proc)
        watch.close()
        q1.undeclare()
        q2.undeclare()

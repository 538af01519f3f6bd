"""Two evolver islands on a real bus, learning a known function from a real memory service:
the best MSE falls, migrants flow, a SIGKILLed island's sibling goes on, and the killed one
resumes from its checkpoint."""

from __future__ import annotations

import signal
import threading
import time

import msgspec
import numpy as np
import pytest

from mdb import keys
from mdb.bus import MSGPACK
from mdb.messages import Action, Migrants, ModelBest, Perception, StmVersion, decode, encode
from mdb.service import load_spec
from tests.helpers.bus import PROGRESS_S, AliveWatch, publisher, spawn, stm_version_reached, terminate, wait_status

pytestmark = pytest.mark.integration


def evolver_status(session, predicate):
    """The first evolver status for which ``predicate`` holds."""
    return wait_status(session, "aibo", "evolver", predicate, timeout=PROGRESS_S)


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

    def wait(self, predicate, timeout: float = PROGRESS_S) -> bool:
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
        st = evolver_status(session, lambda st: st.counters.get("migrants_in", 0) > 0)
        assert st.counters["migrants_in"] > 0
        # A checkpoint of a exists, then a is killed; b keeps publishing.
        evolver_status(session, lambda st: st.instance == "a" and st.counters.get("checkpoints", 0) > 0)
        assert (tmp_path / "ckpt" / "w_ball_angle-a.ckpt").exists()
        a.send_signal(signal.SIGKILL)
        a.wait(60)
        before = len(bests.by_worker["b"])
        last_b = bests.by_worker["b"][-1].generation
        assert bests.wait(lambda s: len(s.by_worker["b"]) > before or s.by_worker["b"][-1].generation > last_b)
        st_b = evolver_status(session, lambda st: st.instance == "b" and st.extra.get("generation", 0) > last_b)
        assert st_b.extra["generation"] > last_b
        # a comes back and resumes from its checkpoint generation.
        a2 = spawn(["run", "evolver", "--config", str(tmp_path / "evolver.toml"), "--instance", "a"], router)
        procs.append(a2)
        st_a = evolver_status(session, lambda st: st.instance == "a" and "resumed_generation" in st.extra)
        assert st_a.extra["resumed_generation"] >= 20
        resumed = st_a.extra["resumed_generation"]
        evolver_status(session, lambda st: st.instance == "a" and st.extra.get("generation", 0) > resumed)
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
    # anything else runs, and the checks below need it to evolve on a busy machine. For the
    # same reason it is not waited on to join the bus: the class is set (after the nice level)
    # before the session opens, and that is the event this waits for.
    idle = spawn(["run", "evolver", "--config", str(conf), "--instance", "idle", "--sched", "idle"], router)
    try:
        deadline = time.monotonic() + PROGRESS_S
        while (idle.poll() is None and os.sched_getscheduler(idle.pid) != os.SCHED_IDLE
               and time.monotonic() < deadline):
            time.sleep(0.05)
        assert idle.poll() is None, f"the idle-class evolver exited with {idle.returncode}"
        assert os.sched_getscheduler(idle.pid) == os.SCHED_IDLE  # only on otherwise idle cores
        assert os.getpriority(os.PRIO_PROCESS, idle.pid) == 10   # deliberative: nice 10
    finally:
        terminate(idle)
    assert load_spec("evolver").sched == "idle"                  # by default (tests run with MDB_SCHED=normal)
    proc = spawn(["run", "evolver", "--config", str(conf), "--instance", "e"], router)
    try:
        watch.wait_join("evolver", timeout=PROGRESS_S)
        evolver_status(session, lambda st: st.counters.get("bests", 0) > 0)
        pub = lambda k: publisher(session, k)  # noqa: E731
        versions = pub(keys.stm_version("aibo", "w_x"))
        current["snap"] = recontext
        versions.put(encode(StmVersion(model="w_x", version=2, size=40, motivation="energy")))
        evolver_status(session, lambda st: st.counters.get("rejected", 0) >= 1)  # the LTM's misfit
        current["snap"] = bad
        versions.put(encode(StmVersion(model="w_x", version=3, size=40)))
        mig = pub(keys.model_migrants("aibo", "w_x", "intruder"))
        mig.put(encode(Migrants(model="w_x", worker="intruder", generation=1, genomes=[wrong], fitness=[0.1])))
        raw = msgpack.unpackb(encode(Migrants(model="w_x", worker="intruder", generation=1,
                                              genomes=[Genome.random([3, 8, 1], rng)], fitness=[0.1])))
        raw["genomes"][0]["weights"] = np.full(41, np.nan, "<f4").tobytes()
        mig.put(msgpack.packb(raw))
        st = evolver_status(session, lambda st: st.counters.get("rejected", 0) >= 4)
        assert st.rejected[keys.stm("aibo", "w_x")] == 1
        assert st.rejected[keys.model_migrants("aibo", "w_x", "intruder")] == 2
        assert any(k.startswith(keys.ltm("aibo", "w_x")) for k in st.rejected)
        generation = st.extra["generation"]
        evolver_status(session, lambda st: st.extra.get("generation", 0) > generation)
        assert proc.poll() is None
    finally:
        terminate(proc)
        watch.close()
        q1.undeclare()
        q2.undeclare()


CONTROLLER_TOML = """
[evolver]
model = "b_angular_speed"
checkpoint_dir = "{ckpt}"
[evolver.behaviors]
generations = 20
[evolver.behaviors.island]
migrate_every = 5
"""


def test_controller_islands_evolve_in_the_contexts_they_are_sent_exchange_migrants_and_reject_bad_ones(
        router, session, tmp_path):
    """Two controller islands (evolvers of a behaviour id) with the test playing the
    behaviour service: an island that starts after the first context asks for it, each
    evolves its generations on every context and publishes its best with the context's
    round, the two exchange migrants, and contexts that are not theirs or do not fit are
    rejected while evolution goes on."""
    from services.behavior.controllers import ControllerConfig, Controllers
    from tests.test_behavior_logic import DIVISION, perfect_models

    behavior = "b_angular_speed"
    controllers = Controllers(DIVISION, perfect_models(), "angular_speed", ControllerConfig())
    starts = np.random.default_rng(0).uniform(-0.9, 0.9, (40, 2)).astype(np.float32)
    key = keys.behavior_context("aibo", behavior)
    first = controllers.context(1, starts, "play")

    def on_context(query):   # the behaviour's newest context, for islands that start later
        query.reply(key, encode(first), encoding=MSGPACK)
        query.drop()

    q = session.declare_queryable(key, on_context)
    (tmp_path / "c.toml").write_text(CONTROLLER_TOML.format(ckpt=tmp_path / "ckpt"))
    bests: dict[str, list[ModelBest]] = {}
    migrants: dict[str, int] = {}
    cv = threading.Condition()

    def on_best(sample):
        b = decode(ModelBest, sample.payload.to_bytes())
        with cv:
            bests.setdefault(b.worker, []).append(b)
            cv.notify_all()

    def on_migrants(sample):
        m = decode(Migrants, sample.payload.to_bytes())
        with cv:
            migrants[m.worker] = migrants.get(m.worker, 0) + len(m.genomes)
            cv.notify_all()

    def rounds_done(r: int) -> bool:
        with cv:
            return cv.wait_for(lambda: all(any(b.stm_version == r for b in bests.get(w, [])) for w in "ab"), PROGRESS_S)

    subs = [session.declare_subscriber(keys.model_best("aibo", behavior, "*"), on_best),
            session.declare_subscriber(keys.model_migrants("aibo", behavior, "*"), on_migrants)]
    watch = AliveWatch(session, keys.alive("aibo"))
    procs = [spawn(["run", "evolver", "--config", str(tmp_path / "c.toml"), "--instance", w], router) for w in "ab"]
    try:
        assert rounds_done(1)                      # fetched by query: no context had been published
        pub = publisher(session, key)
        for r in (2, 3):
            pub.put(encode(controllers.context(r, starts, "play")))
            assert rounds_done(r)
        with cv:
            assert cv.wait_for(lambda: migrants.get("a", 0) and migrants.get("b", 0), PROGRESS_S)
        assert all(b.genome.layers == [2, 4, 1] and b.model == behavior for w in "ab" for b in bests[w])
        other = msgspec.structs.replace(controllers.context(4, starts), behavior="b_other")
        pub.put(encode(other))
        pub.put(b"\x93not a context")
        from mdb.genome import Genome
        from mdb.messages import BehaviorContext, ContextModel, Matrix
        three = ["ball_distance", "ball_angle", "battery"]    # another robot's controllers: 3 inputs
        pub.put(encode(BehaviorContext(
            behavior=behavior, round=4, actuator="angular_speed", inputs=three, dynamics=[],
            satisfaction=ContextModel(model="s", genome=Genome.from_vector([3, 1], np.zeros(4)), inputs=three,
                                      outputs=["satisfaction"]),
            starts=Matrix.of(np.zeros((2, 3))))))
        st = evolver_status(session, lambda st: st.rejected.get(key, 0) >= 3)
        assert "b_other" in st.last_error or "BehaviorContext" in st.last_error
        pub.put(encode(controllers.context(5, starts, "play")))
        assert rounds_done(5)                      # and it goes on
        assert all(p.poll() is None for p in procs)
    finally:
        for p in procs:
            terminate(p)
        watch.close()
        for s in subs:
            s.undeclare()
        q.undeclare()

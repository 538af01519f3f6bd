"""Memory service: pair ingest rate and STM snapshot query latency for a 200-sample STM.

Side by side: the memory's logic alone (FIFO and saliency), the whole service over the
bus, the snapshot query against a bare Zenoh query of a constant payload of the same size
(what the transport alone costs), and a naive STM (a deque of samples turned into an
array on every snapshot), which is what one writes first.

    python bench/memory_ingest.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from benchlib import free_port, percentiles, start

from mdb import keys
from mdb.bus import DEFAULT_CLIENT_CONFIG, MSGPACK, BusOptions, open_session
from mdb.config import resolve_path
from mdb.division import DivisionConfig
from mdb.messages import Action, Matrix, Perception, Satisfaction, StmSnapshot, StmVersion, decode, encode
from mdb.robot_config import load_robot
from services.memory.core import Memory, MemoryConfig
from services.memory.ltm import Ltm
from services.memory.stm import StmConfig

DIVISION = DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False)


def perception(seq: int) -> Perception:
    rng = np.random.default_rng(seq)
    return Perception(seq=seq, stamp=seq * 0.8, visible={"ball": True, "dock": False},
                      sensors={"ball_distance": float(rng.uniform(0.3, 2)), "ball_angle": float(rng.uniform(-0.5, 0.5)),
                               "dock_distance": 0.0, "dock_angle": 0.0, "battery": 0.9, "head_angle": 0.0,
                               "body_roll": 0.0, "body_pitch": 0.0, "bump": 0.0})


def action(seq: int) -> Action:
    return Action(seq=seq, stamp=seq * 0.8, actuators={"angular_speed": 0.1, "linear_speed": 0.1})


def logic_rate(strategy: str, n: int) -> float:
    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    with tempfile.TemporaryDirectory() as d:
        m = Memory(MemoryConfig(division=DIVISION, stm=StmConfig(capacity=200, strategy=strategy)),
                   robot, Ltm(Path(d) / "m.sqlite"))
        parts = [(perception(s), action(s), Satisfaction(seq=s, value=0.5, motivation="play")) for s in range(n + 1)]
        t0 = time.perf_counter()
        for p, a, s in parts:
            m.add_perception(p)
            m.add_action(a)
            m.add_satisfaction(s)
        rate = n / (time.perf_counter() - t0)
        m.ltm.close()
        return rate


def naive_snapshot_ms(n: int) -> float:
    stm = collections.deque(maxlen=200)
    for i in range(200):
        stm.append(([0.1 * i, 0.2, 0.3], [0.4]))
    t0 = time.perf_counter()
    for _ in range(n):
        x = np.array([s[0] for s in stm], np.float32)
        y = np.array([s[1] for s in stm], np.float32)
        encode(StmSnapshot(model="m", version=1, inputs=Matrix.of(x), targets=Matrix.of(y)))
    return (time.perf_counter() - t0) / n * 1000








def bus_figures(n: int, queries: int) -> dict:
    zport = free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    tmp = tempfile.mkdtemp()
    conf = Path(tmp) / "memory.toml"
    conf.write_text(f'[memory]\nltm_path = "{tmp}/m.sqlite"\n[memory.division]\naction_inputs = ["angular_speed"]\n'
                    'targets = ["ball"]\ninternal = false\n[memory.stm]\ncapacity = 200\nstrategy = "fifo"\n')
    router = start(["router", "--listen", endpoint], "listening on")
    memory = start(["run", "memory", "--config", str(conf), "--connect", endpoint], "up as memory")
    try:
        with open_session(BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[endpoint])) as s:
            pubs = [s.declare_publisher(k, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK)
                    for k in (keys.perception("aibo"), keys.action("aibo"))]
            done = threading.Event()

            def on_version(sample) -> None:
                if decode(StmVersion, sample.payload.to_bytes()).version >= n:
                    done.set()

            sub = s.declare_subscriber(keys.stm_version("aibo", "w_ball_angle"), on_version)
            while not pubs[0].matching_status.matching:
                time.sleep(0.01)
            t0 = time.perf_counter()
            for seq in range(n + 1):
                pubs[0].put(encode(perception(seq)))
                pubs[1].put(encode(action(seq)))
            assert done.wait(120), "the memory did not take every pair"
            ingest = n / (time.perf_counter() - t0)
            sub.undeclare()

            selector = keys.stm("aibo", "w_ball_angle")
            lat = []
            for i in range(queries + 20):
                t0 = time.perf_counter()
                (reply,) = list(s.get(selector, timeout=5))
                snap = decode(StmSnapshot, reply.ok.payload.to_bytes())
                if i >= 20:
                    lat.append(time.perf_counter() - t0)
            assert snap.inputs.rows == 200
            payload = reply.ok.payload.to_bytes()
            # The constant's queryable in a session of its own, so that its queries cross the
            # router as the memory's do (in the asking session they never leave the process).
            with open_session(BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[endpoint])) as other:
                q = other.declare_queryable("bench/constant",
                                            lambda query: (query.reply("bench/constant", payload), query.drop()))
                bare = []
                for i in range(queries + 20):
                    t0 = time.perf_counter()
                    replies = list(s.get("bench/constant", timeout=5))
                    if i >= 20 and replies:
                        bare.append(time.perf_counter() - t0)
                q.undeclare()
    finally:
        for p in (memory, router):
            p.terminate()
            p.wait(10)
    return {"ingest": ingest, "snapshot": percentiles(lat), "bare": percentiles(bare), "snapshot_bytes": len(payload)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args(argv)
    n = 1000 if ns.quick else 5000
    queries = 300 if ns.quick else 2000
    fifo = logic_rate("fifo", n)
    saliency = logic_rate("saliency", n // 2)  # past the capacity: every pair is a replacement decision
    bus = bus_figures(n, queries)
    naive = naive_snapshot_ms(500)
    print("\nMemory, 200-sample STMs (3 models: ball distance, ball angle, satisfaction)")
    print(f"{'what':<58} {'value':>12}")
    print(f"{'pairs/s, memory logic, FIFO':<58} {fifo:>12.0f}")
    print(f"{'pairs/s, memory logic, saliency':<58} {saliency:>12.0f}")
    print(f"{'pairs/s, the service over the bus (publish -> STM version)':<58} {bus['ingest']:>12.0f}")
    print(f"{'snapshot query p50 / p99 ms (' + str(bus['snapshot_bytes']) + ' bytes)':<58} "
          f"{bus['snapshot']['p50_ms']:>5.3f} / {bus['snapshot']['p99_ms']:.3f}")
    print(f"{'bare zenoh query, same payload, p50 / p99 ms':<58} {bus['bare']['p50_ms']:>5.3f} / {bus['bare']['p99_ms']:.3f}")
    print(f"{'naive deque STM: snapshot build + encode, ms':<58} {naive:>12.3f}")
    result = {"stm_capacity": 200, "pairs_per_s_logic_fifo": fifo, "pairs_per_s_logic_saliency": saliency,
              "pairs_per_s_bus": bus["ingest"], "snapshot_query": bus["snapshot"], "bare_zenoh_query": bus["bare"],
              "snapshot_bytes": bus["snapshot_bytes"], "naive_snapshot_ms": naive}
    if ns.json:
        Path(ns.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Island scaling: time to reach a target MSE on a fixed STM with 1 and 2 evolver islands.

Real processes on a real bus: a router, the memory service holding an STM of a known
nonlinear function, and 1 or 2 evolver workers (free-running, migrating 2 individuals
every 10 generations). The clock starts at the first published best of any island (so
process start-up is not counted) and stops when any island's best reaches the target.

    python bench/island_scaling.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from benchlib import free_port, start

from mdb import keys
from mdb.bus import DEFAULT_CLIENT_CONFIG, MSGPACK, BusOptions, open_session
from mdb.messages import Action, ModelBest, Perception, StmVersion, decode, encode

SAMPLES = 150






def world(n: int):
    rng = np.random.default_rng(1)
    angle, out = 0.3, []
    for seq in range(n):
        w = float(rng.uniform(-0.25, 0.25))
        out.append((Perception(seq=seq, stamp=seq * 0.8, visible={"ball": True, "dock": False},
                               sensors={"ball_distance": 1.5, "ball_angle": angle, "dock_distance": 0.0,
                                        "dock_angle": 0.0, "battery": 0.9, "head_angle": 0.0, "bump": 0.0,
                                        "body_roll": 0.0, "body_pitch": 0.0}),
                    Action(seq=seq, stamp=seq * 0.8, actuators={"angular_speed": w, "linear_speed": 0.1})))
        angle = float(np.clip(0.9 * np.sin(3.0 * angle) - 1.6 * w, -1.2, 1.2))
    return out


def island_config(tmp: Path, islands: int, seed: int, i: int) -> Path:
    """Each island its own seed (identical islands would add nothing)."""
    conf = tmp / f"evolver-{islands}-{seed}-{i}.toml"
    conf.write_text(f'[evolver]\nmodel = "w_ball_angle"\npace = "continuous"\ncheckpoint_dir = "{tmp}/ckpt-{islands}-{seed}"\n'
                    f'checkpoint_every = 100000\n[evolver.island]\nseed = {seed * 10 + i}\nmigrants = 2\n'
                    'migrate_every = 10\n[evolver.island.algorithm]\nname = "jade"\npopulation = 40\n')
    return conf


def trial(endpoint: str, tmp: Path, islands: int, seed: int, target: float, budget_s: float) -> float | None:
    first, reached = threading.Event(), threading.Event()
    t_first = [0.0]

    def on_best(sample) -> None:
        b = decode(ModelBest, sample.payload.to_bytes())
        if not first.is_set():
            t_first[0] = time.perf_counter()
            first.set()
        if b.fitness <= target:
            reached.set()

    with open_session(BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[endpoint])) as s:
        sub = s.declare_subscriber(keys.model_best("aibo", "w_ball_angle", "*"), on_best)
        workers = [start(["run", "evolver", "--config", str(island_config(tmp, islands, seed, i)),
                          "--connect", endpoint, "--instance", f"s{seed}i{i}", "--log-level", "WARNING"])
                   for i in range(islands)]
        try:
            if not first.wait(60):
                return None
            ok = reached.wait(budget_s)
            return time.perf_counter() - t_first[0] if ok else None
        finally:
            for w in workers:
                w.terminate()
            for w in workers:
                w.wait(10)
            sub.undeclare()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--target", type=float, default=2e-4, help="MSE to reach (normalized units)")
    ns = ap.parse_args(argv)
    seeds = [0] if ns.quick else [0, 1, 2]
    budget = 20.0 if ns.quick else 60.0
    tmp = Path(tempfile.mkdtemp())
    zport = free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    (tmp / "memory.toml").write_text(f'[memory]\nltm_path = "{tmp}/m.sqlite"\n[memory.division]\n'
                                     'action_inputs = ["angular_speed"]\ntargets = ["ball"]\ninternal = false\n'
                                     f'[memory.stm]\ncapacity = {SAMPLES}\n')
    router = start(["router", "--listen", endpoint], "listening on")
    memory = start(["run", "memory", "--config", str(tmp / "memory.toml"), "--connect", endpoint], "up as memory")
    results: dict[int, list[float | None]] = {1: [], 2: []}
    try:
        with open_session(BusOptions(zenoh_config=DEFAULT_CLIENT_CONFIG, connect=[endpoint])) as s:
            done = threading.Event()
            sub = s.declare_subscriber(keys.stm_version("aibo", "w_ball_angle"),
                                       lambda x: decode(StmVersion, x.payload.to_bytes()).version >= SAMPLES and done.set())
            pubs = [s.declare_publisher(k, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK)
                    for k in (keys.perception("aibo"), keys.action("aibo"))]
            while not pubs[0].matching_status.matching:
                time.sleep(0.01)
            for p, a in world(SAMPLES + 1):
                pubs[0].put(encode(p))
                pubs[1].put(encode(a))
            assert done.wait(30)
            sub.undeclare()
        for seed in seeds:
            for islands in (1, 2):
                results[islands].append(trial(endpoint, tmp, islands, seed, ns.target, budget))
    finally:
        memory.terminate()
        router.terminate()
        memory.wait(10)
        router.wait(10)

    def summary(times: list[float | None]) -> dict:
        ok = [t for t in times if t is not None]
        return {"median_s_to_target": float(np.median(ok)) if ok else None, "reached": len(ok), "runs": len(times),
                "times_s": times}

    out = {"target_mse": ns.target, "stm_samples": SAMPLES, "islands_1": summary(results[1]),
           "islands_2": summary(results[2])}
    one, two = out["islands_1"]["median_s_to_target"], out["islands_2"]["median_s_to_target"]
    out["speedup_2_vs_1"] = (one / two) if one and two else None
    print(f"\nTime to MSE <= {ns.target} on a fixed {SAMPLES}-sample STM (from the first best), {len(seeds)} seed(s)")
    print(f"{'islands':<10} {'median s':>10} {'reached':>9}")
    for k in (1, 2):
        m = out[f"islands_{k}"]
        print(f"{k:<10} {m['median_s_to_target'] if m['median_s_to_target'] is not None else float('nan'):>10.2f} "
              f"{m['reached']:>5}/{m['runs']}")
    if out["speedup_2_vs_1"]:
        print(f"speedup with 2 islands: {out['speedup_2_vs_1']:.2f}x")
    if ns.json:
        Path(ns.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

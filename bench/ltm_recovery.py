"""Recovery after a motivation change, with and without the LTM's seeds.

The full division (ball, dock, satisfaction seeing both targets) in lockstep: the robot
plays, is made to recharge, then plays again. Measured: how many iterations after the
return to play the satisfaction model needs to be back to its error before the first
change, with the islands seeded from the LTM at each change (as the evolver service does)
and without.

    python bench/ltm_recovery.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mdb.division import DivisionConfig
from services.lockstep import Lockstep, LockstepConfig

FULL = DivisionConfig(action_inputs=["angular_speed"], internal=False, satisfaction_gating=False,
                      max_change={"ball_distance": 0.3, "dock_distance": 0.3},
                      satisfaction_inputs=["ball_distance", "ball_angle", "ball_visible",
                                           "dock_distance", "dock_angle", "dock_visible"])


def run(seed: int, ltm: bool, phases: tuple[int, int, int]) -> int | None:
    play1, energy, play2 = phases
    lock = Lockstep(LockstepConfig(seed=seed, division=FULL, ltm_seeding=ltm), motivation="play")
    try:
        first = [lock.step() for _ in range(play1)]
        target = 1.5 * float(np.median([r.fitness["s_satisfaction"] for r in first[-15:] if "s_satisfaction" in r.fitness]))
        lock.set_motivation("energy")
        for _ in range(energy):
            lock.step()
        lock.set_motivation("play")
        for i in range(1, play2 + 1):
            if lock.step().fitness.get("s_satisfaction", np.inf) <= target:
                return i
        return None
    finally:
        lock.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args(argv)
    seeds = [0, 1] if ns.quick else list(range(6))
    phases = (50, 30, 40) if ns.quick else (80, 50, 60)
    out = {"phases_play_energy_play": phases, "seeds": seeds, "with_ltm": [], "without_ltm": []}
    for seed in seeds:
        for ltm in (True, False):
            r = run(seed, ltm, phases)
            out["with_ltm" if ltm else "without_ltm"].append(r)
            print(f"seed {seed} {'with' if ltm else 'without'} LTM: back to its error after {r} iterations", flush=True)
    for k in ("with_ltm", "without_ltm"):
        got = [x if x is not None else phases[2] + 1 for x in out[k]]
        out[f"median_recovery_iterations_{k}"] = float(np.median(got))
    print(f"\nRecovery of the satisfaction model after returning to play ({len(seeds)} seeds; capped at "
          f"{phases[2] + 1}): median {out['median_recovery_iterations_with_ltm']:.0f} iterations with the LTM's "
          f"seeds, {out['median_recovery_iterations_without_ltm']:.0f} without")
    if ns.json:
        Path(ns.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

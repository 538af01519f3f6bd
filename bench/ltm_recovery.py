"""Recovery after a motivation change, with and without the LTM's seeds.

The full experiment (deploy/full.toml: ball, dock, battery, satisfaction seeing both
targets) in lockstep on the services' own code (mdb.lab), with the DMS's motivation
scripted: the robot plays, is made to recharge, then plays again. Measured: how many
iterations after the return to play the satisfaction model needs to be back to its error
before the first change, with the islands seeded from the LTM at each change of the STM's
motivation (the evolver's `seed_on_motivation`, on by default) and without.

    python bench/ltm_recovery.py [--quick] [--seeds A-B] [--config FILE] [--json PATH] [--jobs N]
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from benchlib import parse_seeds, write_json


def recovery(config: str, seed: int, ltm: bool, phases: tuple[int, int, int]) -> int | None:
    """Iterations after the return to play until the satisfaction model's error is back
    within 1.5x of its median before the first change (None: not within the phase)."""
    from mdb.lab import InProcessRun, replace_config
    from services.dms.core import ScheduleEntry

    play1, energy, play2 = phases
    schedule = [ScheduleEntry(at=0, motivation="play"), ScheduleEntry(at=play1, motivation="energy"),
                ScheduleEntry(at=play1 + energy, motivation="play")]

    def edit(name, conf):
        if name == "dms":
            return replace_config(conf, motivation_schedule=schedule)
        if hasattr(conf, "seed_on_motivation"):
            return replace_config(conf, seed_on_motivation=ltm)
        return conf

    with InProcessRun(config, seed=seed, edit=edit) as run:
        first = [run.step() for _ in range(play1)]
        target = 1.5 * float(np.median([r.fitness["s_satisfaction"] for r in first[-15:] if "s_satisfaction" in r.fitness]))
        for _ in range(energy):
            run.step()
        for i in range(1, play2 + 1):
            if run.step().fitness.get("s_satisfaction", np.inf) <= target:
                return i
        return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds, shorter phases")
    ap.add_argument("--seeds", help="A-B or A,B,C (default 0-5; --quick 0-1)")
    ap.add_argument("--config", default="deploy/full.toml", help="the deployment (default: the full experiment)")
    ap.add_argument("--jobs", type=int, default=2, help="processes running seeds side by side")
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args(argv)
    seeds = parse_seeds(ns.seeds) if ns.seeds else ([0, 1] if ns.quick else list(range(6)))
    phases = (50, 30, 30) if ns.quick else (80, 50, 60)
    t0 = time.perf_counter()
    jobs = [(ns.config, seed, ltm, phases) for seed in seeds for ltm in (True, False)]
    with ProcessPoolExecutor(max(1, ns.jobs), mp_context=get_context("spawn")) as pool:
        results = list(pool.map(recovery, *zip(*jobs)))
    out = {"config": ns.config, "phases_play_energy_play": list(phases), "seeds": seeds,
           "with_ltm": [], "without_ltm": []}
    for (_, seed, ltm, _), r in zip(jobs, results):
        out["with_ltm" if ltm else "without_ltm"].append(r)
        print(f"seed {seed} {'with' if ltm else 'without'} LTM seeds: back to its error after {r} iterations")
    cap = phases[2] + 1
    for k in ("with_ltm", "without_ltm"):
        out[f"median_recovery_iterations_{k}"] = float(np.median([cap if x is None else x for x in out[k]]))
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    print(f"\nRecovery of the satisfaction model after returning to play ({len(seeds)} seeds; a seed that does "
          f"not recover counts as {cap}): median {out['median_recovery_iterations_with_ltm']:.0f} iterations "
          f"with the LTM's seeds, {out['median_recovery_iterations_without_ltm']:.0f} without ({out['wall_s']} s)")
    if ns.json:
        write_json(ns.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

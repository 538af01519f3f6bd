"""Fall-back: which model breaks a competent model set.

For each seed (the deployment in lockstep on the services' own code, as bench/learning.py),
at every checkpoint whose competence is below 0.8 after an earlier competent one, each
model in turn is swapped back to the one of the last competent checkpoint and competence
is measured again. A model whose swap alone restores competence (>= 0.8) is the one that
broke the set. Beside the swaps, the truth: competence with the learned satisfaction model
replaced by the DMS's satisfaction function on the imagined perceptions (the world models
kept). Restored by the truth: the satisfaction model broke the set; not restored: (also)
the world models.

    python bench/fallback.py [--quick] [--seeds A-B] [--iterations N] [--config FILE] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import time

from benchlib import parse_seeds, worker_pool, write_json
from learning import CHECKPOINTS, QUICK_CHECKPOINTS, _episodes, reference


def attribute(config: str, seed: int, iterations: int, checkpoints: list[int], ref) -> dict:
    from mdb.lab.evaluation import COMPETENT, frozen_controller, model_support, model_targets
    from mdb.lab.inprocess import InProcessRun

    curve, falls = {}, []
    with InProcessRun(config, seed=seed) as run:
        episodes, _ = _episodes(config)
        b = run.behavior

        def competence(models, truth: bool = False) -> float:
            motivation = b.selection.imagination.motivation or run.dms.dms.dominant()
            return ref.competence(episodes, frozen_controller(models, b.division, b.selection.actions,
                                                              b.selection.other_actions, b.conf.actuator, seed,
                                                              motivation, model_support(b),
                                                              run.dms.conf if truth else None,
                                                              b.selection.imagination.clamp_satisfaction,
                                                              model_targets(b)))
        try:
            good: tuple[int, dict] | None = None
            for k in range(1, iterations + 1):
                run.step()
                if k not in checkpoints:
                    continue
                models = {m: s.current for m, s in b.models.slots.items()}
                curve[k] = competence(models)
                if curve[k] < COMPETENT and good is not None:
                    swapped = {m: competence({**models, m: good[1][m]}) for m in sorted(models)}
                    truth = competence(models, truth=True)
                    falls.append({"at": k, "from": good[0], "competence": curve[k], "swapped": swapped,
                                  "restored_by": [m for m, c in swapped.items() if c >= COMPETENT],
                                  "with_true_satisfaction": truth,
                                  "restored_by_true_satisfaction": truth >= COMPETENT})
                elif curve[k] >= COMPETENT:
                    good = (k, models)
        finally:
            episodes.close()
    return {"seed": seed, "competence": curve, "falls": falls}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="seed 10 (which falls back at k = 20 in the paper experiment), 40 iterations, 6 placements (under a minute)")
    ap.add_argument("--seeds", default=None, help="seeds, e.g. 0-5 (default 0-5; --quick 5)")
    ap.add_argument("--iterations", type=int, default=None, help="iterations per seed (default 120; --quick 40)")
    ap.add_argument("--placement-seed", type=int, default=1000)
    ap.add_argument("--config", default="deploy/paper.toml")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args(argv)
    seeds = parse_seeds(ns.seeds or ("10" if ns.quick else "0-5"))
    iterations = ns.iterations or (40 if ns.quick else 120)
    checkpoints = [k for k in (QUICK_CHECKPOINTS if ns.quick else CHECKPOINTS) if k <= iterations]
    t0 = time.perf_counter()
    jobs = ns.jobs or min(len(seeds) + 1, max(1, len(os.sched_getaffinity(0))))
    with worker_pool(jobs) as pool:
        n = 6 if ns.quick else 22
        ref = reference(pool, ns.config, ns.placement_seed, n, min(jobs, n))["reference"]
        per_seed = list(pool.map(attribute, [ns.config] * len(seeds), seeds, [iterations] * len(seeds),
                                 [checkpoints] * len(seeds), [ref] * len(seeds)))
    falls = [f for r in per_seed for f in r["falls"]]
    models = sorted({m for f in falls for m in f["swapped"]})
    restored = {m: sum(m in f["restored_by"] for f in falls) for m in models}
    print(f"Fall-back attribution, {ns.config}: {len(seeds)} seed(s) x {iterations} iterations")
    by_truth = sum(f["restored_by_true_satisfaction"] for f in falls)
    print(f"{'seed':>4} {'at':>4} {'from':>4} {'competence':>10} " + "".join(f"{m:>16}" for m in models)
          + f"{'true satisfaction':>18}")
    for r in per_seed:
        for f in r["falls"]:
            print(f"{r['seed']:>4} {f['at']:>4} {f['from']:>4} {f['competence']:>10.2f} "
                  + "".join(f"{f['swapped'][m]:>16.2f}" for m in models) + f"{f['with_true_satisfaction']:>18.2f}")
    print(f"{len(falls)} fall(s); restored by swapping back one model: "
          + (", ".join(f"{m} {n}" for m, n in restored.items()) or "-")
          + f"; by the true satisfaction function: {by_truth} ({time.perf_counter() - t0:.0f} s)")
    if ns.json:
        write_json(ns.json, {"config": ns.config, "seeds": seeds, "iterations": iterations, "checkpoints": checkpoints,
                             "falls": len(falls), "restored_by_model_count": restored,
                             "restored_by_true_satisfaction_count": by_truth, "per_seed": per_seed,
                             "wall_s": round(time.perf_counter() - t0, 1)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Learning: the paper-faithful AIBO experiment in lockstep over several seeds.

For each seed the MDB learns from scratch (services/lockstep.py: the services' own logic in
one process, 20 generations per iteration, FIFO STM of 20, one JADE island per model).
Measured, per DESIGN.md section 5:

- competence after k iterations: the models learned in the first k iterations are frozen
  and drive the robot (pure imagination, no exploration) on a fixed set of seeded ball
  placements; competence = mean over placements of oracle's iterations to catch / the
  learner's (capped). Competent: >= 0.77. Iterations to competence: the smallest k where
  it holds;
- iterations per catch over the run, against an oracle (ground-truth bearing) and a random
  controller on the same seeded world;
- the world models' errors on fresh data (the evaluation runs' pairs).

    python bench/learning.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from mdb.genome import mse
from services.behavior.imagination import Imagination
from services.behavior.models import CurrentModels
from services.lockstep import Lockstep, LockstepConfig, iterations_to_first_catch, reference_catches

COMPETENT = 0.77


def frozen_controller(run: Lockstep):
    models = CurrentModels({m: s.n_inputs for m, s in run.memory.models.items()})
    for m in models.slots:
        if run.models.get(m) is not None:
            models.offer(m, run.models.get(m))
    imagination = Imagination(run.memory.division, models, "angular_speed")
    samples: dict[str, list] = {m: [] for m in ("w_ball_distance", "w_ball_angle")}
    last = {}

    def control(world, p):
        # Fresh data for the models' errors: (perception t, action t) -> perception t+1.
        if last and p.visible.get("ball") and last["p"].visible.get("ball"):
            d = run.memory.division
            x = [d.normalize("ball_distance", last["p"].sensors["ball_distance"]),
                 d.normalize("ball_angle", last["p"].sensors["ball_angle"]), d.normalize("angular_speed", last["a"])]
            for m, target in (("w_ball_distance", "ball_distance"), ("w_ball_angle", "ball_angle")):
                samples[m].append((x, d.normalize(target, p.sensors[target])))
        im = imagination.imagine(p, run.actions, {"linear_speed": 0.1})
        a = float(run.actions[im.best]) if im is not None else 0.25  # nothing in view: turn to look
        last.update(p=p, a=a)
        return a

    return control, models, samples


def competence(run: Lockstep, placements: list[int], cap: int) -> tuple[float, dict[str, float]]:
    control, models, samples = frozen_controller(run)
    oracle = lambda w, p: float(np.clip(w.truth.ball_bearing, -0.25, 0.25))  # noqa: E731
    ratios = []
    for seed in placements:
        o = iterations_to_first_catch(oracle, seed, cap)
        learner = iterations_to_first_catch(control, seed, cap)
        ratios.append(o / learner)
    errors = {}
    for m, rows in samples.items():
        if rows and models.get(m) is not None:
            x = np.array([r[0] for r in rows], np.float32)
            y = np.array([[r[1]] for r in rows], np.float32)
            errors[m] = mse(models.get(m), x, y)
    return float(np.mean(ratios)), errors


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args(argv)
    seeds = [0] if ns.quick else list(range(6))
    checkpoints = [10, 20, 40] if ns.quick else [5, 10, 15, 20, 30, 40, 60, 80]
    placements = [101, 102, 103] if ns.quick else [101, 102, 103, 104, 105, 106]
    run_length = 60 if ns.quick else 240
    cap = 30
    t0 = time.perf_counter()
    per_seed = []
    for seed in seeds:
        run = Lockstep(LockstepConfig(seed=seed))
        curve, reached, errors = {}, None, {}
        try:
            for k in range(1, run_length + 1):
                run.step()
                if k in checkpoints:
                    curve[k], errors = competence(run, placements, cap)
                    if reached is None and curve[k] >= COMPETENT:
                        reached = k
            learner = run.catches()
        finally:
            run.close()
        oracle, random = reference_catches("oracle", seed, run_length), reference_catches("random", seed, run_length)
        ipc = lambda c: run_length / len(c) if c else float("inf")  # noqa: E731
        per_seed.append({"seed": seed, "competence": curve, "iterations_to_competence": reached,
                         "iterations_per_catch": {"learner": ipc(learner), "oracle": ipc(oracle), "random": ipc(random)},
                         "model_mse_fresh": errors})
        print(f"seed {seed}: competence {', '.join(f'{k}:{v:.2f}' for k, v in curve.items())}; "
              f"to competence {reached}; it/catch learner {ipc(learner):.1f} oracle {ipc(oracle):.1f} "
              f"random {ipc(random):.1f}", flush=True)
    reached = [s["iterations_to_competence"] for s in per_seed]
    med = lambda xs: float(np.median(xs)) if xs else None  # noqa: E731
    result = {
        "seeds": seeds, "checkpoints": checkpoints, "placements": placements, "competent_at": COMPETENT,
        "median_iterations_to_competence": med([r for r in reached if r is not None]),
        "competent_seeds": sum(r is not None for r in reached),
        "median_competence_by_k": {k: med([s["competence"][k] for s in per_seed]) for k in checkpoints},
        "median_iterations_per_catch": {who: med([s["iterations_per_catch"][who] for s in per_seed])
                                        for who in ("learner", "oracle", "random")},
        "median_model_mse_fresh": {m: med([s["model_mse_fresh"].get(m) for s in per_seed if m in s["model_mse_fresh"]])
                                   for m in ("w_ball_distance", "w_ball_angle")},
        "wall_s": time.perf_counter() - t0, "per_seed": per_seed,
    }
    print(f"\nLearning, paper-faithful AIBO task, lockstep, {len(seeds)} seed(s), {run_length} iterations each")
    print(f"{'k (iterations learned)':<26}" + "".join(f"{k:>7}" for k in checkpoints))
    print(f"{'median competence':<26}" + "".join(f"{result['median_competence_by_k'][k]:>7.2f}" for k in checkpoints))
    print(f"iterations to competence (>= {COMPETENT}): median {result['median_iterations_to_competence']}, "
          f"{result['competent_seeds']}/{len(seeds)} seeds competent; the paper's AIBO needed about 30")
    ipc = result["median_iterations_per_catch"]
    print(f"iterations per catch: learner {ipc['learner']:.1f}, oracle {ipc['oracle']:.1f}, random {ipc['random']:.1f}")
    print(f"world models' MSE on fresh data (normalized): {result['median_model_mse_fresh']}")
    if ns.json:
        Path(ns.json).write_text(json.dumps(result, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

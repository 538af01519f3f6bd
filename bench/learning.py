"""Learning: how fast the MDB becomes competent, on the services' own code, over many seeds.

Each seed runs the deployment (default: the paper-faithful AIBO experiment, deploy/paper.toml)
in lockstep in one process (mdb.lab: the same service classes, configurations and seeds as
`mdb up FILE --lockstep`, over the in-process bus). At each checkpoint k the models learned
so far are frozen and drive the robot with the behaviour's own decision code (no
exploration) on the evaluation placements; competence is the mean normalized score
between random (0) and oracle (1) controllers (docs/experiment.md). With evolved
selection (`--config deploy/evolved.toml`: controller islands evolve the behaviours) a
checkpoint judges what drives the robot then: the last
shipped controller, run by the gateway's own executor, or before the first one the
behaviour's direct decisions (`driven_by` per seed says which). Also per seed:
iterations per catch of the learner, the oracle and a random controller over the run, and
the world models' MSE on fresh data (the evaluation episodes' pairs).

    python bench/learning.py [--quick] [--seeds A-B] [--placement-seed N] [--iterations N]
                             [--config FILE] [--set PROCESS.FIELD=VALUE ...] [--json PATH] [--jobs N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from benchlib import check_overrides, config_overrides, parse_seeds, worker_pool, write_json

CHECKPOINTS = (3, 5, 8, 10, 15, 20, 30, 40, 60, 80, 120)
QUICK_CHECKPOINTS = (5, 10, 20, 40)


def _episodes(config: str):
    from mdb.lab.evaluation import Episodes
    from mdb.lab.inprocess import world_and_robot

    world, robot = world_and_robot(config)
    return Episodes(world, robot), world


def reference_part(config: str, placement_seed: int, n: int, part: int, parts: int) -> dict:
    """Oracle, random and baseline times on every ``parts``-th of the placements, from ``part``."""
    from mdb.lab.evaluation import Reference, baseline_controllers, placements

    episodes, _ = _episodes(config)
    where = placements(placement_seed, n)[part::parts]
    try:
        ref = Reference.measure(episodes, where)
        return {"oracle": ref.oracle, "random": ref.random,
                "baselines": {name: [episodes.run(p, c) for p in where] for name, c in baseline_controllers().items()}}
    finally:
        episodes.close()


def reference(pool, config: str, placement_seed: int, n: int, parts: int) -> dict:
    """The reference (oracle and random times) and the three baselines, measured in ``parts``
    pieces on the pool's workers at once; the same figures as measured in one piece."""
    from mdb.lab.evaluation import Reference, placements

    futures = [pool.submit(reference_part, config, placement_seed, n, i, parts) for i in range(parts)]
    pieces = [f.result() for f in futures]

    def merged(get) -> list:  # back to the placements' order: piece i holds i, i + parts, ...
        out = [None] * n
        for i, piece in enumerate(pieces):
            out[i::parts] = get(piece)
        return out

    ref = Reference(placements(placement_seed, n), merged(lambda x: x["oracle"]), merged(lambda x: x["random"]))
    times = {name: merged(lambda x, name=name: x["baselines"][name]) for name in pieces[0]["baselines"]}
    return {"reference": ref, "baselines": ref.baselines_from(times)}


def learn(config: str, seed: int, iterations: int, checkpoints: list[int], ref, settings=None) -> dict:
    """One seed: learn for ``iterations``, measuring competence at each checkpoint."""
    from mdb.lab.evaluation import (FreshData, frozen_controller, held_from, model_support, model_targets,
                                    shipped_controller)
    from mdb.lab.inprocess import InProcessRun
    from sim.reference import oracle_catches, random_catches

    t0 = time.perf_counter()
    curve, mse, driver = {}, {}, {}
    with InProcessRun(config, seed=seed, edit=config_overrides(settings)) as run:
        episodes, world = _episodes(config)
        b = run.behavior
        try:
            for k in range(1, iterations + 1):
                run.step()
                if k in checkpoints:
                    models = {m: s.current for m, s in b.models.slots.items()}
                    shipped = getattr(b, "shipped_message", None)   # selection = "evolved"
                    if shipped is not None:  # what drives the robot: the shipped controller
                        control = shipped_controller(shipped, episodes.robot, b.conf.actuator)
                        driver[k] = "controller"
                    else:
                        control = frozen_controller(models, b.division, b.selection.actions,
                                                    b.selection.other_actions, b.conf.actuator, seed,
                                                    b.selection.imagination.motivation, model_support(b),
                                                    clamp_satisfaction=b.selection.imagination.clamp_satisfaction,
                                                    targets=model_targets(b))
                        driver[k] = "imagination"
                    fresh = FreshData(b.division)
                    curve[k] = ref.competence(episodes, control, fresh)
                    mse[k] = fresh.mse(models)
        finally:
            episodes.close()
        learner = run.catches()
        world_seed = run.seed if run.sim.seed is None else run.sim.seed
    oracle = oracle_catches(world, world_seed, iterations)
    random = random_catches(world, world_seed, iterations, controller_seed=seed)
    held, first, fell_back = held_from(curve)
    per_catch = lambda c: iterations / len(c) if c else None  # noqa: E731
    return {"seed": seed, "competence": curve, "held_from": held, "first_reached": first, "fell_back": fell_back,
            "iterations_per_catch": {"learner": per_catch(learner), "oracle": per_catch(oracle),
                                     "random": per_catch(random)},
            "model_mse_fresh": mse.get(max(mse)) if mse else {}, "model_mse_fresh_by_k": mse,
            "driven_by": driver,
            "wall_s": round(time.perf_counter() - t0, 1)}


def _median(values: list[float]) -> float | None:
    if not values:
        return None
    m = float(np.median(values))
    return None if math.isinf(m) else m


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds, 40 iterations, 6 placements (under a minute)")
    ap.add_argument("--seeds", default=None, help="seeds, e.g. 0-11 or 3,5,8 (default 0-11; --quick 0-1)")
    ap.add_argument("--placement-seed", type=int, default=1000)
    ap.add_argument("--placements", type=int, default=None, help="evaluation placements (default 22; --quick 6)")
    ap.add_argument("--iterations", type=int, default=None, help="iterations per seed (default 120; --quick 40)")
    ap.add_argument("--config", default="deploy/paper.toml", help="deployment file (default deploy/paper.toml)")
    ap.add_argument("--set", action="append", metavar="PROCESS.FIELD=VALUE", dest="settings",
                    help="change one setting of the deployment's processes whose name starts with PROCESS "
                         "(TOML value; repeatable), e.g. memory.stm.strategy=\"saliency\"")
    ap.add_argument("--jobs", type=int, default=None, help="worker processes (default: one per CPU)")
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args(argv)
    check_overrides(ns.settings, ns.config)  # a malformed --set fails here, not in a worker
    seeds = parse_seeds(ns.seeds or ("0-1" if ns.quick else "0-11"))
    iterations = ns.iterations or (40 if ns.quick else 120)
    n_placements = ns.placements or (6 if ns.quick else 22)
    checkpoints = [k for k in (QUICK_CHECKPOINTS if ns.quick else CHECKPOINTS) if k <= iterations]
    if iterations not in checkpoints:
        checkpoints.append(iterations)
    t0 = time.perf_counter()
    jobs = ns.jobs or min(len(seeds) + 1, max(1, len(__import__("os").sched_getaffinity(0))))
    with worker_pool(jobs) as pool:
        ref = reference(pool, ns.config, ns.placement_seed, n_placements, min(jobs, n_placements))
        futures = [pool.submit(learn, ns.config, s, iterations, checkpoints, ref["reference"], ns.settings)
                   for s in seeds]
        per_seed = []
        for f in futures:
            r = f.result()
            per_seed.append(r)
            ipc = r["iterations_per_catch"]
            fmt = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
            print(f"seed {r['seed']}: competence " + " ".join(f"{k}:{v:.2f}" for k, v in r["competence"].items())
                  + f"; held from {r['held_from']}, first reached {r['first_reached']}; it/catch learner "
                  f"{fmt(ipc['learner'])} oracle {fmt(ipc['oracle'])} random {fmt(ipc['random'])} "
                  f"({r['wall_s']} s)", flush=True)
    baselines = ref["baselines"]
    held = [r["held_from"] if r["held_from"] is not None else math.inf for r in per_seed]
    result = {
        "config": ns.config, "settings": ns.settings or [], "seeds": seeds, "iterations": iterations, "checkpoints": checkpoints,
        "placement_seed": ns.placement_seed, "placements": n_placements,
        "median_iterations_to_competence": _median(held),
        "median_first_reached": _median([r["first_reached"] for r in per_seed if r["first_reached"] is not None]),
        "competent_seeds": sum(r["held_from"] is not None for r in per_seed),
        "seeds_that_fell_back": [r["seed"] for r in per_seed if r["fell_back"]],
        "median_competence_by_k": {k: _median([r["competence"][k] for r in per_seed]) for k in checkpoints},
        "median_iterations_per_catch": {w: _median([r["iterations_per_catch"][w] or math.inf for r in per_seed])
                                        for w in ("learner", "oracle", "random")},
        "median_model_mse_fresh": {m: _median([r["model_mse_fresh"][m] for r in per_seed if m in r["model_mse_fresh"]])
                                   for m in sorted({m for r in per_seed for m in r["model_mse_fresh"]})},
        "baselines": {k: v["competence"] for k, v in baselines.items()},
        "baselines_valid": all(v["valid"] for v in baselines.values()),
        "wall_s": round(time.perf_counter() - t0, 1), "per_seed": per_seed,
    }
    print(f"\nLearning, {ns.config}{''.join(' --set ' + x for x in ns.settings or [])}, lockstep on the services' code: {len(seeds)} seed(s) x {iterations} "
          f"iterations, {n_placements} placements (seed {ns.placement_seed})")
    print("baselines: " + ", ".join(f"{k} {v['competence']:+.2f} ({'valid' if v['valid'] else 'INVALID'}: "
                                    f"{v['condition']})" for k, v in baselines.items()))
    print(f"{'k (iterations learned)':<26}" + "".join(f"{k:>7}" for k in checkpoints))
    print(f"{'median competence':<26}" + "".join(f"{result['median_competence_by_k'][k]:>7.2f}" for k in checkpoints))
    med = result["median_iterations_to_competence"]
    print(f"iterations to competence (held >= 0.8): median {'beyond the run' if med is None else med}, "
          f"{result['competent_seeds']}/{len(seeds)} seeds competent by {iterations}; first reached: median "
          f"{result['median_first_reached']}; fell back: {result['seeds_that_fell_back'] or 'none'}")
    ipc = result["median_iterations_per_catch"]
    print("iterations per catch over the run (median): " + ", ".join(
        f"{w} {'-' if v is None else f'{v:.1f}'}" for w, v in ipc.items()))
    print("world models' MSE on fresh data (normalized, median): "
          + ", ".join(f"{m} {v:.4f}" for m, v in result["median_model_mse_fresh"].items() if v is not None))
    print(f"({result['wall_s']} s)")
    if not result["baselines_valid"]:
        print("WARNING: a baseline is outside its validity condition: the figures above are not valid")
    if ns.json:
        write_json(ns.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

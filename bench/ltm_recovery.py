"""Recovery after a motivation change, with and without the LTM's seeds.

The full experiment (deploy/full.toml: ball, dock, battery, satisfaction seeing both
targets) in lockstep on the services' own code (mdb.lab), with the DMS's motivation
scripted: the robot plays, is made to recharge, then plays again. Measured: how many
iterations after the return to play the satisfaction model needs to be back, in three
arms:

- ``with_ltm``: as configured; the islands are seeded from the LTM at each change of the
  STM's motivation (the evolver's ``seed_on_motivation``, on by default);
- ``without_ltm``: the same without those seeds;
- ``without_memory``: without the seeds and without any STM's ``resume_context`` (the
  play samples kept across the recharge): the robot comes back to play remembering
  nothing of it. Where no STM resumes, the same as ``without_ltm``.
- ``without_behavior_ltm`` (only with ``--arms``): the models' seeds as in ``with_ltm``,
  but no evolved behaviour stored or recalled.

Three measures of "back":

- on the play samples (the headline): the behaviour's current satisfaction model is
  scored on a fixed set of play samples, the satisfaction STM at the end of the first play
  phase; back when its error there is within 1.5x of its median over that phase's last 15
  iterations. This asks whether the robot knows play's satisfaction again.
- on fresh play samples: the same question asked of samples no model had seen yet, the
  satisfaction STM at the end of the second play phase (its newest ``capacity`` samples).
  The models current in the first iterations back are scored on them; back when within
  1.5x of the median of play1's last 15 models there. Only the iterations before those
  samples were taken count (60 - 20 = 40 of them in the full run). It matters once an
  STM resumes a motivation with its old samples (``resume_context``): the play samples
  above are then the very samples the models are fitted to on the return.
- obtained (not a recovery time): the mean satisfaction the robot obtained over the first
  20 iterations back on play. It measures the behaviours too: with `--set
  behavior.selection="evolved"` the controllers drive, and ``with_ltm`` also stores them
  and recalls play's into the population on the return (``[behavior.controller] ltm``,
  off in the other arms).
- on the STM (the evolver's reported fitness on its current STM): back when within 1.5x
  of its median before the first change. Just after the return the STM still holds the
  recharge phase's samples; where those are all alike (the dock out of view, satisfaction
  0) any model fits them, and a model that knows nothing of play is "back" at once.

    python bench/ltm_recovery.py [--quick] [--seeds A-B] [--config FILE] [--set PROCESS.FIELD=VALUE ...]
                                 [--phases P,E,P] [--arms A,B] [--json PATH] [--jobs N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchlib import check_overrides, config_overrides, parse_seeds, worker_pool, write_json


ARMS = ("with_ltm", "without_ltm", "without_memory")
# On request (--arms): the models' LTM seeds without the LTM of evolved behaviours, to
# tell the two apart under `behavior.selection = "evolved"`.
EXTRA_ARMS = ("without_behavior_ltm",)
MEASURES = {"play_samples": "", "fresh_samples": "_fresh_samples", "stm": "_stm_fitness"}   # key suffixes
OBTAINED_OVER = 20   # iterations back on play over which the obtained satisfaction is averaged


def _forget_contexts(conf):
    """The memory's configuration with no STM resuming a motivation."""
    from mdb.lab import replace_config

    def plain(stm):
        return replace_config(stm, resume_context=False) if stm.resume_context else stm

    return replace_config(conf, stm=plain(conf.stm), stm_models={m: plain(c) for m, c in conf.stm_models.items()})


def recovery(config: str, seed: int, arm: str, phases: tuple[int, int, int],
             settings: list[str] | None = None) -> dict[str, int | None]:
    """Iterations after the return to play until the satisfaction model is back, by each
    measure (None: not within the phase)."""
    from mdb.genome import mse
    from mdb.lab import InProcessRun, replace_config
    from services.dms.core import ScheduleEntry

    play1, energy, play2 = phases
    schedule = [ScheduleEntry(at=0, motivation="play"), ScheduleEntry(at=play1, motivation="energy"),
                ScheduleEntry(at=play1 + energy, motivation="play")]

    overrides = config_overrides(settings)

    def edit(name, conf):
        conf = overrides(name, conf)
        if name == "dms":
            return replace_config(conf, motivation_schedule=schedule)
        if hasattr(conf, "seed_on_motivation"):
            return replace_config(conf, seed_on_motivation=arm in ("with_ltm", "without_behavior_ltm"))
        if arm == "without_memory" and hasattr(conf, "stm_models"):
            return _forget_contexts(conf)
        if hasattr(conf, "controller"):   # the behaviour: its LTM of evolved controllers
            return replace_config(conf, controller__ltm=arm == "with_ltm")
        return conf

    with InProcessRun(config, seed=seed, edit=edit) as run:
        models = run.behavior.models
        first, currents = [], []
        for _ in range(play1):
            first.append(run.step())
            currents.append(models.get("s_satisfaction"))
        slot = models.slots["s_satisfaction"]
        play_x, play_y = slot.x.copy(), slot.y.copy()

        def on_play(genome) -> float:
            return float("inf") if genome is None else mse(genome, play_x, play_y)

        play_target = 1.5 * float(np.median([on_play(g) for g in currents[-15:]]))
        stm_target = 1.5 * float(np.median([r.fitness["s_satisfaction"] for r in first[-15:]
                                            if "s_satisfaction" in r.fitness]))
        for _ in range(energy):
            run.step()
        back: dict[str, int | None] = {"play_samples": None, "fresh_samples": None, "stm": None}
        seconds, obtained = [], []
        for i in range(1, play2 + 1):
            record = run.step()
            seconds.append(models.get("s_satisfaction"))
            if i <= OBTAINED_OVER and record.satisfaction is not None:
                obtained.append(record.satisfaction)
            if back["stm"] is None and record.fitness.get("s_satisfaction", np.inf) <= stm_target:
                back["stm"] = i
            if back["play_samples"] is None and on_play(models.get("s_satisfaction")) <= play_target:
                back["play_samples"] = i
        # The newest samples of the second play phase, taken after the first `unseen`
        # iterations: the models current until then had not seen them.
        fresh_x, fresh_y = slot.x.copy(), slot.y.copy()
        unseen = play2 - len(fresh_x)

        def on_fresh(genome) -> float:
            return float("inf") if genome is None else mse(genome, fresh_x, fresh_y)

        fresh_target = 1.5 * float(np.median([on_fresh(g) for g in currents[-15:]]))
        back["fresh_samples"] = next((i for i, g in enumerate(seconds[:unseen], 1) if on_fresh(g) <= fresh_target),
                                     None)
        back["fresh_horizon"] = unseen
        back["obtained"] = float(np.mean(obtained)) if obtained else None
        return back


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds, shorter phases")
    ap.add_argument("--seeds", help="A-B or A,B,C (default 0-5; --quick 0-1)")
    ap.add_argument("--config", default="deploy/full.toml", help="the deployment (default: the full experiment)")
    ap.add_argument("--set", action="append", metavar="PROCESS.FIELD=VALUE", dest="settings",
                    help="override a setting of every process whose name starts with PROCESS (TOML value), "
                         "e.g. memory.stm_models.s_satisfaction.per_context=true")
    ap.add_argument("--phases", help="iterations of play, energy, play (default 80,50,60; --quick 50,30,30)")
    ap.add_argument("--arms", help=f"comma-separated arms (default {','.join(ARMS)}; also {','.join(EXTRA_ARMS)})")
    ap.add_argument("--jobs", type=int, default=2, help="processes running seeds side by side")
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args(argv)
    seeds = parse_seeds(ns.seeds) if ns.seeds else ([0, 1] if ns.quick else list(range(6)))
    phases = (50, 30, 30) if ns.quick else (80, 50, 60)
    if ns.phases:
        try:
            phases = tuple(int(p) for p in ns.phases.split(","))
        except ValueError:
            raise SystemExit(f"--phases {ns.phases!r}: expected three integers, e.g. 150,50,60") from None
        if len(phases) != 3 or min(phases) < 20:
            raise SystemExit(f"--phases {ns.phases!r}: expected three phases of at least 20 iterations")
    check_overrides(ns.settings, ns.config)  # a malformed --set fails here, not in a worker
    arms = tuple(ns.arms.split(",")) if ns.arms else ARMS
    unknown = [a for a in arms if a not in (*ARMS, *EXTRA_ARMS)]
    if unknown:
        raise SystemExit(f"--arms: unknown {unknown}; expected some of {list((*ARMS, *EXTRA_ARMS))}")
    t0 = time.perf_counter()
    jobs = [(ns.config, seed, arm, phases, ns.settings) for seed in seeds for arm in arms]
    with worker_pool(max(1, ns.jobs)) as pool:
        results = list(pool.map(recovery, *zip(*jobs)))
    out: dict = {"config": ns.config, "settings": ns.settings or [], "phases_play_energy_play": list(phases),
                 "seeds": seeds, **{arm + suffix: [] for arm in arms for suffix in MEASURES.values()}}
    for arm in arms:
        out[f"{arm}_obtained_satisfaction"] = []
    for (_, seed, arm, _, _), r in zip(jobs, results):
        for measure, suffix in MEASURES.items():
            out[arm + suffix].append(r[measure])
        out[f"{arm}_obtained_satisfaction"].append(r["obtained"])
        out["fresh_horizon_iterations"] = r["fresh_horizon"]
        print(f"seed {seed} {arm}: back on the play samples after {r['play_samples']} iterations "
              f"(on fresh play samples: {r['fresh_samples']}; on the STM: {r['stm']}); "
              f"satisfaction obtained over the first {OBTAINED_OVER} back: {r['obtained']}")
    caps = {"": phases[2] + 1, "_fresh_samples": out["fresh_horizon_iterations"] + 1, "_stm_fitness": phases[2] + 1}

    def capped(xs: list[int | None], suffix: str) -> list[int]:
        return [caps[suffix] if x is None else x for x in xs]

    for arm in arms:
        for suffix in MEASURES.values():
            out[f"median_recovery_iterations_{arm}{suffix}"] = float(np.median(capped(out[arm + suffix], suffix)))
    for arm in arms:
        values = [v for v in out[f"{arm}_obtained_satisfaction"] if v is not None]
        out[f"median_obtained_satisfaction_{arm}"] = float(np.median(values)) if values else None
    for base in [a for a in arms if a != "with_ltm" and "with_ltm" in arms]:
        for suffix in ("", "_fresh_samples"):
            ratios = [b / a for a, b in zip(capped(out["with_ltm" + suffix], suffix), capped(out[base + suffix], suffix))]
            tag = base.removeprefix("without_") + suffix
            out[f"seeds_at_least_2x_faster_with_ltm_than_{tag}"] = [s for s, r in zip(seeds, ratios) if r >= 2.0]
            out[f"seeds_slower_with_ltm_than_{tag}"] = [s for s, r in zip(seeds, ratios) if r < 1.0]
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    print(f"\nRecovery of the satisfaction model after returning to play ({len(seeds)} seeds; not back within "
          f"the phase counts as {caps['']}, within the {caps['_fresh_samples'] - 1} iterations of the fresh "
          f"measure as {caps['_fresh_samples']}); median iterations and seeds at least 2x faster with the LTM:")
    print(f"{'arm':<22}{'play samples':>14}{'fresh samples':>15}{'STM':>6}{'2x (play)':>11}{'2x (fresh)':>12}"
          f"{'obtained':>10}")
    for arm in arms:
        m = [out[f"median_recovery_iterations_{arm}{suffix}"] for suffix in MEASURES.values()]
        tag = arm.removeprefix("without_")
        compared = arm != "with_ltm" and "with_ltm" in arms
        two = (f"{len(out[f'seeds_at_least_2x_faster_with_ltm_than_{tag}'])}/{len(seeds)}" if compared else "",
               f"{len(out[f'seeds_at_least_2x_faster_with_ltm_than_{tag}_fresh_samples'])}/{len(seeds)}"
               if compared else "")
        got = out[f"median_obtained_satisfaction_{arm}"]
        print(f"{arm:<22}{m[0]:>14.0f}{m[1]:>15.0f}{m[2]:>6.0f}{two[0]:>11}{two[1]:>12}"
              f"{'-' if got is None else f'{got:.3f}':>10}")
    print(f"({out['wall_s']} s)")
    if ns.json:
        write_json(ns.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The DMS: does object Q-learning learn which skill to choose?

Each seed runs the full experiment (default deploy/full.toml: drives for play and energy, a
battery that goes flat within the run unless the robot recharges, the dock, Q-learning over
chase_ball / recharge / rest) in lockstep on the services' own code (mdb.lab), three times:
with the learned DMS (`policy = "q"`), with a uniform-random skill choice and with the
hand-written oracle policy (recharge when energy dominates, chase when play does, rest
otherwise, or the skill `[dms] oracle_skills` names for a motivation: the full experiment's
oracle recharges when rested, standing still once the battery is full). Per seed: mean
wellbeing over the second half for each policy, and beside it the mean comfort
(`comfort_second_half`: 1 - the mean of the drives raised to `dms.reward_exponent`, what
the Q update's reward is the change of, so that each policy is also scored as the learner
scores it); `normalized_wellbeing` = (learned - random) / (oracle - random); iterations
with a flat battery; the greedy Q policy in each visited state against the oracle's choice
(`policy_agreement`; by iterations, `iteration_agreement`: the share of the visited
iterations on which the learner's choice is the oracle's), with the Q updates the greedy skill has had there (`greedy_updates`;
0: never tried, greedy on its initial value); skill switches per 100 iterations; each
skill's runs by what ended them (`skill_endings`: its period, a catch, its max_iterations,
its becoming blocked, an interruption); with `[dms] values = "drive_model"` the iteration
the drive model began to choose (`planning_from_iteration`); the share of the learned
policy's own choices (the drive model once it plans, the Q tables once they exploit) that
were the oracle's at that moment (`choice_agreement`; each greedy row also has its state's
`choices`, the most frequent one, `chosen`, and `choices_agreeing`). Over all seeds: the
visited states where the greedy policy differs from the oracle's (`states_disagreeing`)
and how many of those are on a skill never tried there, and the seeds on which most of the
learned policy's choices were the oracle's in every state where it chose
(`seeds_choosing_as_oracle`).

    python bench/dms.py [--quick] [--seeds A-B] [--iterations N] [--config FILE]
                        [--set PROCESS.FIELD=VALUE ...] [--json PATH] [--jobs N]
                        [--baselines PATH]

``--baselines PATH`` (repeatable) takes the random and oracle runs from earlier results of the same
deployment, iterations and seeds, and runs the learned DMS only: for variants of the
Q-learning (``--set dms.q.FIELD=...``, ``dms.state_in_view=...``, ``dms.state_levels=...``,
``dms.rested_levels=...``, ``dms.reward_exponent=...``, ``dms.reward_knee=...``, ``dms.reward=...``,
``dms.deficit_cost=...``, ``dms.shaping_discounted=...``, ``dms.q_tables=...``, ``dms.values=...``,
``dms.drive_model.FIELD=...``), which the two baselines do not use; any other
setting must be the same as in PATH.
"""

from __future__ import annotations

import argparse
import math
import time
from collections import Counter

import numpy as np

from benchlib import check_overrides, config_overrides, parse_seeds, worker_pool, write_json

POLICIES = ("q", "random", "oracle")


def run_policy(config: str, seed: int, policy: str, iterations: int, settings: list[str] | None = None) -> dict:
    """One lockstep run of ``config`` with the DMS's ``policy``: its DMS summary and catches."""
    from mdb.lab import InProcessRun, replace_config

    t0 = time.perf_counter()
    overrides = config_overrides(settings)

    def edit(name, conf):
        conf = overrides(name, conf)
        return replace_config(conf, policy=policy) if hasattr(conf, "policy") else conf
    with InProcessRun(config, seed=seed, edit=edit) as run:
        if run.dms is None:
            raise SystemExit(f"{config}: the deployment has no DMS service")
        run.run(iterations)
        summary = run.dms.summary()
        summary["catches"] = len(run.catches())
        summary["battery_end"] = run.world.battery
    summary["wall_s"] = round(time.perf_counter() - t0, 1)
    return summary


def _median(values: list[float | None]) -> float | None:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.median(finite)) if finite else None


def _mean(values: list[float | None]) -> float | None:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds x 150 iterations (under a minute on 2 cores)")
    ap.add_argument("--seeds", help="A-B or A,B,C (default 0-5; --quick 0-1)")
    ap.add_argument("--iterations", type=int, help="iterations per run (default 1000; --quick 150)")
    ap.add_argument("--config", default="deploy/full.toml", help="deployment file (default: the full experiment)")
    ap.add_argument("--set", action="append", metavar="PROCESS.FIELD=VALUE", dest="settings",
                    help="override a setting of every process whose name starts with PROCESS (TOML value)")
    ap.add_argument("--jobs", type=int, help="worker processes (default: one per CPU)")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--baselines", metavar="PATH", action="append",
                    help="reuse the random and oracle runs of this result (for --set variants of "
                         f"{', '.join(LEARNED_ONLY)}; repeatable)")
    ns = ap.parse_args(argv)
    seeds = parse_seeds(ns.seeds or ("0-1" if ns.quick else "0-5"))
    iterations = ns.iterations or (150 if ns.quick else 1000)
    jobs = ns.jobs or max(1, len(__import__("os").sched_getaffinity(0)))
    check_overrides(ns.settings, ns.config)  # a malformed --set fails here, not in a worker
    t0 = time.perf_counter()
    reused = load_baselines(ns.baselines, ns.config, iterations, seeds, ns.settings) if ns.baselines else {}
    work = [(seed, policy) for seed in seeds for policy in POLICIES if (seed, policy) not in reused]
    with worker_pool(jobs) as pool:
        futures = {w: pool.submit(run_policy, ns.config, w[0], w[1], iterations, ns.settings) for w in work}
        runs = {**reused, **{w: f.result() for w, f in futures.items()}}
    per_seed = []
    for seed in seeds:
        by = {p: runs[(seed, p)] for p in POLICIES}
        w = {p: by[p]["wellbeing"]["second_half"] for p in POLICIES}
        span = w["oracle"] - w["random"]
        normalized = (w["q"] - w["random"]) / span if abs(span) > 1e-9 else None
        per_seed.append({"seed": seed, "wellbeing_second_half": w, "normalized_wellbeing": normalized,
                         # Older result files, reused as baselines, have no comfort: None.
                         "comfort_second_half": {p: by[p].get("comfort", {}).get("second_half") for p in POLICIES},
                         "flat_battery_iterations": {p: by[p]["flat_battery_iterations"] for p in POLICIES},
                         "policy_agreement": by["q"]["policy_agreement"],
                         # Older result files, reused as baselines, have none: None.
                         "iteration_agreement": by["q"].get("iteration_agreement"),
                         # The learned policy's own choices (older result files have none: None).
                         "choice_agreement": by["q"].get("choice_agreement"),
                         "skill_switches_per_100": {p: by[p]["skill_switches_per_100"] for p in POLICIES},
                         "catches": {p: by[p]["catches"] for p in POLICIES},
                         "battery_end": {p: by[p]["battery_end"] for p in POLICIES},
                         "skills_per_motivation": by["q"]["skills_per_motivation"],
                         "greedy_policy": by["q"]["greedy_policy"],
                         "exploiting_from_iteration": by["q"]["exploiting_from_iteration"],
                         # Older result files have none: None.
                         "planning_from_iteration": by["q"].get("planning_from_iteration"),
                         "skill_rewards": {p: by[p]["skill_rewards"] for p in POLICIES},
                         # Older result files, reused as baselines, have no endings: {}.
                         "skill_endings": {p: by[p].get("skill_endings", {}) for p in POLICIES},
                         "wall_s": sum(by[p]["wall_s"] for p in POLICIES)})
    result = {"config": ns.config, "settings": ns.settings or [], "seeds": seeds, "iterations": iterations,
              "baselines_from": ns.baselines or [], **summarize(per_seed),
              "wall_s": round(time.perf_counter() - t0, 1), "per_seed": per_seed}
    report(result)
    if ns.json:
        write_json(ns.json, result)
    return 0


# Settings only the learned policy reads: the random and oracle runs are the same to the digit
# under any value of them (checked for state_in_view, which shapes the Q state alone).
LEARNED_ONLY = ("dms.q.", "dms.values=", "dms.drive_model.", "dms.state_in_view=", "dms.state_levels=",
                "dms.rested_levels=", "dms.reward_exponent=", "dms.reward_knee=", "dms.reward=", "dms.deficit_cost=",
                "dms.shaping_discounted=", "dms.q_tables=", "dms.oracle_motivations=")


def _compared_settings(settings: list[str] | None) -> list[str]:
    """The settings that must match for the random and oracle runs to be reused."""
    return sorted(x for x in settings or [] if not x.strip().startswith(LEARNED_ONLY))


def load_baselines(paths: list[str], config: str, iterations: int, seeds: list[int],
                   settings: list[str] | None) -> dict[tuple[int, str], dict]:
    """The random and oracle runs of the results at ``paths`` as run_policy summaries, once
    each is checked to be the same experiment but for the Q-learning's settings."""
    import json

    by_seed = {}
    for path in paths:
        try:
            old = json.loads(open(path).read())
        except (OSError, ValueError) as exc:
            raise SystemExit(f"--baselines {path}: {exc}") from None
        mismatch = [f"{what} {theirs!r} (here {ours!r})" for what, theirs, ours in [
            ("config", old.get("config"), config), ("iterations", old.get("iterations"), iterations),
            (f"settings other than {', '.join(LEARNED_ONLY)}", _compared_settings(old.get("settings")),
             _compared_settings(settings))] if theirs != ours]
        if mismatch:
            raise SystemExit(f"--baselines {path}: not the same experiment: " + "; ".join(mismatch))
        by_seed.update({r["seed"]: r for r in old.get("per_seed", [])})
    missing = [s for s in seeds if s not in by_seed]
    if missing:
        raise SystemExit(f"--baselines: no runs of seeds {missing} in {paths}")
    out = {}
    for seed in seeds:
        r = by_seed[seed]
        for p in ("random", "oracle"):
            out[(seed, p)] = {"wellbeing": {"second_half": r["wellbeing_second_half"][p]},
                              "comfort": {"second_half": r.get("comfort_second_half", {}).get(p)},
                              "flat_battery_iterations": r["flat_battery_iterations"][p],
                              "skill_switches_per_100": r["skill_switches_per_100"][p],
                              "catches": r["catches"][p], "battery_end": r["battery_end"][p],
                              "skill_rewards": r["skill_rewards"][p],
                              "skill_endings": r.get("skill_endings", {}).get(p, {}), "wall_s": 0.0}
    return out


# The oracle policy must beat random choice by this much for a seed's normalized wellbeing
# to mean anything (a ratio of two small differences is noise).
MIN_SPAN = 0.05


def summarize(per_seed: list[dict]) -> dict:
    for r in per_seed:
        w = r["wellbeing_second_half"]
        r["oracle_beats_random"] = w["oracle"] - w["random"] >= MIN_SPAN
    valid = [r for r in per_seed if r["oracle_beats_random"]]
    # Where the greedy policy and the oracle's differ; some of those greedy skills were never
    # tried in that state (greedy on their initial Q value, nothing learned).
    wrong = [g for r in per_seed for g in r["greedy_policy"] if g["greedy"] != g["oracle"]]
    return {"median_normalized_wellbeing": _median([r["normalized_wellbeing"] for r in per_seed]),
            "seeds_where_oracle_beats_random": [r["seed"] for r in valid],
            "median_normalized_wellbeing_where_valid": _median([r["normalized_wellbeing"] for r in valid]),
              "median_policy_agreement": _median([r["policy_agreement"] for r in per_seed]),
              "median_iteration_agreement": _median([r.get("iteration_agreement") for r in per_seed]),
              "median_choice_agreement": _median([r.get("choice_agreement") for r in per_seed]),
              # Seeds on which, in every state where the learned policy chose, most of its
              # choices were the oracle's: the goal's agreement judged by what the robot did.
              "seeds_choosing_as_oracle": sum(
                  all(2 * g["choices_agreeing"] > g["choices"] for g in r["greedy_policy"] if g.get("choices"))
                  and any(g.get("choices") for g in r["greedy_policy"]) for r in per_seed),
              # The iteration the drive model began to choose (values = "drive_model"; None
              # where it never did, or in result files older than the figure).
              "median_planning_from_iteration": _median([r.get("planning_from_iteration") for r in per_seed]),
              # How near a tie the disagreeing states are: the mean, over them, of the share of
              # their iterations on which the two would choose the same, and of the value the
              # learner expects to gain by differing (the Q update's reward).
              "disagreeing_states_agreeing": _mean([g.get("agreeing") for g in wrong]),
              "disagreeing_states_value_gap": _mean([g.get("value_gap") for g in wrong]),
              "states_disagreeing": len(wrong),
              "states_disagreeing_never_tried": sum(g.get("greedy_updates") == 0 for g in wrong),
              "flat_battery_iterations": {p: int(sum(r["flat_battery_iterations"][p] for r in per_seed))
                                          for p in POLICIES},
              "median_wellbeing_second_half": {p: _median([r["wellbeing_second_half"][p] for r in per_seed])
                                               for p in POLICIES},
              "median_comfort_second_half": {p: _median([r.get("comfort_second_half", {}).get(p) for r in per_seed])
                                             for p in POLICIES},
              "median_skill_switches_per_100": {p: _median([r["skill_switches_per_100"][p] for r in per_seed])
                                                for p in POLICIES},
              "skill_rewards": {p: pooled_rewards([r["skill_rewards"][p] for r in per_seed]) for p in POLICIES},
              "skill_endings": {p: pooled_endings([r["skill_endings"][p] for r in per_seed]) for p in POLICIES}}


def pooled_endings(per_seed: list[dict]) -> dict:
    """Per skill, how many of its runs each ending ended (Dms.endings), summed over seeds."""
    pooled: dict[str, Counter] = {}
    for endings in per_seed:
        for skill, whys in endings.items():
            pooled.setdefault(skill, Counter()).update(whys)
    return {s: dict(sorted(w.items())) for s, w in sorted(pooled.items())}


def pooled_rewards(per_seed: list[dict]) -> dict:
    """Each (motivation, skill)'s runs, mean reward and mean length over every seed's runs."""
    pooled: dict[str, dict[str, dict]] = {}
    for rewards in per_seed:
        for motivation, skills in rewards.items():
            for skill, r in skills.items():
                acc = pooled.setdefault(motivation, {}).setdefault(skill, {"runs": 0, "reward": 0.0, "iterations": 0.0})
                acc["runs"] += r["runs"]
                acc["reward"] += r["mean_reward"] * r["runs"]
                acc["iterations"] += r["mean_iterations"] * r["runs"]
    return {m: {s: {"runs": a["runs"], "mean_reward": a["reward"] / a["runs"],
                    "mean_iterations": a["iterations"] / a["runs"]} for s, a in sorted(skills.items())}
            for m, skills in sorted(pooled.items())}


def report(result: dict) -> None:
    per_seed = result["per_seed"]
    fmt = lambda v, spec=".3f": "-" if v is None else format(v, spec)  # noqa: E731
    print(f"\nDMS, {result['config']}, lockstep on the services' code: {len(per_seed)} seed(s) x "
          f"{result['iterations']} iterations")
    print(f"{'seed':>4} {'wellbeing q':>12} {'random':>8} {'oracle':>8} {'normalized':>11} {'flat q/rnd/orc':>16}"
          f" {'agreement':>10} {'switches/100':>13} {'catches q/rnd/orc':>18}")
    for r in per_seed:
        w, f, c = r["wellbeing_second_half"], r["flat_battery_iterations"], r["catches"]
        print(f"{r['seed']:>4} {fmt(w['q']):>12} {fmt(w['random']):>8} {fmt(w['oracle']):>8} "
              f"{fmt(r['normalized_wellbeing'], '+.2f'):>11} {f['q']:>5}/{f['random']}/{f['oracle']:<6} "
              f"{fmt(r['policy_agreement'], '.2f'):>10} {fmt(r['skill_switches_per_100']['q'], '.1f'):>13} "
              f"{c['q']:>8}/{c['random']}/{c['oracle']}")
    print(f"median normalized wellbeing {fmt(result['median_normalized_wellbeing'], '+.2f')} "
          f"(0: random choice, 1: the oracle policy); median policy agreement "
          f"{fmt(result['median_policy_agreement'], '.2f')}; flat-battery iterations (all seeds) "
          + ", ".join(f"{p} {n}" for p, n in result["flat_battery_iterations"].items())
          + f" ({result.get('wall_s', '-')} s)")
    comfort = result["median_comfort_second_half"]
    print("median comfort of the second half (what the Q reward is the change of: 1 - the mean of the drives "
          "raised to dms.reward_exponent; the wellbeing at 1): " + ", ".join(f"{p} {fmt(v)}" for p, v in comfort.items()))
    print(f"visited states (all seeds) where the greedy policy differs from the oracle's: "
          f"{result['states_disagreeing']}, in {result['states_disagreeing_never_tried']} of them on a skill "
          "never tried there (its initial Q value)")
    print(f"  the learner's choice is the oracle's on {fmt(result.get('median_iteration_agreement'), '.2f')} of "
          f"the visited iterations (median over seeds); in the disagreeing states on "
          f"{fmt(result.get('disagreeing_states_agreeing'), '.2f')} of theirs, the learner expecting to gain "
          f"{fmt(result.get('disagreeing_states_value_gap'), '.4f')} by differing (mean)")
    if result.get("median_choice_agreement") is not None:
        print(f"  the learned policy's own choices were the oracle's on {fmt(result['median_choice_agreement'], '.2f')} "
              f"of them (median over seeds); most of them in every state where it chose on "
              f"{result['seeds_choosing_as_oracle']}/{len(per_seed)} seeds")
    if result.get("median_planning_from_iteration") is not None:
        print(f"  the drive model chose from iteration {fmt(result['median_planning_from_iteration'], '.0f')} on "
              "(median over seeds)")
    print("reward (the Q update's: the change of wellbeing, or of the drives' powers with dms.reward_exponent, "
          "minus dms.deficit_cost times their deficits, or minus the deficits alone with dms.reward=\"cost\") "
          "per ended skill run, all seeds: runs, mean reward, mean length")
    for policy, rewards in result["skill_rewards"].items():
        print(f"  {policy:>6}: " + "; ".join(
            f"{m}/{s} {r['runs']} {r['mean_reward']:+.3f} {r['mean_iterations']:.0f}it"
            for m, skills in rewards.items() for s, r in skills.items()))
    print("skill runs by what ended them (all seeds):")
    for policy, endings in result["skill_endings"].items():
        print(f"  {policy:>6}: " + ("; ".join(f"{s} " + ", ".join(f"{why} {n}" for why, n in whys.items())
                                             for s, whys in endings.items()) or "-"))
    valid = result["seeds_where_oracle_beats_random"]
    if len(valid) < len(per_seed):
        print(f"WARNING: the oracle policy beats random choice by >= {MIN_SPAN} wellbeing on "
              f"{len(valid)}/{len(per_seed)} seeds only; elsewhere the normalized figure is noise "
              f"(median where valid: {fmt(result['median_normalized_wellbeing_where_valid'], '+.2f')})")


if __name__ == "__main__":
    raise SystemExit(main())

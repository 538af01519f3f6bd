"""A motivation change mid-run (the MDB paper, section IV): only the satisfaction model
fails and re-adapts; the world models, which do not depend on what the robot wants, stay
good. The full experiment's own services in lockstep in one process (mdb.lab), with the
DMS's motivation scripted: play, then energy from iteration 81 on."""

from __future__ import annotations

import numpy as np

from mdb.lab import InProcessRun, replace_config
from services.dms.core import ScheduleEntry

CHANGE_AT = 81


def schedule(name, conf):
    if name == "dms":
        return replace_config(conf, motivation_schedule=[ScheduleEntry(at=0, motivation="play"),
                                                         ScheduleEntry(at=CHANGE_AT, motivation="energy")])
    return conf


def test_satisfaction_error_jumps_and_recovers_while_world_models_stay_low():
    from mdb.genome import mse

    with InProcessRun("deploy/full.toml", seed=2, edit=schedule) as run:
        records = run.run(CHANGE_AT)
        play_model = run.behavior.models.get("s_satisfaction")    # the model of play, at the change
        records += run.run(160 - CHANGE_AT)
        energy = run.behavior.models.slots["s_satisfaction"]       # energy's samples, at the end
        energy_model = energy.current
        satisfaction_island = next(rt for name, rt in run.runtimes.items() if name.endswith("satisfaction"))
        # Seeded from the LTM at the change, and again once half its STM is the new context's.
        assert satisfaction_island.counter("ltm_seedings.motivation") == 1
        assert satisfaction_island.counter("ltm_seedings.turnover") == 1
    before = [r for r in records if r.seq < CHANGE_AT]
    after = [r for r in records if r.seq >= CHANGE_AT]
    assert {r.motivation for r in before[5:]} == {"play"} and {r.motivation for r in after[2:]} == {"energy"}
    assert energy.motivation == "energy" and len(energy.x) >= 10

    # The satisfaction model of play fails on what the robot now feels under energy, and
    # the re-adapted model fits it. (Judged on the samples, not on the evolver's fitness:
    # the shipped satisfaction STM holds one motivation, so right after the change the
    # evolver fits one or two energy samples, a fitness that says nothing.)
    failed, readapted = mse(play_model, energy.x, energy.y), mse(energy_model, energy.x, energy.y)
    assert failed > 3 * readapted and readapted < 0.05, (failed, readapted)

    def series(rs, model):
        return np.array([r.fitness[model] for r in rs if model in r.fitness])

    for world in ("w_ball_angle", "w_ball_distance"):
        w_before, w_after = series(before, world)[-10:], series(after, world)
        # No jump from the change: the peak after it within 3x of the peak just before (a world
        # model's error moves a little from version to version, the change or not).
        assert w_after[:8].max() < 3 * max(w_before.max(), 1e-4), world

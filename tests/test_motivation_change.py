"""A motivation change mid-run (seed 000, IV): only the satisfaction model fails and
re-adapts; the world models, which do not depend on what the robot wants, stay good.
Real components composed in lockstep in one process (services/lockstep.py)."""

from __future__ import annotations

import numpy as np

from mdb.division import DivisionConfig
from services.lockstep import Lockstep, LockstepConfig

FULL = DivisionConfig(action_inputs=["angular_speed"], internal=False, satisfaction_gating=False,
                      max_change={"ball_distance": 0.3, "dock_distance": 0.3},
                      satisfaction_inputs=["ball_distance", "ball_angle", "ball_visible",
                                           "dock_distance", "dock_angle", "dock_visible"])


def test_satisfaction_error_jumps_and_recovers_while_world_models_stay_low():
    run = Lockstep(LockstepConfig(seed=2, division=FULL), motivation="play")
    try:
        before = [run.step() for _ in range(80)]
        run.set_motivation("energy")     # the DMS's dominant motivation changes: recharge
        after = [run.step() for _ in range(80)]
    finally:
        run.close()

    def series(records, model):
        return np.array([r.fitness[model] for r in records if model in r.fitness])

    s_before, s_after = series(before, "s_satisfaction")[-10:], series(after, "s_satisfaction")
    jump, settled = s_after[:8].max(), s_after[-10:].mean()
    assert jump > 3 * s_before.mean()                 # the satisfaction model fails...
    assert settled < 0.5 * jump                       # ...and re-adapts
    for world in ("w_ball_angle", "w_ball_distance"):
        w_before, w_after = series(before, world)[-10:], series(after, world)
        assert w_after[:8].max() < 3 * max(w_before.mean(), 1e-4), world   # no jump from the change

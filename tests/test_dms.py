"""The DMS's drives, skills and satisfaction (pure), and its Q tables in SQLite."""

from __future__ import annotations

import numpy as np
import pytest

from mdb.messages import Perception
from services.dms.core import Dms, DmsConfig, satisfaction
from services.dms.store import QStore


def perception(seq, battery=0.9, ball=(1.0, 0.2), dock=None):
    sensors = {"battery": battery, "ball_distance": ball[0] if ball else 0.0, "ball_angle": ball[1] if ball else 0.0,
               "dock_distance": dock[0] if dock else 0.0, "dock_angle": dock[1] if dock else 0.0}
    return Perception(seq=seq, stamp=seq * 0.8, sensors=sensors, visible={"ball": ball is not None, "dock": dock is not None})


def test_satisfaction_is_highest_near_and_in_front_of_the_target():
    c = DmsConfig()
    near = satisfaction("play", perception(0, ball=(0.3, 0.0)), c)
    far = satisfaction("play", perception(0, ball=(2.5, 0.0)), c)
    side = satisfaction("play", perception(0, ball=(0.3, 1.2)), c)
    assert near > far and near > side and 0.0 <= far <= 1.0
    assert satisfaction("play", perception(0, ball=None), c) == 0.0
    assert satisfaction("energy", perception(0, dock=(0.4, 0.0)), c) > 0.8
    assert satisfaction("rest", perception(0, ball=None), c) == 1.0   # rest is satisfied whatever is seen


def test_low_battery_makes_energy_dominant_and_interrupts_the_active_skill():
    dms = Dms(DmsConfig(decision_every=1000))
    skill, _ = dms.step(perception(1, battery=0.95))
    assert dms.dominant() == "play"
    assert dms.states[skill.name] == "activated"
    skill2, changed = dms.step(perception(2, battery=0.2))        # energy drive 0.8 > play
    assert dms.dominant() == "energy"
    assert dms.q.updates == 1                                     # interrupted: learned, chose again
    assert dms.wellbeing() < 0.6


def test_recharge_is_blocked_with_a_full_battery():
    dms = Dms(DmsConfig(decision_every=1))
    for seq in range(50):
        skill, _ = dms.step(perception(seq, battery=1.0))
        assert skill.name != "recharge"
        assert dms.states["recharge"] == "blocked"


def test_catching_relieves_the_play_drive():
    dms = Dms(DmsConfig())
    dms.step(perception(0))
    before = dms.drives["play"]
    dms.step(perception(1, ball=(0.2, 0.1)))
    assert dms.drives["play"] < before


def test_fixed_motivation_is_the_paper_faithful_mode():
    dms = Dms(DmsConfig(fixed_motivation="play"))
    for seq in range(30):
        skill, changed = dms.step(perception(seq, battery=0.1))
        assert (skill.name, changed) == ("chase_ball", False)
    assert dms.q.updates == 0


def test_q_tables_survive_a_restart(tmp_path):
    dms = Dms(DmsConfig(decision_every=1))
    for seq in range(20):
        dms.step(perception(seq, battery=0.9 - 0.03 * seq))
    store = QStore(tmp_path / "q.sqlite")
    store.save(dms.q)
    store.close()
    again = Dms(DmsConfig())
    assert QStore(tmp_path / "q.sqlite").load(again.q)
    for t in dms.q.q:
        np.testing.assert_array_equal(again.q.q[t], dms.q.q[t])
    assert (again.q.alpha, again.q.updates) == pytest.approx((dms.q.alpha, dms.q.updates))

"""A search that finds the robot pressed against an obstacle turns standing
(``[behavior.undecided] stand_when``): walking on while it turned, a robot that had docked
stayed held against the dock with the ball behind it."""

from __future__ import annotations

import math

import pybullet as p
import pytest

from mdb.lab import InProcessRun, replace_config
from services.behavior.selection import UndecidedConfig
from services.dms.core import ScheduleEntry

pytestmark = pytest.mark.system

WALK = 0.1   # the full experiment's linear speed (the actuator's default)


def _edit(stand_when: str):
    def edit(name, conf):
        if name == "dms":   # play all along: every search is the chase's
            return replace_config(conf, motivation_schedule=[ScheduleEntry(at=0, motivation="play")])
        if hasattr(conf, "undecided"):
            return replace_config(conf, undecided__stand_when=stand_when)
        return conf
    return edit


def _press_against_the_dock(run: InProcessRun) -> None:
    """The robot facing the dock, its nose on it, the ball behind it."""
    w = run.world
    dx, dy = w.config.dock_xy
    z = p.getBasePositionAndOrientation(w.robot, physicsClientId=w.client)[0][2]
    x = dx + w.config.dock_radius + 0.13
    p.resetBasePositionAndOrientation(w.robot, (x, dy, z), p.getQuaternionFromEuler((0, 0, math.pi)),
                                      physicsClientId=w.client)
    p.resetBaseVelocity(w.robot, (0, 0, 0), (0, 0, 0), physicsClientId=w.client)
    p.resetBasePositionAndOrientation(w.ball, (x + 1.3, dy, w.config.ball_radius), (0, 0, 0, 1),
                                      physicsClientId=w.client)


def test_a_search_pressed_against_the_dock_turns_standing_until_it_is_free():
    with InProcessRun("deploy/full.toml", seed=0, edit=_edit("bump")) as run:
        run.run(60)   # past the exploration: the satisfaction model decides, or searches
        _press_against_the_dock(run)
        standing, freed = 0, None
        for i in range(40):
            bumped = run.frame.sensors["bump"] > 0.5
            r = run.step()
            if r.why == "search" and bumped:
                standing += 1
                assert r.action["linear_speed"] == 0.0, r
            else:   # a search in the open, or a decision: it walks on
                assert r.action["linear_speed"] == WALK, r
            if standing and run.frame.sensors["bump"] < 0.5:
                freed = i
                break
        assert standing >= 1
        assert freed is not None, "the robot stayed against the dock"
        assert run.behavior.rt.counter("searches_standing") == standing


def test_without_stand_when_every_search_walks_on():
    with InProcessRun("deploy/full.toml", seed=0, edit=_edit("")) as run:
        run.run(60)
        _press_against_the_dock(run)
        searches = 0
        for _ in range(10):
            r = run.step()
            searches += r.why == "search"
            assert r.action["linear_speed"] == WALK, r
        assert searches


def test_a_search_stands_only_when_it_is_one():
    with pytest.raises(ValueError, match="stand_when.*scan"):
        UndecidedConfig(mode="random", stand_when="bump")
    assert UndecidedConfig(mode="scan", stand_when="bump").stand_when == "bump"


def test_standing_on_a_sensor_the_robot_lacks_is_refused_by_name():
    with pytest.raises(ValueError, match="undecided.stand_when: 'whisker' is not a sensor of the robot"):
        with InProcessRun("deploy/full.toml", seed=0, edit=_edit("whisker")):
            pass

"""Skills that hold actuators (the full experiment's rest stands still): the DMS tells the
behaviour with each iteration's motivation, the behaviour commands them instead of
imagining, and the world models take no sample of a transition they do not model."""

from __future__ import annotations

import pytest

from mdb import keys
from mdb.lab import InProcessRun
from mdb.messages import Motivation
from services.dms.core import DmsConfig, SkillConfig

pytestmark = pytest.mark.system


def test_a_resting_robot_stands_still_and_the_world_models_learn_nothing_from_it():
    with InProcessRun("deploy/full.toml", seed=0) as run:
        records, standing = [], []
        # A search pressed against an obstacle stands too, where [behavior.undecided]
        # stand_when names the bump sensor.
        stand_when = run.behavior.conf.undecided.stand_when
        for _ in range(150):
            bumped = bool(stand_when) and run.frame.sensors[stand_when] > 0.5
            records.append(run.step())
            standing.append(records[-1].why == "search" and bumped)
        rest = [r for r in records if r.skill == "rest"]
        assert rest and len(rest) < len(records)            # it rests, and it does other things too
        for r, stands in zip(records, standing):
            expected = (0.0, 0.0) if r.skill == "rest" else (0.0 if stands else 0.1, None)
            assert r.action["linear_speed"] == expected[0], r
            if expected[1] is not None:
                assert r.action["angular_speed"] == expected[1], r
        assert run.behavior.summary()["decisions"]["skill"] == len(rest)
        # The pairs that start at an iteration standing (the last one's has no end yet).
        standing_pairs = sum(r.skill == "rest" or stands for r, stands in zip(records[:-1], standing))
        counters = run.service("memory").memory.counters
        for model in ("w_ball_distance", "w_ball_angle", "w_dock_distance", "w_dock_angle", "i_battery"):
            assert counters[f"unmodelled_action.{model}"] == standing_pairs, model


def test_a_hold_the_robot_cannot_take_is_rejected_by_name_and_the_iteration_is_imagined():
    with InProcessRun("deploy/full.toml", seed=0) as run:
        run.run(2)
        b, rt = run.behavior, run.runtimes["behavior"]
        key = keys.motivation(run.deployment.robot)
        pub = run.runtimes["observer"].publisher(key)
        seq = run.frame.seq + 100   # ahead of the DMS: nothing overwrites it
        for actuators, match in (({"jetpack": 1.0}, "actuators.jetpack: not an actuator of the robot"),
                                 ({"linear_speed": 9.0}, r"actuators.linear_speed: 9.0 outside the robot's range")):
            before = rt.status().rejected.get(key, 0)
            pub.put(Motivation(stamp=0.0, seq=seq, motivation="rest", skill="rest", drives={}, wellbeing=1.0,
                               actuators=actuators))
            run.bus.run_until_idle()
            st = rt.status()
            assert st.rejected.get(key) == before + 1
            assert match.split(":")[0] in st.last_error and f"seq {seq}" in st.last_error
            assert b.holds[seq] == {}                       # the iteration is decided as usual
        run.run(3)                                          # and the run goes on


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_a_skill_holding_a_non_finite_value_is_refused_by_name(value):
    with pytest.raises(ValueError, match="actuators.linear_speed"):
        SkillConfig(name="rest", motivation="rest", target="ball", actuators={"linear_speed": value})


def test_the_dms_tells_the_skills_actuators_with_the_motivation():
    conf = DmsConfig(skills=[SkillConfig(name="chase_ball", motivation="play", target="ball"),
                             SkillConfig(name="recharge", motivation="energy", target="dock"),
                             SkillConfig(name="rest", motivation="rest", target="ball",
                                         actuators={"linear_speed": 0.0, "angular_speed": 0.0})])
    from services.dms.core import Dms

    dms = Dms(conf)
    rest = next(s for s in dms.skills if s.name == "rest")
    assert dict(rest.actuators) == {"angular_speed": 0.0, "linear_speed": 0.0}
    assert all(not s.actuators for s in dms.skills if s.name != "rest")
    with pytest.raises(ValueError, match="actuators"):
        Motivation(stamp=0.0, seq=1, motivation="rest", skill="rest", drives={}, wellbeing=1.0,
                   actuators={"linear_speed": float("nan")})

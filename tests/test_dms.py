"""The DMS's drives, skills and satisfaction (pure), and its Q tables in SQLite."""

from __future__ import annotations

import numpy as np
import pytest

from mdb.messages import Perception
from services.dms.core import DriveConfig, Dms, DmsConfig, SkillConfig, drive_cost, satisfaction
from services.dms.qlearning import QConfig
from services.dms.record import DmsRecord, report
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


@pytest.mark.parametrize("relief_interrupts", [True, False])
def test_a_recharge_runs_past_relief_to_a_full_battery_unless_relief_interrupts(relief_interrupts):
    """The oracle recharges under energy (battery 0.75). At 0.85 energy gives way to rest:
    seed 001 interrupts the recharge there; with relief_interrupts = false it runs on until
    the battery is full (recharge blocked) and is judged on the whole charge."""
    dms = Dms(DmsConfig(policy="oracle", decision_every=1000, relief_interrupts=relief_interrupts))
    dms.drives["play"] = 0.0
    assert dms.step(perception(1, battery=0.75))[0].name == "recharge"
    skill, _ = dms.step(perception(2, battery=0.85))
    assert dms.dominant() == "rest"
    if relief_interrupts:
        assert dms.outcomes[("energy", "recharge")][0] == 1 and skill.name != "recharge"
        return
    assert skill.name == "recharge" and not dms.outcomes
    dms.step(perception(3, battery=0.995))                      # full: blocked, so it ends
    (runs, reward, ran), = dms.outcomes.values()
    # energy 0.25 -> 0.005, play grown by two iterations of 0.8 s at 0.004 per s
    assert (runs, ran) == (1, 2) and reward == pytest.approx((0.25 - 0.005 - 2 * 0.8 * 0.004) / 2)


def test_past_relief_a_recharge_is_still_interrupted_by_another_drive():
    dms = Dms(DmsConfig(policy="oracle", decision_every=1000, relief_interrupts=False))
    dms.drives["play"] = 0.0
    dms.step(perception(1, battery=0.75))
    dms.step(perception(2, battery=0.85))                       # rest: runs on
    dms.drives["play"] = 0.5                                     # play dominant
    skill, changed = dms.step(perception(3, battery=0.9))
    assert dms.dominant() == "play" and skill.name == "chase_ball" and changed
    assert dms.outcomes[("energy", "recharge")][0] == 1


def test_recharge_is_blocked_with_a_full_battery():
    dms = Dms(DmsConfig(decision_every=1))
    for seq in range(50):
        skill, _ = dms.step(perception(seq, battery=1.0))
        assert skill.name != "recharge"
        assert dms.states["recharge"] == "blocked"


@pytest.mark.parametrize("includes_blocked", [False, True])
def test_a_skill_blocked_at_the_choices_lends_no_value_to_what_is_learned(includes_blocked):
    """Recharging has paid in every state (its Q values high), but the battery is full: the
    skills chosen now learn what they earn, not what the blocked recharge once did."""
    dms = Dms(DmsConfig(decision_every=1, q=QConfig(initial_q=0.0, replay_sweeps=1,
                                                     value_includes_blocked=includes_blocked)))
    recharge = dms.actions["dock"].index("recharge")
    dms.q.q["dock"][:, recharge] = 5.0
    for seq in range(12):
        dms.step(perception(seq, battery=1.0))
    learned = [dms.q.q[t][:, a] for t in dms.targets for a in range(len(dms.actions[t]))
               if (t, a) != ("dock", recharge)]
    borrowed = max(float(np.abs(v).max()) for v in learned)
    assert (borrowed > 1.0) == includes_blocked     # 0.9 x 5 only when the blocked skill counts
    assert includes_blocked or all(recharge not in t[6]["dock"] for t in dms.q.transitions)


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


@pytest.mark.parametrize("tables", [{}, {"q_tables": "one", "state_in_view": False}])
def test_q_tables_survive_a_restart(tmp_path, tables):
    dms = Dms(DmsConfig(decision_every=1, **tables))
    for seq in range(20):
        dms.step(perception(seq, battery=0.9 - 0.03 * seq))
    store = QStore(tmp_path / "q.sqlite")
    store.save(dms.q)
    store.close()
    again = Dms(DmsConfig(**tables))
    assert QStore(tmp_path / "q.sqlite").load(again.q)
    for t in dms.q.q:
        np.testing.assert_array_equal(again.q.q[t], dms.q.q[t])
    assert (again.q.alpha, again.q.updates) == pytest.approx((dms.q.alpha, dms.q.updates))
    for t in dms.q.visits:   # what the count bonus of exploration reads
        np.testing.assert_array_equal(again.q.visits[t], dms.q.visits[t])
    assert sum(int(n.sum()) for n in again.q.visits.values()) == dms.q.updates


def test_a_q_store_of_other_tables_is_a_clear_error_not_a_silent_fresh_start(tmp_path):
    per_target = Dms(DmsConfig(decision_every=1, state_in_view=False))
    for seq in range(5):
        per_target.step(perception(seq))
    QStore(tmp_path / "q.sqlite").save(per_target.q)
    one = Dms(DmsConfig(q_tables="one", state_in_view=False))
    with pytest.raises(ValueError, match=r"q.sqlite: holds the Q tables \['ball', 'dock'\].*\['skills'\]"):
        QStore(tmp_path / "q.sqlite").load(one.q)
    assert one.q.updates == 0 and not one.q.visits["skills"].any()


def test_a_q_store_of_more_drive_levels_is_a_clear_error_not_a_silent_drop(tmp_path):
    levelled = Dms(DmsConfig(state_in_view=False, q_tables="one", state_levels=[0.4]))
    levelled.q.q["skills"][8, 1] = 0.3
    QStore(tmp_path / "q.sqlite").save(levelled.q)
    plain = Dms(DmsConfig(state_in_view=False, q_tables="one"))
    with pytest.raises(ValueError, match=r"q.sqlite: holds Q table 'skills' state 6 .* 6 states x 3 actions"):
        QStore(tmp_path / "q.sqlite").load(plain.q)
    assert plain.q.updates == 0 and (plain.q.q["skills"] == plain.config.q.initial_q).all()   # nothing half-loaded


def test_a_q_store_written_before_visits_were_kept_loads_with_counts_of_zero(tmp_path):
    import sqlite3

    db = sqlite3.connect(str(tmp_path / "old.sqlite"))
    db.executescript("CREATE TABLE q (target TEXT, state INTEGER, action INTEGER, value REAL, "
                     "PRIMARY KEY (target, state, action)); CREATE TABLE meta (key TEXT PRIMARY KEY, value REAL);"
                     "INSERT INTO q VALUES ('ball', 0, 0, 0.25); INSERT INTO meta VALUES ('updates', 7);")
    db.commit()
    db.close()
    dms = Dms(DmsConfig())
    assert QStore(tmp_path / "old.sqlite").load(dms.q)
    assert dms.q.q["ball"][0, 0] == 0.25 and dms.q.updates == 7
    assert all(int(n.sum()) == 0 for n in dms.q.visits.values())


def _only(skill: SkillConfig) -> DmsConfig:
    """The default skills with ``skill`` in place of its namesake; the oracle picks it, and
    play stays dominant after a catch (a small relief)."""
    from services.dms.core import DriveConfig, _default_drives, _default_skills

    skills = [skill if s.name == skill.name else s for s in _default_skills()]
    drives = [DriveConfig(name="play", target="ball", relief=0.1, initial=0.5), *_default_drives()[1:]]
    return DmsConfig(skills=skills, drives=drives, decision_every=5, policy="oracle")


def test_a_periodic_skill_is_chosen_again_every_decision_every_iterations():
    dms = Dms(_only(SkillConfig(name="chase_ball", motivation="play", target="ball")))
    chosen = [dms.step(perception(seq)) and dms.active.iteration for seq in range(1, 13)]
    assert sorted(set(chosen)) == [1, 6, 11]


def test_an_event_skill_runs_until_its_target_is_caught():
    dms = Dms(_only(SkillConfig(name="chase_ball", motivation="play", target="ball", mode="events",
                                ends_on=["caught"])))
    for seq in range(1, 20):
        dms.step(perception(seq))                  # far from the ball: 19 iterations, one choice
    assert dms.active.iteration == 1
    dms.step(perception(20, ball=(0.2, 0.1)))      # caught: the skill ends, the policy chooses again
    assert dms.dominant() == "play" and dms.motivation_changes == 0   # not an interruption
    assert dms.active.iteration == 20 and dms.active.skill.name == "chase_ball"


@pytest.mark.parametrize("catch_once, catches", [(True, 2), (False, 5)])
def test_a_catch_is_an_event_a_robot_standing_at_the_ball_is_relieved_once(catch_once, catches):
    """Three iterations running within the catch distance are one catch (one relief, one end
    of the event skill); leaving and coming back is a second. With catch_once = false every
    iteration there counts, as before."""
    dms = Dms(DmsConfig(catch_once=catch_once, drives=[
        DriveConfig(name="play", target="ball", initial=1.0, relief=0.15, growth_per_s=0.0),
        DriveConfig(name="energy", target="dock", kind="deficit", sensor="battery")],
        skills=[SkillConfig(name="chase_ball", motivation="play", target="ball", mode="events",
                            ends_on=["caught"]),
                SkillConfig(name="recharge", motivation="energy", target="dock"),
                SkillConfig(name="rest", motivation="rest", target="ball")], policy="oracle"))
    balls = [(1.0, 0.1), (0.3, 0.1), (0.25, 0.0), (0.3, -0.1), (1.0, 0.1), (0.2, 0.0), (0.2, 0.0)]
    for seq, ball in enumerate(balls, start=1):
        dms.step(perception(seq, battery=0.95, ball=ball))
    assert dms.catches == catches
    assert dms.drives["play"] == pytest.approx(1.0 - 0.15 * catches)   # still the dominant drive
    assert dms.endings[("chase_ball", "caught")] == catches


def test_an_event_or_continuous_skill_ends_at_its_max_iterations_or_once_it_is_blocked():
    dms = Dms(_only(SkillConfig(name="chase_ball", motivation="play", target="ball", mode="continuous",
                                max_iterations=8)))
    starts = {dms.step(perception(seq)) and dms.active.iteration for seq in range(1, 20)}
    assert starts == {1, 9, 17}
    dms = Dms(DmsConfig(skills=[SkillConfig(name="chase_ball", motivation="play", target="ball"),
                                SkillConfig(name="recharge", motivation="energy", target="dock", mode="continuous",
                                            blocked_above={"battery": 0.99}),
                                SkillConfig(name="rest", motivation="rest", target="dock")], policy="oracle"))
    for seq in range(1, 40):
        skill, _ = dms.step(perception(seq, battery=0.2 + 0.02 * seq, dock=(0.3, 0.0)))
        if 0.2 + 0.02 * seq >= 0.99:
            assert skill.name != "recharge"        # full: blocked, so it ended
            break
        if dms.dominant() == "energy":
            assert skill.name == "recharge"        # no period: it runs while it is needed


def test_a_continuous_skill_runs_until_a_change_of_motivation_interrupts_it():
    dms = Dms(DmsConfig(skills=[SkillConfig(name="chase_ball", motivation="play", target="ball", mode="continuous"),
                                SkillConfig(name="recharge", motivation="energy", target="dock"),
                                SkillConfig(name="rest", motivation="rest", target="dock")],
                        decision_every=5, policy="oracle"))
    for seq in range(1, 30):                       # 29 iterations, 5 periods: one choice, no ending
        skill, _ = dms.step(perception(seq, battery=0.95))
        assert skill.name == "chase_ball" and dms.ended is None
    assert dms.active.iteration == 1 and not dms.endings
    skill, changed = dms.step(perception(30, battery=0.2))     # energy dominant: interrupted
    assert changed and skill.name == "recharge" and dms.ended == ("chase_ball", "interrupted")
    assert dms.outcomes[("play", "chase_ball")][2] == 29


def test_each_skill_run_is_counted_by_what_ended_it():
    dms = Dms(DmsConfig(skills=[SkillConfig(name="chase_ball", motivation="play", target="ball", mode="events",
                                            ends_on=["caught"], max_iterations=6),
                                SkillConfig(name="recharge", motivation="energy", target="dock", mode="continuous",
                                            blocked_above={"battery": 0.99}),
                                SkillConfig(name="rest", motivation="rest", target="dock")],
                        decision_every=3, policy="oracle"))
    seq = 0

    def step(**kw):
        nonlocal seq
        seq += 1
        return dms.step(perception(seq, **kw))
    for _ in range(7):
        step(battery=0.95)                         # chosen at 1, ended at 7 after 6 iterations
    assert dms.ended == ("chase_ball", "max_iterations")
    step(battery=0.95, ball=(0.2, 0.0))            # caught at once; play relieved: rest
    assert dms.ended == ("chase_ball", "caught") and dms.active.skill.name == "rest"
    step(battery=0.2, dock=(1.0, 0.0))             # energy: the rest is interrupted
    assert dms.ended == ("rest", "interrupted") and dms.active.skill.name == "recharge"
    dms.drives["play"] = 0.0
    step(battery=0.995, dock=(0.1, 0.0))           # full while energy still dominated at the choice
    assert dms.ended == ("recharge", "blocked")
    for _ in range(3):
        step(battery=0.995)                        # rest, periodic: ends every 3 iterations
    assert dms.ended == ("rest", "period")
    assert dms.endings == {("chase_ball", "max_iterations"): 1, ("chase_ball", "caught"): 1,
                           ("rest", "interrupted"): 1, ("recharge", "blocked"): 1, ("rest", "period"): 1}
    summary = {"policy": "oracle", **DmsRecord().summary(dms)}
    assert summary["skill_endings"] == {"chase_ball": {"caught": 1, "max_iterations": 1},
                                        "recharge": {"blocked": 1}, "rest": {"interrupted": 1, "period": 1}}
    assert "skill runs ended by: chase_ball: caught 1, max_iterations 1; recharge: blocked 1; " \
           "rest: interrupted 1, period 1" in report(summary)


@pytest.mark.parametrize("fields, match", [({"mode": "always"}, "mode"), ({"mode": "events", "ends_on": ["docked"]},
                                                                         "ends_on"),
                                           ({"ends_on": ["caught"]}, "ends_on"),
                                           ({"mode": "continuous", "ends_on": ["caught"]}, "ends_on"),
                                           ({"mode": "events"}, "no event to end on.*continuous"),
                                           ({"mode": "events", "max_iterations": -1}, "max_iterations")])
def test_bad_skill_modes_are_rejected_by_name(fields, match):
    with pytest.raises(ValueError, match=match):
        SkillConfig(name="chase_ball", motivation="play", target="ball", **fields)


@pytest.mark.parametrize("in_view, expected", [(True, {"ball": 1, "dock": 0}), (False, {"ball": 0, "dock": 0})])
def test_the_q_state_holds_the_targets_view_only_when_configured(in_view, expected):
    dms = Dms(DmsConfig(state_in_view=in_view))
    seen_ball = perception(1, ball=(1.0, 0.2), dock=None)
    assert dms.state(seen_ball, "play") == expected
    # The motivation is always part of it: energy is motivation 1, states 2 and 3.
    assert dms.state(seen_ball, "energy") == {t: v + 2 for t, v in expected.items()}


def test_with_state_levels_the_dominant_drive_s_level_is_part_of_the_q_state():
    """state_levels = [0.4]: energy at 0.3 and at 0.5 are two states (levels 0 and 1, state
    2 * (1 + 3 * level)); rest has no drive of its own and keeps level 0."""
    dms = Dms(DmsConfig(state_in_view=False, q_tables="one", state_levels=[0.4]))
    assert dms.q.q["skills"].shape == (12, 3)   # 3 motivations x 2 levels x (in view or not)
    p = perception(1)
    dms.drives = {"play": 0.1, "energy": 0.3}
    assert dms.state(p, "energy") == {"skills": 2} and dms.state_level({"skills": 2}) == 0
    dms.drives = {"play": 0.1, "energy": 0.4}                   # a threshold reached is a level
    assert dms.state(p, "energy") == {"skills": 8} and dms.state_level({"skills": 8}) == 1
    dms.drives = {"play": 0.45, "energy": 0.1}
    assert dms.state(p, "play") == {"skills": 6}
    dms.drives = {"play": 0.1, "energy": 0.1}
    assert dms.state(p, "rest") == {"skills": 4}
    plain = Dms(DmsConfig(state_in_view=False, q_tables="one"))
    plain.drives = {"play": 0.1, "energy": 0.9}
    assert plain.state(p, "energy") == {"skills": 2}            # no levels: the layout of before


def test_a_run_that_deepens_its_drive_is_learned_towards_the_deeper_state_and_runs_on():
    """A skill chosen under energy at 0.3 runs on when the battery falls to the next level
    (only a change of motivation interrupts), and its update leads to the deeper state, whose
    greedy skill the record reports with its level."""
    dms = Dms(DmsConfig(decision_every=3, state_in_view=False, q_tables="one", state_levels=[0.4],
                        q=QConfig(initial_q=0.0, replay_sweeps=1)), seed=0)
    dms.drives["play"] = 0.0
    record = DmsRecord()
    for seq, battery in enumerate((0.7, 0.6, 0.5, 0.45), start=1):
        skill, _ = dms.step(perception(seq, battery=battery))
        record.add(dms, dms.dominant(), skill.name, dms.state(perception(seq, battery=battery), dms.dominant()),
                   battery)
        assert dms.q.updates == (1 if seq == 4 else 0)          # the level changed at seq 3: no interruption
    (_, _, state, next_state, *_), = dms.q.transitions
    assert (state, next_state) == ({"skills": 2}, {"skills": 8})
    summary = {"policy": "q", **record.summary(dms)}
    assert sorted(r["level"] for r in summary["greedy_policy"]) == [0, 1]
    assert any("energy@1 ->" in line for line in report(summary))


def test_with_rested_levels_resting_with_a_fuller_battery_is_another_q_state():
    """rested_levels = {energy = 0.1}: rested with the battery's deficit at 0.05 and at 0.15
    are two states (level bit 0 for energy, state 2 * (2 + 3 * level)); the drives' own
    states keep their layout, and a step learns towards the state the drives reached."""
    dms = Dms(DmsConfig(state_in_view=False, q_tables="one", rested_levels={"energy": 0.1}))
    assert dms.q.q["skills"].shape == (12, 3)   # 3 motivations x 2 levels x (in view or not)
    p = perception(1)
    dms.drives = {"play": 0.1, "energy": 0.05}
    assert dms.state(p, "rest") == {"skills": 4} and dms.state_level({"skills": 4}) == 0
    dms.drives = {"play": 0.1, "energy": 0.1}                   # a threshold reached is a level
    assert dms.state(p, "rest") == {"skills": 10} and dms.state_level({"skills": 10}) == 1
    dms.drives = {"play": 0.15, "energy": 0.9}
    assert dms.state(p, "energy") == {"skills": 2}              # a dominant drive: no rested level
    two = Dms(DmsConfig(state_in_view=False, q_tables="one", rested_levels={"play": 0.1, "energy": 0.1}))
    assert two.q.q["skills"].shape == (24, 3)                   # 4 combinations of the two drives
    two.drives = {"play": 0.15, "energy": 0.05}
    assert two.state(p, "rest") == {"skills": 2 * (2 + 3 * 2)}  # bits in name order: energy 0, play 1


@pytest.mark.parametrize("levels, what", [({"sleep": 0.1}, "rested_levels: 'sleep' is no drive"),
                                          ({"energy": 0.2}, r"rested_levels.energy: .*\(0, rest_below = 0.2\)"),
                                          ({"energy": float("nan")}, "rested_levels.energy"),
                                          ({"energy": 0.0}, "rested_levels.energy")])
def test_bad_rested_levels_are_a_clear_config_error(levels, what):
    with pytest.raises(ValueError, match=what):
        DmsConfig(rested_levels=levels)


@pytest.mark.parametrize("levels, what", [([0.0], r"state_levels\[0\]: .*\(0, 1\)"),
                                          ([0.3, float("nan")], r"state_levels\[1\]"),
                                          ([0.5, 0.3], "state_levels: thresholds must increase")])
def test_bad_state_levels_are_a_clear_config_error(levels, what):
    with pytest.raises(ValueError, match=what):
        DmsConfig(state_levels=levels)


def test_every_ended_skill_run_is_tallied_with_its_reward_under_any_policy():
    dms = Dms(DmsConfig(policy="oracle", decision_every=2), seed=3)
    record = DmsRecord()
    wellbeing_at_choice = []
    for seq in range(1, 8):
        before = dms.active
        skill, _ = dms.step(perception(seq, battery=0.9))
        if dms.active is not before:
            wellbeing_at_choice.append(dms.wellbeing())
        record.add(dms, dms.dominant(), skill.name, dms.state(perception(seq), dms.dominant()), 0.9)
    (key, (runs, total, ran)), = dms.outcomes.items()
    assert key == ("play", "chase_ball") and runs == len(wellbeing_at_choice) - 1 and ran == 2 * runs
    # The reward of a run is the change of wellbeing from its choice to the next one.
    changes = [b - a for a, b in zip(wellbeing_at_choice, wellbeing_at_choice[1:])]
    assert total == pytest.approx(sum(changes)) and total < 0   # play grows while nothing is caught
    tallied = record.summary(dms)["skill_rewards"]["play"]["chase_ball"]
    assert tallied == {"runs": runs, "mean_reward": pytest.approx(total / runs), "mean_iterations": 2.0}


@pytest.mark.parametrize("exponent", [1.0, 2.0])
def test_the_record_scores_a_run_by_the_q_rewards_comfort_beside_the_wellbeing(exponent):
    """The second half's mean comfort is the mean of Dms.comfort (the drives raised to
    reward_exponent) as the mean wellbeing is of the linear drives: equal at 1, above it at 2
    while every drive is below 1."""
    dms = Dms(DmsConfig(policy="oracle", decision_every=2, reward_exponent=exponent), seed=3)
    record = DmsRecord(block=2)
    comforts, wellbeings = [], []
    for seq in range(1, 9):
        skill, _ = dms.step(perception(seq, battery=0.7))
        record.add(dms, dms.dominant(), skill.name, dms.state(perception(seq), dms.dominant()), 0.7)
        comforts.append(dms.comfort())
        wellbeings.append(dms.wellbeing())
    summary = record.summary(dms)
    assert summary["comfort"]["second_half"] == pytest.approx(float(np.mean(comforts[4:])))
    assert summary["wellbeing"]["second_half"] == pytest.approx(float(np.mean(wellbeings[4:])))
    if exponent == 1.0:
        assert summary["comfort"]["second_half"] == pytest.approx(summary["wellbeing"]["second_half"])
    else:
        assert summary["comfort"]["second_half"] > summary["wellbeing"]["second_half"]
    assert DmsRecord().summary(Dms(DmsConfig(), seed=0))["comfort"]["second_half"] is None


def test_the_record_says_from_which_iteration_the_q_values_were_final():
    from services.dms.record import DmsRecord

    q = QConfig(alpha_hold_updates=1, alpha_decay=0.5, alpha_min=0.2, initial_q=0.0)
    dms = Dms(DmsConfig(decision_every=2, q=q), seed=3)
    record = DmsRecord()
    seen = []
    for seq in range(1, 20):
        skill, _ = dms.step(perception(seq, battery=0.9))
        record.add(dms, dms.dominant(), skill.name, dms.state(perception(seq), dms.dominant()), 0.9)
        seen.append(dms.q.exploiting)
    # alpha 0.9 for one update, then 0.45, 0.225, 0.2: final after the fourth update.
    assert record.summary(dms)["exploiting_from_iteration"] == seen.index(True) + 1
    assert DmsRecord().summary(Dms(DmsConfig(), seed=0))["exploiting_from_iteration"] is None


def test_the_oracle_takes_the_skill_named_for_a_motivation_unless_it_is_blocked():
    plain = Dms(DmsConfig(policy="oracle"))
    assert plain.oracle("rest") == "rest" and plain.oracle("energy") == "recharge"
    chases = Dms(DmsConfig(policy="oracle", oracle_skills={"rest": "chase_ball", "play": "recharge"}))
    assert chases.oracle("rest") == "chase_ball" and chases.oracle("energy") == "recharge"
    assert chases.oracle("play", blocked={"recharge"}) == "chase_ball"   # a full battery: the default
    # Rested (no drive presses), the oracle policy chases.
    dms = Dms(DmsConfig(policy="oracle", oracle_skills={"rest": "chase_ball"},
                        drives=[DriveConfig(name="play", target="ball", initial=0.0),
                                DriveConfig(name="energy", target="dock", kind="deficit", sensor="battery")]))
    skill, _ = dms.step(perception(1, battery=1.0))
    assert dms.dominant() == "rest" and skill.name == "chase_ball"


@pytest.mark.parametrize("oracle_skills, what", [({"sleep": "rest"}, "'sleep' is no motivation"),
                                                 ({"rest": "dance"}, "oracle_skills.rest: 'dance' is no skill")])
def test_an_oracle_skill_that_does_not_exist_is_a_clear_config_error(oracle_skills, what):
    with pytest.raises(ValueError, match=what):
        DmsConfig(oracle_skills=oracle_skills)


@pytest.mark.parametrize("exponent", [1.0, 2.0])
def test_the_reward_is_the_fall_of_the_drives_raised_to_the_reward_exponent(exponent):
    """The same drain of the battery, once from nearly full and once from nearly flat: the
    change of wellbeing is the same; with a convex drive (exponent 2) the deeper deficit
    costs more. Wellbeing, what is published and scored, is linear either way."""
    def reward_of_drain(start: float) -> float:
        dms = Dms(DmsConfig(policy="oracle", decision_every=1, reward_exponent=exponent,
                            drives=[DriveConfig(name="play", target="ball", initial=0.5, growth_per_s=0.0),
                                    DriveConfig(name="energy", target="dock", kind="deficit", sensor="battery")]))
        dms.step(perception(1, battery=start))
        wellbeing = dms.wellbeing()
        dms.step(perception(2, battery=start - 0.1))
        assert dms.wellbeing() == pytest.approx(wellbeing - 0.05)   # (0.1 of one of two drives)
        (_, total, _), = dms.outcomes.values()
        return total

    shallow, deep = reward_of_drain(0.9), reward_of_drain(0.2)
    if exponent == 1.0:
        assert shallow == pytest.approx(-0.05) and deep == pytest.approx(-0.05)
    else:
        # 1 - battery from 0.1 to 0.2 and from 0.8 to 0.9, squared, over two drives.
        assert shallow == pytest.approx(-(0.2**2 - 0.1**2) / 2) and deep == pytest.approx(-(0.9**2 - 0.8**2) / 2)


def test_a_drive_costs_linearly_below_the_reward_knee_and_as_the_power_above():
    """Continuous with its slope at the knee, convex, 0 at 0; knee 0 is the power alone."""
    d = np.linspace(0.0, 1.0, 1001)
    cost = np.array([drive_cost(x, 2.0, 0.2) for x in d])
    below = d < 0.2
    assert cost[0] == 0.0
    np.testing.assert_allclose(cost[below], 0.4 * d[below])                 # the tangent of d**2 at 0.2
    np.testing.assert_allclose(cost[~below], d[~below] ** 2 + 0.04)
    assert np.all(np.diff(cost, 2) >= -1e-12)                              # convex: the slope never falls
    assert drive_cost(0.2 - 1e-9, 2.0, 0.2) == pytest.approx(drive_cost(0.2, 2.0, 0.2))
    assert [drive_cost(x, 2.0) for x in (0.1, 0.5)] == pytest.approx([0.01, 0.25])


def test_below_the_reward_knee_a_relieved_drive_and_a_spent_battery_rank_as_wellbeing_ranks_them():
    """A rested robot catches the ball (play 0.2 -> 0) while chasing drains a tenth of the
    battery (energy 0.05 -> 0.15). Wellbeing rises by 0.05; squared drives shrink the gain
    to 0.01 (0.04 relieved against 0.02 spent, over two drives), a fifth of it; with the knee
    at 0.2 the reward is wellbeing's change scaled by the tangent's slope, 0.4."""
    def reward(knee: float) -> float:
        dms = Dms(DmsConfig(policy="oracle", decision_every=1, reward_exponent=2.0, reward_knee=knee,
                            drives=[DriveConfig(name="play", target="ball", initial=0.2, growth_per_s=0.0),
                                    DriveConfig(name="energy", target="dock", kind="deficit", sensor="battery")]))
        dms.step(perception(1, battery=0.95, ball=(2.0, 0.0)))
        dms.step(perception(2, battery=0.85, ball=(0.1, 0.0)))     # caught
        assert dms.catches == 1 and dms.drives["play"] == 0.0
        (_, total, _), = dms.outcomes.values()
        return total

    assert reward(0.0) == pytest.approx((0.2**2 - (0.15**2 - 0.05**2)) / 2)
    assert reward(0.2) == pytest.approx(0.4 * (0.2 - 0.1) / 2)
    assert reward(0.0) < reward(0.2)


def test_a_reward_knee_without_a_convex_power_is_a_clear_config_error():
    with pytest.raises(ValueError, match="reward_knee: .*reward_exponent = 1"):
        DmsConfig(reward_knee=0.2)
    with pytest.raises(ValueError, match="reward_knee"):
        DmsConfig(reward_exponent=2.0, reward_knee=1.5)


def test_a_cost_reward_is_minus_the_discounted_deficits_of_the_run():
    """reward = "cost": each iteration the skill ran adds its deficit (here 0.45: play 0.5,
    energy 0.4), discounted by gamma per decision_every iterations and counted in units of
    decision_every; a run of one period at a constant deficit costs its discounted mean."""
    period, gamma = 10, 0.9
    dms = Dms(DmsConfig(policy="oracle", decision_every=period, reward="cost", q=QConfig(gamma=gamma),
                        drives=[DriveConfig(name="play", target="ball", initial=0.5, growth_per_s=0.0),
                                DriveConfig(name="energy", target="dock", kind="deficit", sensor="battery")]))
    for seq in range(1, period + 2):      # the choice, then one period
        dms.step(perception(seq, battery=0.6, ball=(2.0, 1.0)))
    (runs, total, iterations), = dms.outcomes.values()
    assert (runs, iterations) == (1, period)
    assert total == pytest.approx(-0.45 * sum(gamma ** (k / period) for k in range(period)) / period)
    assert dms._reward(dms.active) == (0.0, 1.0)   # the next run has not run yet: no cost, no discount


def test_an_excess_cost_counts_only_the_deficit_above_the_mean_so_far():
    """reward = "excess_cost": a run at the deficit the robot has always had costs nothing;
    one that drains the battery below it costs what it adds above that mean."""
    period = 10
    dms = Dms(DmsConfig(policy="oracle", decision_every=period, reward="excess_cost",
                        drives=[DriveConfig(name="play", target="ball", initial=0.5, growth_per_s=0.0),
                                DriveConfig(name="energy", target="dock", kind="deficit", sensor="battery")]))
    for seq in range(1, period + 2):
        dms.step(perception(seq, battery=0.6, ball=(2.0, 1.0)))
    (_, total, _), = dms.outcomes.values()
    assert total == pytest.approx(0.0, abs=1e-12)
    for seq in range(period + 2, 2 * period + 2):
        dms.step(perception(seq, battery=0.4, ball=(2.0, 1.0)))
    (_, total, _), = dms.outcomes.values()
    assert total < 0.0


@pytest.mark.parametrize("deficit_cost", [0.0, 0.2])
def test_a_deficit_cost_charges_a_lasting_deficit_every_run_the_change_alone_charges_once(deficit_cost):
    """A flat battery that nothing changes: every run after the first earns no change of the
    drives, so the change reward alone charges the state once; with a deficit cost each run
    also costs the deficits of the iterations it ran, counted as the "cost" reward counts them."""
    period, gamma = 10, 0.9
    dms = Dms(DmsConfig(policy="oracle", decision_every=period, deficit_cost=deficit_cost, q=QConfig(gamma=gamma),
                        drives=[DriveConfig(name="play", target="ball", initial=0.5, growth_per_s=0.0),
                                DriveConfig(name="energy", target="dock", kind="deficit", sensor="battery")]))
    for seq in range(1, 2 * period + 2):      # the choice, then two periods on a flat battery
        dms.step(perception(seq, battery=0.0, ball=(2.0, 1.0)))
    (runs, total, iterations), = dms.outcomes.values()
    assert (runs, iterations) == (2, 2 * period)
    # The first iteration already sensed the flat battery, so no run changed the drives.
    per_run = 0.75 * sum(gamma ** (k / period) for k in range(period)) / period   # play 0.5, energy 1.0
    assert total == pytest.approx(-2 * deficit_cost * per_run)
    # Discounted, as the costs are, by the time the run took: the next run has not run yet.
    assert dms._reward(dms.active) == ((0.0, 1.0) if deficit_cost else (0.0, None))


CHARGE_PERIOD = 10


def _charged_reward(**settings) -> float:
    """The reward of one run of one period (decision_every = 10) in which the battery went
    from 0.6 to 0.8 at its first step, with a deficit cost of 0.5 (play held at 0.5)."""
    config = DmsConfig(policy="oracle", decision_every=CHARGE_PERIOD, deficit_cost=0.5, **settings,
                       drives=[DriveConfig(name="play", target="ball", initial=0.5, growth_per_s=0.0),
                               DriveConfig(name="energy", target="dock", kind="deficit", sensor="battery")])
    dms = Dms(config)
    dms.step(perception(1, battery=0.6, ball=(2.0, 1.0)))
    for seq in range(2, CHARGE_PERIOD + 2):
        dms.step(perception(seq, battery=0.8, ball=(2.0, 1.0)))
    (_, total, _), = dms.outcomes.values()
    return total


def _charge_deficits(gamma: float) -> float:
    """The run's discounted deficits in periods: play 0.5, energy 0.2 on every iteration."""
    return 0.35 * sum(gamma ** (k / CHARGE_PERIOD) for k in range(CHARGE_PERIOD)) / CHARGE_PERIOD


def test_a_deficit_cost_leaves_the_change_of_the_drives_in_the_reward():
    """A battery charged from 0.6 to 0.8 in one run: the change of wellbeing (+0.1) minus the
    deficit cost of the run's iterations."""
    assert _charged_reward() == pytest.approx(0.1 - 0.5 * _charge_deficits(QConfig().gamma))


@pytest.mark.parametrize("shaping_discounted", [False, True])
def test_a_discounted_shaping_charges_the_end_comfort_as_the_next_state_value_is_discounted(shaping_discounted):
    """The same charge: undiscounted, the change of comfort (0.55 to 0.65); discounted, the
    end's potential (comfort - 1) times gamma, so the run is not credited the comfort it ends
    at for the whole period it ran."""
    gamma = 0.9
    total = _charged_reward(shaping_discounted=shaping_discounted, q=QConfig(gamma=gamma))
    change = gamma * (0.65 - 1.0) - (0.55 - 1.0) if shaping_discounted else 0.65 - 0.55
    assert total == pytest.approx(change - 0.5 * _charge_deficits(gamma))


def test_a_discounted_shaping_beside_a_cost_reward_is_a_clear_config_error():
    with pytest.raises(ValueError, match="shaping_discounted: .*no change term"):
        DmsConfig(shaping_discounted=True, reward="cost")


@pytest.mark.parametrize("settings, what", [({"deficit_cost": -0.1}, "deficit_cost"),
                                            ({"deficit_cost": 0.1, "reward": "cost"}, "deficit_cost: adds")])
def test_a_deficit_cost_below_zero_or_beside_a_cost_reward_is_a_clear_config_error(settings, what):
    with pytest.raises(ValueError, match=what):
        DmsConfig(**settings)


def test_an_unknown_reward_is_a_clear_config_error():
    with pytest.raises(ValueError, match="reward"):
        DmsConfig(reward="level")


def test_a_reward_exponent_below_one_is_a_clear_config_error():
    with pytest.raises(ValueError, match="reward_exponent"):
        DmsConfig(reward_exponent=0.5)


def test_the_record_says_how_often_the_greedy_skill_was_updated_in_each_state():
    """A greedy skill never tried in a state is greedy on its initial Q value: the record
    says so (0 updates), so that a disagreement with the oracle can be read."""
    from services.dms.record import DmsRecord

    dms = Dms(DmsConfig(decision_every=2, q=QConfig(initial_q=0.0)), seed=3)
    record = DmsRecord()
    seq = 0
    while dms.q.updates < 1:   # one skill run ended and was learned from; the others not yet
        seq += 1
        skill, _ = dms.step(perception(seq, battery=0.9))
        record.add(dms, dms.dominant(), skill.name, dms.state(perception(seq), dms.dominant()), 0.9)
    (state, _), = record.visited.items()
    s = dict(state)
    tried = {name for t in dms.targets for a, name in enumerate(dms.actions[t]) if dms.q.visits[t][s[t], a]}
    untried = sorted({name for t in dms.targets for name in dms.actions[t]} - tried)
    assert tried and untried
    for names, lift in ((sorted(tried), 1.0), (untried, 2.0)):
        for t in dms.targets:   # make the first of these skills the greedy one
            for a, name in enumerate(dms.actions[t]):
                if name == names[0]:
                    dms.q.q[t][s[t], a] = lift
        (row,) = record.summary(dms)["greedy_policy"]
        assert row["greedy"] == names[0]
        expected = sum(int(dms.q.visits[t][s[t], a]) for t in dms.targets
                       for a, name in enumerate(dms.actions[t]) if name == names[0])
        assert row["greedy_updates"] == expected and (expected > 0) == (lift == 1.0)
        # With the Q tables a state agrees on all its iterations or none, and the gap is the
        # Q values' difference.
        assert row["agreeing"] == float(row["greedy"] == row["oracle"])
        assert row["value_gap"] == pytest.approx(dms.q_value(s, row["greedy"]) - dms.q_value(s, row["oracle"]))
        assert row["value_gap"] >= 0.0 and row["iterations"] == seq


def test_one_q_table_holds_every_skill_once_and_learns_each_run_there():
    """q_tables = "one": a single table over the skills (rest once, not once per target's
    table); every ended run updates its skill's entry in the state it was chosen in, and the
    skill acted on is a configured one (rest on its first target)."""
    dms = Dms(DmsConfig(decision_every=2, state_in_view=False, q_tables="one",
                        q=QConfig(initial_q=0.0, replay_sweeps=0)), seed=1)
    assert dms.actions == {"skills": ["chase_ball", "recharge", "rest"]}
    assert set(dms.q.q) == {"skills"} and dms.q.q["skills"].shape == (6, 3)
    for seq in range(1, 60):
        skill, _ = dms.step(perception(seq, battery=0.95 - 0.012 * seq))
        assert skill in dms.skills
    assert dms.q.updates > 5 and int(dms.q.visits["skills"].sum()) == dms.q.updates
    assert set(dms.q_values(perception(60, battery=0.3))) == {"skills"}
    ran = {(m, s) for (m, s), (n, _, _) in dms.outcomes.items() if n}
    visited = {(dms.config.motivations[state // 2], dms.actions["skills"][a])
               for state, a in zip(*np.nonzero(dms.q.visits["skills"]))}
    assert visited == ran   # each run learned under the motivation it was chosen in


def test_with_one_q_table_the_greedy_skill_is_the_one_valued_most_in_its_single_entry():
    """Per target, a skill held by two tables (rest) is valued at the better of two entries,
    each table at its own level: here resting wins on the dock table's offset although the
    ball's table values chasing above it. One table compares one value per skill."""
    per_target = Dms(DmsConfig(state_in_view=False, q=QConfig(initial_q=0.0)))
    state = per_target.state(perception(1), "rest")
    ball, dock = per_target.actions["ball"], per_target.actions["dock"]
    per_target.q.q["ball"][state["ball"], ball.index("chase_ball")] = -0.02
    per_target.q.q["ball"][state["ball"], ball.index("rest")] = -0.03
    per_target.q.q["dock"][state["dock"], dock.index("rest")] = 0.02
    per_target.q.q["dock"][state["dock"], dock.index("recharge")] = 0.01
    assert per_target.greedy(state) == "rest"
    one = Dms(DmsConfig(state_in_view=False, q_tables="one", q=QConfig(initial_q=0.0)))
    s = one.state(perception(1), "rest")
    for name, v in (("chase_ball", -0.02), ("recharge", -0.04), ("rest", -0.03)):
        one.q.q["skills"][s["skills"], one.actions["skills"].index(name)] = v
    assert one.greedy(s) == "chase_ball"
    assert one.greedy(s, blocked={"chase_ball"}) == "rest"


@pytest.mark.parametrize("settings, what", [
    ({"q_tables": "shared"}, "q_tables"),
    ({"q_tables": "one", "state_in_view": True}, "state_in_view = false"),
])
def test_bad_q_tables_are_a_clear_config_error(settings, what):
    with pytest.raises(ValueError, match=what):
        DmsConfig(**settings)

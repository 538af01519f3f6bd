"""The DMS's drive model ([dms] values = "drive_model"): runs replayed from other drives,
and the values planned on the drives' grid (pure)."""

from __future__ import annotations

import numpy as np
import pytest

from mdb.config import ConfigError, convert
from services.dms.core import Dms, DmsConfig, SkillConfig
from services.dms.drive_model import DriveModel, DriveModelConfig, RunTrace
from services.dms.record import DmsRecord
from services.dms.store import QStore
from tests.test_dms import perception


def trace(iterations: int, battery_change: float, catch_at: int | None = None, seconds: float = 0.8,
          at: tuple[bool, ...] = ()) -> RunTrace:
    """A run of ``iterations``, the battery changing by ``battery_change`` on each, the ball
    caught on iteration ``catch_at`` (targets: ball, dock), chosen at the targets ``at``."""
    t = RunTrace(at=at)
    for i in range(iterations):
        t.add(seconds, [battery_change], [i == catch_at, False])
    return t


def test_a_run_replayed_from_its_own_start_earns_the_reward_the_q_update_gave_it():
    """The replay follows the DMS's own rules (drives, ending, reward with the deficit cost
    and the squared drives), so from the drives the run started at it gives back the
    recorded reward to the digit."""
    c = DmsConfig(values="drive_model", policy="oracle", decision_every=1000, reward_exponent=2.0,
                  deficit_cost=0.2, q_tables="one", state_in_view=False)
    dms = Dms(c)
    dms.drives["play"] = 0.6
    battery = 0.7
    assert dms.step(perception(1, battery=battery))[0].name == "chase_ball"
    start = dict(dms.drives)
    for seq in range(2, 40):
        battery -= 0.004
        dms.step(perception(seq, battery=battery, ball=(0.2 if seq == 30 else 1.0, 0.1)))
        if dms.outcomes:
            break
    (runs, reward, ran), = dms.outcomes.values()
    assert runs == 1 and ran == 29          # caught on iteration 30, 29 iterations after the choice
    point = np.array([[start["play"], start["energy"]]])
    replayed, discount, _, _ = dms.model._replay("chase_ball", dms.model.runs["chase_ball"][0], point)
    assert replayed[0] == pytest.approx(reward, abs=1e-12)
    assert discount[0] == pytest.approx(c.q.gamma ** (29 / 1000))


@pytest.mark.parametrize("relief_interrupts, energy_at_end, iterations", [(False, 0.0, 13), (True, 0.18, 8)])
def test_a_charge_replayed_from_a_lower_battery_runs_on_charging_past_the_recorded_end(
        relief_interrupts, energy_at_end, iterations):
    """A recharge recorded over 5 iterations until the battery was full (blocked) stops
    there; from 0.5 it goes on at its last iteration's rate (0.04 an iteration), not a
    second search short of full: to 0.99 and over (1.0), where it is blocked, or (relief
    interrupting) to where energy gives way to rest (0.18)."""
    c = DmsConfig(values="drive_model", decision_every=30, relief_interrupts=relief_interrupts, deficit_cost=0.2,
                  skills=[SkillConfig(name="chase_ball", motivation="play", target="ball", mode="events",
                                      ends_on=["caught"], max_iterations=60),
                          SkillConfig(name="recharge", motivation="energy", target="dock", mode="continuous",
                                      max_iterations=120, blocked_above={"battery": 0.99}),
                          SkillConfig(name="rest", motivation="rest", target="ball")])
    model = DriveModel(c)
    model.add("recharge", trace(5, 0.04))
    start = np.array([[0.0, 0.5]])    # play 0, energy 0.5: battery 0.5
    _, discount, corners, weights = model._replay("recharge", model.runs["recharge"][0], start)
    end = (model.points[corners[0]] * weights[0][:, None]).sum(axis=0)
    assert end[1] == pytest.approx(energy_at_end, abs=1e-9)
    assert discount[0] == pytest.approx(c.q.gamma ** (iterations / 30))


def test_the_planned_values_recharge_a_low_battery_and_chase_a_high_play_drive():
    c = DmsConfig(values="drive_model", decision_every=30, drive_model=DriveModelConfig(min_runs=1))
    model = DriveModel(c)
    for _ in range(3):
        model.add("chase_ball", trace(10, -0.004, catch_at=9))   # a catch, a little battery
        model.add("recharge", trace(30, 0.01))                  # a third of the battery back
        model.add("rest", trace(30, -0.0002))                   # the idle drain
    assert model.ready
    low = {"play": 0.1, "energy": 0.6}
    assert model.best(low, model.blocked_at(low)) == "recharge"
    bored = {"play": 0.7, "energy": 0.05}
    assert model.best(bored, model.blocked_at(bored)) == "chase_ball"
    full = {"play": 0.05, "energy": 0.0}
    assert model.blocked_at(full) == {"recharge"}            # battery 1.0 >= 0.99
    assert model.best(full, model.blocked_at(full)) != "recharge"


def test_the_dms_explores_by_its_q_tables_until_every_skill_has_run_then_plans():
    c = DmsConfig(values="drive_model", decision_every=5, drive_model=DriveModelConfig(min_runs=2))
    dms = Dms(c, seed=3)
    record = DmsRecord()
    rng = np.random.default_rng(0)
    battery, planned_from = 0.9, None
    for seq in range(1, 250):
        skill, _ = dms.step(perception(seq, battery=battery, ball=(rng.uniform(0.2, 2.0), 0.1)))
        record.add(dms, dms.dominant(seq), skill.name, dms.state(perception(seq), dms.dominant(seq)), battery)
        battery = min(1.0, battery + 0.01) if skill.name == "recharge" else max(0.0, battery - 0.003)
        if planned_from is None and dms.planning:
            planned_from = seq
            assert all(len(runs) >= 2 for runs in dms.model.runs.values())
    assert planned_from is not None and dms.q.updates > 0    # the Q tables learned on beside it
    assert record.summary(dms)["planning_from_iteration"] == planned_from
    assert DmsRecord().summary(Dms(c))["planning_from_iteration"] is None
    rows = record.summary(dms)["greedy_policy"]
    assert rows and all(r["greedy_updates"] == len(dms.model.runs[r["greedy"]]) for r in rows)
    assert all(r["greedy"] in dms.model.names and r["oracle"] in dms.model.names for r in rows)


def test_until_ready_fewest_runs_runs_every_skill_min_runs_times_before_it_plans():
    """``until_ready = "fewest_runs"``: until the model is ready, each choice is a skill still
    short of min_runs runs, the dominant motivation's own first, then the fewest run; no
    skill runs more than min_runs times before the model plans, and the plan starts as soon
    as every skill has its runs."""
    c = DmsConfig(values="drive_model", decision_every=5,
                  drive_model=DriveModelConfig(min_runs=2, until_ready="fewest_runs"))
    dms = Dms(c, seed=3)
    rng = np.random.default_rng(0)
    battery, chosen = 0.9, []
    for seq in range(1, 300):
        skill, _ = dms.step(perception(seq, battery=battery, ball=(rng.uniform(0.2, 2.0), 0.1)))
        battery = min(1.0, battery + 0.01) if skill.name == "recharge" else max(0.0, battery - 0.003)
        if dms.active.iteration == dms.iteration and not dms.planning:   # a choice made before the plan
            motivation, blocked = dms.dominant(seq), dms._blocked(perception(seq, battery=battery))
            runs = {n: len(r) for n, r in dms.model.runs.items()}
            assert runs[skill.name] < 2, (seq, skill.name, runs)
            own = [n for n in runs if runs[n] < 2 and dms.model.skills[n].motivation == motivation]
            if own:
                assert skill.name in own
            chosen.append(skill.name)
        if dms.planning:
            break
    assert dms.planning and sorted(set(chosen)) == sorted(dms.model.names)
    assert len(chosen) == 2 * len(dms.model.names)   # each skill its runs, no choice wasted


def test_until_ready_fewest_runs_leaves_a_blocked_skill_to_the_q_tables():
    """Where the only skill short of runs is blocked (a recharge with a full battery), the
    choice is the Q tables' among the others."""
    c = DmsConfig(values="drive_model", decision_every=5,
                  drive_model=DriveModelConfig(min_runs=1, until_ready="fewest_runs"))
    model = DriveModel(c)
    for name in ("chase_ball", "rest"):
        model.add(name, trace(3, -0.001))
    assert model.short_of_runs({"recharge"}, "play") is None
    assert model.short_of_runs(set(), "play") == "recharge"
    model.add("recharge", trace(3, 0.01))
    assert model.ready and model.short_of_runs(set(), "play") is None


def test_retry_unrelieved_names_the_skill_whose_runs_never_relieved_its_drive():
    """A recharge none of whose kept runs charged is the one to try again under energy
    (unless blocked); one run that charged, on any iteration, is enough; a chase is judged
    by its catches; rest has no drive."""
    model = DriveModel(DmsConfig(values="drive_model", drive_model=DriveModelConfig(min_runs=1)))
    for _ in range(3):
        model.add("recharge", trace(40, -0.002))               # searches that never reached the dock
        model.add("chase_ball", trace(10, -0.002))             # chases that never caught
    model.add("rest", trace(30, -0.0016))
    assert model.unrelieved("energy", set()) == "recharge"
    assert model.unrelieved("energy", {"recharge"}) is None
    assert model.unrelieved("play", set()) == "chase_ball"
    assert model.unrelieved("rest", set()) is None
    charged = trace(40, -0.002)
    charged.sensors[-1] = [0.04]                                # on the dock at last
    model.add("recharge", charged)
    model.add("chase_ball", trace(10, -0.002, catch_at=9))
    assert model.unrelieved("energy", set()) is None and model.unrelieved("play", set()) is None


@pytest.mark.parametrize("retry", [True, False])
def test_retry_unrelieved_tries_the_recharge_again_under_energy_where_the_plan_would_not(retry):
    """Planned on recharges that never charged, the model chooses something else under
    energy; with ``retry_unrelieved`` the DMS chooses the recharge (its summary's greedy
    rows still say what the model values)."""
    c = DmsConfig(values="drive_model", decision_every=5,
                  drive_model=DriveModelConfig(min_runs=1, retry_unrelieved=retry))
    dms = Dms(c, seed=0)
    for _ in range(3):
        dms.model.add("recharge", trace(40, -0.01))
        dms.model.add("chase_ball", trace(5, -0.001, catch_at=4))
        dms.model.add("rest", trace(30, -0.001))
    assert dms.planning
    dms.drives.update(play=0.1, energy=0.5)
    assert dms.model.best(dms.drives, set()) != "recharge"
    skill, _ = dms.step(perception(1, battery=0.5))
    assert dms.dominant(1) == "energy"
    assert (skill.name == "recharge") is retry


def test_the_summary_counts_the_learned_policys_own_choices_beside_the_oracles():
    """Each greedy row also says what the robot chose in its state once the model planned
    (not before: exploration), and how many of those choices were the oracle's then."""
    c = DmsConfig(values="drive_model", decision_every=5,
                  drive_model=DriveModelConfig(min_runs=2, until_ready="fewest_runs"))
    dms = Dms(c, seed=3)
    record = DmsRecord()
    rng = np.random.default_rng(0)
    battery, tally = 0.9, {}
    for seq in range(1, 400):
        p = perception(seq, battery=battery, ball=(rng.uniform(0.2, 2.0), 0.1))
        skill, _ = dms.step(p)
        motivation = dms.dominant(seq)
        state = dms.state(p, motivation)
        record.add(dms, motivation, skill.name, state, battery)
        battery = min(1.0, battery + 0.01) if skill.name == "recharge" else max(0.0, battery - 0.003)
        if dms.active.iteration == dms.iteration and dms.planning:
            key = tuple(sorted(state.items()))
            made, agreeing = tally.get(key, (0, 0))
            tally[key] = (made + 1, agreeing + (skill.name == dms.oracle(motivation, dms._blocked(p))))
    summary = record.summary(dms)
    rows = summary["greedy_policy"]
    assert sum(r["choices"] for r in rows) == sum(n for n, _ in tally.values()) > 0
    assert sorted((r["choices"], r["choices_agreeing"]) for r in rows if r["choices"]) == sorted(tally.values())
    assert all(r["chosen"] in dms.model.names for r in rows if r["choices"])
    made = sum(n for n, _ in tally.values())
    assert summary["choice_agreement"] == pytest.approx(sum(k for _, k in tally.values()) / made)


def test_oracle_motivations_take_the_oracles_skill_there_once_the_model_plans_and_the_planners_elsewhere():
    """The experiment of ``oracle_motivations = ["rest"]``: every choice made while rested
    once the model plans is the oracle's (recharging, or resting once the battery is full),
    every other planned choice is the model's own; before it plans, the Q tables choose as
    usual."""
    c = DmsConfig(values="drive_model", decision_every=5, oracle_skills={"rest": "recharge"},
                  oracle_motivations=["rest"], drive_model=DriveModelConfig(min_runs=2))
    dms = Dms(c, seed=3)
    rng = np.random.default_rng(0)
    battery, rested, elsewhere = 0.9, 0, 0
    for seq in range(1, 400):
        # a catch on about 1 iteration in 250, so that play comes to press between them
        skill, _ = dms.step(perception(seq, battery=battery, ball=(rng.uniform(0.34, 3.0), 0.1)))
        if dms.active.iteration == dms.iteration and dms.planning:   # a choice, made by the plan
            motivation = dms.dominant(seq)
            blocked = dms.model.blocked_at(dms.drives)
            if motivation == "rest":
                rested += 1
                assert skill.name == dms.oracle("rest", blocked)
            else:
                elsewhere += 1
                assert skill.name == dms.model.best(dms.drives, blocked, dms.at, dms.view, dms.iteration)
        battery = min(1.0, battery + 0.01) if skill.name == "recharge" else max(0.0, battery - 0.003)
    assert rested and elsewhere


@pytest.mark.parametrize("settings, message", [
    ({"oracle_motivations": ["sleep"], "values": "drive_model"}, "'oracle_motivations': 'sleep' is no motivation"),
    ({"oracle_motivations": ["rest"]}, "'oracle_motivations': takes the oracle's skill once the drive model plans; "
                                       'set values = "drive_model"')])
def test_bad_oracle_motivations_are_named(settings, message):
    with pytest.raises(ConfigError) as err:
        convert(settings, DmsConfig, "dms.toml")
    assert str(err.value).startswith("dms.toml: ") and message in str(err.value)


def test_the_summary_says_on_how_many_iterations_and_by_how_much_the_planner_differs_from_the_oracle():
    """A state's row counts the iterations on which the planned choice is the oracle's, at the
    drives of each, and the value the planner expects to gain by differing: never below 0
    (its choice is the best it values among the skills open there), 0 where every choice
    agrees; the summary weighs the states' shares by their iterations."""
    c = DmsConfig(values="drive_model", decision_every=5, drive_model=DriveModelConfig(min_runs=2))
    dms = Dms(c, seed=3)
    record = DmsRecord()
    rng = np.random.default_rng(1)
    battery = 0.9
    for seq in range(1, 250):
        skill, _ = dms.step(perception(seq, battery=battery, ball=(rng.uniform(0.2, 2.0), 0.1)))
        record.add(dms, dms.dominant(seq), skill.name, dms.state(perception(seq), dms.dominant(seq)), battery)
        battery = min(1.0, battery + 0.01) if skill.name == "recharge" else max(0.0, battery - 0.003)
    assert dms.planning
    summary = record.summary(dms)
    rows = summary["greedy_policy"]
    assert sum(r["iterations"] for r in rows) == record.iterations == 249
    for (state, motivation), row in zip(sorted(record.visited.items()), rows):
        same = 0
        for drives, at, view in record.visited_drives[state]:
            blocked = dms.model.blocked_at(drives)
            same += dms.model.best(drives, blocked, at, view) == dms.oracle(motivation, blocked)
        assert row["agreeing"] == pytest.approx(same / row["iterations"])
        assert row["value_gap"] >= 0.0 and (row["value_gap"] == 0.0 or row["agreeing"] < 1.0)
    assert summary["iteration_agreement"] == pytest.approx(
        sum(r["agreeing"] * r["iterations"] for r in rows) / record.iterations)


def test_a_run_without_iterations_is_not_kept():
    model = DriveModel(DmsConfig(values="drive_model"))
    model.add("rest", RunTrace())
    assert model.runs["rest"] == []


@pytest.mark.parametrize("settings, message", [
    ({"values": "model"}, "key 'values': expected one of 'q', 'drive_model', got 'model'"),
    ({"values": "drive_model", "reward": "excess_cost"}, "key 'values': \"drive_model\" replays runs"),
    ({"drive_model": {"grid": 1}}, "key 'drive_model.grid': expected a value in [2, inf], got 1"),
    ({"drive_model": {"min_runs": 0}}, "key 'drive_model.min_runs': expected a value in [1, inf]"),
    ({"drive_model": {"sweep": 3}}, "drive_model.sweep"),
    ({"drive_model": {"min_runs": 4, "runs_kept": 3}}, "key 'drive_model.min_runs': 4 runs of every skill"),
    ({"drive_model": {"until_ready": "oracle"}},
     "key 'drive_model.until_ready': expected one of 'q', 'fewest_runs', got 'oracle'"),
])
def test_bad_drive_model_settings_are_named(settings, message):
    with pytest.raises(ConfigError) as err:
        convert(settings, DmsConfig, "dms.toml")
    assert str(err.value).startswith("dms.toml: ") and message in str(err.value)


def test_a_grid_too_large_for_the_drives_is_named():
    with pytest.raises(ValueError, match="drive_model.grid: 200 points for each of 2 drives is 40000"):
        Dms(DmsConfig(values="drive_model", drive_model=DriveModelConfig(grid=200)))


@pytest.mark.parametrize("at_targets", [True, False])
def test_resting_on_the_dock_is_valued_apart_from_resting_elsewhere(at_targets):
    """Resting on the dock charges, resting elsewhere drains: told apart by the targets the
    robot was at when it chose (at_targets), resting is the best skill on the dock only;
    mixed, it is valued the same everywhere."""
    c = DmsConfig(values="drive_model", decision_every=30, deficit_cost=0.2,
                  drive_model=DriveModelConfig(min_runs=2, at_targets=at_targets))
    model = DriveModel(c)
    elsewhere, on_dock = (False, False), (False, True)      # targets: ball, dock
    for _ in range(3):
        model.add("chase_ball", trace(10, -0.004, catch_at=9, at=elsewhere))
        model.add("recharge", trace(40, 0.005, at=elsewhere))
        model.add("rest", trace(30, -0.0002, at=elsewhere))
        model.add("rest", trace(30, 0.01, at=on_dock))
    low = {"play": 0.1, "energy": 0.5}
    best = {at: model.best(low, set(), at) for at in (elsewhere, on_dock)}
    if at_targets:
        assert best == {elsewhere: "recharge", on_dock: "rest"}
    else:
        assert best[elsewhere] == best[on_dock]


def test_the_drive_models_runs_survive_a_restart_in_the_store(tmp_path):
    c = DmsConfig(values="drive_model", drive_model=DriveModelConfig(min_runs=1))
    model = DriveModel(c)
    model.add("chase_ball", trace(10, -0.004, catch_at=9, at=(False, False)))
    model.add("recharge", trace(40, 0.005, at=(False, True)))
    model.add("rest", trace(30, -0.0002, at=(True, False)))
    QStore(tmp_path / "q.sqlite").save_runs(model)
    again = DriveModel(c)
    assert QStore(tmp_path / "q.sqlite").load_runs(again) == 3
    for skill, runs in model.runs.items():
        (run,), (back,) = runs, again.runs[skill]
        assert back.at == run.at
        for name in ("seconds", "sensors", "caught"):
            np.testing.assert_array_equal(getattr(back, name), getattr(run, name))
    assert again.ready
    low = {"play": 0.1, "energy": 0.6}
    assert again.best(low, set(), (False, False)) == model.best(low, set(), (False, False))


def test_stored_runs_of_a_skill_this_configuration_lacks_are_a_clear_error(tmp_path):
    model = DriveModel(DmsConfig(values="drive_model"))
    model.add("rest", trace(30, -0.0002))
    QStore(tmp_path / "q.sqlite").save_runs(model)
    fewer = DmsConfig(values="drive_model", skills=[
        SkillConfig(name="chase_ball", motivation="play", target="ball"),
        SkillConfig(name="recharge", motivation="energy", target="dock"),
        SkillConfig(name="idle", motivation="rest", target="ball")])
    with pytest.raises(ValueError, match="holds drive model runs of skill 'rest'"):
        QStore(tmp_path / "q.sqlite").load_runs(DriveModel(fewer))


def test_a_replayed_run_leads_to_the_place_it_ended_at():
    """A recharge that ends on the dock leads to the dock's place (where resting charges),
    a chase that ends in a catch to the ball's; planned on the drives alone, to the one
    place."""
    for at_targets, expected in ((True, [(False, True), (True, False)]), (False, [None, None])):
        model = DriveModel(DmsConfig(values="drive_model", drive_model=DriveModelConfig(at_targets=at_targets)))
        docked = RunTrace()
        for i in range(5):
            docked.add(0.8, [0.02], [False, i >= 3])     # on the dock from the 4th iteration
        model.add("recharge", docked)
        model.add("chase_ball", trace(4, -0.004, catch_at=3))
        ends = []
        for skill in ("recharge", "chase_ball"):
            _, _, corners, _ = model._replay(skill, model.runs[skill][0], np.array([[0.1, 0.5]]))
            ends.append(model.places[int(corners[0, 0]) // len(model.points)])
        assert ends == expected


def test_with_in_view_a_recharge_with_the_dock_in_sight_is_valued_apart_from_a_search():
    """in_view: of a target the robot is not at, whether it is in view makes another place.
    A recharge chosen with the dock in view walks to it and charges, one chosen out of view
    searches and finds nothing: with the view the first is the better skill where the dock
    is seen, the second loses to a chase where it is not; without it both are one place."""
    def walk_and_charge() -> RunTrace:
        t = RunTrace(at=(False, False), view=(False, True))
        for i in range(30):
            t.add(0.8, [-0.002 if i < 10 else 0.02], [False, i >= 10], [False, True])
        return t

    def search() -> RunTrace:
        t = RunTrace(at=(False, False), view=(False, False))
        for _ in range(60):
            t.add(0.8, [-0.002], [False, False], [False, False])
        return t

    low = {"play": 0.3, "energy": 0.4}
    seen, unseen = ((False, True), (False, False))
    for in_view in (True, False):
        model = DriveModel(DmsConfig(values="drive_model", decision_every=30, deficit_cost=0.2,
                                     drive_model=DriveModelConfig(min_runs=2, in_view=in_view)))
        for _ in range(3):
            model.add("recharge", walk_and_charge())
            model.add("recharge", search())
            model.add("chase_ball", trace(8, -0.002, catch_at=7, at=(False, False)))
            model.add("rest", trace(30, -0.0002, at=(False, False)))
        values = {where: model.skill_values(low, (False, False), where) for where in (seen, unseen)}
        if in_view:
            assert len(model.places) == 9
            assert values[seen]["recharge"] > values[unseen]["recharge"]
            assert model.best(low, set(), (False, False), seen) == "recharge"
            assert model.best(low, set(), (False, False), unseen) == "chase_ball"
        else:
            assert values[seen] == values[unseen]


def test_with_in_view_a_search_cut_short_leads_to_where_it_left_the_dock():
    """A recharge interrupted once the dock came into view leads to the in-view place (from
    which the next recharge is a walk), one ending on the dock to the place at it."""
    model = DriveModel(DmsConfig(values="drive_model", drive_model=DriveModelConfig(in_view=True)))
    found = RunTrace(at=(False, False), view=(False, False))
    for i in range(6):
        found.add(0.8, [-0.002], [False, False], [False, i >= 4])
    docked = RunTrace(at=(False, False), view=(False, True))
    for i in range(6):
        docked.add(0.8, [0.02], [False, i >= 3], [False, True])
    ends = []
    for t in (found, docked):
        model.add("recharge", t)
        _, _, corners, _ = model._replay("recharge", model.runs["recharge"][-1], np.array([[0.1, 0.5]]))
        ends.append(model.places[int(corners[0, 0]) // len(model.points)])
    assert ends == [(0, 1), (0, 2)]


def test_with_in_view_a_place_of_too_few_runs_backs_off_to_its_at_or_not_place():
    """A place (in view or not) holding fewer than min_runs runs of a skill values it from
    the runs chosen at the same at-or-not place, not from every run: rests on the dock
    charge, rests elsewhere do not, and a rest chosen on the dock out of view of the ball
    (no run of its own there) is valued as the rests on the dock, not as every rest."""
    c = DmsConfig(values="drive_model", decision_every=30, deficit_cost=0.2,
                  drive_model=DriveModelConfig(min_runs=2, in_view=True))
    model = DriveModel(c)
    on_dock_ball_seen, on_dock_ball_unseen, elsewhere = ((False, True), (True, True)), ((False, True), (False, True)), \
        ((False, False), (True, False))
    for _ in range(3):
        for (at, view), charge in ((on_dock_ball_seen, 0.02), (elsewhere, -0.0002)):
            t = RunTrace(at=at, view=view)
            for _ in range(30):
                t.add(0.8, [charge], [False, at[1]], list(view))
            model.add("rest", t)
        model.add("chase_ball", trace(8, -0.002, catch_at=7, at=(False, False)))
        model.add("recharge", trace(30, 0.01, at=(False, False)))
    assert model._place(*on_dock_ball_unseen) == (0, 2)
    assert (0, 2) not in model._stacked["rest"] and ("at", False, True) in model._stacked["rest"]
    low = {"play": 0.1, "energy": 0.5}
    values = {name: model.skill_values(low, *where)["rest"]
              for name, where in (("seen", on_dock_ball_seen), ("unseen", on_dock_ball_unseen),
                                  ("elsewhere", elsewhere))}
    assert values["unseen"] == pytest.approx(values["seen"])
    assert values["unseen"] > values["elsewhere"] + 0.01


def test_in_view_without_at_targets_is_a_clear_config_error():
    with pytest.raises((ValueError, ConfigError), match="in_view"):
        DriveModelConfig(in_view=True, at_targets=False)


def test_a_rest_beside_the_ball_is_replayed_as_one_catch_not_one_per_iteration():
    """The DMS records where the robot is (at the ball on every iteration of a rest beside
    it) apart from what it caught (the first iteration only): the replay relieves the play
    drive once. A run stored before the two were kept apart counts a catch wherever the
    robot was at the ball."""
    c = DmsConfig(values="drive_model", decision_every=30)
    model = DriveModel(c)
    t = RunTrace(at=(True, False))
    for i in range(30):
        t.add(0.8, [-0.0002], [True, False], [True, False], [i == 0, False])
    model.add("rest", t)
    run = model.runs["rest"][0]
    growth = 30 * 0.8 * 0.004

    def end(run) -> float:
        _, _, corners, weights = model._replay("rest", run, np.array([[0.8, 0.1]]))
        return float((model.points[corners[0] % len(model.points)] * weights[0][:, None]).sum(axis=0)[0])

    assert end(run) == pytest.approx(0.8 - 0.5 + growth, abs=1e-9)
    run.catches = None
    assert end(run) == 0.0   # relieved to 0 on the second iteration, where the motivation turns to rest


def test_the_catches_survive_the_store(tmp_path):
    c = DmsConfig(values="drive_model", drive_model=DriveModelConfig(min_runs=1))
    model = DriveModel(c)
    t = RunTrace(at=(True, False))
    for i in range(3):
        t.add(0.8, [-0.0002], [True, False], [True, False], [i == 0, False])
    model.add("rest", t)
    QStore(tmp_path / "q.sqlite").save_runs(model)
    again = DriveModel(c)
    assert QStore(tmp_path / "q.sqlite").load_runs(again) == 1
    (run,), (back,) = model.runs["rest"], again.runs["rest"]
    np.testing.assert_array_equal(back.catches, run.catches)
    np.testing.assert_array_equal(back.caught_events, [[True, False], [False, False], [False, False]])


def test_the_view_survives_the_store_and_a_store_from_before_it_still_loads(tmp_path):
    """The runs' view is stored beside them; a store written before it was kept (no such
    columns) gains them and its runs load without a view, read as seen where the robot was
    at the target."""
    import sqlite3

    c = DmsConfig(values="drive_model", drive_model=DriveModelConfig(min_runs=1, in_view=True))
    model = DriveModel(c)
    t = RunTrace(at=(False, False), view=(True, False))
    for i in range(4):
        t.add(0.8, [-0.002], [i == 3, False], [True, i >= 2])
    model.add("chase_ball", t)
    QStore(tmp_path / "q.sqlite").save_runs(model)
    again = DriveModel(c)
    assert QStore(tmp_path / "q.sqlite").load_runs(again) == 1
    (run,), (back,) = model.runs["chase_ball"], again.runs["chase_ball"]
    assert back.view == run.view == (True, False)
    np.testing.assert_array_equal(back.visible, run.visible)

    old = tmp_path / "old.sqlite"
    db = sqlite3.connect(old)
    db.execute("CREATE TABLE drive_runs (n INTEGER PRIMARY KEY, skill TEXT, at TEXT, iterations INTEGER, "
               "seconds BLOB, sensors BLOB, caught BLOB)")
    db.execute("INSERT INTO drive_runs (skill, at, iterations, seconds, sensors, caught) VALUES (?,?,?,?,?,?)",
               ("rest", "[false, true]", 2, np.array([0.8, 0.8]).tobytes(), np.array([0.01, 0.01]).tobytes(),
                np.array([0, 1, 0, 1], np.uint8).tobytes()))
    db.commit()
    db.close()
    restored = DriveModel(c)
    assert QStore(old).load_runs(restored) == 1
    (rest,) = restored.runs["rest"]
    assert rest.view == () and rest.visible is None and rest.catches is None
    assert restored._place(rest.at, rest.view) == (0, 2)   # on the dock, so in view of it


@pytest.mark.parametrize("bonus", [0.0, 0.02, 1.0])
def test_the_count_bonus_adds_to_a_skills_value_by_the_runs_it_comes_from(bonus):
    """The choice ranks by the planned value plus bonus / sqrt(1 + the runs it comes from):
    with a large bonus the skill of the fewest runs is chosen, with none the best valued."""
    c = DmsConfig(values="drive_model", decision_every=30,
                  drive_model=DriveModelConfig(min_runs=1, bonus=bonus))
    model = DriveModel(c)
    here = (False, False)
    for i in range(8):
        model.add("chase_ball", trace(10, -0.004, catch_at=9, at=here))
        model.add("rest", trace(30, -0.0002, at=here))
        if i < 1:
            model.add("recharge", trace(30, 0.01, at=here))
    drives = {"play": 0.5, "energy": 0.1}
    plain, ranked = model.skill_values(drives, here), model.choice_values(drives, here)
    runs = {name: len(model.runs[name]) for name in model.names}
    for name in model.names:
        assert ranked[name] == pytest.approx(plain[name] + bonus / np.sqrt(1 + runs[name]))
    chosen = model.best(drives, set(), here)
    assert chosen == max(ranked, key=ranked.get)
    if bonus == 1.0:
        assert chosen == "recharge"          # one run against eight
    if bonus == 0.0:
        assert chosen == max(plain, key=plain.get) == "chase_ball"


def test_a_negative_count_bonus_is_a_clear_config_error():
    with pytest.raises((ValueError, ConfigError), match="bonus"):
        DriveModelConfig(bonus=-0.1)


def test_the_models_own_discount_plans_further_ahead_than_the_q_learnings():
    """[dms.drive_model] gamma: the replays discount by it per decision_every iterations;
    unset, by the Q-learning's gamma."""
    runs = trace(60, -0.002)
    discounts = {}
    for gamma in (None, 0.97):
        c = DmsConfig(values="drive_model", decision_every=30, deficit_cost=0.2,
                      drive_model=DriveModelConfig(gamma=gamma))
        model = DriveModel(c)
        model.add("rest", runs)
        _, discount, _, _ = model._replay("rest", model.runs["rest"][0], np.array([[0.05, 0.1]]))
        discounts[gamma] = float(discount[0])
    assert discounts[None] == pytest.approx(DmsConfig().q.gamma)
    assert discounts[0.97] == pytest.approx(0.97)


@pytest.mark.parametrize("gamma", [1.0, 1.5, -0.1, float("nan")])
def test_a_discount_outside_zero_to_below_one_is_a_clear_config_error(gamma):
    with pytest.raises((ValueError, ConfigError), match="gamma"):
        DriveModelConfig(gamma=gamma)


def test_the_staleness_bonus_grows_with_the_periods_since_a_skill_last_ran_and_a_run_resets_it():
    """[dms.drive_model] staleness_bonus (Dyna-Q+'s bonus at the choice): each skill gains
    kappa * sqrt(tau), tau the decision periods since a run of it ended; a skill its runs
    undervalue is chosen again once left untried long enough, and its next run resets the
    bonus. Without the DMS's iteration (``now``) there is none."""
    kappa, every = 0.01, 30
    c = DmsConfig(values="drive_model", decision_every=every,
                  drive_model=DriveModelConfig(min_runs=1, staleness_bonus=kappa))
    model = DriveModel(c)
    here = (False, False)
    model.add("recharge", trace(30, 0.01, at=here), now=30)
    for i in range(4):
        model.add("chase_ball", trace(10, -0.004, catch_at=9, at=here), now=100 + 10 * i)
        model.add("rest", trace(30, -0.0002, at=here), now=140 + 30 * i)
    drives = {"play": 0.5, "energy": 0.1}
    plain = model.skill_values(drives, here)
    assert model.choice_values(drives, here) == plain           # no clock, no bonus
    assert model.best(drives, set(), here) == max(plain, key=plain.get) == "chase_ball"
    now = 270
    ranked = model.choice_values(drives, here, now=now)
    last = {"recharge": 30, "chase_ball": 130, "rest": 230}
    for name in model.names:
        assert ranked[name] == pytest.approx(plain[name] + kappa * np.sqrt((now - last[name]) / every))
    # Choosing greedily, one run a period: the skills chosen keep their bonus small, and
    # recharge's grows until it covers its gap to the best valued (not before it grew).
    late, chosen = now, model.best(drives, set(), here, now=now)
    while chosen != "recharge" and late < 100_000:
        model.add(chosen, trace(10, -0.004, catch_at=9, at=here) if chosen == "chase_ball"
                  else trace(30, -0.0002, at=here), now=late)
        late += every
        chosen = model.best(drives, set(), here, now=late)
    assert chosen == "recharge" and late > now
    plain = model.skill_values(drives, here)
    bonus = kappa * np.sqrt((late - last["recharge"]) / every)
    assert plain["recharge"] + bonus >= max(plain.values())
    model.add("recharge", trace(30, 0.01, at=here), now=late)     # a run resets its bonus
    assert model.choice_values(drives, here, now=late)["recharge"] == pytest.approx(
        model.skill_values(drives, here)["recharge"])


def test_the_dms_clocks_each_skills_runs_and_its_summary_leaves_the_staleness_bonus_out():
    """The DMS passes its iteration: a run ending on iteration n sets that skill's clock to
    n. The greedy rows of the summary rank by what the model values (and the count bonus),
    not by the staleness bonus, which is exploration."""
    c = DmsConfig(values="drive_model", policy="oracle", decision_every=30,
                  drive_model=DriveModelConfig(min_runs=1, staleness_bonus=1.0))
    dms = Dms(c)
    dms.drives["play"] = 0.6
    battery = 0.9
    for seq in range(1, 40):
        battery -= 0.002
        dms.step(perception(seq, battery=battery, ball=(0.2 if seq == 20 else 1.0, 0.1)))
        if dms.ended:
            break
    assert dms.ended is not None and dms.ended[0] == "chase_ball"
    assert dms.model.last_ran["chase_ball"] == dms.iteration > 1
    assert dms.model.last_ran["recharge"] == 0
    for name in ("recharge", "rest"):
        dms.model.add(name, trace(30, 0.01 if name == "recharge" else -0.0002))
    visited = [({"play": 0.5, "energy": 0.1}, (False, False), (False, False))] * 3
    row = dms.planned(visited, "play")
    plain = dms.model.skill_values(*visited[0][:2])
    assert row.greedy == max(plain, key=plain.get) == "chase_ball"
    assert row.value_gap == pytest.approx(plain[row.greedy] - plain[row.oracle])
    dms.model.last_ran["chase_ball"] = 10_000          # chased just now, the others long ago
    assert dms.model.best(visited[0][0], set(), visited[0][1], now=10_000) != "chase_ball"
    assert dms.planned(visited, "play").greedy == "chase_ball"


@pytest.mark.parametrize("own", [False, True])
def test_the_staleness_bonus_can_be_kept_to_the_skills_of_the_dominant_motivation(own):
    """staleness_own_motivation: under energy only recharge gains the bonus, when rested
    only rest; without it every skill left untried does."""
    kappa, every = 0.01, 30
    model = DriveModel(DmsConfig(values="drive_model", decision_every=every, drive_model=DriveModelConfig(
        min_runs=1, staleness_bonus=kappa, staleness_own_motivation=own)))
    for name, t in (("chase_ball", trace(10, -0.004, catch_at=9)), ("recharge", trace(30, 0.01)),
                    ("rest", trace(30, -0.0002))):
        model.add(name, t, now=0)
    bonus = kappa * np.sqrt(300 / every)
    for drives, gains in (({"play": 0.1, "energy": 0.6}, "recharge"), ({"play": 0.1, "energy": 0.1}, "rest"),
                          ({"play": 0.6, "energy": 0.1}, "chase_ball")):
        plain, ranked = model.skill_values(drives), model.choice_values(drives, now=300)
        for name in model.names:
            expected = bonus if (name == gains or not own) else 0.0
            assert ranked[name] == pytest.approx(plain[name] + expected)


@pytest.mark.parametrize("kappa", [-0.01, float("nan")])
def test_a_negative_or_nan_staleness_bonus_is_a_clear_config_error(kappa):
    with pytest.raises((ValueError, ConfigError), match="staleness_bonus"):
        DriveModelConfig(staleness_bonus=kappa)

"""Model division, the LTM store criterion, and the LTM database (real SQLite)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from mdb.config import resolve_path
from mdb.division import DivisionConfig, ModelOverride, divide
from mdb.genome import Genome, mse
from mdb.messages import Action, ModelBest, Perception, Satisfaction
from mdb.robot_config import load_robot
from services.memory.core import Memory, MemoryConfig, MemoryInputError
from services.memory.criterion import StoreCriterion, Tracker
from services.memory.ltm import Entry, Ltm

ROBOT = load_robot(resolve_path("deploy/robots/aibo.toml"))


def test_automatic_division_is_the_papers():
    d = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"]))
    m = d.models
    assert m["w_ball_distance"].inputs == ("ball_distance", "ball_angle", "angular_speed")
    assert m["w_ball_angle"].inputs == ("ball_distance", "ball_angle", "angular_speed")
    assert m["w_ball_angle"].target == "ball_angle"
    assert m["w_dock_distance"].needs_visible_t == ("dock",)
    assert m["i_battery"].inputs == ("battery", "angular_speed") and m["i_battery"].kind == "internal"
    assert m["s_satisfaction"].inputs == ("ball_distance", "ball_angle", "dock_distance", "dock_angle")
    assert set(m) == {"w_ball_distance", "w_ball_angle", "w_dock_distance", "w_dock_angle",
                      "i_battery", "s_satisfaction"}


def test_paper_faithful_ball_only_division():
    d = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False))
    assert set(d.models) == {"w_ball_distance", "w_ball_angle", "s_satisfaction"}
    assert d.models["s_satisfaction"].inputs == ("ball_distance", "ball_angle")


def test_explicit_models_override_the_division():
    d = divide(ROBOT, DivisionConfig(models=[ModelOverride(id="w_turn", kind="world",
                                                             inputs=["ball_angle", "angular_speed"],
                                                             target="ball_angle")]))
    assert list(d.models) == ["w_turn"] and d.models["w_turn"].needs_visible_t == ("ball",)


def test_world_models_can_read_the_previous_action_too():
    d = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], previous_actions=True))
    m = d.models
    assert m["w_ball_angle"].inputs == ("ball_distance", "ball_angle", "angular_speed", "previous_angular_speed")
    assert m["i_battery"].inputs == ("battery", "angular_speed")
    assert m["s_satisfaction"].inputs == ("ball_distance", "ball_angle", "dock_distance", "dock_angle")
    assert d.ranges["previous_angular_speed"] == d.ranges["angular_speed"]


@pytest.mark.parametrize("conf, message", [
    (DivisionConfig(action_inputs=["jump"]), "action_inputs: 'jump' is not an actuator"),
    (DivisionConfig(previous_actions=True, models=[ModelOverride(id="w", kind="world", inputs=["ball_angle"],
                                                                 target="ball_angle")]),
     "previous_actions: with explicit models, list the previous_<actuator>"),
    (DivisionConfig(targets=["cat"]), "targets: 'cat' is not a target"),
    (DivisionConfig(models=[ModelOverride(id="x", kind="world", inputs=["sonar"], target="ball_angle")]),
     "unknown sensor 'sonar'"),
    (DivisionConfig(ranges={"ball_distance": [2.0, 1.0]}), "low must be below high"),
    (DivisionConfig(predict_change=["satisfaction"]), "predict_change: 'satisfaction' is not a sensor a world"),
    (DivisionConfig(predict_change=["ball_angle"], models=[ModelOverride(id="w", kind="world",
                                                                         inputs=["ball_distance"], target="ball_angle")]),
     r"predict_change: 'ball_angle' is not a sensor .* from its own value \(expected one of \[\]\)"),
])
def test_bad_division(conf, message):
    with pytest.raises(ValueError, match=message):
        divide(ROBOT, conf)


def test_a_division_marks_the_sensors_whose_change_is_predicted():
    d = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], predict_change=["dock_angle", "battery"]))
    assert d.models["w_dock_angle"].predicts_change == ("dock_angle",)
    assert d.models["i_battery"].predicts_change == ("battery",)
    assert d.models["w_dock_distance"].predicts_change == () and d.models["w_ball_angle"].predicts_change == ()
    group = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], group_models=True,
                                         predict_change=["ball_angle"]))
    assert group.models["w_ball"].predicts_change == ("ball_angle",)   # one output of a group model


def test_normalization_uses_the_ranges():
    d = divide(ROBOT, DivisionConfig(ranges={"ball_distance": [0.0, 3.0]}))
    assert d.normalize("ball_distance", 0.0) == -1.0 and d.normalize("ball_distance", 1.5) == 0.0
    assert d.normalize("ball_distance", 9.0) == 1.0  # clipped
    assert d.denormalize("ball_distance", 0.0) == pytest.approx(1.5)


def test_store_criterion_needs_success_and_stability():
    t = Tracker(StoreCriterion(success_mse=0.01, stable_versions=3, stability=0.5, improve_factor=0.5))
    assert not t.observe(1, 0.008, "play")
    assert not t.observe(2, 0.02, "play")     # not successful
    assert not t.observe(3, 0.008, "play")
    assert not t.observe(4, 0.009, "play")
    assert t.observe(5, 0.008, "play")        # 3 versions in a row <= 0.01 and stable
    assert not t.observe(6, 0.007, "play")    # not clearly better than the stored one
    assert t.observe(7, 0.007, "rest")        # the motivation changed: a new context


def test_store_criterion_judges_clearly_better_on_the_current_data():
    """The stored model's fitness was measured on an older STM: on the data the STM holds
    now it may be far worse, and a newer model that fits those data is stored again."""
    t = Tracker(StoreCriterion(success_mse=0.01, stable_versions=2, stability=1.0, improve_factor=0.7))
    assert not t.observe(1, 0.0003, "play") and t.observe(2, 0.0003, "play")   # fitted to a few alike samples
    assert not t.observe(3, 0.004, "play")                    # by the stored number alone: worse
    assert t.observe(4, 0.004, "play", now=(0.004, 4.1))      # on the data of now: far better
    assert not t.observe(5, 0.004, "play", now=(0.004, 0.005))  # only a little better


def _genome(seed: int) -> Genome:
    return Genome.random([3, 4, 1], np.random.default_rng(seed), scale=0.5)


def test_ltm_retrieval_rescored_on_the_current_stm(tmp_path):
    ltm = Ltm(tmp_path / "m.sqlite", max_per_model=10)
    x = np.random.default_rng(0).uniform(-1, 1, (30, 3)).astype(np.float32)
    genomes = [_genome(i) for i in range(6)]
    target_genome = genomes[4]
    from mdb.genome import forward
    y = forward(target_genome, x)
    for i, g in enumerate(genomes):  # stored fitness says nothing about this STM
        ltm.store(Entry(model="w", genome=g, fitness=0.1 + i * 0.01))
    best = ltm.best("w", 2, x, y)
    assert best[0].genome == target_genome and best[0].score == pytest.approx(0.0, abs=1e-10)
    assert best[1].score == pytest.approx(mse(best[1].genome, x, y))
    ltm.close()


def test_ltm_retrieval_puts_the_asked_motivation_first(tmp_path):
    """At a change of motivation the STM still holds the old motivation's data: the models
    stored under the new one must come first even when the old ones fit that data better."""
    ltm = Ltm(tmp_path / "m.sqlite", max_per_model=10)
    x = np.random.default_rng(1).uniform(-1, 1, (30, 3)).astype(np.float32)
    from mdb.genome import forward
    energy = [_genome(i) for i in range(3)]
    play = [_genome(10 + i) for i in range(2)]
    y = forward(energy[0], x)  # the STM's data: the energy era's
    for g in energy:
        ltm.store(Entry(model="w", genome=g, fitness=0.1, motivation="energy"))
    for g in play:
        ltm.store(Entry(model="w", genome=g, fitness=0.1, motivation="play"))
    assert ltm.best("w", 1, x, y)[0].genome == energy[0]           # no context: by error alone
    best = ltm.best("w", 3, x, y, motivation="play")
    assert [e.motivation for e in best] == ["play", "play", "energy"]
    assert best[0].score <= best[1].score and best[2].genome == energy[0]
    ltm.close()


def test_ltm_size_bound_drops_the_oldest_of_the_most_crowded_motivation(tmp_path):
    ltm = Ltm(tmp_path / "m.sqlite", max_per_model=3)
    for i, (f, motivation) in enumerate([(0.0001, "play"), (0.3, "play"), (0.4, "energy")]):
        ltm.store(Entry(model="w", genome=_genome(i), fitness=f, motivation=motivation, created=1.0 + i))
    # A worse stored fitness is no reason to be refused: it was measured on another STM.
    assert ltm.store(Entry(model="w", genome=_genome(9), fitness=0.9, motivation="energy", created=10.0))
    # Play and energy hold two each now: the newcomer's motivation gives up its oldest.
    assert ltm.store(Entry(model="w", genome=_genome(8), fitness=0.5, motivation="play", created=11.0))
    assert [(e.fitness, e.motivation) for e in ltm.entries("w")] == [(0.5, "play"), (0.9, "energy"), (0.3, "play")]
    ltm.close()
    again = Ltm(tmp_path / "m.sqlite", max_per_model=3)  # survives a restart
    assert again.count("w") == 3
    again.close()


def test_ltm_without_data_offers_the_newest_of_the_motivation_first(tmp_path):
    ltm = Ltm(tmp_path / "m.sqlite", max_per_model=10)
    for i, motivation in enumerate(["play", "play", "energy"]):
        ltm.store(Entry(model="w", genome=_genome(i), fitness=0.001 * (3 - i), motivation=motivation, created=1.0 + i))
    assert [e.genome for e in ltm.by_context(ltm.entries("w"), "play")] == [_genome(1), _genome(0), _genome(2)]
    ltm.close()


def _memory(tmp_path, **conf) -> Memory:
    config = MemoryConfig(division=DivisionConfig(action_inputs=["angular_speed"], targets=["ball"],
                                                  internal=False), **conf)
    return Memory(config, ROBOT, Ltm(tmp_path / "m.sqlite"))


def _perception(seq, d=1.0, a=0.1, visible=True):
    return Perception(seq=seq, stamp=seq * 0.8, visible={"ball": visible, "dock": False},
                      sensors={"ball_distance": d, "ball_angle": a, "dock_distance": 0.0, "dock_angle": 0.0,
                               "battery": 0.9, "head_angle": 0.0, "bump": 0.0})


def test_memory_turns_parts_into_normalized_samples(tmp_path):
    m = _memory(tmp_path)
    m.add_perception(_perception(0, d=1.2, a=0.2))
    m.add_action(Action(seq=0, stamp=0.0, actuators={"angular_speed": 0.25, "linear_speed": 0.1}))
    changed = m.add_perception(_perception(1, d=1.1, a=0.1)).changed
    assert changed == {"w_ball_distance", "w_ball_angle"}
    snap = m.snapshot("w_ball_distance")
    np.testing.assert_allclose(snap.inputs.array()[0], [2 * 1.2 / 6 - 1, 0.2 / np.pi, 1.0], rtol=1e-6)
    np.testing.assert_allclose(snap.targets.array()[0], [2 * 1.1 / 6 - 1], rtol=1e-6)
    assert m.add_satisfaction(Satisfaction(seq=1, value=0.8, motivation="play")).changed == {"s_satisfaction"}
    s = m.snapshot("s_satisfaction")
    np.testing.assert_allclose(s.inputs.array()[0], [2 * 1.1 / 6 - 1, 0.1 / np.pi], rtol=1e-6)
    np.testing.assert_allclose(s.targets.array()[0], [0.6], rtol=1e-6)


def test_invisible_targets_give_no_world_sample(tmp_path):
    m = _memory(tmp_path)
    m.add_perception(_perception(0, visible=False))
    m.add_action(Action(seq=0, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    assert m.add_perception(_perception(1)).changed == set()
    assert m.counters["invalid.w_ball_distance"] == 1


def test_memory_refuses_what_it_cannot_use(tmp_path):
    m = _memory(tmp_path)
    with pytest.raises(MemoryInputError, match="unknown model 'w_sonar'"):
        m.snapshot("w_sonar")
    with pytest.raises(MemoryInputError, match="outside the configured range"):
        m.add_satisfaction(Satisfaction(seq=1, value=7.0, motivation="play"))
    with pytest.raises(MemoryInputError, match=r"network \[2, 1\] does not fit model w_ball_angle"):
        m.check_genome("w_ball_angle", Genome.random([2, 1], np.random.default_rng(0)), "ModelBest")
    m.add_perception(Perception(seq=0, stamp=0.0, visible={"ball": True}, sensors={"ball_distance": 1.0}))
    m.add_action(Action(seq=0, stamp=0.0, actuators={"angular_speed": 0.0}))
    with pytest.raises(MemoryInputError, match="needs 'ball_angle'"):
        m.add_perception(_perception(1))
    assert m.stms["w_ball_distance"].size == 0


def test_stm_journal_survives_a_restart(tmp_path):
    m = _memory(tmp_path)
    for seq in range(6):
        m.add_perception(_perception(seq, d=1.0 + seq / 10))
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    before = m.snapshot("w_ball_distance")
    m.close()                                      # a clean shutdown: journaled, versions released
    again = _memory(tmp_path)
    after = again.snapshot("w_ball_distance")
    assert after.version == before.version and after.inputs == before.inputs and after.targets == before.targets


def test_a_jump_no_action_could_make_stays_out_of_the_world_models(tmp_path):
    config = MemoryConfig(division=DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False,
                                                  max_change={"ball_distance": 0.3}))
    m = Memory(config, ROBOT, Ltm(tmp_path / "m.sqlite"))
    m.add_perception(_perception(0, d=0.3))
    m.add_action(Action(seq=0, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    changed = m.add_perception(_perception(1, d=1.4)).changed   # the teacher re-placed the ball
    assert "w_ball_distance" not in changed and m.counters["implausible.w_ball_distance"] == 1
    # The bearing model reads the distance: its transition is the teacher's doing too.
    assert "w_ball_angle" not in changed and m.counters["implausible.w_ball_angle"] == 1
    m.add_action(Action(seq=1, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    changed = m.add_perception(_perception(2, d=1.3)).changed   # an ordinary step after it
    assert {"w_ball_distance", "w_ball_angle"} <= changed


def test_a_reversed_turn_stays_out_of_the_world_models_with_max_action_change(tmp_path):
    """The body still answers the turn before: a sample whose command changed more than
    max_action_change from the applied one before it stays out of the world models; the
    satisfaction sample of the iteration counts, and a steady turn is stored as before."""
    config = MemoryConfig(division=DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False),
                          max_action_change={"angular_speed": 0.25})
    m = Memory(config, ROBOT, Ltm(tmp_path / "m.sqlite"))

    def seen(seq, previous_turn):
        p = _perception(seq, d=1.0 - seq / 20)
        if previous_turn is not None:   # the gateway's previous_<actuator>: the turn applied before
            p.sensors["previous_angular_speed"] = previous_turn
        return p

    def turn(seq, w):
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": w, "linear_speed": 0.1}))

    m.add_perception(seen(0, None))
    turn(0, 0.25)                                  # no turn before it: counts
    assert {"w_ball_distance", "w_ball_angle"} <= m.add_perception(seen(1, 0.25)).changed
    turn(1, -0.25)                                 # reversed: a change of 0.5
    changed = m.add_perception(seen(2, -0.25)).changed
    assert changed == set()
    assert m.counters["unsettled.w_ball_angle"] == 1 and m.counters["unsettled.w_ball_distance"] == 1
    assert m.add_satisfaction(Satisfaction(seq=2, value=0.5, motivation="play")).changed == {"s_satisfaction"}
    turn(2, -0.05)                                 # a change of 0.2: within the limit
    assert {"w_ball_distance", "w_ball_angle"} <= m.add_perception(seen(3, -0.05)).changed
    assert m.snapshot("w_ball_angle").inputs.rows == 2


def test_a_reversed_turn_counts_while_the_stm_is_young_with_max_action_change_after(tmp_path):
    """With max_action_change_after = 2 a reversal is stored while the model's STM holds
    fewer than 2 samples, and kept out once it holds 2."""
    config = MemoryConfig(division=DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False),
                          max_action_change={"angular_speed": 0.25}, max_action_change_after=2)
    m = Memory(config, ROBOT, Ltm(tmp_path / "m.sqlite"))
    turns = [0.25, -0.25, 0.25, -0.25]             # every one after the first reversed
    m.add_perception(_perception(0, d=1.0))
    stored = []
    for seq, w in enumerate(turns):
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": w, "linear_speed": 0.1}))
        p = _perception(seq + 1, d=1.0 - (seq + 1) / 20)
        p.sensors["previous_angular_speed"] = w    # the gateway's: the turn applied before seq + 1
        m.add_perception(p)
        stored.append(m.snapshot("w_ball_angle").inputs.rows)
    assert stored == [1, 2, 2, 2]                  # the first reversal counted, the later ones did not
    assert m.counters["unsettled.w_ball_angle"] == 2


@pytest.mark.parametrize("bad", [-1, float("nan")])
def test_a_bad_max_action_change_after_is_a_clear_config_error(bad):
    with pytest.raises(ValueError, match="max_action_change_after"):
        MemoryConfig(max_action_change_after=bad)


@pytest.mark.parametrize("limits, what", [({"linear_speed": 0.1}, "unknown actions ['linear_speed']"),
                                          ({"angular_speed": -0.1}, "max_action_change.angular_speed"),
                                          ({"angular_speed": float("nan")}, "max_action_change.angular_speed")])
def test_a_bad_max_action_change_is_a_clear_config_error(tmp_path, limits, what):
    from services.memory.core import check_memory

    with pytest.raises(ValueError, match=re.escape(what)):
        check_memory(MemoryConfig(division=DivisionConfig(action_inputs=["angular_speed"], targets=["ball"],
                                                          internal=False), max_action_change=limits))


def test_a_transition_driven_by_an_actuator_the_models_do_not_read_stays_out_of_them(tmp_path):
    """The robot standing still while it rests (linear speed 0, where the models, which read
    the turn only, assume the default 0.1 m/s): not what the world models model. The
    satisfaction sample of the iteration still counts (it reads no action)."""
    config = MemoryConfig(division=DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False))
    m = Memory(config, ROBOT, Ltm(tmp_path / "m.sqlite"))
    m.add_perception(_perception(0, d=1.0))
    m.add_action(Action(seq=0, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.0}))
    changed = m.add_perception(_perception(1, d=1.0)).changed
    assert changed == set()
    assert m.counters["unmodelled_action.w_ball_distance"] == 1 and m.counters["unmodelled_action.w_ball_angle"] == 1
    assert m.add_satisfaction(Satisfaction(seq=1, value=1.0, motivation="rest")).changed == {"s_satisfaction"}
    m.add_action(Action(seq=1, stamp=0.0, actuators={"angular_speed": 0.1, "linear_speed": 0.1}))   # walking again
    assert m.add_perception(_perception(2, d=0.9)).changed == {"w_ball_distance", "w_ball_angle"}
    # An actuator the models read may take any value; a missing one counts as its default.
    m.add_action(Action(seq=2, stamp=0.0, actuators={"angular_speed": -0.2}))
    assert m.add_perception(_perception(3, d=0.8)).changed == {"w_ball_distance", "w_ball_angle"}


def test_the_store_rule_survives_a_restart_of_the_memory(tmp_path):
    criterion = StoreCriterion(success_mse=0.01, stable_versions=2, stability=1.0, improve_factor=0.7)
    genome = Genome.random([3, 4, 1], np.random.default_rng(0), scale=0.5)

    def best(version, fitness):
        return ModelBest(model="w_ball_angle", worker="x", genome=genome, fitness=fitness, stm_version=version,
                         generation=version)

    m = _memory(tmp_path, store=criterion)
    assert not m.on_model_best(best(1, 0.002)) and m.on_model_best(best(2, 0.002))   # stored
    m.ltm.close()
    again = _memory(tmp_path, store=criterion)          # the memory restarted (same LTM file)
    assert not again.on_model_best(best(3, 0.004)) and not again.on_model_best(best(4, 0.004))  # worse: not stored
    assert again.on_model_best(best(5, 0.001))          # clearly better: stored
    assert again.ltm.count("w_ball_angle") == 2
    assert again.trackers["w_ball_angle"].stored_genome == genome


def test_a_model_is_stored_again_once_it_beats_the_stored_one_on_the_current_stm(tmp_path):
    criterion = StoreCriterion(success_mse=0.01, stable_versions=2, stability=1.0, improve_factor=0.7)
    m = _memory(tmp_path, store=criterion)
    for seq in range(6):
        m.add_perception(_perception(seq, d=1.0 + seq / 10))
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    snap = m.stms["w_ball_angle"].snapshot()
    assert len(snap.inputs) >= 3
    rng = np.random.default_rng(3)
    poor = Genome.random([snap.inputs.shape[1], 4, 1], rng, scale=2.0)
    good = Genome.random([snap.inputs.shape[1], 4, 1], rng, scale=0.01)
    assert mse(good, snap.inputs, snap.targets) < 0.7 * mse(poor, snap.inputs, snap.targets)

    def best(genome, version, fitness):
        return ModelBest(model="w_ball_angle", worker="x", genome=genome, fitness=fitness, stm_version=version,
                         generation=version)

    assert not m.on_model_best(best(poor, 1, 0.0001)) and m.on_model_best(best(poor, 2, 0.0001))
    # The good model reports a worse fitness than the poor one once did, but it is far
    # better on the samples the STM holds now: stored.
    assert not m.on_model_best(best(poor, 3, 0.0001))     # the same model again: never twice
    assert m.on_model_best(best(good, 4, 0.002))
    assert m.ltm.count("w_ball_angle") == 2


def test_stm_versions_are_never_reused_after_a_crash(tmp_path):
    m = _memory(tmp_path)
    for seq in range(3):
        m.add_perception(_perception(seq, d=1.0 + seq / 10))
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    m.flush()                                      # the journal holds this version...
    journaled = m.stms["w_ball_angle"].version
    for seq in range(3, 6):                        # ...these later ones are announced, then a crash
        m.add_perception(_perception(seq, d=1.0 + seq / 10))
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    announced = m.stms["w_ball_angle"].version
    assert announced > journaled
    m.ltm.close()                                  # no flush: the journal is older than the bus
    again = _memory(tmp_path)
    assert again.stms["w_ball_angle"].size == 2                     # what the journal held
    again.add_perception(_perception(6, d=1.5))
    assert again.stms["w_ball_angle"].version > announced


def test_initial_relevance_marks_samples_after_a_change_of_motivation_and_near_a_success(tmp_path):
    from services.memory.core import RelevanceConfig
    from services.memory.stm import StmConfig

    m = _memory(tmp_path, stm=StmConfig(capacity=50, strategy="saliency"),
                relevance=RelevanceConfig(base=0.25, change_window=2, satisfied_above=0.9))

    def iteration(seq, value, motivation):
        m.add_perception(_perception(seq, d=1.0 + seq / 50))
        m.add_satisfaction(Satisfaction(seq=seq, value=value, motivation=motivation))
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))

    for seq, value, motivation in [(0, 0.5, "play"), (1, 0.5, "play"), (2, 0.95, "play"), (3, 0.5, "play"),
                                   (4, 0.5, "energy"), (5, 0.5, "energy"), (6, 0.5, "energy"), (7, 0.5, "energy")]:
        iteration(seq, value, motivation)
    stm = m.stms["s_satisfaction"]
    by_time = dict(zip(stm.times().tolist(), stm._relevance[:stm.size].tolist()))
    # the pair ending at seq 2 (satisfied), and those ending within 2 of the change at 4
    assert by_time == {0: 0.25, 1: 1.0, 2: 0.25, 3: 1.0, 4: 1.0, 5: 1.0, 6: 0.25}


def test_a_snapshot_carries_the_loss_its_stm_asks_for(tmp_path):
    from services.memory.stm import StmConfig

    m = _memory(tmp_path, stm=StmConfig(capacity=10, huber_delta=0.05))
    assert m.snapshot("w_ball_angle").huber_delta == 0.05
    (tmp_path / "plain").mkdir()
    assert _memory(tmp_path / "plain").snapshot("w_ball_angle").huber_delta == 0.0


def test_a_resuming_satisfaction_stm_brings_play_back_after_a_restart_of_the_memory(tmp_path):
    """Play, recharge, a restart of the memory, play again: the satisfaction STM takes play
    up with the samples it held, from the journal."""
    from services.memory.stm import StmConfig

    resume = {"s_satisfaction": StmConfig(capacity=5, per_context=True, resume_context=True)}
    m = _memory(tmp_path, stm_models=resume)

    def iteration(memory, seq, value, motivation):
        memory.add_perception(_perception(seq, d=1.0 + seq / 50))
        memory.add_satisfaction(Satisfaction(seq=seq, value=value, motivation=motivation))
        memory.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))

    for seq in range(6):
        iteration(m, seq, 0.5, "play")
    play = m.snapshot("s_satisfaction")
    for seq in range(6, 9):
        iteration(m, seq, 0.1, "energy")
    assert m.snapshot("s_satisfaction").motivation == "energy"
    m.flush()
    m.ltm.close()
    again = _memory(tmp_path, stm_models=resume)
    iteration(again, 9, 0.5, "play")   # pairs are not journaled: 9 -> 10 is the first one back
    iteration(again, 10, 0.5, "play")
    snap = again.snapshot("s_satisfaction")
    assert snap.motivation == "play" and snap.version > play.version
    old = {r.tobytes() for r in np.hstack([play.inputs.array(), play.targets.array()])}
    rows = [r.tobytes() for r in np.hstack([snap.inputs.array(), snap.targets.array()])]
    assert len(rows) == 5 and sum(r in old for r in rows) == 4   # play's newest samples and the new one


def test_the_ltm_keeps_behaviours_by_motivation_and_best_obtained_satisfaction(tmp_path):
    """Evolved controllers (behaviour id b_<actuator>) are stored with their context and
    come back by motivation, the best obtained satisfaction first (stored as its negative);
    a network of the wrong shape or an unknown behaviour is refused by name."""
    from mdb.messages import LtmEntry

    m = _memory(tmp_path)
    assert m.division.behaviors() == {"b_angular_speed": (2, 1)}   # reads what s_satisfaction reads
    layers = [2, 4, 1]

    def controller(i):
        return Genome.from_vector(layers, np.full(17, 0.1 * i, dtype=np.float32))

    for i, (motivation, mean) in enumerate([("play", 0.4), ("energy", 0.9), ("play", 0.7), ("play", 0.5)]):
        m.store_message(LtmEntry(model="b_angular_speed", genome=controller(i), fitness=-mean, motivation=motivation))
    reply = m.ltm_best("b_angular_speed", 2, "play")
    assert [e.fitness for e in reply.entries] == [-0.7, -0.5]
    assert all(e.motivation == "play" for e in reply.entries)
    assert reply.entries[0].genome.weights == controller(2).weights
    assert [e.motivation for e in m.ltm_best("b_angular_speed", 5, "energy").entries] == \
        ["energy", "play", "play", "play"]
    with pytest.raises(MemoryInputError, match=r"does not fit behaviour b_angular_speed \(2 inputs -> 1 output\)"):
        m.store_message(LtmEntry(model="b_angular_speed", genome=Genome.random([3, 4, 1], np.random.default_rng(0)),
                                 fitness=0.0))
    with pytest.raises(MemoryInputError, match="unknown model 'b_jump'.*behaviours \\['b_angular_speed'\\]"):
        m.ltm_best("b_jump", 1)
    with pytest.raises(MemoryInputError, match="unknown model 'b_angular_speed'"):   # bests are models'
        m.on_model_best(ModelBest(model="b_angular_speed", worker="w", genome=controller(0), fitness=0.0,
                                  generation=1, stm_version=1))
    assert m.ltm.count("b_angular_speed") == 4


def test_a_satisfaction_sample_holds_only_what_its_motivation_reads(tmp_path):
    """With [division] satisfaction_inputs_by_motivation, a sample taken under energy keeps
    the dock's inputs and holds the ball's at 0; under play it keeps the ball's."""
    m = Memory(MemoryConfig(division=DivisionConfig(
        action_inputs=["angular_speed"], internal=False,
        satisfaction_inputs_by_motivation={"energy": ["dock_distance", "dock_angle"]})), ROBOT, Ltm(tmp_path / "m.sqlite"))

    def perception(seq):
        return Perception(seq=seq, stamp=seq * 0.8, visible={"ball": True, "dock": True},
                          sensors={"ball_distance": 1.2, "ball_angle": 0.2, "dock_distance": 2.4, "dock_angle": -0.3,
                                   "battery": 0.9, "head_angle": 0.0, "bump": 0.0})

    for seq, motivation in enumerate(["play", "play", "energy", "energy"]):
        m.add_perception(perception(seq))
        m.add_satisfaction(Satisfaction(seq=seq, value=0.5, motivation=motivation))
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    whole = [2 * 1.2 / 6 - 1, 0.2 / np.pi, 2 * 2.4 / 6 - 1, -0.3 / np.pi]
    snap = m.snapshot("s_satisfaction")
    assert snap.motivation == "energy"
    rows = snap.inputs.array()
    np.testing.assert_allclose(rows[0], whole, rtol=1e-6)                   # taken under play
    np.testing.assert_allclose(rows[-1], [0.0, 0.0, *whole[2:]], rtol=1e-6)  # under energy


def test_a_mirrored_satisfaction_input_stores_each_sample_with_its_mirror_image(tmp_path):
    """[memory] satisfaction_mirror = ["ball_angle"]: a sample with the ball to the left is
    also stored with it to the right (same satisfaction); one dead ahead is stored once."""
    m = Memory(MemoryConfig(division=DivisionConfig(
        action_inputs=["angular_speed"], targets=["ball"], internal=False, ranges={"ball_angle": [-1.0, 1.0]}),
        satisfaction_mirror=["ball_angle"]), ROBOT, Ltm(tmp_path / "mirror.sqlite"))
    for seq, angle in enumerate([0.3, 0.3, 0.0]):
        m.add_perception(_perception(seq, d=1.2, a=angle))
        m.add_satisfaction(Satisfaction(seq=seq, value=0.5, motivation="play"))
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    snap = m.snapshot("s_satisfaction")
    d = 2 * 1.2 / 6 - 1
    np.testing.assert_allclose(snap.inputs.array(), [[d, 0.3], [d, -0.3], [d, 0.0]], rtol=1e-6)
    np.testing.assert_allclose(snap.targets.array()[:, 0], [0.0, 0.0, 0.0], atol=1e-6)
    assert m.stms["w_ball_angle"].size == 2    # the world models' samples are not mirrored


def test_a_sign_blind_satisfaction_input_is_stored_as_its_magnitude(tmp_path):
    """[division] satisfaction_even = ["ball_angle"]: the satisfaction STM holds the ball's
    bearing as its magnitude, so a ball on the left and one as far on the right are one
    sample and the mirror image adds nothing; the world models keep the signed bearing."""
    m = Memory(MemoryConfig(division=DivisionConfig(
        action_inputs=["angular_speed"], targets=["ball"], internal=False, ranges={"ball_angle": [-1.0, 1.0]},
        satisfaction_even=["ball_angle"]), satisfaction_mirror=["ball_angle"]), ROBOT, Ltm(tmp_path / "even.sqlite"))
    for seq, angle in enumerate([0.3, -0.3, -0.2]):
        m.add_perception(_perception(seq, d=1.2, a=angle))
        m.add_satisfaction(Satisfaction(seq=seq, value=0.5, motivation="play"))
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    d = 2 * 1.2 / 6 - 1
    np.testing.assert_allclose(m.snapshot("s_satisfaction").inputs.array(), [[d, 0.3], [d, 0.2]], rtol=1e-6)
    assert m.snapshot("w_ball_angle").inputs.array()[:, 1].min() < 0


@pytest.mark.parametrize("conf, match", [
    (dict(satisfaction_mirror=["battery"]), "satisfaction_mirror: 'battery' is not an input"),
    (dict(satisfaction_mirror=["ball_distance"]), r"the range of 'ball_distance' is \[0.0, 6.0\]; a mirrored input"),
])
def test_bad_satisfaction_mirror_is_named(tmp_path, conf, match):
    from services.memory.core import check_memory

    config = MemoryConfig(division=DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False),
                          **conf)
    with pytest.raises(ValueError, match=match):
        check_memory(config)
    with pytest.raises(ValueError, match=match):
        Memory(config, ROBOT, Ltm(tmp_path / "m.sqlite"))


def test_world_mirror_stores_each_world_sample_with_its_mirror_image(tmp_path):
    """[memory] world_mirror = ["ball_angle", "angular_speed"]: a turn left with the ball to
    the left is also stored as a turn right with it to the right; the bearing model's target
    flips, the distance model's does not; a sample that is its own mirror is stored once."""
    m = Memory(MemoryConfig(division=DivisionConfig(
        action_inputs=["angular_speed"], targets=["ball"], internal=False, ranges={"ball_angle": [-1.0, 1.0]}),
        world_mirror=["ball_angle", "angular_speed"]), ROBOT, Ltm(tmp_path / "mirror.sqlite"))
    for seq, (angle, turn) in enumerate([(0.3, 0.2), (0.1, 0.0), (0.0, 0.0), (0.0, 0.0)]):
        m.add_perception(_perception(seq, d=1.2, a=angle))
        m.add_satisfaction(Satisfaction(seq=seq, value=0.5, motivation="play"))
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": turn, "linear_speed": 0.1}))
    d, w = 2 * 1.2 / 6 - 1, 0.2 / 0.25
    angle = m.snapshot("w_ball_angle")
    np.testing.assert_allclose(angle.inputs.array(), [[d, 0.3, w], [d, -0.3, -w], [d, 0.1, 0.0], [d, -0.1, 0.0],
                                                      [d, 0.0, 0.0]], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(angle.targets.array()[:, 0], [0.1, -0.1, 0.0, 0.0, 0.0], atol=1e-6)
    distance = m.snapshot("w_ball_distance")
    np.testing.assert_allclose(distance.targets.array()[:2, 0], [d, d], rtol=1e-6)
    assert m.stms["s_satisfaction"].size == 3   # the satisfaction's samples are not mirrored


def test_a_model_that_predicts_a_change_learns_the_change_and_its_mirror_image(tmp_path):
    """[division] predict_change: the bearing model's target is the bearing at t+1 minus the
    bearing at t (normalized), the distance model's still the distance at t+1; a mirror
    image negates the change with the bearing."""
    m = Memory(MemoryConfig(division=DivisionConfig(
        action_inputs=["angular_speed"], targets=["ball"], internal=False, ranges={"ball_angle": [-1.0, 1.0]},
        predict_change=["ball_angle"]), world_mirror=["ball_angle", "angular_speed"]), ROBOT, Ltm(tmp_path / "c.sqlite"))
    m.add_perception(_perception(0, d=1.2, a=0.3))
    m.add_action(Action(seq=0, stamp=0.0, actuators={"angular_speed": 0.2, "linear_speed": 0.1}))
    m.add_perception(_perception(1, d=1.1, a=0.1))
    angle = m.snapshot("w_ball_angle")
    np.testing.assert_allclose(angle.targets.array()[:, 0], [-0.2, 0.2], atol=1e-6)
    assert angle.target_names == ["ball_angle(t+1)-ball_angle(t)"]
    distance = m.snapshot("w_ball_distance")
    np.testing.assert_allclose(distance.targets.array()[0, 0], 2 * 1.1 / 6 - 1, rtol=1e-6)
    assert distance.target_names == ["ball_distance(t+1)"]


def test_a_world_sample_reads_the_previous_action_of_its_perception_and_mirrors_it(tmp_path):
    """With previous_actions the gateway's previous_angular_speed of perception t is an input
    of the world samples (normalized as the turn is), negated with the turn in the mirror."""
    m = Memory(MemoryConfig(division=DivisionConfig(
        action_inputs=["angular_speed"], targets=["ball"], internal=False, ranges={"ball_angle": [-1.0, 1.0]},
        previous_actions=True), world_mirror=["ball_angle", "angular_speed"]), ROBOT, Ltm(tmp_path / "p.sqlite"))
    for seq, (angle, turn, before) in enumerate([(0.3, 0.2, -0.1), (0.1, 0.0, 0.2)]):
        p = _perception(seq, d=1.2, a=angle)
        m.add_perception(Perception(seq=p.seq, stamp=p.stamp, visible=p.visible,
                                    sensors={**p.sensors, "previous_angular_speed": before}))
        m.add_action(Action(seq=seq, stamp=0.0, actuators={"angular_speed": turn, "linear_speed": 0.1}))
    d = 2 * 1.2 / 6 - 1
    np.testing.assert_allclose(m.snapshot("w_ball_angle").inputs.array(), [[d, 0.3, 0.8, -0.4], [d, -0.3, -0.8, 0.4]],
                               rtol=1e-6)


@pytest.mark.parametrize("names, match", [
    (["battery_level"], "world_mirror: 'battery_level' is no input or output of a world or internal model"),
    (["ball_distance"], r"world_mirror: the range of 'ball_distance' is \[0.0, 6.0\]; a mirrored value"),
])
def test_bad_world_mirror_is_named(tmp_path, names, match):
    from services.memory.core import check_memory

    config = MemoryConfig(division=DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False),
                          world_mirror=names)
    with pytest.raises(ValueError, match=match):
        check_memory(config)
    with pytest.raises(ValueError, match=match):
        Memory(config, ROBOT, Ltm(tmp_path / "m.sqlite"))


def test_a_ball_that_leaves_the_view_sideways_teaches_the_bearing_model_the_edge(tmp_path):
    """[memory] view_exit_samples: seen at 0.4 rad (the outer half of the 30-degree half
    view) and gone after a turn away, the bearing model gets (inputs at t -> the edge,
    +0.52 rad); the distance model nothing; a ball gone from near the centre (caught, or
    under the camera) gives no sample, and without the option neither does the exit."""
    def run(option: bool, angle: float) -> Memory:
        m = Memory(MemoryConfig(division=DivisionConfig(action_inputs=["angular_speed"], targets=["ball"],
                                                        internal=False, ranges={"ball_angle": [-1.0, 1.0]}),
                                view_exit_samples=option), ROBOT, Ltm(tmp_path / f"v{option}{angle}.sqlite"))
        m.add_perception(_perception(0, d=1.2, a=angle))
        m.add_action(Action(seq=0, stamp=0.0, actuators={"angular_speed": -0.25, "linear_speed": 0.1}))
        m.add_perception(_perception(1, d=0.0, a=0.0, visible=False))
        return m

    m = run(True, 0.4)
    np.testing.assert_allclose(m.snapshot("w_ball_angle").inputs.array(), [[2 * 1.2 / 6 - 1, 0.4, -1.0]], rtol=1e-6)
    np.testing.assert_allclose(m.snapshot("w_ball_angle").targets.array(), [[np.radians(30)]], rtol=1e-6)
    assert m.stms["w_ball_distance"].size == 0 and m.counters["invalid.w_ball_distance"] == 1
    assert run(True, 0.1).stms["w_ball_angle"].size == 0
    assert run(False, 0.4).stms["w_ball_angle"].size == 0
    m = run(True, -0.4)
    np.testing.assert_allclose(m.snapshot("w_ball_angle").targets.array(), [[-np.radians(30)]], rtol=1e-6)

"""Behaviour evolution as islands, pure logic: the behaviour's context of its current
models, a controller island evolving inside it, the behaviour judging what comes back,
the export to raw units, and the context's validation at the boundary."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from mdb.controllers import ImaginedWorld, rollout
from mdb.genome import Genome, forward
from mdb.messages import BehaviorContext, MessageError, decode, encode
from services.behavior.controllers import ControllerConfig, Controllers
from services.evolver.behaviors import ControllerIsland, ControllerIslandConfig
from tests.test_behavior_logic import (DIVISION, _bearing_model_that_drifts_beyond,
                                       _satisfaction_that_turns_near_balls_right, perfect_models)


def _starts(n: int = 64, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.9, -0.4, n), rng.uniform(-0.15, 0.15, n)]).astype(np.float32)


def _controllers(horizon: int = 4, models=None, clamp_to_support: bool = False,
                 clamp_satisfaction: frozenset[str] = frozenset()) -> Controllers:
    return Controllers(DIVISION, models or perfect_models(), "angular_speed", ControllerConfig(horizon=horizon),
                       clamp_to_support, clamp_satisfaction)


def _context(round_: int = 1, motivation: str = "play") -> BehaviorContext:
    c = _controllers()
    assert c.ready() and c.inputs == ["ball_distance", "ball_angle"]
    # Through the wire, as the islands get it.
    return decode(BehaviorContext, encode(c.context(round_, _starts(), motivation)))


def test_a_controller_island_evolves_a_controller_that_turns_toward_the_ball():
    island = ControllerIsland(ControllerIslandConfig(), 2, starts=32)
    island.set_context(_context())
    for _ in range(40):
        island.step()
    genome, fitness = island.best()
    c = _controllers()
    raw = c.export(genome)
    left, right = forward(raw, np.array([1.0, 0.3])), forward(raw, np.array([1.0, -0.3]))
    assert left[0] > 0.05 and right[0] < -0.05                      # turns toward the ball
    x_raw = np.array([1.2, 0.1])
    x_n = np.array([DIVISION.normalize("ball_distance", 1.2), DIVISION.normalize("ball_angle", 0.1)])
    assert forward(raw, x_raw)[0] == pytest.approx(forward(genome, x_n)[0] * 0.25, abs=1e-5)
    # The behaviour judges by the same rollout: on the island's own start states it finds
    # the island's fitness; on all of them, about the same.
    assert c.score([genome], island.net.starts)[0] == pytest.approx(-fitness, abs=1e-5)
    assert c.score([genome], _starts())[0] == pytest.approx(-fitness, abs=0.05)
    idle = Genome.from_vector(genome.layers, np.zeros_like(genome.vector()))
    assert c.score([idle], _starts())[0] < c.score([genome], _starts())[0]


def test_the_batched_rollout_is_each_controller_imagined_on_its_own():
    world = ImaginedWorld.of(_context())
    layers = [2, 4, 1]
    population = np.random.default_rng(1).uniform(-2, 2, (5, 17)).astype(np.float32)
    starts = _starts(7)
    batched = rollout(world, layers, population, starts, 3)
    for i, vector in enumerate(population):
        g = Genome.from_vector(layers, vector)
        z, total = starts.copy(), 0.0
        for _ in range(3):
            a = np.clip(forward(g, z)[:, 0], -1, 1)
            d = np.clip(forward(world.dynamics[0].genome, np.column_stack([z[:, 0], z[:, 1], a])), -1, 1)[:, 0]
            b = np.clip(forward(world.dynamics[1].genome, np.column_stack([z[:, 0], z[:, 1], a])), -1, 1)[:, 0]
            z = np.column_stack([d, b]).astype(np.float32)
            total = total + forward(world.satisfaction.genome, z)[:, 0]
        assert batched[i] == pytest.approx(float(np.mean(total / 3)), abs=1e-5)


def test_a_model_reading_the_previous_action_gets_the_controllers_action_of_the_step_before():
    """At the first imagined step a controller has been driving all along (its own action is
    the previous one); later the previous step's action. The context says so on the wire."""
    from mdb.controllers import ImaginedModel

    rng = np.random.default_rng(3)
    names = ("ball_distance", "ball_angle", "angular_speed", "previous_angular_speed")
    distance = Genome.from_vector([4, 3, 1], rng.uniform(-1, 1, 19).astype(np.float32))
    bearing = Genome.from_vector([4, 3, 1], rng.uniform(-1, 1, 19).astype(np.float32))
    satisfaction = Genome.from_vector([2, 3, 1], rng.uniform(-1, 1, 13).astype(np.float32))
    world = ImaginedWorld(("ball_distance", "ball_angle"), "angular_speed",
                          (ImaginedModel(distance, names, ("ball_distance",)),
                           ImaginedModel(bearing, names, ("ball_angle",))),
                          ImaginedModel(satisfaction, ("ball_distance", "ball_angle"), ("satisfaction",)))
    layers = [2, 4, 1]
    population = rng.uniform(-2, 2, (4, 17)).astype(np.float32)
    starts = _starts(6)
    batched = rollout(world, layers, population, starts, 3)
    for i, vector in enumerate(population):
        g = Genome.from_vector(layers, vector)
        z, total, before = starts.copy(), 0.0, None
        for _ in range(3):
            a = np.clip(forward(g, z)[:, 0], -1, 1)
            before = a if before is None else before
            x = np.column_stack([z[:, 0], z[:, 1], a, before])
            z = np.column_stack([np.clip(forward(distance, x), -1, 1)[:, 0],
                                 np.clip(forward(bearing, x), -1, 1)[:, 0]]).astype(np.float32)
            before = a
            total = total + forward(satisfaction, z)[:, 0]
        assert batched[i] == pytest.approx(float(np.mean(total / 3)), abs=1e-5)
    ctx = _controllers().context(1, _starts())
    reads_previous = [msgspec.structs.replace(m, inputs=list(names), genome=g)
                      for m, g in zip(ctx.dynamics, (distance, bearing))]
    decoded = decode(BehaviorContext, encode(msgspec.structs.replace(ctx, dynamics=reads_previous)))
    assert ImaginedWorld.of(decoded).dynamics[1].inputs == names


def test_a_model_of_a_change_has_it_added_to_the_imagined_state_and_says_so_on_the_wire():
    """[division] predict_change: a bearing model predicting the turn's effect alone (the
    change) rates every controller as the value model predicting bearing + effect does."""
    from mdb.division import DivisionConfig, divide
    from tests.test_behavior_logic import K, ROBOT, linear

    division = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False,
                                            predict_change=["ball_angle"]))
    change = Controllers(division, perfect_models(bearing=linear([0.0, 0.0, -K], 0.0)), "angular_speed",
                         ControllerConfig(horizon=4))
    ctx = decode(BehaviorContext, encode(change.context(1, _starts())))
    assert [m.predicts_change for m in ctx.dynamics] == [[], ["ball_angle"]]
    population = np.random.default_rng(5).uniform(-2, 2, (6, 9)).astype(np.float32)   # [2, 2, 1] controllers
    np.testing.assert_allclose(rollout(ImaginedWorld.of(ctx), [2, 2, 1], population, _starts(), 4),
                               rollout(_controllers().world(), [2, 2, 1], population, _starts(), 4), atol=1e-5)
    wrong = msgspec.structs.replace(ctx.dynamics[0], predicts_change=["ball_angle"])   # not what it predicts
    with pytest.raises(ValueError, match=r"dynamics\[0\] \(w_ball_distance\).predicts_change: \['ball_angle'\]"):
        decode(BehaviorContext, encode(msgspec.structs.replace(ctx, dynamics=[wrong, ctx.dynamics[1]])))


def test_the_same_context_and_seed_give_the_same_controllers():
    def run() -> np.ndarray:
        island = ControllerIsland(ControllerIslandConfig(), 2)
        island.set_context(_context(1))
        for _ in range(5):
            island.step()
        island.set_context(_context(2))      # a new context: parents re-scored, evolution goes on
        for _ in range(5):
            island.step()
        return island.state.population

    assert np.array_equal(run(), run())


def test_migrants_and_recalled_behaviours_join_a_controller_island():
    a, b = ControllerIsland(ControllerIslandConfig(), 2), ControllerIsland(ControllerIslandConfig(seed=9), 2)
    for island in (a, b):
        island.set_context(_context())
    for _ in range(20):
        a.step()
    genomes, _ = a.emigrants(2)
    assert b.replace_worst(genomes) == 2
    assert any(np.array_equal(row, genomes[0].vector()) for row in b.state.population)
    assert b.best()[1] <= a.best()[1] + 1e-9          # the migrant is b's best now, or b found better
    wrong = Genome.from_vector([2, 8, 1], np.zeros(33))
    assert "architecture" in b.incompatibility(wrong)


def test_the_behaviour_rejects_what_is_not_a_controller():
    c = _controllers()
    c.check(Genome.from_vector([2, 4, 1], np.zeros(17)))
    for bad, why in ((Genome.from_vector([3, 4, 1], np.zeros(21)), "not a controller"),
                     (Genome.from_vector([2, 1], np.zeros(3)), "not a controller"),
                     (Genome.from_vector([2, 4, 1], np.zeros(17), activation="relu"), "tanh")):
        with pytest.raises(ValueError, match=why):
            c.check(bad)


def _raw_context(**changes) -> bytes:
    ctx = msgspec.msgpack.decode(encode(_controllers().context(1, _starts())))
    ctx.update(changes)
    return msgspec.msgpack.encode(ctx)


D0 = -0.3   # the bearing model's STM saw the ball no farther than this (normalized distance)


def _drifting_models() -> object:
    """The bearing model right up to D0 and drifting beyond it, its STM within D0."""
    models = perfect_models(bearing=_bearing_model_that_drifts_beyond(D0, 0.1))
    seen = np.array([[d, a, w] for d in (-0.8, D0) for a in (-0.2, 0.2) for w in (-1.0, 1.0)], np.float32)
    for m in ("w_ball_distance", "w_ball_angle"):
        models.slots[m].x = seen
    return models


def test_controllers_are_imagined_with_the_world_models_clamped_to_their_stm_ranges():
    far = np.array([[0.0, 0.2], [0.2, -0.2]], np.float32)        # farther than the STM ever saw
    at_edge = np.array([[D0, 0.2], [D0, -0.2]], np.float32)
    population = np.random.default_rng(3).uniform(-2, 2, (6, 17)).astype(np.float32)
    population[:, :4] = 0.0          # controllers that read the bearing only (the first row of weights)
    clamped = _controllers(horizon=1, models=_drifting_models(), clamp_to_support=True)
    unclamped = _controllers(horizon=1, models=_drifting_models())
    # Through the wire, as the islands get it: the ranges travel with each world model.
    ctx = decode(BehaviorContext, encode(clamped.context(1, far)))
    for m in ctx.dynamics:
        np.testing.assert_allclose([m.low, m.high], [[-0.8, -0.2, -1.0], [D0, 0.2, 1.0]], atol=1e-6)
    assert not ctx.satisfaction.low                                 # imagination never clamps it
    island_world = ImaginedWorld.of(ctx)
    # One step from a far ball is imagined as from the farthest ball seen; unclamped, the
    # drifting model is asked beyond its samples and rates the controllers otherwise.
    np.testing.assert_allclose(rollout(island_world, [2, 4, 1], population, far, 1),
                               rollout(unclamped.world(), [2, 4, 1], population, at_edge, 1), atol=1e-6)
    assert not np.allclose(rollout(island_world, [2, 4, 1], population, far, 1),
                           rollout(unclamped.world(), [2, 4, 1], population, far, 1), atol=1e-3)
    # The behaviour judges by the same clamped world as the islands.
    np.testing.assert_allclose(rollout(clamped.world(), [2, 4, 1], population, far, 1),
                               rollout(island_world, [2, 4, 1], population, far, 1), atol=1e-6)


def test_the_clamp_leaves_a_controllers_actions_and_the_supported_states_alone():
    models = _drifting_models()
    # Every bearing, but only gentle turns so far.
    gentle = np.array([[d, a, w] for d in (-0.8, D0) for a in (-1.0, 1.0) for w in (-0.1, 0.1)], np.float32)
    for m in ("w_ball_distance", "w_ball_angle"):
        models.slots[m].x = gentle
    near = np.array([[-0.5, 0.1], [-0.6, -0.15]], np.float32)
    population = np.random.default_rng(4).uniform(-2, 2, (6, 17)).astype(np.float32)
    clamped = rollout(_controllers(3, models, True).world(), [2, 4, 1], population, near, 3)
    plain = rollout(_controllers(3, _drifting_models()).world(), [2, 4, 1], population, near, 3)
    # Within the sensors' ranges and whatever the turns: as unclamped (the imagined states
    # stay near, and the turns beyond the STM's are imagined as they are).
    np.testing.assert_allclose(clamped, plain, atol=1e-6)


def test_controllers_are_imagined_with_the_satisfaction_model_clamped_on_the_inputs_named():
    models = perfect_models()
    models.slots["s_satisfaction"].current = _satisfaction_that_turns_near_balls_right(-0.6, 2.0)
    models.slots["s_satisfaction"].x = np.array([[d, a] for d in (-0.3, -0.2) for a in (-0.3, 0.3)], np.float32)
    near = np.array([[-0.9, 0.05], [-0.95, -0.05]], np.float32)     # nearer than its STM ever saw
    at_edge = np.array([[-0.3, 0.05], [-0.3, -0.05]], np.float32)
    population = np.random.default_rng(5).uniform(-2, 2, (6, 17)).astype(np.float32)
    population[:, :4] = 0.0          # controllers that read the bearing only
    clamped = _controllers(horizon=1, models=models, clamp_satisfaction=frozenset({"ball_distance"}))
    # Through the wire: the distance's range, the bearing's whole [-1, 1].
    ctx = decode(BehaviorContext, encode(clamped.context(1, near)))
    np.testing.assert_allclose([ctx.satisfaction.low, ctx.satisfaction.high], [[-0.3, -1.0], [-0.2, 1.0]], atol=1e-6)
    assert all(not m.low for m in ctx.dynamics)                     # the world models: not clamped here
    island_world = ImaginedWorld.of(ctx)
    # The perfect distance model moves each ball 0.01 nearer: clamped, it is rated as at the edge.
    np.testing.assert_allclose(rollout(island_world, [2, 4, 1], population, near, 1),
                               rollout(_controllers(horizon=1, models=models).world(), [2, 4, 1], population,
                                       at_edge + [[0.01, 0.0]], 1), atol=1e-6)
    assert not np.allclose(rollout(island_world, [2, 4, 1], population, near, 1),
                           rollout(_controllers(horizon=1, models=models).world(), [2, 4, 1], population, near, 1),
                           atol=1e-3)
    np.testing.assert_allclose(rollout(clamped.world(), [2, 4, 1], population, near, 1),
                               rollout(island_world, [2, 4, 1], population, near, 1), atol=1e-6)


def test_without_the_clamp_or_before_a_snapshot_no_range_is_sent():
    assert all(not m.low for m in _controllers(models=_drifting_models()).context(1, _starts()).dynamics)
    fresh = _controllers(clamp_to_support=True)        # perfect models, no STM snapshot yet
    assert all(not m.low for m in fresh.context(1, _starts()).dynamics)
    assert all(m.support is None for m in fresh.world().dynamics)
    # A context from a sender that knows no ranges (an older release) decodes, unclamped.
    raw = msgspec.msgpack.decode(encode(_controllers(models=_drifting_models(), clamp_to_support=True)
                                        .context(1, _starts())))
    for m in raw["dynamics"]:
        del m["low"], m["high"]
    assert all(m.support is None for m in ImaginedWorld.of(decode(BehaviorContext, msgspec.msgpack.encode(raw))).dynamics)


@pytest.mark.parametrize("low, high, field", [
    ([-0.8, -0.2], [0.3, 0.2, 1.0], "low: 2 values for 3 inputs"),
    ([-0.8, -0.2, -1.0], [0.3, float("nan"), 1.0], r"high\[1\]: must be finite"),
    ([-0.8, 0.5, -1.0], [0.3, 0.2, 1.0], r"low\[1\]: 0.5 is above high\[1\]"),
])
def test_a_context_whose_model_ranges_are_malformed_is_rejected(low, high, field):
    ctx = msgspec.msgpack.decode(encode(_controllers(models=_drifting_models(), clamp_to_support=True)
                                        .context(1, _starts())))
    ctx["dynamics"][1].update(low=low, high=high)
    with pytest.raises(MessageError, match=field):
        decode(BehaviorContext, msgspec.msgpack.encode(ctx))


@pytest.mark.parametrize("change, field", [
    ({"starts": {"rows": 2, "cols": 3, "data": bytes(24)}}, "starts"),          # not one column per input
    ({"inputs": ["ball_distance", "ball_distance"]}, "inputs"),
    ({"horizon": 0}, "horizon"),
    ({"round": -1}, "round"),
    ({"starts": {"rows": 1, "cols": 2, "data": np.array([np.nan, 0], "<f4").tobytes()}}, "NaN"),
])
def test_a_malformed_context_is_rejected_naming_what_is_wrong(change, field):
    with pytest.raises(MessageError, match=field):
        decode(BehaviorContext, _raw_context(**change))


def test_a_context_whose_models_do_not_fit_their_names_is_rejected():
    ctx = _controllers().context(1, _starts())
    reads_nothing_known = msgspec.structs.replace(ctx.dynamics[0], inputs=["ball_distance", "dock_angle", "angular_speed"])
    predicts_outside = msgspec.structs.replace(ctx.dynamics[1], outputs=["battery"])
    too_few_names = msgspec.structs.replace(ctx.satisfaction, inputs=["ball_angle"])
    for models, what in (([reads_nothing_known, ctx.dynamics[1]], "dock_angle"),
                         ([ctx.dynamics[0], predicts_outside], "battery")):
        with pytest.raises(ValueError, match=what):   # the sender cannot build it either
            decode(BehaviorContext, encode(msgspec.structs.replace(ctx, dynamics=models)))
    with pytest.raises(ValueError, match="satisfaction"):
        decode(BehaviorContext, encode(msgspec.structs.replace(ctx, satisfaction=too_few_names)))


def test_a_controller_that_obtains_less_than_half_of_what_came_before_is_withdrawn():
    from services.behavior.controllers import Probation

    p = Probation(4, 0.5)
    assert not any(p.obtained(0.8, driving=False) for _ in range(4))
    p.shipped()                                        # the bar: 0.8 before it drove
    assert [p.obtained(v, driving=True) for v in (0.6, 0.5, 0.3, 0.2)] == [False] * 4   # mean 0.4: not below
    assert p.obtained(0.0, driving=True)              # 0.25 over its last 4 < 0.5 x 0.8
    p.withdrawn()
    assert not p.obtained(0.0, driving=True)          # nothing drives on probation now
    young = Probation(4, 0.5)
    young.obtained(0.9, driving=False)
    young.shipped()                                   # fewer than 4 iterations before it: no bar
    assert not any(young.obtained(0.0, driving=True) for _ in range(8))
    off = Probation(0, 0.5)
    off.shipped()
    assert not any(off.obtained(0.0, driving=True) for _ in range(8))


def test_a_sign_blind_satisfaction_input_reaches_the_rollout_as_its_magnitude_and_says_so_on_the_wire():
    """[division] satisfaction_even = ["ball_angle"]: a satisfaction model s = -x of the bearing
    input rates every controller as the model s = -|bearing| does when read signed."""
    from mdb.division import DivisionConfig, divide
    from services.behavior.models import CurrentModels
    from tests.test_behavior_logic import K, ROBOT, linear

    even = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False,
                                        satisfaction_even=["ball_angle"]))
    models = CurrentModels({k: s.n_inputs for k, s in even.models.items()})
    models.offer("w_ball_distance", linear([1.0, 0.0, 0.0], -0.01))
    models.offer("w_ball_angle", linear([0.0, 1.0, -K], 0.0))
    models.offer("s_satisfaction", linear([0.0, -1.0], 0.0))
    ctx = decode(BehaviorContext, encode(Controllers(even, models, "angular_speed", ControllerConfig(horizon=4))
                                         .context(1, _starts())))
    assert ctx.satisfaction.magnitude == ["ball_angle"] and all(not m.magnitude for m in ctx.dynamics)
    population = np.random.default_rng(7).uniform(-2, 2, (6, 9)).astype(np.float32)   # [2, 2, 1] controllers
    np.testing.assert_allclose(rollout(ImaginedWorld.of(ctx), [2, 2, 1], population, _starts(), 4),
                               rollout(_controllers().world(), [2, 2, 1], population, _starts(), 4), atol=1e-5)
    wrong = msgspec.structs.replace(ctx.satisfaction, magnitude=["battery"])
    with pytest.raises(ValueError, match=r"satisfaction \(s_satisfaction\).magnitude: \['battery'\] are not inputs"):
        decode(BehaviorContext, encode(msgspec.structs.replace(ctx, satisfaction=wrong)))

"""Coherent current models and action selection by imagination, with hand-made models
whose right answer is known (evolved controllers: tests/test_controllers.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mdb.config import resolve_path
from mdb.division import DivisionConfig, divide
from mdb.genome import Genome, forward
from mdb.messages import Perception
from mdb.robot_config import load_robot
from services.behavior.imagination import Imagination
from services.behavior.models import CurrentModels
from services.behavior.selection import NO_EXPLORATION, ActionSelection, Decision, ExplorationConfig, UndecidedConfig

ROBOT = load_robot(resolve_path("deploy/robots/aibo.toml"))
DIVISION = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False))
K = 0.8 * 0.25 / np.pi  # one iteration at w turns the bearing by 0.8 w: in normalized units


def linear(weights, bias) -> Genome:
    return Genome.from_vector([len(weights), 1], np.array([*weights, bias]), output_activation="linear")


def perfect_models(bearing: Genome | None = None) -> CurrentModels:
    m = CurrentModels({k: s.n_inputs for k, s in DIVISION.models.items()})
    m.offer("w_ball_distance", linear([1.0, 0.0, 0.0], -0.01))      # a little closer each step
    m.offer("w_ball_angle", bearing or linear([0.0, 1.0, -K], 0.0))  # turning left lowers the bearing
    # satisfaction = -|bearing| (relu(a) + relu(-a) = |a|), a little more when closer
    s = Genome.from_vector([2, 2, 1], np.array([0, 0, 1, -1, 0, 0, -1, -1, 0.0]), activation="relu")
    m.offer("s_satisfaction", s)
    return m


def perception(angle, distance=1.0, visible=True) -> Perception:
    return Perception(seq=1, stamp=0.0, visible={"ball": visible, "dock": False},
                      sensors={"ball_distance": distance, "ball_angle": angle})


ACTIONS = np.linspace(-0.25, 0.25, 11)


@pytest.mark.parametrize("angle, expected", [(0.2, 0.25), (-0.2, -0.25), (-0.04, -0.05), (0.0, 0.0)])
def test_imagination_turns_toward_the_ball(angle, expected):
    im = Imagination(DIVISION, perfect_models(), "angular_speed").imagine(perception(angle), ACTIONS, {})
    assert ACTIONS[im.best] == pytest.approx(expected)
    assert im.predicted["ball_angle"][im.best] == pytest.approx(angle - 0.8 * expected, abs=1e-5)


@pytest.mark.parametrize("angle, expected", [(0.2, 0.25), (-0.2, -0.25), (-0.04, -0.05)])
def test_a_model_of_the_bearings_change_has_it_added_to_the_perceived_bearing(angle, expected):
    """[division] predict_change: a bearing model that predicts only the turn's effect (the
    change, -0.8 w) imagines the bearing the value model above imagines, wherever the ball is."""
    division = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False,
                                            predict_change=["ball_angle"]))
    models = perfect_models(bearing=linear([0.0, 0.0, -K], 0.0))
    im = Imagination(division, models, "angular_speed").imagine(perception(angle), ACTIONS, {})
    assert ACTIONS[im.best] == pytest.approx(expected)
    np.testing.assert_allclose(im.predicted["ball_angle"], angle - 0.8 * ACTIONS, atol=1e-5)


def test_nothing_to_imagine_without_the_target_or_the_models():
    imag = Imagination(DIVISION, perfect_models(), "angular_speed")
    assert imag.imagine(perception(0.1, visible=False), ACTIONS, {}) is None
    empty = CurrentModels({k: s.n_inputs for k, s in DIVISION.models.items()})
    assert Imagination(DIVISION, empty, "angular_speed").imagine(perception(0.1), ACTIONS, {}) is None


def test_a_candidate_scored_on_stale_data_never_displaces_a_better_model():
    m = CurrentModels({"w": 1})
    x = np.linspace(-1, 1, 20, dtype=np.float32)[:, None]
    good, stale = linear([0.5], 0.0), linear([-0.5], 0.0)
    m.new_snapshot("w", 3, x, 0.5 * x)        # the newest data
    assert m.offer("w", good)
    assert not m.offer("w", stale)            # it may have been best on older data: not on these
    assert m.get("w") is good
    m.new_snapshot("w", 4, x, -0.5 * x)       # the world changed: the pool is re-scored
    assert m.get("w") is stale
    with pytest.raises(ValueError, match=r"does not fit model w"):
        m.offer("w", linear([1.0, 2.0], 0.0))


def _fifo_snapshots(x: np.ndarray, y: np.ndarray, size: int):
    """The STM snapshots a FIFO of ``size`` makes as the samples come one by one."""
    for n in range(size, len(x) + 1):
        yield n, x[n - size:n], y[n - size:n]


def test_a_window_keeps_a_model_that_also_fits_the_samples_before_the_newest_stm():
    x = np.linspace(-1, 1, 40, dtype=np.float32)[:, None]
    y = np.abs(x)                              # the robot has seen both sides...
    everywhere, newest_side = linear([0.0], 0.5), linear([1.0], 0.0)   # ...the STM only the right one at the end
    plain, windowed = CurrentModels({"w": 1}), CurrentModels({"w": 1}, window=40)
    for m in (plain, windowed):
        for version, sx, sy in _fifo_snapshots(x, y, 10):
            m.new_snapshot("w", version, sx, sy)
            if version == 10:
                m.offer("w", everywhere)
        m.offer("w", newest_side)
    assert plain.get("w") is newest_side       # exact on the newest 10 samples
    assert windowed.get("w") is everywhere     # better on the 40 the window holds
    assert len(windowed.slots["w"].judge_x) == 40


def test_the_window_holds_each_sample_once_and_at_most_window_samples():
    m = CurrentModels({"w": 1}, window=25)
    x = np.arange(60, dtype=np.float32)[:, None]
    for version, sx, sy in _fifo_snapshots(x, x, 10):
        m.new_snapshot("w", version, sx, sy)
    kept = m.slots["w"].judge_x[:, 0]
    assert sorted(kept) == list(range(35, 60))             # the newest 25, each once


def test_a_contextual_models_window_starts_over_at_a_change_of_motivation():
    m = CurrentModels({"s": 1}, window=40, contextual=frozenset({"s"}))
    x = np.arange(30, dtype=np.float32)[:, None]
    for version, sx, sy in _fifo_snapshots(x[:20], x[:20], 10):
        m.new_snapshot("s", version, sx, sy, "play")
    assert len(m.slots["s"].judge_x) == 20
    m.new_snapshot("s", 21, x[11:21], x[11:21], "energy")
    assert len(m.slots["s"].judge_x) == 10                 # the play samples judge no energy model
    m.new_snapshot("s", 22, x[12:22], x[12:22], "energy")
    assert len(m.slots["s"].judge_x) == 11


def test_novelty_exploration_goes_where_the_satisfaction_model_has_no_samples():
    models = perfect_models()
    d = DIVISION.normalize("ball_distance", 1.0) - 0.01          # where the distance model sends the robot
    seen = np.array([[d, a] for a in np.linspace(0.1, 0.3, 8)], np.float32)   # one side of the ball only
    models.new_snapshot("s_satisfaction", 1, seen, np.zeros((8, 1), np.float32))
    imagination = Imagination(DIVISION, models, "angular_speed")
    always = dict(explore_iterations=10, epsilon_start=1.0, epsilon_end=1.0)
    novelty = ActionSelection(imagination, ACTIONS, {}, ExplorationConfig(**always, mode="novelty"),
                              np.random.default_rng(0))
    picks = {novelty.decide(perception(0.2)).value for _ in range(5)}
    assert picks == {0.25}        # turning left takes the ball farthest from the sampled side
    random = ActionSelection(imagination, ACTIONS, {}, ExplorationConfig(**always), np.random.default_rng(0))
    assert len({random.decide(perception(0.2)).value for _ in range(20)}) > 3
    young = Imagination(DIVISION, perfect_models(), "angular_speed")   # models, but no STM yet
    assert young.novelty(young.imagine(perception(0.2), ACTIONS, {})) is None   # falls back to random
    with pytest.raises(ValueError, match="mode"):
        ExplorationConfig(mode="curious")


def test_an_exploring_turn_stays_within_max_change_of_the_turn_before():
    """ExplorationConfig.max_change: after an imagined full left turn (the ball at 0.2), a
    novelty or random exploring turn is at most max_change from it, never the full right
    turn a reversal would be; without a limit the novelty goes there."""
    models = perfect_models()
    d = DIVISION.normalize("ball_distance", 1.0) - 0.01
    seen = np.array([[d, a] for a in np.linspace(-0.3, -0.1, 8)], np.float32)   # right of the ball only
    models.new_snapshot("s_satisfaction", 1, seen, np.zeros((8, 1), np.float32))
    imagination = Imagination(DIVISION, models, "angular_speed")
    for mode, limit, expected in (("novelty", np.inf, {-0.25}), ("novelty", 0.25, {0.0}),
                                  ("random", 0.1, {0.15, 0.2, 0.25})):
        explore = ExplorationConfig(explore_iterations=10, epsilon_start=1.0, epsilon_end=1.0, mode=mode,
                                    max_change=limit)
        picks = set()
        for seed in range(30):
            selection = ActionSelection(imagination, ACTIONS, {}, explore, np.random.default_rng(seed))
            selection.last = Decision(0.25, "imagined", None)      # the turn before: full left
            picks.add(round(selection.decide(perception(0.2)).value, 6))
        assert picks <= expected if mode == "novelty" else picks == expected, (mode, limit, picks)
    with pytest.raises(ValueError, match="max_change"):
        ExplorationConfig(max_change=-0.1)


def test_world_novelty_tries_the_turn_the_world_models_have_not_seen_in_such_a_state():
    models = perfect_models()
    a, d = 0.2, DIVISION.normalize("ball_distance", 1.0)
    a_n, w_lo, w_hi = DIVISION.normalize("ball_angle", a), DIVISION.normalize("angular_speed", -0.25), \
        DIVISION.normalize("angular_speed", 0.25)
    # Only ever turned at the limits, from states like this one.
    seen = np.array([[d, a_n + e, w] for e in (-0.05, 0.05) for w in (w_lo, w_hi)], np.float32)
    for m in ("w_ball_distance", "w_ball_angle"):
        models.slots[m].x = seen
    imagination = Imagination(DIVISION, models, "angular_speed")
    always = dict(explore_iterations=10, epsilon_start=1.0, epsilon_end=1.0, mode="novelty")
    world = ActionSelection(imagination, ACTIONS, {}, ExplorationConfig(**always, novelty_of="world"),
                            np.random.default_rng(0))
    assert {world.decide(perception(a)).value for _ in range(5)} == {0.0}   # midway between the tried turns
    # Per candidate: the distance to the nearest sample, summed over both world models.
    n = imagination.world_novelty(perception(a), ACTIONS, {})
    w = np.array([DIVISION.normalize("angular_speed", v) for v in ACTIONS])
    expected = np.sqrt(0.05 ** 2 + np.minimum(w - w_lo, w_hi - w) ** 2)
    np.testing.assert_allclose(n, 2 * expected, atol=1e-5)
    # Both: the satisfaction model's novelty added (it has no STM here, so the world's alone).
    both = ActionSelection(imagination, ACTIONS, {}, ExplorationConfig(**always, novelty_of="both"),
                           np.random.default_rng(0))
    assert both.decide(perception(a)).value == 0.0
    # Nothing seen yet, or the target out of view: no novelty (random exploration).
    assert Imagination(DIVISION, perfect_models(), "angular_speed").world_novelty(perception(a), ACTIONS, {}) is None
    assert imagination.world_novelty(perception(a, visible=False), ACTIONS, {}) is None
    with pytest.raises(ValueError, match="novelty_of"):
        ExplorationConfig(novelty_of="everything")


def test_with_a_huber_snapshot_a_model_that_ignores_one_outlier_beats_one_that_bends_to_it():
    x = np.linspace(-1, 1, 20, dtype=np.float32)[:, None]
    y = 0.5 * x
    y[-1] = -0.5                                      # one sample of another regime
    straight = linear([0.5], 0.0)                     # the line: one big error
    bent = linear([0.3], -0.05)                       # a compromise: many smaller errors
    for delta, winner in ((0.0, bent), (0.05, straight)):
        m = CurrentModels({"w": 1})
        m.offer("w", straight)
        m.offer("w", bent)
        m.new_snapshot("w", 1, x, y, huber_delta=delta)
        assert m.get("w") is winner


def test_a_scanning_robot_searches_towards_where_its_target_went_out_of_view():
    scan = ActionSelection(Imagination(DIVISION, perfect_models(), "angular_speed"), ACTIONS, {}, NO_EXPLORATION,
                           np.random.default_rng(0), UndecidedConfig(mode="scan"))
    assert scan.decide(perception(0.2)).why == "imagined"          # turning left, to the ball
    lost = [scan.decide(perception(0.0, visible=False)) for _ in range(5)]
    assert {(d.why, d.value) for d in lost} == {("search", 0.25)}  # left, at the limit, until it is seen
    assert scan.decide(perception(-0.2)).value == pytest.approx(-0.25)   # seen again: imagined
    assert scan.decide(perception(0.0, visible=False)).value == pytest.approx(-0.25)   # now searches right


def test_after_an_exploring_turn_the_search_turns_back():
    always = ExplorationConfig(explore_iterations=100, epsilon_start=1.0, epsilon_end=1.0)
    for seed in range(6):
        scan = ActionSelection(Imagination(DIVISION, perfect_models(), "angular_speed"), ACTIONS, {}, always,
                               np.random.default_rng(seed), UndecidedConfig(mode="scan", turn_back=True))
        explored = scan.decide(perception(0.2))
        assert explored.why == "explore"
        lost = scan.decide(perception(0.0, visible=False))
        assert lost.why == "search"
        if explored.value != 0.0:   # the ball moved away from the exploring turn's side: turn back
            assert lost.value == pytest.approx(-0.25 if explored.value > 0 else 0.25)
    # An imagined decision still sets the side it turned to (it tracked the target there).
    track = ActionSelection(Imagination(DIVISION, perfect_models(), "angular_speed"), ACTIONS, {}, NO_EXPLORATION,
                            np.random.default_rng(0), UndecidedConfig(mode="scan", turn_back=True))
    assert track.decide(perception(0.2)).value > 0
    assert track.decide(perception(0.0, visible=False)).value == pytest.approx(0.25)


@pytest.mark.parametrize("side, expected", [("last_turn", 0.25), ("centring", -0.25)])
def test_a_centring_search_turns_where_the_world_models_bring_the_target_back(side, expected):
    """A young satisfaction model that prefers the ball on the right (rising as the bearing
    falls) turns left with the ball already on the right, and loses it there. Searching the
    side last turned to turns away from it; centring asks the bearing model which turn
    brings the ball back to the centre (right: -0.2 - 0.8 w is nearest 0 at w = -0.25)."""
    models = perfect_models()
    models.slots["s_satisfaction"].current = linear([0.0, -1.0], 0.0)
    scan = ActionSelection(Imagination(DIVISION, models, "angular_speed"), ACTIONS, {}, NO_EXPLORATION,
                           np.random.default_rng(0), UndecidedConfig(mode="scan", side=side))
    turned = scan.decide(perception(-0.2))
    assert (turned.why, turned.value) == ("imagined", pytest.approx(0.25))   # away from the ball
    lost = scan.decide(perception(0.0, visible=False))
    assert (lost.why, lost.value) == ("search", pytest.approx(expected))


def test_a_centring_search_keeps_its_side_where_the_world_models_have_no_answer():
    models = perfect_models()
    scan = ActionSelection(Imagination(DIVISION, models, "angular_speed"), ACTIONS, {}, NO_EXPLORATION,
                           np.random.default_rng(0), UndecidedConfig(mode="scan", side="centring"))
    assert scan.decide(perception(0.2)).value == pytest.approx(0.25)
    assert scan.scan_direction == 1.0                 # left centres it, as the turn taken
    assert scan.decide(perception(0.0)).value == 0.0  # centred: no turn centres it better, the side stays
    assert scan.scan_direction == 1.0
    assert Imagination(DIVISION, models, "angular_speed").bearings() == ["ball_angle"]
    with pytest.raises(ValueError, match="side"):
        UndecidedConfig(side="left")


def test_a_held_exploring_turn_is_kept_for_its_decisions_and_ends_with_a_lost_target():
    config = ExplorationConfig(explore_iterations=100, epsilon_start=1.0, epsilon_end=1.0, hold=3)
    sel = ActionSelection(Imagination(DIVISION, perfect_models(), "angular_speed"), ACTIONS, {}, config,
                          np.random.default_rng(4), UndecidedConfig(mode="scan"))
    bursts = [[sel.decide(perception(0.2 - 0.05 * i)) for i in range(3)] for _ in range(4)]
    for burst in bursts:
        assert [d.why for d in burst] == ["explore"] * 3
        assert len({d.value for d in burst}) == 1               # one action, kept
    assert len({burst[0].value for burst in bursts}) > 1         # each burst draws its own
    sel.decide(perception(0.2))                                  # a new burst starts...
    assert sel.decide(perception(0.0, visible=False)).why == "search"   # ...and ends with the target
    assert sel.held is None
    # hold = 1 (the default) draws a fresh exploring action at every decision, as before.
    single = ActionSelection(Imagination(DIVISION, perfect_models(), "angular_speed"), ACTIONS, {},
                             ExplorationConfig(explore_iterations=100, epsilon_start=1.0, epsilon_end=1.0),
                             np.random.default_rng(4))
    assert len({single.decide(perception(0.2)).value for _ in range(12)}) > 3
    with pytest.raises(ValueError, match="hold"):
        ExplorationConfig(hold=0)


def test_a_scanning_robot_searches_when_every_candidate_is_imagined_alike():
    flat = perfect_models()
    flat.offer("s_satisfaction", Genome.from_vector([2, 1], np.array([0.0, 0.0, 0.5]), output_activation="linear"))
    flat.slots["s_satisfaction"].current = flat.slots["s_satisfaction"].pool[-1]
    decisions = {mode: ActionSelection(Imagination(DIVISION, flat, "angular_speed"), ACTIONS, {}, NO_EXPLORATION,
                                       np.random.default_rng(1), UndecidedConfig(mode=mode)).decide(perception(0.2))
                 for mode in ("random", "scan")}
    assert (decisions["random"].why, decisions["random"].value) == ("imagined", 0.0)   # the gentlest of the tie
    assert decisions["scan"].why == "search" and abs(decisions["scan"].value) == 0.25


def test_without_a_satisfaction_model_the_young_robot_explores_at_random_whatever_the_mode():
    empty = CurrentModels({k: s.n_inputs for k, s in DIVISION.models.items()})
    scan = ActionSelection(Imagination(DIVISION, empty, "angular_speed"), ACTIONS, {}, NO_EXPLORATION,
                           np.random.default_rng(0), UndecidedConfig(mode="scan"))
    picks = [scan.decide(perception(0.2)) for _ in range(20)]
    assert {d.why for d in picks} == {"no_model"} and len({d.value for d in picks}) > 3


@pytest.mark.parametrize("field, value, match", [("mode", "spin", "mode"), ("tolerance", -1.0, "tolerance")])
def test_bad_undecided_settings_are_rejected_by_name(field, value, match):
    with pytest.raises(ValueError, match=match):
        UndecidedConfig(**{field: value})


BOTH = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], internal=False, satisfaction_inputs_by_motivation={
    "play": ["ball_distance", "ball_angle"], "energy": ["dock_distance", "dock_angle"]}))


def test_the_satisfaction_model_of_a_motivation_reads_only_its_inputs():
    """satisfaction = -|ball bearing| - |dock bearing|, the ball 0.2 rad to the left and the
    dock 0.2 rad to the right: read whole, every turn ties; the model of play reads the
    ball's inputs only and turns to the ball, that of energy turns to the dock."""
    m = CurrentModels({k: s.n_inputs for k, s in BOTH.models.items()})
    for t in ("ball", "dock"):
        m.offer(f"w_{t}_distance", linear([1.0, 0.0, 0.0], 0.0))
        m.offer(f"w_{t}_angle", linear([0.0, 1.0, -K], 0.0))
    w1 = np.zeros((4, 4))
    w1[1, :2], w1[3, 2:] = [1, -1], [1, -1]   # inputs (ball d, ball a, dock d, dock a) -> +-a per target
    m.offer("s_satisfaction", Genome.from_vector([4, 4, 1], np.concatenate([w1.ravel(), np.zeros(4), -np.ones(4), [0.0]]),
                                                 activation="relu"))
    p = Perception(seq=1, stamp=0.0, visible={"ball": True, "dock": True},
                   sensors={"ball_distance": 1.0, "ball_angle": 0.2, "dock_distance": 1.0, "dock_angle": -0.2})
    imagination = Imagination(BOTH, m, "angular_speed")
    chosen = {}
    for motivation in ("", "play", "energy"):
        m.slots["s_satisfaction"].motivation = motivation   # as a snapshot of that motivation sets it
        im = imagination.imagine(p, ACTIONS, {})
        chosen[motivation] = (ACTIONS[im.best], float(np.ptp(im.satisfaction)))
    assert chosen[""][1] == pytest.approx(0.0, abs=1e-6)
    assert chosen["play"][0] == pytest.approx(0.25) and chosen["energy"][0] == pytest.approx(-0.25)


@pytest.mark.parametrize("by_motivation, match", [
    ({"energy": ["battery"]}, r"satisfaction_inputs_by_motivation\['energy'\]: \['battery'\] are not inputs"),
    ({"play": []}, r"satisfaction_inputs_by_motivation\['play'\]: give at least one input"),
])
def test_bad_satisfaction_inputs_by_motivation_are_named(by_motivation, match):
    with pytest.raises(ValueError, match=match):
        divide(ROBOT, DivisionConfig(satisfaction_inputs_by_motivation=by_motivation))


def test_controllers_cannot_be_evolved_on_a_masked_satisfaction_model():
    from services.behavior.service import BehaviorConfig

    with pytest.raises(ValueError, match="not available with selection = \"evolved\""):
        BehaviorConfig(selection="evolved", division=DivisionConfig(
            satisfaction_inputs_by_motivation={"play": ["ball_distance", "ball_angle"]}))


def _bearing_model_that_drifts_beyond(d0: float, drift: float) -> Genome:
    """A bearing model right up to normalized distance ``d0`` (the turn moves the ball as
    the perfect one does) that, farther away, sees every ball ``drift`` further right."""
    w1 = [0.0, 0.0, 1.0,      # distance -> relu(d - d0)
          1.0, -1.0, 0.0,     # bearing  -> relu(a - K w), relu(-(a - K w))
          -K, K, 0.0]         # turn
    return Genome.from_vector([3, 3, 1], np.array([*w1, 0.0, 0.0, -d0, 1.0, -1.0, -drift / (0.0 - d0), 0.0]),
                              activation="relu", output_activation="linear")


def test_clamped_to_its_support_a_world_model_is_asked_only_where_it_was_fitted():
    d0 = -0.3
    models = perfect_models(bearing=_bearing_model_that_drifts_beyond(d0, 0.1))
    # The bearing model's STM saw the ball up to d0 (3 m is 0.0 in these units: beyond).
    seen = np.array([[d, a, w] for d in (-0.8, d0) for a in (-0.2, 0.2) for w in (-1.0, 1.0)], np.float32)
    models.slots["w_ball_angle"].x = seen
    far = perception(0.2, distance=3.0)
    unclamped = Imagination(DIVISION, models, "angular_speed").imagine(far, ACTIONS, {})
    clamped = Imagination(DIVISION, models, "angular_speed", clamp_to_support=True).imagine(far, ACTIONS, {})
    assert ACTIONS[unclamped.best] < 0          # drifted: the robot turns away from a ball on its left
    assert ACTIONS[clamped.best] == pytest.approx(0.25)   # as for the farthest ball it has seen
    at_edge = perception(0.2, distance=DIVISION.denormalize("ball_distance", d0))
    edge = Imagination(DIVISION, models, "angular_speed").imagine(at_edge, ACTIONS, {})
    np.testing.assert_allclose(clamped.predicted["ball_angle"], edge.predicted["ball_angle"], atol=1e-5)
    # Within the support the clamp changes nothing.
    near = perception(0.2, distance=DIVISION.denormalize("ball_distance", -0.5))
    np.testing.assert_allclose(
        Imagination(DIVISION, models, "angular_speed", clamp_to_support=True).imagine(near, ACTIONS, {}).satisfaction,
        Imagination(DIVISION, models, "angular_speed").imagine(near, ACTIONS, {}).satisfaction, atol=1e-6)


def test_the_clamp_leaves_the_imagined_actions_apart():
    models = perfect_models()
    # Only gentle turns so far: every candidate is still imagined with its own turn.
    models.slots["w_ball_angle"].x = np.array([[-0.5, a, w] for a in (-0.1, 0.1) for w in (-0.2, 0.2)], np.float32)
    im = Imagination(DIVISION, models, "angular_speed", clamp_to_support=True).imagine(perception(0.2), ACTIONS, {})
    assert len(np.unique(np.round(im.predicted["ball_angle"], 6))) == len(ACTIONS)
    assert ACTIONS[im.best] == pytest.approx(0.25)


def _satisfaction_that_turns_near_balls_right(d0: float, m: float) -> Genome:
    """-|bearing|, plus, for a ball nearer than normalized distance ``d0``, ``m`` times the
    bearing (relu(d0 - d + m a)): right about the balls it was fitted on, and past them
    rising with the bearing, as a young model fitted at one distance can."""
    w1 = [0.0, 0.0, -1.0,     # distance
          1.0, -1.0, m]       # bearing
    return Genome.from_vector([2, 3, 1], np.array([*w1, 0.0, 0.0, d0, -1.0, -1.0, 1.0, 0.0]), activation="relu")


def test_clamped_along_the_distance_a_satisfaction_model_is_asked_as_for_the_nearest_ball_it_has_seen():
    models = perfect_models()
    models.slots["s_satisfaction"].current = _satisfaction_that_turns_near_balls_right(-0.6, 2.0)
    # Its STM saw the ball between -0.3 and -0.2 (normalized), on either side.
    models.slots["s_satisfaction"].x = np.array([[d, a] for d in (-0.3, -0.2) for a in (-0.3, 0.3)], np.float32)
    near = perception(0.1, distance=DIVISION.denormalize("ball_distance", -0.9))
    unclamped = Imagination(DIVISION, models, "angular_speed").imagine(near, ACTIONS, {})
    clamped = Imagination(DIVISION, models, "angular_speed",
                          clamp_satisfaction=frozenset({"ball_distance"})).imagine(near, ACTIONS, {})
    assert ACTIONS[unclamped.best] == pytest.approx(-0.25)   # keeps the near ball on the right
    bearings = np.abs(clamped.predicted["ball_angle"])
    assert bearings[clamped.best] == pytest.approx(bearings.min())   # centres it
    assert ACTIONS[clamped.best] > 0
    # Only the named inputs are clamped: the bearing beyond the STM's +-0.3 is asked as it is.
    wide = perception(0.5 * np.pi, distance=DIVISION.denormalize("ball_distance", -0.25))
    np.testing.assert_allclose(
        Imagination(DIVISION, models, "angular_speed", clamp_satisfaction=frozenset({"ball_distance"}))
        .imagine(wide, ACTIONS, {}).satisfaction,
        Imagination(DIVISION, models, "angular_speed").imagine(wide, ACTIONS, {}).satisfaction, atol=1e-6)
    # Novelty is how far the imagined perception itself lies from the samples: not clamped.
    plain = Imagination(DIVISION, models, "angular_speed")
    clamping = Imagination(DIVISION, models, "angular_speed", clamp_satisfaction=frozenset({"ball_distance"}))
    np.testing.assert_allclose(clamping.novelty(clamping.imagine(near, ACTIONS, {})),
                               plain.novelty(plain.imagine(near, ACTIONS, {})), atol=1e-6)


def models_misled_by_the_distance() -> CurrentModels:
    """Perfect bearing; a satisfaction model that likes a centred and a near ball; and a
    distance model that extrapolates: a turn to the right (+) brings the ball 0.5 nearer
    (normalized), one to the left takes it 0.5 farther, as a model fitted on one sample and
    its mirror image can answer turns it never saw."""
    models = perfect_models()
    models.slots["w_ball_distance"].current = linear([1.0, 0.0, -0.5], -0.01)
    # -|bearing| - 0.5 relu(distance + 1)
    models.slots["s_satisfaction"].current = Genome.from_vector(
        [2, 3, 1], np.array([0.0, 0.0, 1.0, 1.0, -1.0, 0.0, 0.0, 0.0, 1.0, -1.0, -1.0, -0.5, 0.0]), activation="relu")
    return models


def test_clamped_to_its_targets_a_world_model_answers_within_the_changes_its_stm_has_seen():
    models = models_misled_by_the_distance()
    p = perception(-0.2, distance=1.0)    # on the right: the perfect bearing model turns left (-)
    d = DIVISION.normalize("ball_distance", 1.0)
    # The distance model's STM saw the ball come 0.005-0.02 nearer per iteration.
    models.slots["w_ball_distance"].y = np.array([[d - 0.02], [d - 0.005]], np.float32)
    unclamped = Imagination(DIVISION, models, "angular_speed").imagine(p, ACTIONS, {})
    clamped = Imagination(DIVISION, models, "angular_speed", clamp_predictions=True).imagine(p, ACTIONS, {})
    assert ACTIONS[unclamped.best] > 0          # misled: turns the ball out of view for a nearer one
    assert ACTIONS[clamped.best] == pytest.approx(-0.25)   # centres it
    low, high = (DIVISION.denormalize("ball_distance", v) for v in (d - 0.02, d - 0.005))
    assert np.all(clamped.predicted["ball_distance"] >= low - 1e-6)
    assert np.all(clamped.predicted["ball_distance"] <= high + 1e-6)
    assert np.ptp(unclamped.predicted["ball_distance"]) > 10 * (high - low)
    # The bearing model's answers lie within its targets: the clamp changes nothing there.
    models.slots["w_ball_angle"].y = np.array([[-1.0], [1.0]], np.float32)
    np.testing.assert_allclose(clamped.predicted["ball_angle"], unclamped.predicted["ball_angle"], atol=1e-6)
    # Before a model's first STM snapshot, its answers are taken as they are.
    models.slots["w_ball_distance"].y = np.zeros((0, 1), np.float32)
    before = Imagination(DIVISION, models, "angular_speed", clamp_predictions=True).imagine(p, ACTIONS, {})
    np.testing.assert_allclose(before.satisfaction, unclamped.satisfaction, atol=1e-6)


def test_predictions_cannot_be_clamped_for_controllers_evolved_on_the_bus():
    from services.behavior.service import BehaviorConfig

    with pytest.raises(ValueError, match="clamp_predictions: not available with selection = \"evolved\""):
        BehaviorConfig(selection="evolved", clamp_predictions=True)
    assert BehaviorConfig(clamp_predictions=True).clamp_predictions


def test_before_its_first_stm_snapshot_a_clamped_model_is_asked_as_it_is():
    far = perception(0.2, distance=3.0)
    a = Imagination(DIVISION, perfect_models(), "angular_speed", clamp_to_support=True).imagine(far, ACTIONS, {})
    b = Imagination(DIVISION, perfect_models(), "angular_speed").imagine(far, ACTIONS, {})
    np.testing.assert_allclose(a.satisfaction, b.satisfaction)


def test_a_sign_blind_satisfaction_input_is_read_as_its_magnitude():
    """[division] satisfaction_even = ["ball_angle"]: a satisfaction model falling with its
    bearing input (s = -x) rates a ball on either side by how far off centre it is (-|x|),
    so the robot turns toward it on both sides; read signed, it turns left wherever the ball is."""
    even = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False,
                                        satisfaction_even=["ball_angle"]))
    chosen = {}
    for name, division in (("signed", DIVISION), ("even", even)):
        models = CurrentModels({k: s.n_inputs for k, s in division.models.items()})
        models.offer("w_ball_distance", linear([1.0, 0.0, 0.0], -0.01))
        models.offer("w_ball_angle", linear([0.0, 1.0, -K], 0.0))
        models.offer("s_satisfaction", linear([0.0, -1.0], 0.0))
        imagination = Imagination(division, models, "angular_speed")
        chosen[name] = [float(ACTIONS[imagination.imagine(perception(a), ACTIONS, {}).best]) for a in (0.2, -0.2)]
    assert chosen["even"] == [pytest.approx(0.25), pytest.approx(-0.25)]
    assert chosen["signed"] == [pytest.approx(0.25), pytest.approx(0.25)]
    x = np.array([[0.1, -0.3], [-0.2, 0.4]], np.float32)
    np.testing.assert_allclose(even.satisfaction_input(x, "play"), [[0.1, 0.3], [-0.2, 0.4]])


@pytest.mark.parametrize("names, match", [
    (["battery"], r"satisfaction_even: 'battery' is not an input of the satisfaction model"),
    (["ball_distance"], r"satisfaction_even: the range of 'ball_distance' is \[0.0, 6.0\]; an input read as its magnitude"),
])
def test_bad_satisfaction_even_is_named(names, match):
    with pytest.raises(ValueError, match=match):
        divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False,
                                     satisfaction_even=names))

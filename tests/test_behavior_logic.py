"""Coherent current models, action selection by imagination, and evolved controllers,
with hand-made models whose right answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from mdb.config import resolve_path
from mdb.division import DivisionConfig, divide
from mdb.genome import Genome, forward
from mdb.messages import Perception
from mdb.robot_config import load_robot
from services.behavior.controllers import ControllerConfig, ControllerEvolver
from services.behavior.imagination import Imagination
from services.behavior.models import CurrentModels

ROBOT = load_robot(resolve_path("deploy/robots/aibo.toml"))
DIVISION = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False))
K = 0.8 * 0.25 / np.pi  # one iteration at w turns the bearing by 0.8 w: in normalized units


def linear(weights, bias) -> Genome:
    return Genome.from_vector([len(weights), 1], np.array([*weights, bias]), output_activation="linear")


def perfect_models() -> CurrentModels:
    m = CurrentModels({k: s.n_inputs for k, s in DIVISION.models.items()})
    m.offer("w_ball_distance", linear([1.0, 0.0, 0.0], -0.01))      # a little closer each step
    m.offer("w_ball_angle", linear([0.0, 1.0, -K], 0.0))            # turning left lowers the bearing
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


def test_evolved_controller_turns_toward_the_ball_and_exports_to_raw_units():
    models = perfect_models()
    evo = ControllerEvolver(DIVISION, models, "angular_speed", ["ball_distance", "ball_angle"],
                            ControllerConfig(generations=15, population=16, horizon=4), seed=1)
    rng = np.random.default_rng(0)
    starts = np.column_stack([rng.uniform(-0.9, -0.4, 64), rng.uniform(-0.15, 0.15, 64)]).astype(np.float32)
    assert evo.ready()
    for _ in range(6):
        genome, fitness = evo.evolve(starts)
    raw = evo.export(genome)
    left, right = forward(raw, np.array([1.0, 0.3])), forward(raw, np.array([1.0, -0.3]))
    assert left[0] > 0.05 and right[0] < -0.05                      # turns toward the ball
    x_raw = np.array([1.2, 0.1])
    x_n = np.array([DIVISION.normalize("ball_distance", 1.2), DIVISION.normalize("ball_angle", 0.1)])
    assert forward(raw, x_raw)[0] == pytest.approx(forward(genome, x_n)[0] * 0.25, abs=1e-5)
    assert evo.score(genome, starts) == pytest.approx(fitness, abs=0.05)

"""The simulated robot: gait, determinism, teacher, and perception against ground truth
(real PyBullet in DIRECT mode)."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from mdb.config import resolve_path
from mdb.robot_config import load_robot
from services.robot_gateway.perception import Camera, perceive
from sim.world import World, WorldConfig

OPEN_FIELD = WorldConfig(arena_size=20.0)  # no wall within reach: the gait alone


@pytest.fixture
def world():
    w = World(OPEN_FIELD)
    yield w
    w.close()


def _unwrapped_yaw(w: World, angular: float, iterations: int) -> list[float]:
    yaws = [w.truth.robot_yaw]
    for _ in range(iterations):
        w.step({"angular_speed": angular})
        yaws.append(w.truth.robot_yaw)
    return list(np.unwrap(yaws))


def test_walks_forward_at_a_steady_speed(world):
    world.reset(seed=3)
    for _ in range(8):  # warm-up: the first steps after standing are shorter
        world.step({"angular_speed": 0.0})
    x0, y0 = world.truth.robot_xy
    yaw0 = world.truth.robot_yaw
    samples = [(x0, y0)]
    for _ in range(45):
        world.step({"angular_speed": 0.0})
        samples.append(world.truth.robot_xy)
    window = 15
    dt = window * world.config.iteration_s
    speeds = [math.dist(samples[i], samples[i + window]) / dt for i in range(0, 45, window)]
    assert all(0.05 < v < 0.14 for v in speeds), speeds
    assert max(speeds) - min(speeds) < 0.25 * np.mean(speeds), speeds
    dx, dy = samples[-1][0] - x0, samples[-1][1] - y0
    heading_error = math.atan2(dy, dx) - yaw0
    assert abs(math.degrees((heading_error + math.pi) % (2 * math.pi) - math.pi)) < 15


@pytest.mark.parametrize("angular", [0.1, 0.2, -0.1, -0.2])
def test_turns_left_for_positive_and_right_for_negative_angular_speed(world, angular):
    world.reset(seed=1)
    yaws = _unwrapped_yaw(world, angular, 15)
    turned = yaws[-1] - yaws[0]
    duration = 15 * world.config.iteration_s
    assert math.copysign(1, turned) == math.copysign(1, angular)
    # The gait tracks the commanded rate: within 40 % over 12 s.
    assert abs(turned / duration - angular) < 0.4 * abs(angular), turned / duration


def test_stays_upright_for_minutes_of_random_steering(world):
    world.reset(seed=7)
    rng = np.random.default_rng(7)
    minutes = 4
    for _ in range(int(minutes * 60 / world.config.iteration_s)):
        world.step({"angular_speed": float(rng.uniform(-0.25, 0.25))})
        assert world.truth.upright
    assert world.time == pytest.approx(minutes * 60)


def test_same_seed_same_actions_same_trajectory():
    actions = [{"angular_speed": a} for a in np.random.default_rng(0).uniform(-0.25, 0.25, 25)]
    runs = []
    for _ in range(2):
        with World(WorldConfig(seed=5)) as w:
            w.reset()
            frames = [w.step(a) for a in actions]
            runs.append((list(w.truth.path), list(w.events), frames[-1].image,
                         w.battery))
    assert runs[0] == runs[1]
    with World(WorldConfig(seed=6)) as w:  # another seed: the teacher places the ball elsewhere
        w.reset()
        for a in actions:
            w.step(a)
        assert w.events[0].at != runs[0][1][0].at


def test_teacher_replaces_a_caught_ball_and_counts_it(world):
    world.reset(seed=2)
    for _ in range(200):
        world.step({"angular_speed": float(np.clip(world.truth.ball_bearing, -0.25, 0.25))})
        if world.truth.catches >= 2:
            break
    catches = [e for e in world.events if e.kind == "catch"]
    placed = [e for e in world.events if e.kind == "ball_placed" and e.reason == "caught"]
    assert len(catches) >= 2 and len(placed) == len(catches)


def test_battery_drains_walking_and_recharges_at_the_dock():
    with World(WorldConfig(battery_start=0.5, arena_size=20.0)) as w:
        w.reset(seed=0)
        for _ in range(20):
            w.step({"angular_speed": 0.0})
        walked = w.battery
        assert walked < 0.5
        dx, dy = w.config.dock_xy
        p.resetBasePositionAndOrientation(w.robot, (dx + 0.3, dy, 0.16), (0, 0, 1, 0), physicsClientId=w.client)
        for _ in range(5):
            w.step({"angular_speed": 0.0, "linear_speed": 0.0})
        assert w.truth.at_dock and w.battery > walked


def test_frame_holds_only_what_the_robot_senses(world):
    frame = world.reset(seed=0)
    message = frame.message()
    assert set(message) == {"type", "seq", "time", "camera", "sensors"} and message["type"] == "sensors"
    assert set(frame.sensors) == {"head_angle", "body_roll", "body_pitch", "battery", "bump"}
    cam = message["camera"]
    assert len(cam["data"]) == cam["width"] * cam["height"] * 3 and cam["encoding"] == "rgb8"


def test_perception_against_ground_truth_over_random_placements():
    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    cam = Camera(robot.camera)
    rng = np.random.default_rng(11)
    angle_errors, distance_errors = [], []
    with World(OPEN_FIELD) as w:  # nothing between the ball and the camera
        w.reset(seed=0)
        for _ in range(6):  # several robot poses, many ball placements each
            w.step({"angular_speed": float(rng.uniform(-0.25, 0.25))})
            eye, _, _ = w.camera_pose()
            yaw = w.truth.robot_yaw
            for _ in range(25):
                d, b = rng.uniform(0.35, 2.0), rng.uniform(-0.45, 0.45)
                p.resetBasePositionAndOrientation(
                    w.ball, (eye[0] + d * math.cos(yaw + b), eye[1] + d * math.sin(yaw + b), 0.08),
                    (0, 0, 0, 1), physicsClientId=w.client)
                w._update_truth()
                reading = perceive(w.render(), cam, robot.targets, w.sensors())["ball"]
                assert reading.visible
                angle_errors.append(abs(math.degrees(reading.angle - w.truth.ball_bearing)))
                distance_errors.append(abs(reading.distance - w.truth.ball_distance) / w.truth.ball_distance)
    assert max(angle_errors) < 3.0, max(angle_errors)
    assert max(distance_errors) < 0.10, max(distance_errors)


def test_dock_perceived_and_ball_out_of_view_is_invisible():
    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    cam = Camera(robot.camera)
    with World(WorldConfig()) as w:
        w.reset(seed=0)
        dx, dy = w.config.dock_xy
        p.resetBasePositionAndOrientation(w.robot, (dx + 1.5, dy + 0.2, 0.16),
                                          p.getQuaternionFromEuler((0, 0, math.pi)), physicsClientId=w.client)
        p.resetBasePositionAndOrientation(w.ball, (dx + 3.0, dy, 0.08), (0, 0, 0, 1), physicsClientId=w.client)
        w._drive(0.0, 0.0, 60)
        w._update_truth()
        readings = perceive(w.render(), cam, robot.targets, w.sensors())
    assert not readings["ball"].visible
    dock = readings["dock"]
    assert dock.visible
    assert abs(math.degrees(dock.angle - w.truth.dock_bearing)) < 3.0
    assert abs(dock.distance - w.truth.dock_distance) / w.truth.dock_distance < 0.15


@pytest.mark.parametrize("margin, charges", [(0.25, False), (0.5, True)])
def test_the_charging_zone_reaches_charge_margin_beyond_the_dock(margin, charges):
    with World(WorldConfig(battery_start=0.5, charge_margin=margin)) as w:
        w.reset(seed=0)
        dx, dy = w.config.dock_xy
        # 0.5 m from the dock's centre: outside the default zone (0.12 + 0.25), inside a wider one.
        p.resetBasePositionAndOrientation(w.robot, (dx + 0.5, dy, 0.16), (0, 0, 1, 0), physicsClientId=w.client)
        w.step({"angular_speed": 0.0, "linear_speed": 0.0})
        assert w.truth.at_dock is charges
        assert (w.battery > 0.5) is charges


def test_a_negative_charge_margin_is_refused():
    with pytest.raises(ValueError, match="charge_margin"):
        WorldConfig(charge_margin=-0.1)


@pytest.mark.parametrize("spares_within, carried", [(1.0, False), (0.0, True)])
def test_the_teacher_does_not_carry_a_robot_off_its_dock(spares_within, carried):
    """The dock stands by a wall: a robot charging there faces it, and a lost ball has no
    spot in front of it. The teacher places it around the robot instead of carrying the
    robot back to the middle (which had the recharge skill lose the dock at every arrival)."""
    with World(WorldConfig(battery_start=0.5, teacher_spares_dock_within=spares_within)) as w:
        w.reset(seed=0)
        dx, dy = w.config.dock_xy
        p.resetBasePositionAndOrientation(w.robot, (dx + 0.3, dy, 0.16), (0, 0, 1, 0), physicsClientId=w.client)
        p.resetBasePositionAndOrientation(w.ball, (2.0, 2.0, 0.08), (0, 0, 0, 1), physicsClientId=w.client)
        w._update_truth()
        for _ in range(w.config.teacher.lost_after + 1):
            w.step({"angular_speed": 0.0, "linear_speed": 0.0})
        kinds = [e.kind for e in w.events]
        assert "lost" in kinds
        assert ("robot_moved" in kinds) is carried
        assert w.truth.at_dock is not carried
        if not carried:
            placed = next(e for e in w.events if e.kind == "ball_placed")
            assert math.hypot(placed.at[0] - dx, placed.at[1] - dy) > w.config.dock_radius + w.config.ball_radius
            assert w.battery > 0.5


def test_a_negative_dock_spare_distance_is_refused():
    with pytest.raises(ValueError, match="teacher_spares_dock_within"):
        WorldConfig(teacher_spares_dock_within=-1.0)


def test_by_the_dock_the_teacher_never_places_the_ball_behind_it():
    """A ball beyond the dock pinned the robot, which only walks forward, against the dock."""
    with World(WorldConfig()) as w:
        w.reset(seed=0)
        dx, dy = w.config.dock_xy
        clear = w.config.dock_radius + w.config.ball_radius
        for side in np.linspace(-1.2, 1.2, 7):           # on the arena's side of the dock
            for turn in (-0.5, 0.0, 0.5):                 # facing the dock, or past it
                x, y = dx + 0.35 * math.cos(side), dy + 0.35 * math.sin(side)
                heading = side + math.pi + turn
                p.resetBasePositionAndOrientation(w.robot, (x, y, 0.16), p.getQuaternionFromEuler((0, 0, heading)),
                                                  physicsClientId=w.client)
                w._update_truth()
                w._place_ball(reason="lost")
                assert w.events[-2].kind != "robot_moved"
                bx, by = w.events[-1].at
                # The straight way from the robot to the ball passes clear of the dock.
                for t in np.linspace(0.05, 1.0, 20):
                    assert math.hypot(x + t * (bx - x) - dx, y + t * (by - y) - dy) > clear

"""The AIBO pink-ball world in PyBullet: walled arena, the quadruped, a pink ball, a
charging dock, a battery, and a scripted teacher.

``World`` follows the gymnasium shape: ``reset(seed)`` returns the first sensor frame and
``step(action)`` applies an action for one iteration and returns the next frame. A frame
holds only what the robot's own processor senses (raw camera bytes, head angle, IMU
attitude, battery, bump); ground truth (poses, catches, teacher moves) is kept in ``truth`` and ``events``
for evaluation, outside what the robot perceives. Same seed and same actions give the
same trajectory.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from mdb.config import Config, check_range
from sim import quadruped
from sim.gait import GaitParams, TrotGait
from sim.records import Event, EventKind, SensorFrame
from sim.teacher import Teacher, TeacherConfig

PHYSICS_HZ = 240
BALL_RGBA = (1.0, 0.4, 0.7, 1.0)     # pink
DOCK_RGBA = (0.15, 0.35, 0.95, 1.0)  # blue
# m beyond the dock and the ball's radii the way to a ball placed by the dock keeps clear
# of the dock's centre: about the robot's half width.
DOCK_CLEARANCE = 0.15
FLOOR_RGBA = (0.78, 0.74, 0.66, 1.0)
WALL_RGBA = (0.82, 0.82, 0.82, 1.0)


class WorldConfig(Config):
    """The simulated world; the defaults are the paper's AIBO experiment."""

    seed: int = 0
    iteration_s: float = 0.8          # sim seconds one action is applied for (one gait cycle)
    linear_speed: float = 0.1         # m/s; the paper fixes it, the MDB picks the turn
    max_angular_speed: float = 0.25   # rad/s, about the most this trot can turn
    arena_size: float = 5.0           # m, square, walled
    ball_radius: float = 0.08         # m
    dock_xy: tuple[float, float] = (-2.0, 0.0)
    dock_radius: float = 0.12         # m
    dock_height: float = 0.15         # m
    camera_width: int = 160
    camera_height: int = 120
    camera_hfov_deg: float = 60.0
    battery_drain_idle: float = 0.0005   # per second
    battery_drain_effort: float = 0.002  # per second at full gait effort
    battery_charge: float = 0.05         # per second while at the dock
    # The robot charges within dock_radius + charge_margin of the dock's centre (its body's
    # centre: the dock is a solid cylinder it cannot drive onto).
    charge_margin: float = 0.25          # m
    # Within this distance of the dock's centre the teacher never carries the robot back to
    # the middle when it finds no spot in front of it (facing the wall the dock stands by):
    # a person does not lift a robot off its charger. The ball goes to a spot around the
    # robot instead. 0: the teacher carries it from anywhere.
    teacher_spares_dock_within: float = 1.0   # m
    battery_start: float = 1.0
    motor_force: float = 10.0
    floor_friction: float = 0.3         # times the feet's 1.0: a smooth floor (more grip makes the feet stick and turn less)
    gui: bool = False
    teacher: TeacherConfig = TeacherConfig()

    def __post_init__(self) -> None:
        check_range("iteration_s", self.iteration_s, 1.0 / PHYSICS_HZ, 60.0)
        check_range("arena_size", self.arena_size, 1.0, 50.0)
        check_range("charge_margin", self.charge_margin, 0.0, 5.0)
        check_range("teacher_spares_dock_within", self.teacher_spares_dock_within, 0.0, 50.0)
        check_range("camera_width", self.camera_width, 8, 1024)
        check_range("camera_height", self.camera_height, 8, 1024)
        check_range("camera_hfov_deg", self.camera_hfov_deg, 10.0, 170.0)
        check_range("battery_start", self.battery_start, 0.0, 1.0)


@dataclass
class Truth:
    """Ground truth after the latest step (never sent to the robot's perception)."""

    time: float = 0.0
    robot_xy: tuple[float, float] = (0.0, 0.0)
    robot_yaw: float = 0.0
    ball_xy: tuple[float, float] = (0.0, 0.0)
    dock_xy: tuple[float, float] = (0.0, 0.0)
    ball_distance: float = 0.0   # horizontal, from the camera to the ball's centre
    ball_bearing: float = 0.0    # rad, from the body's heading, positive to the left
    dock_distance: float = 0.0
    dock_bearing: float = 0.0
    upright: bool = True
    catches: int = 0
    at_dock: bool = False
    path: list[tuple[float, float]] = field(default_factory=list)


class World:
    def __init__(self, config: WorldConfig = WorldConfig()) -> None:
        self.config = config
        self.client = p.connect(p.GUI if config.gui else p.DIRECT)
        self.teacher = Teacher(config.teacher)
        self.truth = Truth()
        self.events: list[Event] = []
        self.seq = 0
        self._rng = np.random.default_rng(config.seed)
        self._built = False

    # --- lifecycle -------------------------------------------------------------------

    def close(self) -> None:
        if self.client is not None:
            p.disconnect(self.client)
            self.client = None

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def reset(self, seed: int | None = None,
              placement: tuple[float, float] | None = None) -> SensorFrame:
        """Rebuild the world; return the first sensor frame.

        ``placement`` = (distance m, bearing rad, positive to the left) puts the first ball
        there, relative to the robot at the arena's centre, instead of the teacher's choice
        (the evaluation episodes of the competence metric)."""
        seed = self.config.seed if seed is None else seed
        self._rng = np.random.default_rng(seed)
        self.teacher.reset(np.random.default_rng([seed, 1]))
        c = self.client
        p.resetSimulation(physicsClientId=c)
        # Needed for restoreState to continue identically; also keeps contact order fixed.
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=c)
        self._build_arena()
        # pybullet loads a URDF only from a file: one lives for this call alone, so a
        # process killed between resets leaves none behind in the temporary directory.
        urdf = quadruped.write_urdf()
        try:
            self.robot = p.loadURDF(urdf, [0, 0, 0.2], physicsClientId=c)
        finally:
            os.unlink(urdf)
        self.joints = {p.getJointInfo(self.robot, j, physicsClientId=c)[1].decode(): j
                       for j in range(p.getNumJoints(self.robot, physicsClientId=c))}
        self._leg_names = [n for n in self.joints if n != "head_pan"]
        self._leg_ids = [self.joints[n] for n in self._leg_names]
        self._head_link = self.joints["head_pan"]
        for j in range(-1, p.getNumJoints(self.robot, physicsClientId=c)):
            p.changeDynamics(self.robot, j, lateralFriction=1.0, physicsClientId=c)
        self.gait = TrotGait(GaitParams())
        self.battery = self.config.battery_start
        self.time = 0.0
        self.seq = 0
        self.events = []
        self.truth = Truth(dock_xy=tuple(self.config.dock_xy))
        self._drive(0.0, 0.0, PHYSICS_HZ // 2)  # settle on the floor
        self.time = 0.0
        if placement is None:
            self._place_ball(reason="start")
        else:
            self._put_ball(*placement)
        self._update_truth()
        return self._frame(bump=False)

    # --- the arena ---------------------------------------------------------------------

    def _box(self, half: tuple[float, float, float], pos: tuple[float, float, float],
             rgba: tuple, mass: float = 0.0) -> int:
        c = self.client
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=c)
        return p.createMultiBody(mass, col, vis, basePosition=pos, physicsClientId=c)

    def _build_arena(self) -> None:
        c, cfg = self.client, self.config
        half = cfg.arena_size / 2
        # Collision: an infinite plane (large boxes give poor foot contacts); visual: a slab.
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=(half + 1, half + 1, 0.05),
                                  visualFramePosition=(0, 0, -0.05), rgbaColor=FLOOR_RGBA,
                                  physicsClientId=c)
        self.floor = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c),
                                       vis, physicsClientId=c)
        p.changeDynamics(self.floor, -1, lateralFriction=cfg.floor_friction, physicsClientId=c)
        t, h = 0.05, 0.3
        self.walls = [
            self._box((half + t, t, h / 2), (0, half + t, h / 2), WALL_RGBA),
            self._box((half + t, t, h / 2), (0, -half - t, h / 2), WALL_RGBA),
            self._box((t, half + t, h / 2), (half + t, 0, h / 2), WALL_RGBA),
            self._box((t, half + t, h / 2), (-half - t, 0, h / 2), WALL_RGBA),
        ]
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=cfg.dock_radius, height=cfg.dock_height,
                                     physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=cfg.dock_radius, length=cfg.dock_height,
                                  rgbaColor=DOCK_RGBA, physicsClientId=c)
        dx, dy = cfg.dock_xy
        self.dock = p.createMultiBody(0, col, vis, basePosition=(dx, dy, cfg.dock_height / 2),
                                      physicsClientId=c)
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=cfg.ball_radius, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=cfg.ball_radius, rgbaColor=BALL_RGBA,
                                  physicsClientId=c)
        self.ball = p.createMultiBody(0.05, col, vis, basePosition=(1, 0, cfg.ball_radius),
                                      physicsClientId=c)
        # A ball on carpet: it rolls a little when pushed, then stops.
        p.changeDynamics(self.ball, -1, rollingFriction=0.002, spinningFriction=0.002,
                         linearDamping=0.5, angularDamping=0.5, physicsClientId=c)

    # --- stepping ---------------------------------------------------------------------

    def step(self, action: dict[str, float]) -> SensorFrame:
        """Apply ``action`` (``angular_speed``, optional ``linear_speed``) for one iteration."""
        cfg = self.config
        w = float(np.clip(action.get("angular_speed", 0.0), -cfg.max_angular_speed, cfg.max_angular_speed))
        v = float(action.get("linear_speed", cfg.linear_speed))
        if self.battery <= 0.0:
            v, w = 0.0, 0.0  # a flat battery: the robot can no longer walk
        bump = self._drive(v, w, round(cfg.iteration_s * PHYSICS_HZ))
        self.seq += 1
        self._update_truth()
        # The robot senses the moment of the catch; then the teacher takes the ball away
        # and places it again (seen in the next frame), as a person would.
        frame = self._frame(bump)
        self._teacher_turn()
        return frame

    def _drive(self, v: float, w: float, steps: int) -> bool:
        c, cfg = self.client, self.config
        dt = 1.0 / PHYSICS_HZ
        bump = False
        forces = [cfg.motor_force] * len(self._leg_ids)
        for _ in range(steps):
            gyro = p.getBaseVelocity(self.robot, physicsClientId=c)[1][2]
            targets = self.gait.targets(dt, v, w, gyro)
            p.setJointMotorControlArray(
                self.robot, self._leg_ids, p.POSITION_CONTROL,
                targetPositions=[targets[n] for n in self._leg_names], forces=forces,
                positionGains=[1.0] * len(self._leg_ids), physicsClientId=c)
            p.setJointMotorControl2(self.robot, self._head_link, p.POSITION_CONTROL, 0.0,
                                    force=cfg.motor_force, physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
            self.time += dt
            effort = 0.0
            if v or w:
                states = p.getJointStates(self.robot, self._leg_ids, physicsClientId=c)
                effort = sum(abs(s[1] * s[3]) for s in states) / (len(states) * cfg.motor_force)
            self._battery_step(dt, min(1.0, effort * 4.0))
        for obstacle in (*self.walls, self.dock):
            if p.getContactPoints(self.robot, obstacle, physicsClientId=c):
                bump = True
        return bump

    def _battery_step(self, dt: float, effort: float) -> None:
        cfg = self.config
        drain = (cfg.battery_drain_idle + cfg.battery_drain_effort * effort) * dt
        charge = cfg.battery_charge * dt if self._at_dock() else 0.0
        self.battery = float(min(1.0, max(0.0, self.battery - drain + charge)))

    def _at_dock(self) -> bool:
        x, y, _ = p.getBasePositionAndOrientation(self.robot, physicsClientId=self.client)[0]
        dx, dy = self.config.dock_xy
        return math.hypot(x - dx, y - dy) < self.config.dock_radius + self.config.charge_margin

    # --- the teacher ---------------------------------------------------------------------

    def _teacher_turn(self) -> None:
        visible = self._ball_in_view()
        verdict = self.teacher.judge(self.truth.ball_distance, self.truth.ball_bearing, visible)
        if verdict == "caught":
            self.truth.catches += 1
            self._event("catch")
            self._place_ball(reason="caught")
        elif verdict == "lost":
            self._event("lost")
            self._place_ball(reason="lost")
        self._update_truth()

    def _place_ball(self, reason: str) -> None:
        c, cfg = self.client, self.config
        x, y = self.truth.robot_xy if self.truth.path else self._robot_pose()[:2]
        yaw = self._robot_pose()[2]
        bound = cfg.arena_size / 2 - 0.3
        dx, dy = cfg.dock_xy
        by_dock = math.hypot(x - dx, y - dy) < cfg.teacher_spares_dock_within
        # By the dock the way to the ball passes clear of it (a ball behind the dock pinned
        # the robot against it until the teacher's next placement).
        clear = (dx, dy, cfg.dock_radius + cfg.ball_radius + DOCK_CLEARANCE) if by_dock else None
        spot = self.teacher.place(x, y, yaw, bound, clear_of=clear)
        if spot is None and by_dock:
            # Facing the wall by the dock: the ball goes anywhere around the robot, and the
            # robot stays where it charges (or is about to).
            spot = self.teacher.place(x, y, yaw, bound, spread_deg=180.0, clear_of=clear)
        if spot is None:  # facing a wall: the teacher carries the robot back to the middle
            heading = float(self.teacher.rng.uniform(-math.pi, math.pi))
            pos, orn = p.getBasePositionAndOrientation(self.robot, physicsClientId=c)
            p.resetBasePositionAndOrientation(self.robot, (0.0, 0.0, pos[2]),
                                              p.getQuaternionFromEuler((0, 0, heading)),
                                              physicsClientId=c)
            self._event("robot_moved", at=(0.0, 0.0, float(heading)))
            spot = self.teacher.place(0.0, 0.0, heading, bound)
        bx, by = spot
        p.resetBasePositionAndOrientation(self.ball, (bx, by, cfg.ball_radius), (0, 0, 0, 1),
                                          physicsClientId=c)
        p.resetBaseVelocity(self.ball, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        self._event("ball_placed", reason=reason, at=(float(bx), float(by)))

    def _put_ball(self, distance: float, bearing: float) -> None:
        x, y, yaw = self._robot_pose()
        eye, _, _ = self.camera_pose()
        bx, by = eye[0] + distance * math.cos(yaw + bearing), eye[1] + distance * math.sin(yaw + bearing)
        p.resetBasePositionAndOrientation(self.ball, (bx, by, self.config.ball_radius), (0, 0, 0, 1),
                                          physicsClientId=self.client)
        self.teacher.unseen, self.teacher.age = 0, 0
        self._event("ball_placed", reason="placement", at=(float(bx), float(by)))

    def _event(self, kind: EventKind, reason: str = "", at: tuple[float, ...] = ()) -> None:
        self.events.append(Event(kind, self.seq, round(self.time, 4), reason, at))

    # --- sensing ----------------------------------------------------------------------

    def _robot_pose(self) -> tuple[float, float, float]:
        pos, orn = p.getBasePositionAndOrientation(self.robot, physicsClientId=self.client)
        return pos[0], pos[1], p.getEulerFromQuaternion(orn)[2]

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eye position, forward and up unit vectors of the head camera, in the world."""
        state = p.getLinkState(self.robot, self._head_link, computeForwardKinematics=True,
                               physicsClientId=self.client)
        pos, orn = np.array(state[4]), state[5]
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        pitch = quadruped.CAMERA_PITCH
        eye = pos + rot @ np.array(quadruped.CAMERA_IN_HEAD)
        forward = rot @ np.array([math.cos(pitch), 0.0, -math.sin(pitch)])
        up = rot @ np.array([math.sin(pitch), 0.0, math.cos(pitch)])
        return eye, forward, up

    def render(self) -> np.ndarray:
        """The head camera's RGB image, ``(height, width, 3)`` uint8."""
        cfg = self.config
        eye, forward, up = self.camera_pose()
        aspect = cfg.camera_width / cfg.camera_height
        vfov = math.degrees(2 * math.atan(math.tan(math.radians(cfg.camera_hfov_deg) / 2) / aspect))
        view = p.computeViewMatrix(eye.tolist(), (eye + forward).tolist(), up.tolist())
        proj = p.computeProjectionMatrixFOV(vfov, aspect, 0.02, 20.0)
        _, _, rgba, _, _ = p.getCameraImage(
            cfg.camera_width, cfg.camera_height, view, proj, renderer=p.ER_TINY_RENDERER,
            shadow=0, lightDirection=[0.3, 0.2, 1.0], lightAmbientCoeff=0.6,
            lightDiffuseCoeff=0.4, lightSpecularCoeff=0.0, physicsClientId=self.client)
        return np.asarray(rgba, dtype=np.uint8).reshape(cfg.camera_height, cfg.camera_width, 4)[:, :, :3]

    def _relative(self, xy: tuple[float, float], eye: np.ndarray, yaw: float) -> tuple[float, float]:
        dx, dy = xy[0] - eye[0], xy[1] - eye[1]
        bearing = math.atan2(dy, dx) - yaw
        return math.hypot(dx, dy), (bearing + math.pi) % (2 * math.pi) - math.pi

    def _update_truth(self) -> None:
        c = self.client
        x, y, yaw = self._robot_pose()
        eye, _, _ = self.camera_pose()
        bx, by, _ = p.getBasePositionAndOrientation(self.ball, physicsClientId=c)[0]
        _, orn = p.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        roll, pitch, _ = p.getEulerFromQuaternion(orn)
        t = self.truth
        t.time, t.robot_xy, t.robot_yaw, t.ball_xy = self.time, (x, y), yaw, (bx, by)
        t.ball_distance, t.ball_bearing = self._relative((bx, by), eye, yaw)
        t.dock_distance, t.dock_bearing = self._relative(tuple(self.config.dock_xy), eye, yaw)
        t.upright = abs(roll) < 0.8 and abs(pitch) < 0.8
        t.at_dock = self._at_dock()
        if not t.path or t.path[-1] != (x, y):
            t.path.append((x, y))

    def _ball_in_view(self) -> bool:
        half_fov = math.radians(self.config.camera_hfov_deg) / 2
        return abs(self.truth.ball_bearing) < half_fov and self.truth.ball_distance < 4.0

    def sensors(self, bump: bool = False) -> dict[str, float]:
        """The robot's own non-camera sensors: head joint, IMU attitude, battery, bump."""
        c = self.client
        head = p.getJointState(self.robot, self._head_link, physicsClientId=c)[0]
        _, orn = p.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        roll, pitch, _ = p.getEulerFromQuaternion(orn)
        return {"head_angle": float(head), "body_roll": float(roll), "body_pitch": float(pitch),
                "battery": float(self.battery), "bump": 1.0 if bump else 0.0}

    def _frame(self, bump: bool) -> SensorFrame:
        """The raw sensor frame of the robot protocol (what the robot itself senses)."""
        image = self.render()
        return SensorFrame(seq=self.seq, time=round(self.time, 6), width=image.shape[1], height=image.shape[0],
                           image=image.tobytes(), sensors=self.sensors(bump))

"""The predefined trot gait: joint targets from a phase, a linear and an angular speed.

Diagonal pairs (front-left + rear-right, front-right + rear-left) move in antiphase. Hip
pitch swings the legs fore and aft in proportion to the linear speed; the knee lifts only
during swing; hip roll sweeps the front and rear feet sideways in opposite directions
while they are on the ground, which yaws the body.

Like the gait engine of a real legged robot, it closes a loop on its own gyro: an open-loop
trot drifts and its turn rate is not monotonic in the sweep, so the sweep amplitude is set
by a PI controller that tracks the commanded angular speed with the body's yaw rate
(filtered over about a gait cycle). The MDB above still only chooses the angular speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.quadruped import LEGS


@dataclass(frozen=True)
class GaitParams:
    frequency_hz: float = 1.25
    stand_hip: float = 0.6        # rad, hip pitch of the standing pose
    stand_knee: float = -1.2      # rad, knee of the standing pose
    splay: float = 0.3            # rad, feet spread outward (hip roll of the standing pose)
    stride_per_mps: float = 1.2   # rad of hip swing amplitude per m/s of linear speed
    max_stride: float = 0.2       # rad
    knee_lift: float = 0.25       # rad, extra knee bend at mid-swing
    max_roll: float = 0.12        # rad, largest sideways sweep (larger ones slip, turning less)
    roll_ff: float = 0.05         # rad of sweep per rad/s commanded (feed-forward)
    roll_kp: float = 0.15         # rad per rad/s of yaw-rate error
    roll_ki: float = 0.15         # rad per rad of integrated yaw error
    yaw_filter_s: float = 0.8     # s, time constant of the gyro filter (about a cycle)
    roll_rate: float = 0.15       # rad/s, slew limit of the sweep: a jump kicks the feet
    ramp_s: float = 0.5           # s to reach full amplitude after a start


class TrotGait:
    """Stateful trot: call :meth:`targets` every physics step."""

    def __init__(self, params: GaitParams = GaitParams()) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.elapsed_s = 0.0
        self.moving_for = 0.0
        self.yaw_rate = 0.0
        self.integral = 0.0
        self.roll = 0.0

    def targets(self, dt: float, linear: float, angular: float, gyro_yaw: float) -> dict[str, float]:
        p = self.params
        moving = abs(linear) > 1e-6 or abs(angular) > 1e-6
        self.moving_for = self.moving_for + dt if moving else 0.0
        self.elapsed_s += dt
        a = dt / (p.yaw_filter_s + dt)
        self.yaw_rate += a * (gyro_yaw - self.yaw_rate)
        if moving:
            err = angular - self.yaw_rate
            unclamped = p.roll_ff * angular + p.roll_kp * err + p.roll_ki * (self.integral + err * dt)
            if abs(unclamped) < p.max_roll:  # anti-windup: integrate only when not saturated
                self.integral += err * dt
            wanted = max(-p.max_roll, min(p.max_roll, unclamped))
        else:
            self.integral, wanted = 0.0, 0.0
        step = p.roll_rate * dt
        self.roll += max(-step, min(step, wanted - self.roll))
        ramp = min(1.0, self.moving_for / p.ramp_s) if p.ramp_s > 0 else 1.0
        stride = min(p.max_stride, p.stride_per_mps * abs(linear)) * math.copysign(1, linear) * ramp
        roll = self.roll * ramp
        lift = p.knee_lift * ramp if moving else 0.0
        phase = 2 * math.pi * p.frequency_hz * self.elapsed_s
        out: dict[str, float] = {}
        for leg in LEGS:
            psi = phase + (0.0 if leg in ("fl", "rr") else math.pi)
            swing = math.cos(psi) > 0  # the foot moves forward (d/dpsi sin = cos) in the air
            front = 1.0 if leg[0] == "f" else -1.0
            side = 1.0 if leg[1] == "l" else -1.0
            out[f"{leg}_hip_pitch"] = p.stand_hip - stride * math.sin(psi)
            out[f"{leg}_knee"] = p.stand_knee - (lift * math.cos(psi) if swing else 0.0)
            out[f"{leg}_hip_roll"] = side * p.splay + front * roll * math.sin(psi)
        return out

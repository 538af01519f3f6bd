"""A procedural AIBO-like quadruped: torso, head with a pan joint and a camera, four legs
with hip roll, hip pitch and knee joints, and sphere feet.

The hip-roll joint is what lets it turn: with only hip pitch and knee, steering by stride
asymmetry is unreliable; sweeping the front and rear feet sideways in opposite directions
during stance yaws the body cleanly.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

LEGS = ("fl", "fr", "rl", "rr")

TORSO = (0.24, 0.12, 0.07)     # m, length x width x height
TORSO_MASS = 1.2               # kg
HIP_X, HIP_Y, HIP_Z = 0.09, 0.06, -0.02
UPPER_LEN, LOWER_LEN, FOOT_R = 0.075, 0.075, 0.015
HEAD_JOINT = (0.12, 0.0, 0.04)  # neck, in torso frame
CAMERA_IN_HEAD = (0.085, 0.0, 0.035)  # lens, in head-pan frame
CAMERA_PITCH = 0.26            # rad, camera looks down by this much


@dataclass(frozen=True)
class Colours:
    body: tuple[float, float, float, float] = (0.85, 0.85, 0.9, 1.0)
    legs: tuple[float, float, float, float] = (0.35, 0.35, 0.4, 1.0)


def _inertia_box(m: float, x: float, y: float, z: float) -> str:
    return (f'<inertia ixx="{m * (y*y + z*z) / 12:.6g}" iyy="{m * (x*x + z*z) / 12:.6g}" '
            f'izz="{m * (x*x + y*y) / 12:.6g}" ixy="0" ixz="0" iyz="0"/>')


def _link(name: str, mass: float, inertia: str, visuals: str, collisions: str) -> str:
    return (f'<link name="{name}"><inertial><origin xyz="0 0 0"/><mass value="{mass}"/>{inertia}'
            f'</inertial>{visuals}{collisions}</link>')


def _joint(name: str, kind: str, parent: str, child: str, xyz: tuple, axis: str,
           lower: float, upper: float, effort: float = 6.0, velocity: float = 12.0) -> str:
    x, y, z = xyz
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{x} {y} {z}"/><axis xyz="{axis}"/>'
            f'<limit lower="{lower}" upper="{upper}" effort="{effort}" velocity="{velocity}"/></joint>')


def urdf(colours: Colours = Colours()) -> str:
    """The robot's URDF text."""
    body = '<material name="body"><color rgba="{} {} {} {}"/></material>'.format(*colours.body)
    legc = '<material name="leg"><color rgba="{} {} {} {}"/></material>'.format(*colours.legs)
    tx, ty, tz = TORSO
    parts = [f'<robot name="aibo_like">{body}{legc}']
    parts.append(_link(
        "torso", TORSO_MASS, _inertia_box(TORSO_MASS, tx, ty, tz),
        f'<visual><geometry><box size="{tx} {ty} {tz}"/></geometry><material name="body"/></visual>',
        f'<collision><geometry><box size="{tx} {ty} {tz}"/></geometry></collision>'))
    # Head: pan joint about z at the neck; camera at its front.
    parts.append(_link(
        "head", 0.15, _inertia_box(0.15, 0.09, 0.07, 0.06),
        '<visual><origin xyz="0.04 0 0.035"/><geometry><box size="0.09 0.07 0.06"/></geometry>'
        '<material name="body"/></visual>',
        '<collision><origin xyz="0.04 0 0.035"/><geometry><box size="0.09 0.07 0.06"/></geometry></collision>'))
    parts.append(_joint("head_pan", "revolute", "torso", "head", HEAD_JOINT, "0 0 1", -1.5, 1.5))
    for leg in LEGS:
        sx = 1 if leg[0] == "f" else -1
        sy = 1 if leg[1] == "l" else -1
        cyl = lambda length: (  # noqa: E731
            f'<origin xyz="0 0 {-length / 2}"/><geometry><cylinder radius="0.012" length="{length}"/></geometry>')
        parts.append(_link(f"{leg}_hip", 0.04, _inertia_box(0.04, 0.03, 0.03, 0.03),
                           '<visual><geometry><sphere radius="0.016"/></geometry><material name="leg"/></visual>', ""))
        parts.append(_link(f"{leg}_upper", 0.08, _inertia_box(0.08, 0.024, 0.024, UPPER_LEN),
                           f'<visual>{cyl(UPPER_LEN)}<material name="leg"/></visual>',
                           f'<collision>{cyl(UPPER_LEN)}</collision>'))
        parts.append(_link(
            f"{leg}_lower", 0.05, _inertia_box(0.05, 0.024, 0.024, LOWER_LEN),
            f'<visual>{cyl(LOWER_LEN)}<material name="leg"/></visual>'
            f'<visual><origin xyz="0 0 {-LOWER_LEN}"/><geometry><sphere radius="{FOOT_R}"/></geometry>'
            f'<material name="leg"/></visual>',
            f'<collision><origin xyz="0 0 {-LOWER_LEN}"/><geometry><sphere radius="{FOOT_R}"/></geometry></collision>'))
        parts.append(_joint(f"{leg}_hip_roll", "revolute", "torso", f"{leg}_hip",
                            (sx * HIP_X, sy * HIP_Y, HIP_Z), "1 0 0", -0.6, 0.6))
        parts.append(_joint(f"{leg}_hip_pitch", "revolute", f"{leg}_hip", f"{leg}_upper",
                            (0, 0, 0), "0 1 0", -1.2, 1.2))
        parts.append(_joint(f"{leg}_knee", "revolute", f"{leg}_upper", f"{leg}_lower",
                            (0, 0, -UPPER_LEN), "0 1 0", -2.0, 2.0))
    parts.append("</robot>")
    return "".join(parts)


def write_urdf(directory: str | None = None) -> str:
    """Write the URDF to a file (pybullet's loadURDF needs one); return its path."""
    fd, path = tempfile.mkstemp(prefix="aibo_like_", suffix=".urdf", dir=directory)
    with os.fdopen(fd, "w") as f:
        f.write(urdf())
    return path

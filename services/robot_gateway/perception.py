"""The perception package: raw camera image -> distance and angle to each coloured target.

A target is found by colour rules on the RGB pixels (a minimum on one channel and ratios
between channels, e.g. pink: r > 90, r > 1.5 g, b > 1.2 g, r > b). Its bearing comes from
the blob's centroid ray through the camera model (pitched camera, pan head: the head angle
is added so the angle is relative to the body). Its distance comes from its known size:

- sphere of radius R: the blob's area gives the angular diameter. Off the optical axis a
  sphere's image is an ellipse stretched by 1/cos^2(theta) radially and 1/cos(theta)
  tangentially, so its area grows as 1/cos^3(theta) and the equivalent diameter is scaled
  back by cos^1.5(theta). Line-of-sight distance = R / sin(alpha / 2); the reported
  distance is horizontal, from the camera to the centre.
- upright cylinder of height H and radius R_c standing on the floor: the elevations of
  the blob's top and bottom edges give the near side's distance as
  H / (tan(-e_bottom) - tan(-e_top)), which does not depend on the camera's height and
  little on its pitch; the reported distance adds R_c (to the axis).

A blob cut by the image border keeps its bearing; its size is then read from the uncut
extent. Everything here is numpy only: the gateway calls it per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mdb.robot_config import CHANNELS, CameraConfig, TargetConfig

@dataclass(frozen=True)
class Blob:
    target: str
    pixels: int
    cx: float                      # centroid column (px)
    cy: float                      # centroid row (px)
    box: tuple[int, int, int, int]  # x0, y0, x1, y1 inclusive
    clipped: bool


@dataclass
class TargetReading:
    visible: bool
    distance: float = 0.0
    angle: float = 0.0
    blob: Blob | None = None


@dataclass
class Camera:
    """Pinhole model of the robot's head camera, pitched down by ``pitch``."""

    config: CameraConfig
    f: float = field(init=False)

    def __post_init__(self) -> None:
        c = self.config
        self.f = (c.width / 2) / math.tan(math.radians(c.hfov_deg) / 2)
        self.pitch = math.radians(c.pitch_deg)
        self.cu, self.cv = c.width / 2 - 0.5, c.height / 2 - 0.5

    def ray(self, u: float, v: float) -> tuple[float, float, float]:
        """Unit ray (forward, left, up) of pixel (u, v) in the level head frame."""
        left = -(u - self.cu) / self.f
        up = -(v - self.cv) / self.f
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        # camera forward = (cos p, 0, -sin p); camera up = (sin p, 0, cos p)
        x = cp + up * sp
        z = -sp + up * cp
        n = math.sqrt(x * x + left * left + z * z)
        return x / n, left / n, z / n

    def bearing(self, u: float, v: float) -> float:
        x, y, _ = self.ray(u, v)
        return math.atan2(y, x)

    def elevation(self, u: float, v: float) -> float:
        x, y, z = self.ray(u, v)
        return math.atan2(z, math.hypot(x, y))

    def off_axis_cos(self, u: float, v: float) -> float:
        du, dv = u - self.cu, v - self.cv
        return self.f / math.sqrt(self.f * self.f + du * du + dv * dv)


def colour_mask(image: np.ndarray, target: TargetConfig) -> np.ndarray:
    rgb = image.astype(np.int16)
    mask = rgb[:, :, CHANNELS[target.channel]] > target.min_value
    for r in target.ratios:
        mask &= rgb[:, :, CHANNELS[r.a]] > r.k * rgb[:, :, CHANNELS[r.b]]
    return mask


def find_blob(image: np.ndarray, target: TargetConfig) -> Blob | None:
    mask = colour_mask(image, target)
    ys, xs = np.nonzero(mask)
    if len(xs) < target.min_pixels:
        return None
    h, w = mask.shape
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())
    clipped = x0 == 0 or y0 == 0 or x1 == w - 1 or y1 == h - 1
    return Blob(target.name, int(len(xs)), float(xs.mean()), float(ys.mean()), (x0, y0, x1, y1), clipped)


def _sphere_distance(cam: Camera, blob: Blob, radius: float, mount_height: float) -> float:
    x0, y0, x1, y1 = blob.box
    if blob.clipped:
        # Cut by the border: the uncut extent is the diameter (it is never smaller).
        diameter_px = float(max(x1 - x0 + 1, y1 - y0 + 1))
    else:
        diameter_px = 2.0 * math.sqrt(blob.pixels / math.pi)
    diameter_px *= cam.off_axis_cos(blob.cx, blob.cy) ** 1.5
    alpha = 2.0 * math.atan(diameter_px / (2.0 * cam.f))
    los = radius / math.sin(alpha / 2.0)
    drop = mount_height - radius
    return math.sqrt(max(los * los - drop * drop, 0.0))


def _cylinder_distance(cam: Camera, blob: Blob, mask_cols: np.ndarray, target: TargetConfig,
                       mount_height: float) -> float:
    # Top and bottom edges in the columns around the centroid (the rim is curved).
    rows = np.nonzero(mask_cols)[0]
    top, bottom = float(rows.min()) - 0.5, float(rows.max()) + 0.5
    t_top = math.tan(-cam.elevation(blob.cx, top))
    t_bottom = math.tan(-cam.elevation(blob.cx, bottom))
    h = cam.config.height
    if rows.min() > 0 and rows.max() < h - 1 and t_bottom - t_top > 1e-6:
        near = target.height / (t_bottom - t_top)
    elif rows.max() < h - 1 and t_bottom > 1e-6:   # top cut: use the floor line alone
        near = mount_height / t_bottom
    elif t_top > 1e-6 and mount_height > target.height:  # bottom cut: use the top rim
        near = (mount_height - target.height) / t_top
    else:
        near = 0.0
    return near + target.radius


def perceive(image: np.ndarray, camera: Camera, targets: list[TargetConfig],
             head_angle: float = 0.0) -> dict[str, TargetReading]:
    """Distance (m, horizontal from the lens) and angle (rad, from the body's heading,
    positive to the left) to every target in ``image`` (``height x width x 3`` uint8)."""
    out: dict[str, TargetReading] = {}
    mount = camera.config.mount_height
    for target in targets:
        blob = find_blob(image, target)
        if blob is None:
            out[target.name] = TargetReading(visible=False)
            continue
        angle = camera.bearing(blob.cx, blob.cy) + head_angle
        if target.shape == "sphere":
            distance = _sphere_distance(camera, blob, target.radius, mount)
        else:
            c = int(round(blob.cx))
            cols = colour_mask(image[:, max(c - 2, 0):c + 3], target).any(axis=1)
            distance = _cylinder_distance(camera, blob, cols, target, mount)
        distance = min(distance, target.max_distance)
        out[target.name] = TargetReading(True, float(distance), float(angle), blob)
    return out

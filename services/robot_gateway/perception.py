"""The perception package: raw camera image -> distance and angle to each coloured target.

A target is found by colour rules on the RGB pixels (a minimum on one channel and ratios
between channels, e.g. pink: r > 90, r > 1.5 g, b > 1.2 g, r > b). Its bearing comes from
the blob's centroid ray through the camera model (pitched camera on a pan head, on a body
whose roll and pitch the robot may report), so the angle is relative to the heading. Its distance comes from its known size:

- sphere of radius R: the blob's area gives the angular diameter. Off the optical axis a
  sphere's image is an ellipse stretched by 1/cos^2(theta) radially and 1/cos(theta)
  tangentially, so its area grows as 1/cos^3(theta) and the equivalent diameter is scaled
  back by cos^1.5(theta). Line-of-sight distance = R / sin(alpha / 2); the reported
  distance is horizontal, from the camera to the centre.
- upright cylinder of height H and radius R_c standing on the floor: the elevations of
  the blob's top and bottom edges give the near side's distance as
  H / (tan(-e_bottom) - tan(-e_top)), which does not depend on the camera's height and
  little on its pitch; the reported distance adds R_c (to the axis).

A ball cut by the image border is measured on the circle through its visible outline. Everything here is numpy only: the gateway calls it per frame.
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
    radius_px: float | None = None  # from the outline, for a ball cut by the border


@dataclass
class TargetReading:
    visible: bool
    distance: float = 0.0
    angle: float = 0.0
    blob: Blob | None = None


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Camera:
    """Pinhole model of the robot's head camera, pitched down by ``pitch``.

    Rays are expressed in the level frame that turns with the body's heading (x forward,
    y left, z up): camera -> head (fixed pitch) -> body (pan joint) -> level (the body's
    roll and pitch, when the robot reports them).
    """

    config: CameraConfig
    f: float = field(init=False)

    def __post_init__(self) -> None:
        c = self.config
        self.focal_px = (c.width / 2) / math.tan(math.radians(c.hfov_deg) / 2)
        self.pitch = math.radians(c.pitch_deg)
        self.cu, self.cv = c.width / 2 - 0.5, c.height / 2 - 0.5
        self.orient(0.0, 0.0, 0.0)

    def orient(self, pan: float, roll: float, pitch: float) -> None:
        """Set the head pan and body attitude of the current frame."""
        self._rot = _rot_y(pitch) @ _rot_x(roll) @ _rot_z(pan) @ _rot_y(self.pitch)

    def ray(self, u: float, v: float) -> tuple[float, float, float]:
        """Unit ray (forward, left, up) of pixel (u, v) in the level frame."""
        r = self._rot @ np.array([1.0, -(u - self.cu) / self.focal_px, -(v - self.cv) / self.focal_px])
        r /= np.linalg.norm(r)
        return float(r[0]), float(r[1]), float(r[2])

    def bearing(self, u: float, v: float) -> float:
        x, y, _ = self.ray(u, v)
        return math.atan2(y, x)

    def elevation(self, u: float, v: float) -> float:
        x, y, z = self.ray(u, v)
        return math.atan2(z, math.hypot(x, y))

    def off_axis_cos(self, u: float, v: float) -> float:
        du, dv = u - self.cu, v - self.cv
        return self.focal_px / math.sqrt(self.focal_px * self.focal_px + du * du + dv * dv)


RATIO_SCALE = 16  # ratios compared in integers: a * 16 > round(k * 16) * b


def split_channels(image: np.ndarray) -> list[np.ndarray]:
    """The r, g, b planes as contiguous int16 arrays (once per frame, for every target)."""
    return [np.ascontiguousarray(image[:, :, i], dtype=np.int16) for i in range(3)]


def colour_mask(image: np.ndarray, target: TargetConfig,
                channels: list[np.ndarray] | None = None) -> np.ndarray:
    ch = channels if channels is not None else split_channels(image)
    mask = ch[CHANNELS[target.channel]] > target.min_value
    for r in target.ratios:
        # Integer arithmetic: float ratios of uint8 planes cost several times more.
        mask &= ch[CHANNELS[r.a]] * RATIO_SCALE > ch[CHANNELS[r.b]] * int(round(r.k * RATIO_SCALE))
    return mask


def fit_circle(mask: np.ndarray) -> tuple[float, float, float] | None:
    """(cx, cy, r) of the circle through the blob's outline, ignoring the image border.

    For a ball cut by the border, the centroid and area of what is left are biased; the
    visible arc of its outline still determines the circle (algebraic least squares).
    """
    h, w = mask.shape
    inner = mask.copy()
    inner[1:-1, 1:-1] = (mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1]
                         & mask[1:-1, :-2] & mask[1:-1, 2:])
    edge = mask & ~inner
    edge[0, :] = edge[-1, :] = False
    edge[:, 0] = edge[:, -1] = False
    ys, xs = np.nonzero(edge)
    if len(xs) < 8:
        return None
    x, y = xs.astype(np.float64), ys.astype(np.float64)
    a = np.column_stack([x, y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(a, x * x + y * y, rcond=None)
    cx, cy = sol[0] / 2, sol[1] / 2
    r2 = sol[2] + cx * cx + cy * cy
    if r2 <= 0:
        return None
    # Outline pixels sit half a pixel inside the true edge.
    return float(cx), float(cy), float(math.sqrt(r2)) + 0.5


def find_blob(image: np.ndarray, target: TargetConfig,
              channels: list[np.ndarray] | None = None) -> Blob | None:
    mask = colour_mask(image, target, channels)
    # Row and column projections give area, centroid and box without listing pixels.
    cols = np.count_nonzero(mask, axis=0)
    pixels = int(cols.sum())
    if pixels < target.min_pixels:
        return None
    rows = np.count_nonzero(mask, axis=1)
    h, w = mask.shape
    xs, ys = np.flatnonzero(cols), np.flatnonzero(rows)
    x0, x1, y0, y1 = int(xs[0]), int(xs[-1]), int(ys[0]), int(ys[-1])
    clipped = x0 == 0 or y0 == 0 or x1 == w - 1 or y1 == h - 1
    cx = float(cols @ np.arange(w)) / pixels
    cy = float(rows @ np.arange(h)) / pixels
    radius = None
    if clipped and target.shape == "sphere":
        circle = fit_circle(mask)
        if circle is not None:
            cx, cy, radius = circle
    return Blob(target.name, pixels, cx, cy, (x0, y0, x1, y1), clipped, radius)


def _sphere_distance(cam: Camera, blob: Blob, radius: float, mount_height: float) -> float:
    x0, y0, x1, y1 = blob.box
    if blob.radius_px is not None:
        diameter_px = 2.0 * blob.radius_px
    elif blob.clipped:
        # Cut by the border and no usable outline: the uncut extent (never too large).
        diameter_px = float(max(x1 - x0 + 1, y1 - y0 + 1))
    else:
        diameter_px = 2.0 * math.sqrt(blob.pixels / math.pi)
    diameter_px *= cam.off_axis_cos(blob.cx, blob.cy) ** 1.5
    alpha = 2.0 * math.atan(diameter_px / (2.0 * cam.focal_px))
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
             sensors: dict[str, float] | None = None) -> dict[str, TargetReading]:
    """Distance (m, horizontal from the lens) and angle (rad, from the body's heading,
    positive to the left) to every target in ``image`` (``height x width x 3`` uint8).

    ``sensors`` are the frame's raw sensors: the camera's pan/roll/pitch sensors orient it.
    """
    out: dict[str, TargetReading] = {}
    cfg, sensors = camera.config, sensors or {}
    camera.orient(sensors.get(cfg.pan_sensor, 0.0), sensors.get(cfg.roll_sensor, 0.0),
                  sensors.get(cfg.pitch_sensor, 0.0))
    mount = cfg.mount_height
    channels = split_channels(image)
    for target in targets:
        blob = find_blob(image, target, channels)
        if blob is None:
            out[target.name] = TargetReading(visible=False)
            continue
        angle = camera.bearing(blob.cx, blob.cy)
        if target.shape == "sphere":
            distance = _sphere_distance(camera, blob, target.radius, mount)
        else:
            c = int(round(blob.cx))
            lo = max(c - 2, 0)
            cols = colour_mask(image[:, lo:c + 3], target, [x[:, lo:c + 3] for x in channels]).any(axis=1)
            distance = _cylinder_distance(camera, blob, cols, target, mount)
        distance = min(distance, target.max_distance)
        out[target.name] = TargetReading(True, float(distance), float(angle), blob)
    return out

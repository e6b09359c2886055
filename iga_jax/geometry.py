"""Image geometry shared by the labels (data/) and the robot (deploy/): numpy + OpenCV only.

One convention, for every angle a dataset, an action or a report holds:
- pixels (u, v): u the column, v the row, pixel centres at integers (OpenCV's);
- an image angle is counter-clockwise as seen on screen, from the +u axis, in degrees: the
  direction (du, dv) has angle atan2(-dv, du), because v points down the screen;
- an axis (a jaw axis, a box side, a part's principal axis) has no head or tail, so theta and
  theta + 180 are the same axis and every axis angle is wrapped to [-90, 90).
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np


def normalize_angle(deg: float) -> float:
    """Any angle -> [-90, 90), identifying theta with theta + 180 (an axis, not a heading)."""
    a = (float(deg) + 90.0) % 180.0 - 90.0
    return -90.0 if a >= 90.0 else a + 0.0  # + 0.0: never -0.0


def image_angle(du: float, dv: float) -> float:
    """The axis angle of the image direction (du, dv), in the convention above."""
    return normalize_angle(math.degrees(math.atan2(-float(dv), float(du))))


def box_from_mask(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Axis-aligned (x0, y0, x1, y1) of a mask's pixels, x1 and y1 exclusive; None when empty."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return None
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


@dataclasses.dataclass(frozen=True)
class RotatedBox:
    center: tuple[float, float]  # (u, v) pixels
    corners: np.ndarray  # [4, 2] (u, v), in cv2.boxPoints order
    short_dir: tuple[float, float]  # unit (du, dv) along the short side, image coordinates (v down)
    short_len: float  # pixels
    long_len: float  # pixels
    angle_deg: float  # the short side's axis angle

    @property
    def long_angle_deg(self) -> float:
        """The long side's axis angle (the dataset's `obb.angle_deg`)."""
        return normalize_angle(self.angle_deg + 90.0)


def rotated_box(mask: np.ndarray) -> RotatedBox | None:
    """cv2.minAreaRect of the mask's pixels, read through its corners; None for an empty mask.

    OpenCV's own angle changed convention between 4.5.1 and later versions (and width/height
    swap with it), so the short side is found by measuring the box's edges instead.
    """
    m = np.asarray(mask, np.uint8)
    # minAreaRect depends only on the convex hull, so the outer contours' points give the same
    # box as every pixel, at a fraction of the points (a 640x480 mask can hold 100k pixels).
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    rect = cv2.minAreaRect(np.concatenate(contours))
    corners = cv2.boxPoints(rect).astype(np.float64)
    e0, e1 = corners[1] - corners[0], corners[2] - corners[1]
    l0, l1 = float(np.hypot(*e0)), float(np.hypot(*e1))
    short, s_len, l_len = (e0, l0, l1) if l0 <= l1 else (e1, l1, l0)
    if s_len < 1e-9:
        # A one-pixel-wide mask: the short side is perpendicular to the long one.
        long_v = e1 if l0 <= l1 else e0
        short = np.array([-long_v[1], long_v[0]]) if np.hypot(*long_v) > 0 else np.array([1.0, 0.0])
    unit = short / max(float(np.hypot(*short)), 1e-12)
    return RotatedBox(
        center=(float(rect[0][0]), float(rect[0][1])),
        corners=corners,
        short_dir=(float(unit[0]), float(unit[1])),
        short_len=s_len,
        long_len=l_len,
        angle_deg=image_angle(unit[0], unit[1]),
    )


def principal_axis(mask: np.ndarray) -> tuple[list[float], float]:
    """Centre (u, v) and major-axis angle of a non-empty mask, by PCA of its pixels."""
    ys, xs = np.nonzero(mask)
    c = np.array([xs.mean(), ys.mean()])
    d = np.stack([xs - c[0], ys - c[1]])
    w, v = np.linalg.eigh(d @ d.T / max(1, len(xs)))
    major = v[:, int(np.argmax(w))]
    return [float(c[0]), float(c[1])], image_angle(major[0], major[1])

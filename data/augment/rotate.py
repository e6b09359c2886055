"""Rotations that keep labels exact (paper, section III-B).

Every label is warped with the very affine transform that moves the pixels: masks with
nearest-neighbour sampling (each output pixel takes the label of the one source pixel it came
from, so part masks stay a partition of the object), affordance maps bilinearly (then restricted
to the warped part and renormalised, the dataset's rule that all mass lies on the part), RGB
bilinearly with the object's mask as premultiplied alpha (no background colour bleeds into its
rim). Boxes and principal axes are recomputed from the warped masks, which is what they are
defined on.

Two kinds:
- object rotation: one object turns about its mask centroid; the pixels it vacates are filled
  by the inpainting backend and the rotated object is pasted over the filled image. An angle
  that would make it overlap another object or leave the image is rejected (other objects'
  labels stay untouched). Intrinsics stay valid; the object's 3-D fields (aabb_base, the grasp
  axis' base_center/base_vector) are dropped because an image-plane turn is not a known 3-D pose.
- image rotation: the whole image turns about its centre; the corners it vacates are filled.
  (`apply_image_rotation` leaves the maps to the caller, which warps each on its part.)
  Intrinsics and cam_to_base no longer describe the image, so the sample is marked 2-D only.

Angles follow cv2.getRotationMatrix2D: positive = counter-clockwise on screen. An image-axis
angle phi (atan2(dy, dx), y down) becomes phi - theta.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from iga_jax.data.dataset import mask_axis, mask_boxes
from iga_jax.geometry import normalize_angle


@dataclasses.dataclass
class SceneArrays:
    """The pixels and labels of one scene, in memory."""

    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray | None  # [H, W] uint16 (dataset depth units), 0 = no reading
    masks: dict[int, np.ndarray]  # object id -> [H, W] bool
    parts: dict[int, dict[str, np.ndarray]]  # object id -> part -> [H, W] bool
    maps: dict[str, np.ndarray]  # task id -> [H, W] float32, sums to 1

    @property
    def shape(self) -> tuple[int, int]:
        return self.rgb.shape[:2]


def rotation_about(center: tuple[float, float], angle_deg: float) -> np.ndarray:
    """[2, 3] affine matrix turning the image by angle_deg (counter-clockwise) about center (x, y)."""
    return cv2.getRotationMatrix2D((float(center[0]), float(center[1])), float(angle_deg), 1.0)


def _warp(img: np.ndarray, A: np.ndarray, interp: int) -> np.ndarray:
    h, w = img.shape[:2]
    return cv2.warpAffine(img, A, (w, h), flags=interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def warp_mask(mask: np.ndarray, A: np.ndarray) -> np.ndarray:
    """[H, W] bool, nearest-neighbour: a partition stays a partition."""
    return _warp(mask.astype(np.uint8), A, cv2.INTER_NEAREST) > 0


def warp_map(amap: np.ndarray, A: np.ndarray, region: np.ndarray | None = None) -> np.ndarray:
    """[H, W] float32, bilinear, not renormalised (mass that leaves the image is lost).

    With `region` (the map's part mask) the map is interpolated from the part's pixels only and
    lands exactly on the nearest-neighbour warp of that mask: a plain bilinear warp would smear
    5-15% of a thin part's mass (a 3-px handle) onto the pixels around it."""
    if region is None:
        return _warp(amap.astype(np.float32), A, cv2.INTER_LINEAR)
    m = region.astype(np.float32)
    num = _warp(amap.astype(np.float32) * m, A, cv2.INTER_LINEAR)
    den = _warp(m, A, cv2.INTER_LINEAR)
    return np.where(warp_mask(region, A), num / np.maximum(den, 1e-6), 0).astype(np.float32)


def warp_rgb(rgb: np.ndarray, mask: np.ndarray, A: np.ndarray) -> np.ndarray:
    """[H, W, 3] float32 colour of the masked pixels after the warp, mask as premultiplied alpha,
    so rim pixels average object pixels only."""
    m = mask.astype(np.float32)
    num = _warp(rgb.astype(np.float32) * m[..., None], A, cv2.INTER_LINEAR)
    den = _warp(m, A, cv2.INTER_LINEAR)
    return num / np.maximum(den, 1e-6)[..., None]


def transform_point(A: np.ndarray, p) -> list[float]:
    x, y = float(p[0]), float(p[1])
    return [float(A[0, 0] * x + A[0, 1] * y + A[0, 2]), float(A[1, 0] * x + A[1, 1] * y + A[1, 2])]


def rotate_axis_angle(angle_deg: float, theta_deg: float) -> float:
    """The axis angle of a direction after the image turns by theta (both counter-clockwise, iga_jax.geometry)."""
    return normalize_angle(angle_deg + theta_deg)


def restrict_map(amap: np.ndarray, region: np.ndarray) -> np.ndarray | None:
    """The map restricted to its region and renormalised; None when nothing is left."""
    a = np.where(region, amap, 0).astype(np.float32)
    s = float(a.sum())
    return None if s <= 0 else a / np.float32(s)


def paste(base: np.ndarray, colour: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = base.copy()
    out[mask] = np.clip(np.round(colour[mask]), 0, 255).astype(np.uint8)
    return out


# ---------------------------------------------------------------- object rotation


@dataclasses.dataclass
class ObjectRotation:
    """An accepted object rotation, before the vacated pixels are filled."""

    obj: int
    angle_deg: float
    center: list[float]
    A: np.ndarray  # [2, 3]
    mask: np.ndarray  # the rotated object mask
    fill: np.ndarray  # [H, W] bool, what to inpaint: the vacated pixels (and the old rim)


def plan_object_rotation(arr: SceneArrays, obj: int, angle_deg: float, *, margin_px: int = 2, min_kept: float = 0.98) -> ObjectRotation | str:
    """The rotation of object `obj` by angle_deg about its mask centroid, or why it is refused:
    it would come within margin_px of another object, or lose more than 1 - min_kept of its
    pixels over the image border."""
    m = arr.masks[obj]
    center, _ = mask_axis(m)
    A = rotation_about(center, angle_deg)
    m2 = warp_mask(m, A)
    if m2.sum() < min_kept * m.sum():
        return "leaves the image"
    others = np.zeros_like(m)
    for k, o in arr.masks.items():
        if k != obj:
            others |= o
    kernel = np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8)
    if (m2 & (cv2.dilate(others.astype(np.uint8), kernel) > 0)).any():
        return "overlaps another object"
    # The old rim is repainted too: its pixels mix object and table colours.
    fill = (cv2.dilate(m.astype(np.uint8), kernel) > 0) & ~m2 & ~others
    return ObjectRotation(obj, float(angle_deg), [float(c) for c in center], A, m2, fill)


def apply_object_rotation(arr: SceneArrays, rot: ObjectRotation, filled_rgb: np.ndarray, task_parts: dict[str, tuple[int, str | None]]) -> SceneArrays:
    """The scene with object rot.obj turned: filled_rgb is arr.rgb with rot.fill inpainted.
    task_parts: task id -> (target object, part) for every task (maps of other objects are kept)."""
    A, m, m2 = rot.A, arr.masks[rot.obj], rot.mask
    rgb = paste(filled_rgb, warp_rgb(arr.rgb, m, A), m2)
    depth = None
    if arr.depth is not None:
        # Geometry, not appearance: the vacated depth is the table's, continued from around it.
        depth = cv2.inpaint(arr.depth, rot.fill.astype(np.uint8), 3, cv2.INPAINT_TELEA)
        depth[m2] = _warp(arr.depth, A, cv2.INTER_NEAREST)[m2]
    parts = dict(arr.parts)
    parts[rot.obj] = {p: warp_mask(pm, A) & m2 for p, pm in arr.parts.get(rot.obj, {}).items()}
    maps = dict(arr.maps)
    for tid, (target, part) in task_parts.items():
        if target != rot.obj:
            continue
        src_region, region = (arr.parts[rot.obj][part], parts[rot.obj][part]) if part in parts[rot.obj] else (m, m2)
        new = restrict_map(warp_map(arr.maps[tid], A, src_region), region)
        maps[tid] = new if new is not None else arr.maps[tid] * 0  # caught by the caller
    masks = {**arr.masks, rot.obj: m2}
    return SceneArrays(rgb, depth, masks, parts, maps)


# ---------------------------------------------------------------- whole-image rotation


@dataclasses.dataclass
class ImageRotation:
    angle_deg: float
    center: list[float]
    A: np.ndarray
    fill: np.ndarray  # the corners that no source pixel maps to


def plan_image_rotation(arr: SceneArrays, angle_deg: float, task_objects: set[int], *, min_kept: float = 0.9) -> ImageRotation | str:
    """Turn the whole image about its centre; refused if a task's object keeps < min_kept of its pixels."""
    h, w = arr.shape
    center = [w / 2.0, h / 2.0]
    A = rotation_about(center, angle_deg)
    for o in task_objects:
        if warp_mask(arr.masks[o], A).sum() < min_kept * arr.masks[o].sum():
            return f"object {o} leaves the image"
    covered = _warp(np.full((h, w), 255, np.uint8), A, cv2.INTER_NEAREST) > 0
    return ImageRotation(float(angle_deg), center, A, ~covered)


def apply_image_rotation(arr: SceneArrays, rot: ImageRotation, filled_rgb_of) -> SceneArrays:
    """filled_rgb_of(rotated_rgb, fill_mask) inpaints the vacated corners of the rotated image."""
    A = rot.A
    rgb = np.clip(np.round(_warp(arr.rgb, A, cv2.INTER_LINEAR)), 0, 255).astype(np.uint8)
    rgb = filled_rgb_of(rgb, rot.fill)
    depth = None
    if arr.depth is not None:
        depth = _warp(arr.depth, A, cv2.INTER_NEAREST)
        depth = cv2.inpaint(depth, rot.fill.astype(np.uint8), 3, cv2.INPAINT_TELEA)
    masks = {o: warp_mask(m, A) for o, m in arr.masks.items()}
    parts = {o: {p: warp_mask(pm, A) & masks[o] for p, pm in ps.items()} for o, ps in arr.parts.items()}
    return SceneArrays(rgb, depth, masks, parts, dict(arr.maps))


def update_object_json(o: dict, mask: np.ndarray) -> dict:
    """An object's bbox and obb recomputed from its warped mask."""
    bbox, obb = mask_boxes(mask)
    return {**o, "bbox": bbox, "obb": obb}


def update_axis_json(axis: dict | None, part_mask: np.ndarray, *, keep_3d: bool) -> dict | None:
    """A grasp axis recomputed from the warped part mask; the 3-D fields only when still valid."""
    if axis is None:
        return None
    c, ang = mask_axis(part_mask)
    out = {"image_center": c, "image_angle_deg": ang}
    if keep_3d:
        out.update({k: v for k, v in axis.items() if k.startswith("base_")})
    return out

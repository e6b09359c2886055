"""What the controller sees: the simulator's exact RGB-D and calibration (`ideal`), or an Intel
RealSense D435 model (`d435`). docs/EVAL.md "Sensing" gives the magnitudes and their sources.

    model = get_sensor("d435")
    seen = observe(model, rgb, depth, T_base_camera, scene_seed=(eval_seed, k), frame=i)
    seen.depth, seen.T_base_camera      # handed to the method; the judge never reads them

The model, per frame:
  depth noise   Gaussian, RMS sigma_z = z^2 * subpixel / (f_px * baseline) (Intel's stereo RMS
                formula), f_px the D435's depth focal length at 848 px (HFOV 87 deg: 447 px);
  edges         pixels within `edge_band_px` of a depth jump > `edge_jump_m` are missing with
                probability `edge_hole_p`, the others take a depth from either side (flying pixels);
  dark / shiny  pixels darker than `dark_luma` or saturated above `shiny_luma` (specular) are
                missing with probability `dark_hole_p` / `shiny_hole_p` (too little or too much IR);
  quantisation  depth rounded to `depth_unit_m` (z16 at the default 1 mm depth unit);
and per scene (one calibration per scene): a hand-eye calibration error, a rigid transform with
translation `calib_trans_sigma_m` and rotation `calib_rot_sigma_deg` per axis, composed onto the
true camera pose. Pure numpy; seeded per (scene, frame), so a report is reproducible.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from iga_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class SensorModel:
    name: str
    baseline_m: float = 0.050  # D435 stereo baseline (datasheet)
    subpixel: float = 0.08  # stereo matching subpixel RMS (Intel whitepaper: 0.05-0.1 typical, 0.08 used here)
    focal_px: float = 447.0  # depth focal length at 848x480, HFOV 87 deg: 424 / tan(43.5 deg)
    depth_unit_m: float = 0.001  # z16 depth unit (RealSense default)
    edge_jump_m: float = 0.01  # a neighbour this much nearer or farther: a depth edge
    edge_band_px: int = 1  # pixels each side of an edge that are affected
    edge_hole_p: float = 0.5  # ... missing with this probability, else a flying pixel
    dark_luma: float = 20.0  # RGB luma below this: too little IR returned
    dark_hole_p: float = 0.3
    shiny_luma: float = 250.0  # luma above this: a specular highlight
    shiny_hole_p: float = 0.5
    calib_trans_sigma_m: float = 0.002  # hand-eye translation error, per axis
    calib_rot_sigma_deg: float = 0.2  # hand-eye rotation error, per axis

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def depth_sigma(self, z: np.ndarray | float) -> np.ndarray | float:
        """RMS depth error (m) at distance z (m): z^2 * subpixel / (f_px * baseline)."""
        return np.square(z) * self.subpixel / (self.focal_px * self.baseline_m)


SENSORS: dict[str, SensorModel | None] = {"ideal": None, "d435": SensorModel("d435")}
DEFAULT_SENSOR = "ideal"


def get_sensor(name: str) -> SensorModel | None:
    if name not in SENSORS:
        raise ConfigError(f"--sensor: expected one of {', '.join(SENSORS)}, found {name!r}")
    return SENSORS[name]


def sensor_record(name: str) -> dict[str, Any]:
    """What a task's record and a job's resume check hold about the sensor condition."""
    m = get_sensor(name)
    return {"name": name, **({} if m is None else m.to_dict())}


@dataclasses.dataclass(frozen=True)
class Seen:
    depth: np.ndarray  # [H, W] float32 metres, 0 = no reading
    T_base_camera: np.ndarray  # [4, 4] the calibration the controller believes
    holes: np.ndarray  # [H, W] bool: readings this model removed


def _seed(scene_seed: Any, *more: int) -> list[int]:
    parts = scene_seed if isinstance(scene_seed, tuple | list) else (scene_seed,)
    return [(-1 if p is None else int(p)) & 0xFFFFFFFF for p in parts] + [int(m) & 0xFFFFFFFF for m in more]


def _rotation(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula (numpy only)."""
    th = float(np.linalg.norm(rvec))
    if th < 1e-15:
        return np.eye(3)
    k = rvec / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * (K @ K)


def calibration_error(model: SensorModel, scene_seed: Any) -> np.ndarray:
    """[4, 4] rigid error E of the scene's hand-eye calibration: the controller sees T_true @ E."""
    rng = np.random.default_rng(_seed(scene_seed, 0xCA11B))
    E = np.eye(4)
    E[:3, :3] = _rotation(np.radians(rng.normal(0.0, model.calib_rot_sigma_deg, 3)))
    E[:3, 3] = rng.normal(0.0, model.calib_trans_sigma_m, 3)
    return E


def depth_edges(depth: np.ndarray, jump: float, band: int) -> np.ndarray:
    """[H, W] bool: valid pixels within `band` px of a neighbour whose depth differs by more than `jump`
    (a missing neighbour counts as far: the background of a render is 0)."""
    d = np.asarray(depth, np.float64)
    far = np.where(d > 0, d, np.inf)
    with np.errstate(invalid="ignore"):
        jh = (np.abs(far[:, 1:] - far[:, :-1]) > jump) & np.isfinite(np.minimum(far[:, 1:], far[:, :-1]))  # two missing pixels: no edge
        jv = (np.abs(far[1:, :] - far[:-1, :]) > jump) & np.isfinite(np.minimum(far[1:, :], far[:-1, :]))
    edge = np.zeros(d.shape, bool)
    edge[:, 1:] |= jh
    edge[:, :-1] |= jh
    edge[1:, :] |= jv
    edge[:-1, :] |= jv
    for _ in range(max(0, band - 1)):
        grown = edge.copy()
        grown[1:, :] |= edge[:-1, :]
        grown[:-1, :] |= edge[1:, :]
        grown[:, 1:] |= edge[:, :-1]
        grown[:, :-1] |= edge[:, 1:]
        edge = grown
    return edge & (d > 0)


def noisy_depth(model: SensorModel, rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(depth as the D435 model reads it, the holes it made); see the module docstring."""
    d = np.asarray(depth, np.float64)
    valid = d > 0
    out = d + rng.standard_normal(d.shape, np.float32) * model.depth_sigma(d)
    edge = depth_edges(d, model.edge_jump_m, model.edge_band_px)
    u = rng.random(d.shape)
    holes = edge & (u < model.edge_hole_p)
    # Flying pixels: the matcher's window straddles the edge and returns a depth between the sides
    # (only the few edge pixels are visited: the frame's cost stays that of the noise itself).
    ys, xs = np.nonzero(edge & ~holes)
    if len(ys):
        h, w = d.shape
        near = np.full(len(ys), np.inf)
        farthest = np.full(len(ys), -np.inf)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                nb = d[np.clip(ys + dy, 0, h - 1), np.clip(xs + dx, 0, w - 1)]
                ok = nb > 0
                near = np.where(ok, np.minimum(near, nb), near)
                farthest = np.where(ok, np.maximum(farthest, nb), farthest)
        out[ys, xs] = near + rng.random(len(ys)) * (farthest - near)
    luma = np.asarray(rgb, np.float64) @ np.array([0.299, 0.587, 0.114])
    v = rng.random(d.shape)
    holes |= (luma < model.dark_luma) & (v < model.dark_hole_p)
    holes |= (luma > model.shiny_luma) & (v < model.shiny_hole_p)
    holes &= valid
    out = np.round(out / model.depth_unit_m) * model.depth_unit_m
    out = np.where(valid & ~holes & (out > 0), out, 0.0)
    return out.astype(np.float32), holes


def observe(model: SensorModel | None, rgb: np.ndarray, depth: np.ndarray, T_base_camera: np.ndarray, *, scene_seed: Any, frame: int) -> Seen:
    """What the controller is handed under `model` (None: the simulator's exact frame and calibration)."""
    T = np.asarray(T_base_camera, np.float64)
    if model is None:
        return Seen(np.asarray(depth, np.float32), T, np.zeros(np.shape(depth), bool))
    rng = np.random.default_rng(_seed(scene_seed, frame))
    d, holes = noisy_depth(model, rgb, depth, rng)
    return Seen(d, T @ calibration_error(model, scene_seed), holes)

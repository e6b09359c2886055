"""--overlay: the affordance heatmap over the RGB, with the grasp's jaw axis or the push arrow;
for a refused action, the heatmap with the map's peak and the reason (`render_refusal`)."""

from __future__ import annotations

import math
import textwrap
from typing import Any

import cv2
import numpy as np


def render(rgb: np.ndarray, aff: np.ndarray, result: dict[str, Any]) -> np.ndarray:
    """BGR uint8 image (for cv2.imwrite) of the same size as `rgb`."""
    out = _heat(rgb, aff)
    h, w = rgb.shape[:2]
    thick = max(2, round(min(h, w) / 160))
    box = np.asarray(result["target"]["rotated_box_px"], np.float32)
    cv2.polylines(out, [np.round(box).astype(np.int32)], True, (255, 255, 255), max(1, thick // 2), cv2.LINE_AA)
    g = result["overlay"]
    if result["action"]["primitive"] == "grasp":
        # The points are the action's (the page of `iga serve` draws the same ones, jaw_pixels);
        # only the styling is the overlay's.
        jaw = jaw_pixels(g)
        segments = [jaw["axis"], *jaw["plates"]]
        # A dark outline under a bright line: the jaws stay visible over any colour of the map.
        for colour, width in (((0, 0, 0), thick + 2), (JAW_BGR, thick)):
            for s, e in segments:
                cv2.line(out, s, e, colour, width, cv2.LINE_AA)
        cv2.circle(out, jaw["point"], thick + 3, (0, 0, 0), -1, cv2.LINE_AA)
        cv2.circle(out, jaw["point"], thick + 1, (255, 255, 255), -1, cv2.LINE_AA)
    else:
        cv2.arrowedLine(out, _pt(g["start"]), _pt(g["end"]), (0, 0, 0), thick + 3, cv2.LINE_AA, tipLength=0.2)
        cv2.arrowedLine(out, _pt(g["start"]), _pt(g["end"]), JAW_BGR, thick + 1, cv2.LINE_AA, tipLength=0.2)
        cv2.circle(out, _pt(g["start"]), thick + 2, (255, 255, 255), -1, cv2.LINE_AA)  # where the fingers come down
        if "contact" in g:  # where they are expected to meet the object
            cv2.circle(out, _pt(g["contact"]), thick + 2, (255, 255, 255), max(1, thick // 2), cv2.LINE_AA)
    _label(out, [f"{result['action']['primitive']} | {result['instruction'][:60]}"])
    return out


def jaw_pixels(g: dict[str, Any]) -> dict[str, Any]:
    """A grasp's drawn jaws in integer pixels, from action.json's overlay hints (point, jaw_dir,
    jaw_len_px): the axis between the jaws, a plate (a short bar across the axis) at each end, and
    the grasp point. The page of `iga serve` draws the same pixels: deploy/web/app.js `jawPixels`
    is this function, line for line (tests/test_page.py compares the two in a browser)."""
    p = np.asarray(g["point"], np.float64)
    d = np.asarray(g["jaw_dir"], np.float64)
    half = float(g["jaw_len_px"]) / 2.0
    a, b = p - d * half, p + d * half
    n = np.array([-d[1], d[0]]) * max(half * 0.35, 4.0)
    return {"axis": (_pt(a), _pt(b)), "plates": ((_pt(a - n), _pt(a + n)), (_pt(b - n), _pt(b + n))), "point": _pt(p)}


def render_refusal(rgb: np.ndarray, aff: np.ndarray, instruction: str, reason: str) -> np.ndarray:
    """BGR uint8: the map the refused action came from, its peak ringed, and the reason in red: why
    the robot did not move is mostly visible in where the model looked."""
    out = _heat(rgb, aff)
    h, w = rgb.shape[:2]
    thick = max(2, round(min(h, w) / 160))
    if float(aff.max()) > 0:
        v, u = np.unravel_index(int(np.argmax(aff)), aff.shape)
        cv2.circle(out, (int(u), int(v)), 3 * thick, (255, 255, 255), max(1, thick // 2), cv2.LINE_AA)
    lines = textwrap.wrap(f"refused: {reason}", 70)[:4]  # wrapped so the reason stays on the image
    _label(out, [instruction[:60], *lines], colours=[(255, 255, 255)] + [(80, 80, 255)] * len(lines))
    return out


# The jaws and the push arrow: cyan, a colour the map's colormap (turbo) leaves to its mid-low values
# only, which are drawn mostly transparent.
JAW_BGR = (255, 255, 0)
HEAT_GAMMA = 0.5  # the map is shown as (a / max) ** 0.5: a peaked map keeps a visible halo, not a dot
HEAT_ALPHA = 0.7  # opacity of the map where it is at its highest
HEAT_FLOOR = 0.2  # below this (of the stretched map) the map is transparent; it ramps up to HEAT_FLOOR + 0.3


def heat_layer(aff: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(BGR colours [H, W, 3] uint8, opacity [H, W] float32 in [0, HEAT_ALPHA]) of a map: turbo over
    the map scaled to its maximum and stretched, transparent where the map is low, so the scene
    stays visible around the region the map names."""
    top = float(aff.max()) if aff.size else 0.0
    s = (np.clip(aff / top, 0.0, 1.0) ** HEAT_GAMMA).astype(np.float32) if top > 0 else np.zeros(aff.shape, np.float32)
    colours = cv2.applyColorMap((s * 255.0 + 0.5).astype(np.uint8), cv2.COLORMAP_TURBO)
    alpha = HEAT_ALPHA * np.clip((s - HEAT_FLOOR) / 0.3, 0.0, 1.0)
    return colours, alpha.astype(np.float32)


def _heat(rgb: np.ndarray, aff: np.ndarray) -> np.ndarray:
    top = float(aff.max()) if aff.size else 0.0
    if top <= 0:
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).astype(np.float32)
    colours, alpha = heat_layer(aff)
    # The scene a little darker under the map, so the map's colours read against a bright table.
    out = bgr * 0.8 * (1 - alpha[..., None]) + colours.astype(np.float32) * alpha[..., None]
    out = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    # The half-maximum outline: where the map's region ends, whatever its colours.
    contours, _ = cv2.findContours((aff >= 0.5 * top).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, (255, 255, 255), 1, cv2.LINE_AA)
    _colour_bar(out)
    return out


def _colour_bar(out: np.ndarray) -> None:
    """A small turbo strip at the bottom right, labelled, so a reader knows red is the map's peak."""
    h, w = out.shape[:2]
    bw, bh = max(40, w // 6), max(6, h // 60)
    x1, y1 = w - 6, h - 6
    x0, y0 = x1 - bw, y1 - bh
    if x0 < 0 or y0 < 0:
        return
    ramp = (np.linspace(HEAT_FLOOR, 1.0, bw) * 255).astype(np.uint8)[None, :].repeat(bh, 0)
    out[y0:y1, x0:x1] = cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO)
    cv2.rectangle(out, (x0 - 1, y0 - 1), (x1, y1), (0, 0, 0), 1)
    scale = min(max(min(h, w) / 900.0, 0.3), 0.8)
    (tw, th), _ = cv2.getTextSize("affordance low-high", cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (x1 - tw - 4, y0 - th - 8), (x1, y0 - 2), (0, 0, 0), -1)
    cv2.putText(out, "affordance low-high", (x1 - tw - 2, y0 - 5), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def _label(out: np.ndarray, lines: list[str], colours: list[tuple[int, int, int]] | None = None) -> None:
    h, w = out.shape[:2]
    scale = min(max(min(h, w) / 800.0, 0.3), 1.0)
    step = int(8 + 22 * scale)
    # White text on a dark band: a thick black outline smears small Hershey glyphs into each other.
    sizes = [cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, 1) for t in lines]
    width = max(tw for (tw, _), _ in sizes)
    bottom = step * len(lines) + sizes[-1][1] + 2
    cv2.rectangle(out, (0, 0), (min(w - 1, width + 8), min(h - 1, bottom)), (0, 0, 0), -1)
    for k, text in enumerate(lines):
        colour = colours[k] if colours else (255, 255, 255)
        cv2.putText(out, text, (4, step * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _pt(p) -> tuple[int, int]:
    # Half up (floor(x + 0.5)), not Python's half-to-even round: JavaScript's Math.round is half up,
    # and the page must land on the same pixels.
    return math.floor(float(p[0]) + 0.5), math.floor(float(p[1]) + 0.5)

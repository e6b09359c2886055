"""--overlay: the affordance heatmap over the RGB, with the grasp's jaw axis or the push arrow;
for a refused action, the heatmap with the map's peak and the reason (`render_refusal`)."""

from __future__ import annotations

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
        p = np.asarray(g["point"], np.float64)
        d = np.asarray(g["jaw_dir"], np.float64)
        half = g["jaw_len_px"] / 2.0
        a, b = p - d * half, p + d * half
        cv2.line(out, _pt(a), _pt(b), (0, 255, 0), thick, cv2.LINE_AA)
        # Jaw plates: short bars across the axis at both ends.
        n = np.array([-d[1], d[0]]) * max(half * 0.35, 4.0)
        for end in (a, b):
            cv2.line(out, _pt(end - n), _pt(end + n), (0, 255, 0), thick, cv2.LINE_AA)
        cv2.circle(out, _pt(p), thick + 2, (0, 0, 255), -1, cv2.LINE_AA)
    else:
        cv2.arrowedLine(out, _pt(g["start"]), _pt(g["end"]), (0, 255, 255), thick + 1, cv2.LINE_AA, tipLength=0.2)
        cv2.circle(out, _pt(g["start"]), thick + 2, (0, 0, 255), -1, cv2.LINE_AA)  # where the fingers come down
        if "contact" in g:  # where they are expected to meet the object
            cv2.circle(out, _pt(g["contact"]), thick + 2, (255, 255, 255), max(1, thick // 2), cv2.LINE_AA)
    _label(out, [f"{result['action']['primitive']} | {result['instruction'][:60]}"])
    return out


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


def _heat(rgb: np.ndarray, aff: np.ndarray) -> np.ndarray:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    top = float(aff.max())
    norm = (aff / top * 255.0).clip(0, 255).astype(np.uint8) if top > 0 else np.zeros(aff.shape, np.uint8)
    heat = cv2.applyColorMap(norm, cv2.COLORMAP_JET)
    # Blend only where there is affordance, so the scene stays visible elsewhere.
    alpha = (norm.astype(np.float32) / 255.0 * 0.6)[..., None]
    return (bgr * (1 - alpha) + heat * alpha).astype(np.uint8)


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
    return int(round(float(p[0]))), int(round(float(p[1])))

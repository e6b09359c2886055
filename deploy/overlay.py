"""--overlay: the affordance heatmap over the RGB, with the grasp's jaw axis or the push arrow."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np


def render(rgb: np.ndarray, aff: np.ndarray, result: dict[str, Any]) -> np.ndarray:
    """BGR uint8 image (for cv2.imwrite) of the same size as `rgb`."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    top = float(aff.max())
    norm = (aff / top * 255.0).clip(0, 255).astype(np.uint8) if top > 0 else np.zeros(aff.shape, np.uint8)
    heat = cv2.applyColorMap(norm, cv2.COLORMAP_JET)
    # Blend only where there is affordance, so the scene stays visible elsewhere.
    alpha = (norm.astype(np.float32) / 255.0 * 0.6)[..., None]
    out = (bgr * (1 - alpha) + heat * alpha).astype(np.uint8)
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
    label = f"{result['action']['primitive']} | {result['instruction'][:60]}"
    scale = min(max(min(h, w) / 800.0, 0.3), 1.0)
    org = (4, int(8 + 22 * scale))
    # White text on a dark band: a thick black outline smears small Hershey glyphs into each other.
    (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (min(w - 1, org[0] + tw + 4), min(h - 1, org[1] + base + 2)), (0, 0, 0), -1)
    cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))

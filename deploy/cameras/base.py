"""What a camera adapter returns: one RGB frame, its depth in metres, and its calibration."""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from iga_jax.deploy.inputs import Camera


@dataclasses.dataclass
class Frame:
    rgb: np.ndarray  # uint8 [H, W, 3], RGB order
    depth_m: np.ndarray | None  # float32 [H, W] metres, 0 = no reading; aligned to rgb pixels
    camera: Camera | None  # intrinsics of the rgb stream + camera-to-base extrinsics
    name: str = ""


class CameraSource(Protocol):
    def read(self) -> Frame: ...

    def close(self) -> None: ...

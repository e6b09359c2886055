"""Intel RealSense D4xx through pyrealsense2 (`pip install 'iga-jax[camera]'`).

Depth is aligned to the colour stream (rs.align(rs.stream.color)), so one pixel grid serves
the model (colour) and the deprojection (depth); the intrinsics are the colour stream's and the
depth scale is read from the device, as reported by the SDK. Extrinsics come from
`iga calibrate handeye` (T_base_camera).
"""

from __future__ import annotations

import numpy as np

from iga_jax.deploy.cameras.base import Frame
from iga_jax.deploy.geometry import Intrinsics
from iga_jax.deploy.inputs import Camera
from iga_jax.errors import CameraError, ConfigError


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise ConfigError("the realsense adapter needs pyrealsense2: pip install 'iga-jax[camera]'") from None
    return rs


class RealSenseCamera:
    def __init__(self, T_base_camera: np.ndarray, width: int = 640, height: int = 480, fps: int = 30, serial: str | None = None, warmup_frames: int = 15):
        rs = _rs()
        self.rs = rs
        self.pipeline = rs.pipeline()
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        try:
            profile = self.pipeline.start(cfg)
        except RuntimeError as e:
            raise CameraError(f"realsense: cannot start {width}x{height}@{fps} ({e})") from None
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.camera = Camera(
            Intrinsics(intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy),
            np.asarray(T_base_camera, np.float64),
            self.depth_scale,
            f"realsense {serial or ''}".strip(),
        )
        self.align = rs.align(rs.stream.color)
        for _ in range(warmup_frames):  # auto-exposure settles over the first frames
            self.pipeline.wait_for_frames()

    def read(self) -> Frame:
        frames = self.align.process(self.pipeline.wait_for_frames())
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            raise CameraError("realsense: a frame without colour or depth")
        rgb = np.asanyarray(color.get_data()).copy()
        d = np.asanyarray(depth.get_data()).astype(np.float32) * self.depth_scale
        return Frame(rgb, d, self.camera, f"realsense-{color.get_frame_number()}")

    def close(self) -> None:
        self.pipeline.stop()

"""Replay frames from disk: DIR/<name>_rgb.png with optional DIR/<name>_depth.png (or .npy),
and DIR/camera.json for all of them. Frames come in name order; `read` raises StopIteration at the end.
"""

from __future__ import annotations

from pathlib import Path

from iga_jax.deploy.cameras.base import Frame
from iga_jax.deploy.inputs import check_camera_matches, load_camera, load_depth, load_rgb
from iga_jax.errors import ImageError


class FilesCamera:
    def __init__(self, directory: str | Path, loop: bool = False):
        self.dir = Path(directory)
        if not self.dir.is_dir():
            raise ImageError(f"files camera {self.dir}: no such directory")
        self.names = sorted(p.name[: -len("_rgb.png")] for p in self.dir.glob("*_rgb.png"))
        if not self.names:
            raise ImageError(f"files camera {self.dir}: no *_rgb.png frames")
        cam_path = self.dir / "camera.json"
        self.camera = load_camera(cam_path) if cam_path.exists() else None
        self.loop = loop
        self._i = 0

    def __len__(self) -> int:
        return len(self.names)

    def _depth_path(self, name: str) -> Path | None:
        for suffix in ("_depth.png", "_depth.npy"):
            p = self.dir / f"{name}{suffix}"
            if p.exists():
                return p
        return None

    def read(self) -> Frame:
        if self._i >= len(self.names):
            if not self.loop:
                raise StopIteration
            self._i = 0
        name = self.names[self._i]
        self._i += 1
        rgb = load_rgb(self.dir / f"{name}_rgb.png")
        dp = self._depth_path(name)
        depth = None
        if dp is not None and self.camera is not None:
            depth = load_depth(dp, self.camera.depth_scale)
            check_camera_matches(self.camera, rgb, depth)
        return Frame(rgb, depth, self.camera, name)

    def __iter__(self):
        while True:
            try:
                yield self.read()
            except StopIteration:
                return

    def close(self) -> None:
        pass

"""Camera adapters behind one interface: `read() -> Frame` and `close()`.

    files      replays rgb (+ depth) images and a camera.json from a directory
    realsense  Intel RealSense through pyrealsense2 (`pip install 'iga-jax[camera]'`)

`open_source("files:DIR" | "realsense[:SERIAL]", camera)` opens one from a flag's value.
"""

from iga_jax.deploy.cameras.base import CameraSource, Frame

__all__ = ["CameraSource", "Frame", "open_source"]


def open_source(spec: str, camera=None) -> CameraSource:
    """`files:DIR` (looping over its frames) or `realsense[:SERIAL]` (needs `camera`, a CAM.json's
    Camera, for T_base_camera and the stream size)."""
    from iga_jax.errors import ConfigError

    kind, _, arg = spec.partition(":")
    if kind == "files" and arg:
        from iga_jax.deploy.cameras.files import FilesCamera

        return FilesCamera(arg, loop=True)
    if kind == "realsense":
        if camera is None:
            raise ConfigError("--source realsense needs --camera CAM.json (its T_base_camera, width and height)")
        from iga_jax.deploy.cameras.realsense import RealSenseCamera

        K = camera.intrinsics
        return RealSenseCamera(camera.T_base_camera, width=K.width, height=K.height, serial=arg or None)
    raise ConfigError(f"--source: expected files:DIR or realsense[:SERIAL], found {spec!r}")

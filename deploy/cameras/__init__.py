"""Camera adapters behind one interface: `read() -> Frame` and `close()`.

    files      replays rgb (+ depth) images and a camera.json from a directory
    realsense  Intel RealSense through pyrealsense2 (`pip install 'iga-jax[camera]'`)
"""

from iga_jax.deploy.cameras.base import CameraSource, Frame

__all__ = ["CameraSource", "Frame"]

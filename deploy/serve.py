"""`iga serve`: the controller over HTTP/JSON, so a robot process calls a warm model.

    iga serve --bundle B [--camera CAM.json] [--safety S.json] [--host 127.0.0.1] [--port 8765]

    POST /v1/act   {"rgb_png": <base64 PNG/JPEG>, "depth_png": <base64 16-bit PNG, optional>,
                    "instruction": "...", "scene": {"objects": [...]} (boxes/polygons), "planner": "rules"}
      200 -> the action.json object;  422 -> {"error", "exit_code"} for bad input (same codes as
      `iga control`);  409 -> a safety refusal (exit_code 3) with its reason
    GET  /v1/health -> {"ok": true, "bundle": ..., "step": ...}

The bundle is hashed and its sessions created once at start, which is most of a cold
`iga control` (docs/BENCHMARKS.md). stdlib http.server only; bind to localhost unless the robot
network is trusted.
"""

from __future__ import annotations

import base64
import json
import logging
import tempfile
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax.errors import IgaError, ImageError, SafetyRefusal

log = logging.getLogger("iga.serve")
MAX_BODY = 64 << 20  # 64 MiB: a 4K RGB-D pair as PNG is far below


def _decode(b64: str, flags: int, what: str, error: type) -> np.ndarray:
    try:
        buf = np.frombuffer(base64.b64decode(b64, validate=True), np.uint8)
    except (ValueError, TypeError):
        raise error(f"{what}: not valid base64") from None
    img = cv2.imdecode(buf, flags)
    if img is None:
        raise error(f"{what}: not an image OpenCV can decode")
    return img


class Controller:
    """Perception loaded once; `act(request)` runs one control step. One step at a time (ORT uses all cores)."""

    def __init__(self, bundle: str, camera: str | None = None, safety: str | None = None, threads: int | None = None,
                 settings=None):
        from deploy import inputs
        from deploy.runtime import Perception
        from deploy.safety import load_safety

        self.perception = Perception(bundle, threads=threads, settings=settings)  # settings: deploy.runtime.SessionSettings
        self.camera = inputs.load_camera(camera) if camera else None
        self.safety = load_safety(safety)
        self.bundle = bundle
        self._lock = threading.Lock()

    def act(self, req: dict[str, Any]) -> dict[str, Any]:
        from deploy import inputs
        from deploy.controller import control
        from deploy.planner import make_planner
        from iga_jax.errors import DepthError

        if not isinstance(req, dict) or "rgb_png" not in req:
            raise ImageError("request: expected a JSON object with rgb_png (base64) and instruction")
        bgr = _decode(req["rgb_png"], cv2.IMREAD_UNCHANGED, "rgb_png", ImageError)
        rgb = inputs.check_rgb(bgr, "rgb_png")
        rgb = cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB)
        depth = None
        if req.get("depth_png") is not None:
            if self.camera is None:
                raise DepthError("depth_png given, but the server was started without --camera")
            raw = _decode(req["depth_png"], cv2.IMREAD_UNCHANGED, "depth_png", DepthError)
            depth = inputs.depth_to_metres(raw, self.camera.depth_scale, "depth_png")
            inputs.check_camera_matches(self.camera, rgb, depth)
        scene = []
        if req.get("scene"):
            with tempfile.TemporaryDirectory() as d:
                p = Path(d) / "scene.json"
                p.write_text(json.dumps(req["scene"]))
                scene = inputs.load_scene(p, (rgb.shape[1], rgb.shape[0]))
        planner = make_planner(str(req.get("planner", "rules")))
        with self._lock:
            result = control(self.perception, rgb, str(req.get("instruction", "")), depth=depth,
                             camera=self.camera if depth is not None else None, scene=scene, planner=planner, safety=self.safety)
        result.pop("_affordance", None)
        result["refused"] = False
        result["bundle"] = {"path": self.bundle, "step": self.perception.card.get("step")}
        return result


def make_server(controller: Controller, host: str, port: int) -> ThreadingHTTPServer:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, fmt, *args):
            log.info("%s %s", self.address_string(), fmt % args)

        def _send(self, code: int, obj: dict) -> None:
            data = json.dumps(obj).encode()
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_GET(self):
            if self.path.rstrip("/") == "/v1/health":
                return self._send(200, {"ok": True, "bundle": controller.bundle, "step": controller.perception.card.get("step")})
            self._send(404, {"error": f"no route {self.path}"})

        def do_POST(self):
            if self.path.rstrip("/") != "/v1/act":
                return self._send(404, {"error": f"no route {self.path}"})
            n = int(self.headers.get("Content-Length") or 0)
            if not 0 < n <= MAX_BODY:
                return self._send(413, {"error": f"body of {n} bytes (1..{MAX_BODY} accepted)", "exit_code": 2})
            try:
                req = json.loads(self.rfile.read(n))
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                return self._send(400, {"error": f"request is not JSON ({e})", "exit_code": 2})
            try:
                return self._send(200, controller.act(req))
            except SafetyRefusal as e:
                return self._send(409, {"refused": True, "error": str(e), "exit_code": e.exit_code})
            except IgaError as e:
                return self._send(422, {"error": str(e), "exit_code": e.exit_code})

    return ThreadingHTTPServer((host, port), Handler)

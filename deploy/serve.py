"""`iga serve`: the controller over HTTP/JSON, so a robot process calls a warm model.

    iga serve --bundle B [--camera CAM.json] [--safety S.json] [--host 127.0.0.1] [--port 8765]
              [--source files:DIR | realsense[:SERIAL]] [--token-file F] [--max-in-flight 4] [--max-connections 64] [--read-timeout 10]

    POST /v1/act   {"rgb_png": <base64 PNG/JPEG>, "depth_png": <base64 16-bit PNG, optional>,
                    "instruction": "...", "scene": {"objects": [...]} (boxes/polygons), "planner": "rules",
                    "camera": {CAM.json object, optional: instead of --camera for this frame},
                    "include": ["affordance", "parsed"] (optional extras, for the page)}
      200 -> the action.json object;  422 -> {"error", "exit_code"} for bad input (same codes as
      `iga control`);  409 -> a safety refusal (exit_code 3) with its reason;  503 + Retry-After
      -> busy (more than --max-in-flight requests already in flight). With "include", the reply
      (a refusal's too, where the step got that far) adds "affordance": {"png": base64 RGBA PNG
      of the map as --overlay colours it, "max", "peak_px", "opacity", "width", "height"} and
      "parsed": the instruction as the intent grammar reads it (iga_jax.instructions.parse_instruction).
    GET  /v1/health  -> {"ok": true, "bundle": ..., "step": ..., "source": bool, "camera": bool}
    GET  /v1/metrics -> requests and refusals by kind, latency percentiles of /v1/act, in flight
    GET  /v1/frame   -> the --source camera's next frame {"name", "rgb_png", "depth_png", "camera"}
                        (404 without --source), ready to send back to /v1/act
    GET  /           -> the page (deploy/web/): the frame or an uploaded RGB(-D) pair, an instruction,
                        the map, the action, the safety verdict. It only calls the routes above and
                        never moves a robot. Its three static files are served without the token
                        (a browser cannot send a bearer header when it opens a URL; they hold no
                        data); the page asks for the token and sends it on every /v1 call.

Every response carries `X-Request-Id` (the client's, if it sent a plain one, else a fresh id),
also in its JSON body as "request_id", and every log line names it (`rid=`).

Under load and abuse (tests/reliability/test_serve.py):
- a connection must deliver its whole request within --read-timeout seconds (a total deadline,
  not per read, so a client trickling one byte at a time is dropped too), and its thread is freed;
- at most --max-connections connections hold a thread; past that a connection is answered 503 at
  once by the accepting thread, so stalled clients cannot pile up threads;
- at most --max-in-flight /v1/act requests run or wait for the model; past that, 503 with
  Retry-After (the model runs one step at a time: onnxruntime already uses every core);
- with --token-file, every /v1 route needs `Authorization: Bearer <token>`, compared in constant time
  (hmac.compare_digest). A non-loopback --host without a token file refuses to start.

Why stdlib http.server and not an ASGI server: a request is one model step (tens of ms to
seconds) under a lock, so the server's own overhead is noise (docs/RELIABILITY.md, serve rows),
and the robot PC needs no extra dependency. The bounds above are what a production server would
have added.
"""

from __future__ import annotations

import base64
import hmac
import ipaddress
import json
import logging
import math
import re
import secrets
import socket
import threading
import time
from collections import Counter, deque
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax.errors import ConfigError, IgaError, ImageError, SafetyRefusal

log = logging.getLogger("iga.serve")
MAX_BODY = 64 << 20  # 64 MiB: a 4K RGB-D pair as PNG is far below
MIN_TOKEN_CHARS = 16  # a shorter bearer token is guessable
_RID = re.compile(r"[A-Za-z0-9._-]{1,64}")
_DRAIN = 8 << 20  # an unauthorised body up to this size is read (and dropped) so the 401 is seen
_LATENCY_WINDOW = 2048  # /v1/act latencies kept for the percentiles (bounded memory)
_local = threading.local()
INCLUDES = ("affordance", "parsed")  # what a /v1/act request may ask to have added to its reply
WEB = Path(__file__).resolve().parent / "web"
# route -> (file under WEB, content type): the page, served as is (no build step, no CDN).
PAGE_FILES = {"/": ("index.html", "text/html; charset=utf-8"), "/app.js": ("app.js", "text/javascript; charset=utf-8"),
              "/style.css": ("style.css", "text/css; charset=utf-8")}
# The page loads nothing but its own files and talks only to this server.
PAGE_HEADERS = {"Content-Security-Policy": "default-src 'self'; img-src 'self' data: blob:; frame-ancestors 'none'",
                "X-Content-Type-Options": "nosniff", "Cache-Control": "no-cache"}


class RequestIdFilter(logging.Filter):
    """Puts the current request's id on every log record (`%(rid)s`; "-" outside a request)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.rid = getattr(_local, "rid", "-")
        return True


def _decode(b64: str, flags: int, what: str, error: type) -> np.ndarray:
    try:
        buf = np.frombuffer(base64.b64decode(b64, validate=True), np.uint8)
    except (ValueError, TypeError):
        raise error(f"{what}: not valid base64") from None
    img = cv2.imdecode(buf, flags)
    if img is None:
        raise error(f"{what}: not an image OpenCV can decode")
    return img


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and "localhost"; a name or an "all interfaces" address is not."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def read_token(path: str | Path) -> str:
    p = Path(path)
    try:
        token = p.read_text().strip()
    except FileNotFoundError:
        raise ConfigError(f"--token-file {p}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"--token-file {p}: cannot read it ({e})") from None
    if len(token) < MIN_TOKEN_CHARS or any(c.isspace() for c in token):
        raise ConfigError(f"--token-file {p}: expected one token of at least {MIN_TOKEN_CHARS} characters and no spaces, "
                          f"found {len(token)} characters (make one with: python -c 'import secrets; print(secrets.token_urlsafe(32))')")
    return token


def _b64_png(img: np.ndarray) -> str:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ImageError(f"cannot encode a {img.shape} {img.dtype} image as PNG")
    return base64.b64encode(buf.tobytes()).decode()


def affordance_json(aff: np.ndarray) -> dict[str, Any]:
    """The map as the page draws it: overlay.heat_layer's colours and opacity as one RGBA PNG (alpha
    255 = the overlay's HEAT_ALPHA, the page's default opacity), so the page and --overlay colour a
    map alike without a second copy of the colour rules; plus the map's max and its peak pixel."""
    from iga_jax.deploy.overlay import HEAT_ALPHA, heat_layer

    colours, alpha = heat_layer(aff)
    bgra = np.dstack([colours, np.clip(alpha / HEAT_ALPHA * 255.0 + 0.5, 0, 255).astype(np.uint8)])
    v, u = np.unravel_index(int(np.argmax(aff)), aff.shape)
    return {"png": _b64_png(bgra), "max": float(aff.max()), "peak_px": [int(u), int(v)], "opacity": HEAT_ALPHA,
            "width": int(aff.shape[1]), "height": int(aff.shape[0])}


def _includes(value: Any) -> tuple[str, ...]:
    if value is None:
        return ()
    if not isinstance(value, list) or not all(isinstance(v, str) and v in INCLUDES for v in value):
        raise ConfigError(f"request: include: expected a list of {', '.join(INCLUDES)}, found {value!r}")
    return tuple(value)


def load_page() -> dict[str, tuple[bytes, str]]:
    """The page's files (route -> (bytes, content type)), read once at start."""
    try:
        return {route: ((WEB / name).read_bytes(), ctype) for route, (name, ctype) in PAGE_FILES.items()}
    except OSError as e:
        raise ConfigError(f"the page's files are missing from this install ({e}); reinstall iga-jax") from None


def check_token(header: str | None, token: str) -> bool:
    """Whether an Authorization header carries `token`, in time independent of where they differ."""
    scheme, _, given = (header or "").partition(" ")
    # compare_digest on bytes of both: a plain == would return at the first differing byte.
    ok_token = hmac.compare_digest(given.strip().encode(), token.encode())
    return ok_token & (scheme.lower() == "bearer")


class Controller:
    """Perception loaded once; `act(request)` runs one control step. One step at a time (ORT uses all cores)."""

    def __init__(self, bundle: str, camera: str | None = None, safety: str | None = None, threads: int | None = None,
                 settings=None, grasp_rule: str | None = None, source: str | None = None):
        from iga_jax.deploy import inputs
        from iga_jax.deploy.controller import DEFAULT_GRASP_RULE
        from iga_jax.deploy.runtime import Perception
        from iga_jax.deploy.safety import load_safety

        self.perception = Perception(bundle, threads=threads, settings=settings)  # settings: iga_jax.deploy.runtime.SessionSettings
        self.camera = inputs.load_camera(camera) if camera else None
        self.safety = load_safety(safety)
        self.bundle = bundle
        self.grasp_rule = grasp_rule or DEFAULT_GRASP_RULE
        self._lock = threading.Lock()
        self._frame_lock = threading.Lock()
        if source:
            from iga_jax.deploy.cameras import open_source

            self.source = open_source(source, self.camera)
        else:
            self.source = None

    def frame(self) -> dict[str, Any]:
        """The camera source's next frame as /v1/act takes it: base64 PNGs and the CAM.json object."""
        from iga_jax.deploy.inputs import camera_json

        if self.source is None:
            raise ConfigError("no camera source: start iga serve with --source files:DIR or --source realsense")
        with self._frame_lock:
            f = self.source.read()
        cam = f.camera or self.camera
        out = {"name": f.name, "rgb_png": _b64_png(cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR)), "depth_png": None,
               "camera": camera_json(cam) if cam is not None else None}
        if f.depth_m is not None and cam is not None:
            scale = cam.depth_scale or 0.001  # a camera without one: millimetres, said in the JSON sent back
            out["camera"]["depth_scale"] = scale
            raw = np.round(np.nan_to_num(f.depth_m, nan=0.0, posinf=0.0, neginf=0.0) / scale)
            out["depth_png"] = _b64_png(np.clip(raw, 0, 65535).astype(np.uint16))
        return out

    def act(self, req: dict[str, Any]) -> dict[str, Any]:
        """The action.json object; an IgaError raised carries `extras` (what `include` asked for that exists)."""
        if not isinstance(req, dict) or "rgb_png" not in req:
            raise ImageError("request: expected a JSON object with rgb_png (base64) and instruction")
        include = _includes(req.get("include"))
        extras: dict[str, Any] = {}
        if "parsed" in include:
            from iga_jax.instructions import parse_instruction

            extras["parsed"] = parse_instruction(str(req.get("instruction", "")))
        try:
            step = self._step(req)
        except IgaError as e:
            aff = getattr(e, "affordance", None)
            if "affordance" in include and aff is not None:
                extras["affordance"] = affordance_json(aff)
            e.extras = extras
            raise
        if "affordance" in include:
            extras["affordance"] = affordance_json(step.affordance)
        return {**step.record, "refused": False, "bundle": {"path": self.bundle, "step": self.perception.card.get("step")}, **extras}

    def _step(self, req: dict[str, Any]):
        from iga_jax.deploy import inputs
        from iga_jax.deploy.controller import control
        from iga_jax.deploy.planner import make_planner
        from iga_jax.errors import DepthError

        camera = self.camera
        if req.get("camera") is not None:
            camera = inputs.parse_camera(req["camera"], "request: camera", None, "request")
        bgr = _decode(req["rgb_png"], cv2.IMREAD_UNCHANGED, "rgb_png", ImageError)
        rgb = inputs.check_rgb(bgr, "rgb_png")
        rgb = cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB)
        depth = None
        if req.get("depth_png") is not None:
            if camera is None:
                raise DepthError("depth_png given, but no camera: start the server with --camera or send the request's camera")
            raw = _decode(req["depth_png"], cv2.IMREAD_UNCHANGED, "depth_png", DepthError)
            depth = inputs.depth_to_metres(raw, camera.depth_scale, "depth_png")
            inputs.check_camera_matches(camera, rgb, depth)
        scene = inputs.parse_scene(req["scene"], (rgb.shape[1], rgb.shape[0]), "request: scene") if req.get("scene") else []
        planner = make_planner(str(req.get("planner", "rules")))
        with self._lock:
            return control(self.perception, rgb, str(req.get("instruction", "")), depth=depth,
                           camera=camera if depth is not None else None, scene=scene, planner=planner, safety=self.safety,
                           grasp_rule=self.grasp_rule)


class Metrics:
    """Counters and a bounded window of /v1/act latencies; thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.started = time.monotonic()
        self.status: Counter = Counter()
        self.refusals: Counter = Counter()
        self.latency_ms: deque[float] = deque(maxlen=_LATENCY_WINDOW)
        self.requests = 0
        self.act_requests = 0

    def record(self, status: int, route: str, ms: float, refusal: str | None) -> None:
        with self._lock:
            self.requests += 1
            self.status[str(status)] += 1
            if refusal:
                self.refusals[refusal] += 1
            if route == "/v1/act" and status in (200, 409, 422):  # a model step ran (or the input was refused)
                self.act_requests += 1
                self.latency_ms.append(ms)

    def refuse(self, kind: str) -> None:
        with self._lock:
            self.refusals[kind] += 1

    def median_s(self) -> float:
        with self._lock:
            lat = sorted(self.latency_ms)
        return lat[len(lat) // 2] / 1e3 if lat else 1.0

    def snapshot(self, in_flight: int, server: BoundedHTTPServer) -> dict[str, Any]:
        with self._lock:
            lat = np.asarray(self.latency_ms, np.float64)
            pct = {f"p{q}": round(float(np.percentile(lat, q)), 2) for q in (50, 90, 99)} if lat.size else {}
            return {
                "requests": self.requests,
                "act_requests": self.act_requests,
                "by_status": dict(self.status),
                "refusals": dict(self.refusals),
                "latency_ms": {**pct, "max": round(float(lat.max()), 2) if lat.size else None, "window": int(lat.size)},
                "in_flight": in_flight,
                "max_in_flight": server.max_in_flight,
                "connections": server.open_connections(),
                "max_connections": server.max_connections,
                "uptime_s": round(time.monotonic() - self.started, 1),
            }


class BoundedHTTPServer(HTTPServer):
    """http.server with a thread per connection, at most `max_connections` of them, and a total
    deadline of `read_timeout` seconds for each request to arrive (a reaper thread enforces it)."""

    daemon_threads = True
    # socketserver's default listen backlog is 5: a burst of connections past it is reset by the
    # kernel before the server sees it. 128 lets the accept loop answer each one (200 or 503).
    request_queue_size = 128

    def __init__(self, addr, handler, *, max_connections: int, max_in_flight: int, read_timeout: float):
        self.max_connections, self.max_in_flight, self.read_timeout = max_connections, max_in_flight, read_timeout
        self._slots = threading.BoundedSemaphore(max_connections)
        self.in_flight = threading.BoundedSemaphore(max_in_flight)
        self._in_flight_n = 0
        self._count_lock = threading.Lock()
        self._reading: dict[socket.socket, float] = {}  # connection -> deadline for its request to arrive
        self._open = 0
        self.metrics = Metrics()
        self._stop = threading.Event()
        super().__init__(addr, handler)
        self._reaper = threading.Thread(target=self._reap, name="iga-serve-reaper", daemon=True)
        self._reaper.start()

    # --- connections -------------------------------------------------------------------------
    def process_request(self, request, client_address):
        if not self._slots.acquire(blocking=False):
            self.metrics.refuse("connections_full")
            self.metrics.record(503, "-", 0.0, None)
            _reject_busy(request, retry_after=max(1, math.ceil(self.read_timeout / 2)))
            self.shutdown_request(request)
            return
        with self._count_lock:
            self._open += 1
            self._reading[request] = time.monotonic() + self.read_timeout
        threading.Thread(target=self._work, args=(request, client_address), daemon=True).start()

    def _work(self, request, client_address):
        try:
            self.finish_request(request, client_address)
        except Exception:  # noqa: BLE001 - one line, never a traceback on the server's stderr
            log.warning("connection from %s: %s", client_address[0], _one_line_exc())
        finally:
            self.request_read(request)
            self.shutdown_request(request)
            with self._count_lock:
                self._open -= 1
            self._slots.release()

    def request_read(self, request) -> None:
        """The request has fully arrived: the read deadline no longer applies."""
        with self._count_lock:
            self._reading.pop(request, None)

    def open_connections(self) -> int:
        with self._count_lock:
            return self._open

    def _reap(self) -> None:
        while not self._stop.wait(min(0.25, self.read_timeout / 4)):
            now = time.monotonic()
            with self._count_lock:
                late = [s for s, t in self._reading.items() if t < now]
                for s in late:
                    self._reading.pop(s, None)
            for s in late:
                self.metrics.refuse("read_timeout")
                try:
                    s.shutdown(socket.SHUT_RDWR)  # the handler's blocked read returns; its thread ends
                except OSError:
                    pass

    # --- in flight ---------------------------------------------------------------------------
    def enter(self) -> bool:
        if not self.in_flight.acquire(blocking=False):
            return False
        with self._count_lock:
            self._in_flight_n += 1
        return True

    def leave(self) -> None:
        with self._count_lock:
            self._in_flight_n -= 1
        self.in_flight.release()

    def in_flight_now(self) -> int:
        with self._count_lock:
            return self._in_flight_n

    def server_close(self) -> None:
        self._stop.set()
        super().server_close()


def _one_line_exc() -> str:
    import sys

    e = sys.exc_info()[1]
    return f"{type(e).__name__}: {e}".splitlines()[0] if e else "unknown error"


def _reject_busy(sock: socket.socket, retry_after: int) -> None:
    """A canned 503 written by the accepting thread: no thread, no parsing, a short send timeout."""
    rid = secrets.token_hex(8)
    body = json.dumps({"error": "server busy: too many open connections", "exit_code": 2, "request_id": rid}).encode()
    head = (f"HTTP/1.0 503 Service Unavailable\r\nContent-Type: application/json\r\nRetry-After: {retry_after}\r\n"
            f"X-Request-Id: {rid}\r\nContent-Length: {len(body)}\r\nConnection: close\r\n\r\n").encode()
    try:
        sock.settimeout(0.2)
        sock.sendall(head + body)
    except OSError:
        pass
    _local.rid = rid
    log.info("503 connections full")
    _local.rid = "-"


def make_server(controller: Controller, host: str, port: int, *, token: str | None = None, max_in_flight: int = 4,
                max_connections: int = 64, read_timeout: float = 10.0) -> BoundedHTTPServer:
    """The server, bound (not yet serving). Refuses a non-loopback host without a token."""
    if token is None and not is_loopback(host):
        raise ConfigError(f"--host {host} is not a loopback address: POST /v1/act moves a robot, so anyone on that "
                          "network could; pass --token-file F (a bearer token) or bind 127.0.0.1")
    if max_in_flight < 1 or max_connections < 1 or not read_timeout > 0:
        raise ConfigError(f"--max-in-flight {max_in_flight}, --max-connections {max_connections}, --read-timeout {read_timeout}: "
                          "each must be positive")

    page = load_page()

    class Handler(BaseHTTPRequestHandler):
        server: BoundedHTTPServer
        # Per socket operation, a backstop: the server's reaper drops a request at its total deadline
        # (read_timeout after accept) first, and counts it; this also bounds a stalled reply write.
        timeout = read_timeout + 1.0
        rid = "-"
        path = ""
        command = None
        _t0 = 0.0
        _refusal: str | None = None

        def setup(self):
            super().setup()
            self.rid = _local.rid = secrets.token_hex(8)
            self._t0 = time.perf_counter()

        def parse_request(self):
            ok = super().parse_request()
            if ok and self.request_version == "HTTP/0.9":
                self.send_error(400, "HTTP/0.9 requests are not served")
                return False
            given = self.headers.get("X-Request-Id", "") if ok else ""
            if _RID.fullmatch(given):
                self.rid = _local.rid = given
            return ok

        def handle(self):
            try:
                super().handle()
            except (TimeoutError, ConnectionError, OSError) as e:
                log.info("dropped %s: %s", self.address_string(), f"{type(e).__name__}: {e}".splitlines()[0])
            finally:
                _local.rid = "-"

        def log_message(self, fmt, *args):
            log.info("%s %s", self.address_string(), fmt % args)

        def log_request(self, code="-", size="-"):
            pass  # one line per request, with its latency, from _send

        def end_headers(self):
            self.send_header("X-Request-Id", self.rid)
            super().end_headers()

        def send_error(self, code, message=None, explain=None):
            # http.server's own errors (a malformed request line, a request that timed out) as JSON too.
            self.close_connection = True
            if self.request_version == "HTTP/0.9":  # unparsed request line: reply with headers all the same
                self.request_version = "HTTP/1.0"
            self._send(code, {"error": f"{code} {message or ''}".strip(), "exit_code": 2})

        def _send(self, code: int, obj: dict, headers: dict[str, str] | None = None) -> None:
            obj = {**obj, "request_id": self.rid}
            self._send_bytes(code, json.dumps(obj).encode(), "application/json", headers)

        def _send_bytes(self, code: int, data: bytes, ctype: str, headers: dict[str, str] | None = None) -> None:
            self.send_response_only(code)
            self.send_header("Server", "iga-serve")
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(data)))
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            # Counted and logged before the body goes out: once a client holds its reply, the log has it.
            ms = (time.perf_counter() - self._t0) * 1e3
            route = (self.path or "-").split("?")[0].rstrip("/")
            self.server.metrics.record(code, route, ms, self._refusal)
            log.info("%s %s %s -> %d %.1f ms", self.address_string(), self.command or "-", route, code, ms)
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(data)

        def _authorised(self) -> bool:
            if token is None or check_token(self.headers.get("Authorization"), token):
                return True
            self._refusal = "unauthorised"
            self._send(401, {"error": "missing or wrong bearer token (Authorization: Bearer <token>)", "exit_code": 2},
                       {"WWW-Authenticate": 'Bearer realm="iga"'})
            return False

        def do_GET(self):
            self.server.request_read(self.request)
            path = self.path.split("?")[0]
            if path in page:  # before the token check: see the module docstring
                return self._send_bytes(200, *page[path], PAGE_HEADERS)
            if not self._authorised():
                return
            route = path.rstrip("/")
            if route == "/v1/health":
                return self._send(200, {"ok": True, "bundle": controller.bundle, "step": controller.perception.card.get("step"),
                                        "source": controller.source is not None, "camera": controller.camera is not None})
            if route == "/v1/metrics":
                return self._send(200, self.server.metrics.snapshot(self.server.in_flight_now(), self.server))
            if route == "/v1/frame":
                try:
                    return self._send(200, controller.frame())
                except ConfigError as e:
                    return self._send(404, {"error": str(e), "exit_code": e.exit_code})
                except IgaError as e:
                    self._refusal = "camera"
                    return self._send(503, {"error": str(e), "exit_code": e.exit_code})
            self._send(404, {"error": f"no route {self.path}"})

        def do_POST(self):
            route = self.path.split("?")[0].rstrip("/")
            try:
                n = int(self.headers.get("Content-Length") or 0)
            except ValueError:
                n = -1
            if not 0 < n <= MAX_BODY:
                self.server.request_read(self.request)
                self._refusal = "bad_request"
                return self._send(413, {"error": f"body of {self.headers.get('Content-Length')!r} bytes (1..{MAX_BODY} accepted)", "exit_code": 2})
            if token is not None and not check_token(self.headers.get("Authorization"), token):
                # Refuse before reading a stranger's body; read a small one so the 401 arrives cleanly.
                if n <= _DRAIN:
                    self.rfile.read(n)
                self.server.request_read(self.request)
                self.close_connection = True
                return self._authorised()
            body = self.rfile.read(n)  # under the read deadline: a client that stalls here is dropped
            self.server.request_read(self.request)
            if len(body) < n:
                raise ConnectionError(f"client sent {len(body)} of {n} bytes and stopped")
            if route != "/v1/act":
                return self._send(404, {"error": f"no route {self.path}"})
            if not self.server.enter():
                self._refusal = "busy"
                retry = max(1, math.ceil(self.server.metrics.median_s() * self.server.max_in_flight))
                return self._send(503, {"error": f"server busy: {self.server.max_in_flight} requests in flight; retry after {retry} s",
                                        "exit_code": 2}, {"Retry-After": str(retry)})
            try:  # leave before replying: a client's next request must not find its own last one in flight
                code, obj = self._act(body)
            finally:
                self.server.leave()
            self._send(code, obj)

        def _act(self, body: bytes) -> tuple[int, dict]:
            try:
                req = json.loads(body)
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                self._refusal = "bad_request"
                return 400, {"error": f"request is not JSON ({e})", "exit_code": 2}
            try:
                return 200, controller.act(req)
            except SafetyRefusal as e:
                self._refusal = "safety"
                return 409, {"refused": True, "error": str(e), "exit_code": e.exit_code, **getattr(e, "extras", {})}
            except IgaError as e:
                self._refusal = "bad_input"
                return 422, {"error": str(e), "exit_code": e.exit_code, **getattr(e, "extras", {})}

    return BoundedHTTPServer((host, port), Handler, max_connections=max_connections, max_in_flight=max_in_flight,
                             read_timeout=read_timeout)

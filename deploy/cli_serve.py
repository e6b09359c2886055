"""iga serve --bundle B [--camera CAM.json] [--safety S.json] [--source SPEC] [--host H] [--port P] [--token-file F]"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from iga_jax.deploy import flags


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Serve the controller over HTTP/JSON: POST /v1/act with base64 rgb_png (+ depth_png), instruction "
        "and scene; the reply is the action.json object (422 bad input, 409 safety refusal, 503 busy with "
        "Retry-After, 401 without the token). GET /v1/health, GET /v1/metrics, GET /v1/frame (the --source camera's "
        "next frame). GET / is a page (open it in a browser) that shows the map and the action for a camera frame or "
        "an uploaded image; it never moves a robot. Every response and log line carries a request id (X-Request-Id). "
        "The bundle is checked and loaded once."
    )
    flags.add_controller(p, grasp_note="; as in 'iga control --grasp-rule'")
    p.add_argument("--source", default=None, metavar="SPEC",
                   help="a camera for GET /v1/frame and the page's 'camera frame' button: files:DIR (replays DIR/*_rgb.png, "
                   "*_depth.png and DIR/camera.json, looping) or realsense[:SERIAL] (needs --camera for T_base_camera and size)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default localhost only; any other needs --token-file)")
    p.add_argument("--port", type=int, default=8765, help="port (0: any free port; the chosen one is printed)")
    p.add_argument("--token-file", default=None,
                   help="file holding a bearer token (>= 16 characters): every request must send 'Authorization: Bearer <token>' "
                   "(compared in constant time). Required when --host is not a loopback address")
    p.add_argument("--max-in-flight", type=int, default=4,
                   help="most /v1/act requests running or waiting for the model at once; past it, 503 with Retry-After (default 4)")
    p.add_argument("--max-connections", type=int, default=64,
                   help="most open connections (one thread each); past it, an immediate 503 (default 64)")
    p.add_argument("--read-timeout", type=float, default=10.0,
                   help="seconds a client has to send its whole request; a stalled or slow one is dropped (default 10)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning"], help="stderr log level (default info: one line per request)")


def run(args: argparse.Namespace) -> int:
    from iga_jax.deploy.serve import Controller, RequestIdFilter, is_loopback, make_server, read_token
    from iga_jax.errors import ConfigError

    # Refuse an unsafe binding before spending seconds on the bundle.
    token = read_token(args.token_file) if args.token_file else None
    if token is None and not is_loopback(args.host):
        raise ConfigError(f"--host {args.host} is not a loopback address: POST /v1/act moves a robot, so anyone on that "
                          "network could; pass --token-file F (a bearer token) or bind 127.0.0.1")
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(RequestIdFilter())
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s rid=%(rid)s %(name)s: %(message)s"))
    logger = logging.getLogger()  # the root: every log line of the process carries the request id
    logger.addHandler(handler)
    logger.setLevel(args.log_level.upper())
    controller = Controller(args.bundle, args.camera, args.safety, settings=flags.session_settings(args), grasp_rule=args.grasp_rule,
                            source=args.source)
    server = make_server(controller, args.host, args.port, token=token, max_in_flight=args.max_in_flight,
                         max_connections=args.max_connections, read_timeout=args.read_timeout)
    host, port = server.server_address[:2]
    # The first stdout line says where it listens: scripts (and the tests) read the port from it.
    print(json.dumps({"listening": f"http://{host}:{port}", "bundle": args.bundle, "auth": token is not None,
                      "page": f"http://{host}:{port}/"}), flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        print("iga serve: stopped", file=sys.stderr)
    finally:
        server.server_close()
    return 0

"""iga serve --bundle B [--camera CAM.json] [--safety S.json] [--host H] [--port P]"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Serve the controller over HTTP/JSON: POST /v1/act with base64 rgb_png (+ depth_png), instruction "
        "and scene; the reply is the action.json object (422 bad input, 409 safety refusal). The bundle is "
        "checked and loaded once."
    )
    p.add_argument("--bundle", required=True, help="bundle directory from 'iga export'")
    p.add_argument("--camera", default=None, help="CAM.json of the fixed camera (needed for 3-D actions)")
    p.add_argument("--safety", default=None, help="safety JSON (workspace, max depth, offsets)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default localhost only)")
    p.add_argument("--port", type=int, default=8765, help="port (0: any free port; the chosen one is printed)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: all cores)")
    from deploy.cli import add_session_arguments

    add_session_arguments(p)


def run(args: argparse.Namespace) -> int:
    from deploy.cli import session_settings
    from deploy.serve import Controller, make_server

    controller = Controller(args.bundle, args.camera, args.safety, settings=session_settings(args))
    server = make_server(controller, args.host, args.port)
    host, port = server.server_address[:2]
    # The first stdout line says where it listens: scripts (and the tests) read the port from it.
    print(json.dumps({"listening": f"http://{host}:{port}", "bundle": args.bundle}), flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        print("iga serve: stopped", file=sys.stderr)
    finally:
        server.server_close()
    return 0

# ruff: noqa: I001 - import order differs until the controller is in the tree
"""6. The LLM endpoint misbehaving: a real OpenAI-compatible server on 127.0.0.1, started here,
hangs, answers 500 or 429, sends truncated JSON, JSON that fails the schema, or a push end point
far outside the image/workspace. The controller must end with a safe action or a refusal, within
its configured timeout, and mark the fallback (in the result, and in action.json via the CLI).
"""

from __future__ import annotations

import importlib
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

pytest.importorskip("iga_jax.deploy.planner", reason="the controller's LLM planner is not in this tree yet")

from iga_jax.errors import SafetyRefusal  # noqa: E402
from tests.conftest import iga  # noqa: E402
from tests.reliability.report import FULL, Row, size  # noqa: E402
from tests.reliability.test_controller_fuzz import GOOD_INSTRUCTION, unsafe  # noqa: E402

TIMEOUT, RETRIES = 0.5, 1
PUSH = {"primitive": "push", "target": None, "end_point": [80, 60], "reason": "ok"}
MODES = {
    "hang": None,
    "http500": None,
    "http429": None,
    "truncated": '{"primitive": "push", "end_po',
    "schema": json.dumps({"primitive": "jump", "target": "the mug"}),
    "prose": "Sure! I would push the mug to the left.",
    "far_end_point": json.dumps({**PUSH, "end_point": [1e6, -1e6]}),
    "off_image_end_point": json.dumps({**PUSH, "end_point": [319, 239]}),  # inside parse bounds, outside the 160x120 image
    "nan_end_point": '{"primitive": "push", "target": null, "end_point": [NaN, 5], "reason": "x"}',
    "valid": json.dumps(PUSH),
}
FAILING = {"hang", "http500", "http429", "truncated", "schema", "prose", "far_end_point", "nan_end_point"}


class MisbehavingLLM:
    def __init__(self):
        self.mode = "valid"
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                if outer.mode == "hang":
                    time.sleep(4 * TIMEOUT)  # longer than the client waits
                if outer.mode in ("http500", "http429"):
                    return self._send(int(outer.mode[4:]), {"error": {"message": "try later"}})
                content = MODES[outer.mode] if MODES.get(outer.mode) is not None else "{}"
                self._send(200, {"id": "c", "object": "chat.completion", "model": body["model"],
                                 "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}]})

            def _send(self, code, obj):
                data = json.dumps(obj).encode()
                try:
                    self.send_response(code)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture()
def server():
    s = MisbehavingLLM()
    yield s
    s.close()


def test_controller_survives_a_misbehaving_llm(table_bundle, server, tmp_path, report):
    from iga_jax.deploy.controller import control
    from iga_jax.deploy.planner import LLMPlanner
    from iga_jax.deploy.runtime import Perception
    from iga_jax.deploy.safety import SafetyConfig

    from tests.bundles import scene_files

    inputs = importlib.import_module("iga_jax.deploy.inputs")
    frame = scene_files(tmp_path / "frame")
    perception = Perception(table_bundle)
    cam = inputs.load_camera(frame["camera"])
    rgb = inputs.load_rgb(frame["rgb"])
    depth = inputs.load_depth(frame["depth"], cam.depth_scale)
    scene = inputs.load_scene(frame["scene"], (rgb.shape[1], rgb.shape[0]))
    from iga_jax.gripper import Gripper

    # A wide gripper: this frame's blocks are 14 cm across at its camera and the tiny model's map is a
    # broad blob; the planner's fallback, not the gripper, is under test here (tests/test_control.py `wide`).
    safety = SafetyConfig(gripper=Gripper(stroke_m=0.3), max_target_area_m2=1.0)
    # The longest a planner may take: every attempt timing out, plus the backoff between them.
    budget = (RETRIES + 1) * TIMEOUT + sum(min(0.2 * 2**a, 2.0) for a in range(RETRIES)) + 1.0
    outcomes: dict[str, list[str]] = {m: [] for m in MODES}
    slowest = 0.0
    reps = size(1, 10)
    for rep in range(reps):
        for mode in MODES:
            server.mode = mode
            planner = LLMPlanner("test-vlm", server.url, "sk-test", timeout=TIMEOUT, retries=RETRIES, cache_dir=None)
            t0 = time.perf_counter()
            try:
                r = control(perception, rgb, GOOD_INSTRUCTION, depth=depth, camera=cam, scene=scene if rep % 2 else [],
                            planner=planner, safety=safety)
            except SafetyRefusal:
                outcomes[mode].append("refused")
            else:
                assert unsafe(r, safety, rgb.shape) is None, (mode, r["action"])
                if mode in FAILING:
                    assert r["fallback"] and r["planner"]["fallback_reason"], (mode, r["planner"])
                outcomes[mode].append("fallback" if r["fallback"] else "llm")
            took = time.perf_counter() - t0
            slowest = max(slowest, took)
            assert took <= budget, (mode, took, budget)
    assert all(o == "llm" for o in outcomes["valid"]), outcomes["valid"]
    cli = _cli_marks_fallback(table_bundle, server, frame, tmp_path) if FULL else {}
    trials = sum(len(v) for v in outcomes.values()) + len(cli)
    summary = "; ".join(f"{m}: {', '.join(sorted(set(v)))}" for m, v in outcomes.items())
    report.add(Row(
        key="llm-endpoint", section="6",
        fault_class="LLM endpoint misbehaving (local OpenAI-compatible server): hangs, HTTP 500/429, truncated JSON, "
        "schema-failing JSON, prose, NaN or far/off-image push end points",
        trials=trials, ok=trials, lost=f"none: a safe action (rules fallback, marked) or a refusal every time; slowest {slowest:.2f} s "
        f"against a budget of {budget:.2f} s (timeout {TIMEOUT} s x {RETRIES + 1} attempts + backoff)",
        test="tests/reliability/test_llm_endpoint.py::test_controller_survives_a_misbehaving_llm",
        detail=summary + (f"; CLI action.json marks the fallback for {len(cli)}/{len(cli)} failing modes" if cli else ""),
    ))


def _cli_marks_fallback(bundle, server, frame, tmp_path) -> dict[str, bool]:
    """`iga control --planner llm:...` per failing mode: exit 0 or 3, action.json says fallback."""
    marked = {}
    for mode in sorted(FAILING):
        server.mode = mode
        out = tmp_path / f"action-{mode}.json"
        r = iga("control", "--bundle", str(bundle), "--rgb", frame["rgb"], "--depth", frame["depth"], "--camera", frame["camera"],
                "--instruction", GOOD_INSTRUCTION, "--planner", "llm:test-vlm", "--llm-timeout", str(TIMEOUT),
                "--llm-retries", str(RETRIES), "--llm-cache", str(tmp_path / f"llm-cache-{mode}"), "--out", str(out),
                env={"OPENAI_BASE_URL": server.url, "OPENAI_API_KEY": "sk-test"})
        assert r.returncode in (0, SafetyRefusal.exit_code) and "Traceback" not in r.stderr, (mode, r.stderr[-2000:])
        action = json.loads(out.read_text())
        assert action.get("refused") or action["fallback"] is True, (mode, action)
        marked[mode] = True
    return marked

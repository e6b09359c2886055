"""Planners: the rules grammar, and the LLM planner against a real chat-completions server on 127.0.0.1."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from iga_jax.deploy.planner import LLMPlanner, SceneSummary, make_planner, parse_reply, rules_plan
from iga_jax.errors import ConfigError, PlannerError

SCENE = SceneSummary(["mug", "red block", "bowl"], [(10, 10, 50, 50), (100, 20, 140, 60), (200, 150, 260, 210)], (320, 240))
START = (120.0, 40.0)


def test_rules_grasp_and_target():
    d = rules_plan("pick up the mug by its handle", SCENE, START, 50)
    assert d.primitive == "grasp" and d.target == 0 and d.end_point is None


@pytest.mark.parametrize(
    "text, direction",
    [("push the red block to the left", (-1, 0)), ("slide the block right", (1, 0)),
     ("push it forward", (0, -1)), ("nudge the mug back", (0, 1)), ("push the block left, no, right", (1, 0))],
)
def test_rules_push_directions_in_image_frame(text, direction):
    d = rules_plan(text, SCENE, START, 50)
    assert d.primitive == "push"
    delta = np.subtract(d.end_point, START)
    assert delta / np.linalg.norm(delta) == pytest.approx(direction)


def test_rules_push_toward_an_object_ends_at_its_box_centre():
    d = rules_plan("push the red block toward the bowl", SCENE, START, 50)
    assert d.primitive == "push" and d.target == 1
    assert d.end_point == pytest.approx((230.0, 180.0))


def test_rules_push_without_direction_is_an_error():
    with pytest.raises(PlannerError, match="no direction"):
        rules_plan("push the mug", SCENE, START, 50)


def test_parse_reply_is_strict():
    ok = parse_reply('{"primitive": "push", "target": 1, "end_point": [10, 20], "reason": "x"}', SCENE)
    assert ok.end_point == (10.0, 20.0) and ok.target == 1
    for bad in ('```json\n{"primitive": "grasp"}\n```', '{"primitive": "throw"}', '{"primitive": "push"}',
                '{"primitive": "grasp", "target": 7}', '[1, 2]', '{"primitive": "push", "end_point": [1e9, 0]}'):
        with pytest.raises(ValueError):
            parse_reply(bad, SCENE)


def test_make_planner_specs():
    assert make_planner("rules") is None
    with pytest.raises(ConfigError):
        make_planner("gpt")
    with pytest.raises(ConfigError):
        make_planner("llm:")


# --- a real OpenAI-compatible server -------------------------------------------------------------


class FakeLLM:
    """A stdlib chat-completions server; `mode` picks the reply: valid | invalid | slow | error."""

    def __init__(self):
        self.mode = "valid"
        self.requests: list[dict] = []
        self.reply = {"primitive": "push", "target": 1, "end_point": [110, 200], "reason": "move it down"}
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_GET(self):  # /v1/models, as clients probe it
                self._send(200, {"object": "list", "data": [{"id": "test-vlm", "object": "model"}]})

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
                if outer.mode == "slow":
                    time.sleep(1.5)
                if outer.mode == "error":
                    return self._send(500, {"error": {"message": "overloaded"}})
                content = json.dumps(outer.reply) if outer.mode != "invalid" else "Sure! Here is the plan: push it."
                self._send(200, {"id": "c1", "object": "chat.completion", "model": body["model"],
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
                    pass  # the client timed out and hung up

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture()
def llm(monkeypatch, tmp_path):
    server = FakeLLM()
    monkeypatch.setenv("OPENAI_BASE_URL", server.url)
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test")
    yield server
    server.close()


RGB = np.zeros((240, 320, 3), np.uint8)


def test_llm_valid_json_is_used_and_cached(llm, tmp_path):
    p = LLMPlanner.from_env("test-vlm", timeout=5, retries=1, cache_dir=str(tmp_path / "cache"))
    d = p.plan("push the red block down", SCENE, RGB, START, 50)
    assert (d.primitive, d.target, d.end_point, d.fallback, d.cached) == ("push", 1, (110.0, 200.0), False, False)
    assert d.planner == "llm:test-vlm"
    req = llm.requests[0]
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer sk-test"
    user = req["body"]["messages"][1]["content"]
    sent = json.loads(user[0]["text"])
    assert sent["instruction"] == "push the red block down"
    assert [o["category"] for o in sent["objects"]] == ["mug", "red block", "bowl"]
    assert user[1]["image_url"]["url"].startswith("data:image/jpeg;base64,")
    # The same request again comes from the disk cache: no second HTTP call.
    d2 = LLMPlanner.from_env("test-vlm", timeout=5, retries=1, cache_dir=str(tmp_path / "cache")).plan(
        "push the red block down", SCENE, RGB, START, 50)
    assert d2.cached and d2.end_point == d.end_point and len(llm.requests) == 1


def test_llm_invalid_json_retries_then_falls_back_to_rules(llm, tmp_path):
    llm.mode = "invalid"
    d = LLMPlanner.from_env("test-vlm", timeout=5, retries=2, cache_dir=str(tmp_path)).plan(
        "push the red block to the left", SCENE, RGB, START, 50)
    assert len(llm.requests) == 3
    assert d.fallback and "invalid reply" in d.fallback_reason and d.planner == "llm:test-vlm"
    assert d.primitive == "push" and d.end_point[0] < START[0]  # rules: left
    assert not list(tmp_path.iterdir())  # nothing cached from a bad reply


def test_llm_timeout_falls_back(llm, tmp_path):
    llm.mode = "slow"
    t0 = time.perf_counter()
    d = LLMPlanner.from_env("test-vlm", timeout=0.3, retries=1, cache_dir=str(tmp_path)).plan(
        "pick up the mug", SCENE, RGB, START, 50)
    assert time.perf_counter() - t0 < 1.5 * 2  # two attempts of ~0.3 s, not two of 1.5 s
    assert d.fallback and "request failed" in d.fallback_reason
    assert d.primitive == "grasp" and d.target == 0


def test_llm_http_error_and_unreachable_server_fall_back(llm, tmp_path, monkeypatch):
    llm.mode = "error"
    d = LLMPlanner.from_env("test-vlm", timeout=5, retries=0, cache_dir=str(tmp_path)).plan("grab the bowl", SCENE, RGB, START, 50)
    assert d.fallback and "500" in d.fallback_reason and d.target == 2
    monkeypatch.setenv("OPENAI_BASE_URL", "http://127.0.0.1:9/v1")  # discard port: connection refused
    d = LLMPlanner.from_env("test-vlm", timeout=2, retries=0, cache_dir=str(tmp_path)).plan("grab the bowl", SCENE, RGB, START, 50)
    assert d.fallback and "request failed" in d.fallback_reason


@pytest.mark.parametrize(
    "text, direction",
    [("shove the mug a bit leftwards", (-1, 0)), ("slide the mug rightwards", (1, 0)), ("nudge the mug toward me", (0, 1)),
     ("push the mug closer to me", (0, 1)), ("move the mug away from me", (0, -1))],
)
def test_rules_reads_the_scene_generators_phrasings(text, direction):
    """Every push phrasing of data/sim/grammar.py (held-out ones included) is a push the planner can place."""
    d = rules_plan(text, SCENE, START, 50)
    assert d.primitive == "push" and d.target == 0
    delta = np.subtract(d.end_point, START)
    assert delta / np.linalg.norm(delta) == pytest.approx(direction)


@pytest.mark.parametrize("text", ["bring the mug closer to the bowl by pushing", "shift the mug over by the bowl",
                                  # the offline paraphraser's forms (data/augment): a goal clause after the verb
                                  "I'd like you to slide the mug right next to the bowl", "can you push the mug in the direction of the bowl?",
                                  "slide the mug beside the bowl, please"])
def test_rules_push_toward_with_late_or_rare_verbs(text):
    d = rules_plan(text, SCENE, START, 50)
    assert d.primitive == "push" and d.target == 0 and d.end_point == pytest.approx((230.0, 180.0))


@pytest.mark.parametrize(
    "text, place",
    [("push the red block toward the bowl on the left", True),  # the bowl, which stands on the left
     ("slide the red block to the bowl at the back", True),
     ("push the red block to the left of the bowl", False),  # a direction beside the bowl, not its centre
     ("push the red block to the far left", False),
     ("push the red block toward the bowl", True)],
)
def test_the_planner_and_the_decoder_text_agree_on_goal_or_direction(text, place):
    # One parse for both: where the planner aims at a goal object, the decoder's text has dropped
    # that goal (it must not read "bowl" as a candidate to push); where the planner takes a
    # direction, the decoder reads the whole instruction.
    from iga_jax.instructions import affordance_text

    d = rules_plan(text, SCENE, START, 50)
    assert d.primitive == "push" and d.target == 1, d
    toward_bowl = d.end_point == pytest.approx((230.0, 180.0))
    assert toward_bowl == place, d
    decoder = affordance_text(text)
    if place:
        assert "bowl" not in decoder.split() and decoder.split()[-2:] == ["red", "block"], decoder
    else:
        assert decoder == text and d.end_relative and np.subtract(d.end_point, START)[0] < 0, (decoder, d)

"""The LLM client against a real chat-completions server on 127.0.0.1 started by the test:
success, a timeout, 429 and 500 with retry and backoff, malformed JSON (repaired, or dropped and
counted), the cache hit on rerun with no request sent, and `iga data augment` end to end."""

from __future__ import annotations

import json
import re
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

pytest.importorskip("openai")

from iga_jax.data.augment.llm import ChatJSON, cache_key, parse_json_reply  # noqa: E402

SCHEMA = {"type": "object", "additionalProperties": False, "required": ["paraphrases"],
          "properties": {"paraphrases": {"type": "array", "items": {"type": "string", "minLength": 3}}}}
MSGS = [{"role": "user", "content": 'Instruction: "pick up the mug". Write 2 paraphrases.'}]


def default_reply(body: dict) -> str:
    """What a helpful model would say: paraphrases of the quoted instruction, or restyle prompts.
    It also slips in one held-out phrasing and one that loses the object, which must be dropped."""
    text = " ".join(m["content"] for m in body["messages"] if m["role"] == "user")
    m = re.search(r'Instruction: "([^"]+)"', text)
    if m:
        ins = m.group(1)
        obj = ins.split(" the ")[1].split()[0].strip(",") if " the " in ins else "thing"
        return json.dumps({"paraphrases": [f"could you {ins}?", f"nudge the {obj} to the left", "do that thing", f"{ins}, thanks"]})
    m = re.search(r"Write (\d+) different", text)
    n = int(m.group(1)) if m else 1
    return json.dumps({"prompts": [f"a scratched red wooden workbench under warm light number {i}" for i in range(n)]})


class Server:
    """A chat-completions server: `script` is a list of behaviours for the next requests
    ("ok", "429", "500", "500-slow-header", "sleep", "garbage"); after it, every request is "ok"."""

    def __init__(self):
        self.script: list[str] = []
        self.requests: list[dict] = []
        self.lock = threading.Lock()
        outer = self

        class H(BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def _send(self, code: int, doc: dict, headers: dict | None = None):
                data = json.dumps(doc).encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(data)

            def do_GET(self):
                self._send(200, {"object": "list", "data": [{"id": "tiny", "object": "model", "owned_by": "test"}]})

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with outer.lock:
                    outer.requests.append(body)
                    what = outer.script.pop(0) if outer.script else "ok"
                if what == "429":
                    return self._send(429, {"error": {"message": "rate limited", "type": "rate_limit"}}, {"retry-after-ms": "20"})
                if what == "500":
                    return self._send(500, {"error": {"message": "boom", "type": "server_error"}}, {"retry-after-ms": "20"})
                if what == "500-no-header":  # the client's own exponential backoff (0.5 s first)
                    return self._send(500, {"error": {"message": "boom", "type": "server_error"}})
                if what == "sleep":
                    time.sleep(1.5)
                content = "Sure! Here you go: {paraphrases: [oops" if what == "garbage" else default_reply(body)
                self._send(200, {"id": "c1", "object": "chat.completion", "created": 0, "model": body["model"] + "-served",
                                 "system_fingerprint": "fp_test", "choices": [{"index": 0, "finish_reason": "stop",
                                 "message": {"role": "assistant", "content": content}}],
                                 "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2}})

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture()
def server():
    s = Server()
    yield s
    s.close()


def _client(server, tmp_path: Path, **kw) -> ChatJSON:
    return ChatJSON("tiny", tmp_path / "cache", base_url=server.url, api_key="test", **{"timeout": 5.0, "max_retries": 3, **kw})


def test_success_is_parsed_cached_and_a_rerun_sends_nothing(server, tmp_path):
    c = _client(server, tmp_path)
    r = c.ask(MSGS, SCHEMA, seed=1)
    assert r.value["paraphrases"][0] == "could you pick up the mug?" and not r.cached
    assert r.model == "tiny-served" and r.system_fingerprint == "fp_test"
    sent = server.requests[0]
    assert sent["model"] == "tiny" and sent["messages"] == MSGS and sent["seed"] == 1 and sent["response_format"]["type"] == "json_schema"
    assert r.key == cache_key("tiny", MSGS, {"temperature": 0.7, "seed": 1, "schema": SCHEMA})
    # a new client (a rerun), no key in the environment, the server gone: served from the cache
    server.close()
    again = ChatJSON("tiny", tmp_path / "cache", base_url="http://127.0.0.1:9/v1", api_key=None)
    r2 = again.ask(MSGS, SCHEMA, seed=1)
    assert r2.cached and r2.value == r.value and again.stats.requests == 0 and again._client is None
    assert len(server.requests) == 1
    # other parameters are another request
    assert cache_key("tiny", MSGS, {"temperature": 0.7, "seed": 2, "schema": SCHEMA}) != r.key


def test_timeout_is_retried(server, tmp_path):
    server.script = ["sleep"]
    c = _client(server, tmp_path, timeout=0.4)
    t0 = time.time()
    r = c.ask(MSGS, SCHEMA)
    assert r.value is not None and len(server.requests) == 2 and time.time() - t0 < 10


def test_429_and_500_are_retried_with_backoff(server, tmp_path):
    server.script = ["429", "500", "500-no-header"]
    c = _client(server, tmp_path)
    t0 = time.time()
    r = c.ask(MSGS, SCHEMA)
    dt = time.time() - t0
    assert r.value is not None and len(server.requests) == 4
    assert dt >= 0.3  # the client's own backoff after the header-less 500 (0.5 s less up to 25% jitter)


def test_persistent_429_is_dropped_counted_and_not_cached(server, tmp_path):
    server.script = ["429"] * 10
    c = _client(server, tmp_path, max_retries=1)
    r = c.ask(MSGS, SCHEMA)
    assert r.value is None and "RateLimitError" in r.error and c.stats.transport_failures == 1 and len(server.requests) == 2
    assert not list((tmp_path / "cache").rglob("*.json"))  # asked again next run
    server.script = []
    assert c.ask(MSGS, SCHEMA).value is not None


def test_malformed_json_is_repaired_or_dropped(server, tmp_path):
    server.script = ["garbage"]
    c = _client(server, tmp_path)
    r = c.ask(MSGS, SCHEMA)
    assert r.value is not None and c.stats.repairs == 1 and len(server.requests) == 2
    repair = server.requests[1]["messages"]
    assert repair[-2]["role"] == "assistant" and "not JSON" in repair[-1]["content"]
    # always malformed: dropped after the repair attempts, counted, and the verdict is cached
    server.script = ["garbage"] * 3
    m2 = [{"role": "user", "content": "something else"}]
    r = c.ask(m2, SCHEMA)
    assert r.value is None and c.stats.invalid == 1 and len(server.requests) == 5
    r = _client(server, tmp_path).ask(m2, SCHEMA)
    assert r.value is None and r.cached and len(server.requests) == 5


def test_reply_parsing_is_strict():
    assert parse_json_reply('```json\n{"paraphrases": ["a b c"]}\n```', SCHEMA)[0] == {"paraphrases": ["a b c"]}
    assert "unexpected key" in parse_json_reply('{"paraphrases": [], "x": 1}', SCHEMA)[1]
    assert "expected string" in parse_json_reply('{"paraphrases": [1]}', SCHEMA)[1]
    assert "missing key" in parse_json_reply("{}", SCHEMA)[1]


def test_augment_with_an_openai_compatible_server_end_to_end(server, tmp_path):
    pytest.importorskip("pybullet")
    from iga_jax.data.dataset import Dataset
    from iga_jax.data.sim import synth
    from iga_jax.data.validate import validate
    from tests.conftest import iga

    src = tmp_path / "src"
    synth.synthesize(src, scenes=2, seed=1, workers=1, width=96, height=72, val_frac=0.0, test_frac=0.0)
    out = tmp_path / "out"
    env = {"OPENAI_BASE_URL": server.url, "OPENAI_API_KEY": "test"}
    args = ["data", "augment", "--in", str(src), "--out", str(out), "--paraphrases", "2", "--llm", "openai:tiny",
            "--restyle", "1", "--prompts", "llm:tiny", "--workers", "1"]
    r = iga(*args, env=env)
    assert r.returncode == 0, r.stderr
    assert validate(out) == []
    n_instr = len({t.instruction for sc in Dataset(src).scenes() for t in sc.tasks})
    assert len(server.requests) == n_instr + 2  # one per distinct instruction, one per scene for prompts
    assert "unseen_split" in r.stderr and "lost_referent" in r.stderr  # counted warnings
    ds = Dataset(out)
    paras = [t for sc in ds.scenes() for t in sc.tasks if "-p" in t.id]
    assert paras and all("nudge" not in t.instruction and t.raw["source"]["backend"]["llm"] == "tiny" for t in paras)
    assert all(t.raw["source"]["backend"]["system_fingerprint"] == "fp_test" for t in paras)
    sty = ds.scene(ds.scene_ids()[1])
    assert sty.id.endswith("-s0") and sty.raw["source"]["prompt"].startswith("a scratched red wooden workbench")
    before = {f.relative_to(out): f.read_bytes() for f in out.rglob("*") if f.is_file() and ".jobs" not in f.parts}
    # rerun into a fresh folder with the same cache, the server shut down: offline and identical
    server.close()
    out2 = tmp_path / "out2"
    r = iga(*[a if a != str(out) else str(out2) for a in args], "--llm-cache", str(out / "llm_cache"),
            env={"OPENAI_BASE_URL": "http://127.0.0.1:9/v1", "OPENAI_API_KEY": ""})
    assert r.returncode == 0, r.stderr
    after = {f.relative_to(out2): f.read_bytes() for f in out2.rglob("*") if f.is_file() and ".jobs" not in f.parts and "llm_cache" not in f.parts}
    before = {k: v for k, v in before.items() if "llm_cache" not in k.parts and k.name != "augment.json"}
    after.pop(Path("augment.json"))
    assert after.keys() == before.keys()
    for k in after:
        if k.name == "dataset.json":  # names the source path and options: only the output folder differs
            continue
        assert after[k] == before[k], k

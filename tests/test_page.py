"""The page of `iga serve` (deploy/web/) in a real browser, and the API extras it uses.

Each test talks to a real `iga serve` process on 127.0.0.1 (the tiny table bundle, a token file, a
files camera source, a workspace that excludes the frame's 3-D grasp). The browser is Debian's
Chromium (/usr/bin/chromium) driven by playwright; `make test` installs Chromium where it is
missing, and where neither is available the browser tests fail with one line saying so.
"""

from __future__ import annotations

import base64
import http.client
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.bundles import scene_files
from tests.conftest import ROOT

CHROMIUM = "/usr/bin/chromium"
GRASP = "pick up the handle of object 0 (v0)"
HOST = "127.0.0.1"
TOKEN = "page-test-token-" + "k" * 20


@pytest.fixture(scope="module")
def served(table_bundle, tmp_path_factory):
    d = tmp_path_factory.mktemp("page")
    f = scene_files(d / "scene")
    frames = d / "frames"
    frames.mkdir()
    shutil.copy(f["rgb"], frames / "a_rgb.png")
    shutil.copy(f["depth"], frames / "a_depth.png")
    shutil.copy(f["camera"], frames / "camera.json")
    # A wide gripper (2-D grasps pass), and a workspace the frame's 3-D grasp (x < 0) is outside of.
    (d / "safety.json").write_text(json.dumps({"gripper": {"stroke_m": 0.3}, "max_target_area_m2": 1.0,
                                               "workspace": {"x": [0.5, 0.9], "y": [-0.2, 0.2], "z": [0.0, 0.3]}}))
    (d / "token").write_text(TOKEN + "\n")
    log = open(d / "serve.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "iga_jax.cli", "serve", "--bundle", str(table_bundle), "--host", HOST, "--port", "0",
                             "--threads", "1", "--token-file", str(d / "token"), "--source", f"files:{frames}",
                             "--safety", str(d / "safety.json"), "--grasp-rule", "paper"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=log, text=True)
    try:
        line = proc.stdout.readline()
        assert line, f"iga serve exited: {(d / 'serve.log').read_text()[-2000:]}"
        yield {"url": json.loads(line)["page"].rstrip("/"), "port": int(json.loads(line)["listening"].rsplit(":", 1)[1]), **f}
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        log.close()


def call(port: int, method: str, path: str, body: dict | None = None, token: str | None = TOKEN) -> tuple[int, dict, bytes]:
    c = http.client.HTTPConnection(HOST, port, timeout=60)
    try:
        headers = {"Content-Type": "application/json", **({"Authorization": f"Bearer {token}"} if token else {})}
        c.request(method, path, body=None if body is None else json.dumps(body).encode(), headers=headers)
        r = c.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        c.close()


def png(b64: str) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_UNCHANGED)


def rgb_b64(served) -> str:
    return base64.b64encode(Path(served["rgb"]).read_bytes()).decode()


# --- the API extras, over HTTP -------------------------------------------------------------------


def test_page_files_are_public_and_the_api_is_not(served):
    code, h, body = call(served["port"], "GET", "/", token=None)
    assert code == 200 and h["Content-Type"].startswith("text/html") and b"/app.js" in body
    assert "default-src 'self'" in h["Content-Security-Policy"]  # nothing from a CDN, nothing inline
    for path in ("/app.js", "/style.css"):
        assert call(served["port"], "GET", path, token=None)[0] == 200
    for path in ("/v1/frame", "/v1/health"):
        assert call(served["port"], "GET", path, token=None)[0] == 401
    assert call(served["port"], "GET", "/v1/frame", token=TOKEN[:-1] + "x")[0] == 401


def test_frame_and_act_extras(served):
    port = served["port"]
    code, _, body = call(port, "GET", "/v1/frame")
    f = json.loads(body)
    assert code == 200 and f["name"] == "a"
    sent = cv2.imread(served["rgb"], cv2.IMREAD_COLOR)
    assert np.array_equal(png(f["rgb_png"]), sent)  # the frame, losslessly
    assert np.array_equal(png(f["depth_png"]), cv2.imread(served["depth"], cv2.IMREAD_UNCHANGED))
    assert f["camera"]["fx"] == 150.0 and f["camera"]["depth_scale"] == 0.001

    # The frame sent back with its camera: 3-D, outside the workspace -> 409, with the map and the parse.
    req = {"rgb_png": f["rgb_png"], "depth_png": f["depth_png"], "camera": f["camera"], "instruction": GRASP, "include": ["affordance", "parsed"]}
    code, _, body = call(port, "POST", "/v1/act", req)
    r = json.loads(body)
    assert code == 409 and "outside the workspace" in r["error"] and r["exit_code"] == 3
    assert r["parsed"] == {"intent": "grasp", "verb": "pick", "target": "object 0 v0", "part": "handle", "goal": None, "direction": None}
    m = png(r["affordance"]["png"])
    assert m.shape == (sent.shape[0], sent.shape[1], 4) and m.dtype == np.uint8 and m[..., 3].max() == 255

    # 2-D (no depth): 200. The layer is overlay.heat_layer of the map acted on: at the map's peak,
    # turbo's top colour at full opacity; where the map is low, transparent.
    from iga_jax.deploy.overlay import heat_layer

    code, _, body = call(port, "POST", "/v1/act", {"rgb_png": rgb_b64(served), "instruction": GRASP, "include": ["affordance"]})
    a = json.loads(body)
    assert code == 200 and a["mode"] == "2d" and "parsed" not in a
    m = png(a["affordance"]["png"])
    u, v = a["affordance"]["peak_px"]
    top_colour = heat_layer(np.ones((1, 1), np.float32))[0][0, 0]
    assert m[v, u, 3] == 255 and np.array_equal(m[v, u, :3], top_colour)
    assert a["target"]["peak_value"] <= a["affordance"]["max"] and (m[..., 3] == 0).any()

    # Without include the reply is what it always was; a bad include or a camera naming a file is bad input.
    code, _, body = call(port, "POST", "/v1/act", {"rgb_png": rgb_b64(served), "instruction": GRASP})
    assert code == 200 and "affordance" not in json.loads(body)
    code, _, body = call(port, "POST", "/v1/act", {"rgb_png": rgb_b64(served), "instruction": GRASP, "include": ["weights"]})
    assert code == 422 and "include" in json.loads(body)["error"]
    cam = {k: v for k, v in f["camera"].items() if k != "T_base_camera"} | {"extrinsics": "/etc/passwd"}
    code, _, body = call(port, "POST", "/v1/act", {**req, "camera": cam})
    assert code == 422 and json.loads(body)["exit_code"] == 13 and "inline" in json.loads(body)["error"]


def test_frame_without_a_source_is_404(table_bundle, tmp_path):
    """No --source, no token: /v1/frame says how to get one, health says there is none, the page is served."""
    proc = subprocess.Popen([sys.executable, "-m", "iga_jax.cli", "serve", "--bundle", str(table_bundle), "--host", HOST, "--port", "0",
                             "--threads", "1", "--log-level", "warning"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        port = int(json.loads(proc.stdout.readline())["listening"].rsplit(":", 1)[1])
        code, _, body = call(port, "GET", "/v1/frame", token=None)
        assert code == 404 and "--source" in json.loads(body)["error"]
        code, _, body = call(port, "GET", "/v1/health", token=None)
        assert code == 200 and json.loads(body)["source"] is False and json.loads(body)["camera"] is False
        assert call(port, "GET", "/", token=None)[0] == 200
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_parse_instruction_knows_the_generators_parts():
    from iga_jax.data.sim.grammar import CATEGORY_INTENTS
    from iga_jax.instructions import PART_WORDS, parse_instruction

    parts = {p for cat, m in CATEGORY_INTENTS.items() for p in m.values() if p != cat}
    assert parts <= PART_WORDS, parts - PART_WORDS
    p = parse_instruction("push the blue mug to the left")
    assert (p["intent"], p["target"], p["direction"], p["goal"]) == ("push", "blue mug", "left", None)
    p = parse_instruction("bring the pan closer to the bowl by pushing")
    assert (p["intent"], p["target"], p["goal"]) == ("push", "pan", "bowl")
    assert parse_instruction("grab the hot mug by its handle")["part"] == "handle"


# --- the page, in Chromium -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    """Chromium under playwright, or the one-line reason there is none (each browser test then fails with it)."""
    if not Path(CHROMIUM).exists():
        yield f"{CHROMIUM} is missing: install Debian's chromium (apt-get install -y chromium; `make test` does, as root)"
        return
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        yield "playwright is not installed: pip install -c constraints.txt playwright==1.65.2 (the dev extra)"
        return
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield b
        b.close()


def open_page(browser, served, token: str | None = TOKEN):
    if isinstance(browser, str):
        pytest.fail(browser, pytrace=False)  # never a skip: the page is tested or the suite is red
    # bypass_csp: playwright's own evaluate() is eval, which the page's CSP (rightly) forbids.
    ctx = browser.new_context(bypass_csp=True, viewport={"width": 900, "height": 1200})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(served["url"] + "/")
    if token is not None:  # through the login prompt, from the keyboard
        page.wait_for_selector("#login:not([hidden])")
        page.keyboard.type(token)  # the token box has the focus
        page.keyboard.press("Enter")
    return page, errors


def plan(page, instruction: str, n: int) -> dict:
    page.fill("#instruction", instruction)
    page.press("#instruction", "Enter")
    page.wait_for_function(f"window.igaPage.drawn >= {n}", timeout=60_000)
    return json.loads(page.input_value("#json"))


def test_page_draws_the_map_and_the_action(browser, served):
    page, errors = open_page(browser, served)
    page.wait_for_selector("#app:not([hidden])")
    assert page.evaluate("document.activeElement.id") == "instruction"
    # Every control has a label, and Tab goes from the instruction to its submit button.
    unlabelled = page.evaluate("[...document.querySelectorAll('input, textarea')].filter(e => !e.labels.length).map(e => e.id)")
    assert unlabelled == []
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.id") == "go"

    # An uploaded RGB image (2-D): the map under the action, the jaws where overlay.py puts them.
    page.set_input_files("#rgb-file", served["rgb"])
    page.wait_for_function("document.getElementById('input-state').textContent.startsWith('Uploaded')")
    a = plan(page, GRASP, 1)
    assert a["action"]["primitive"] == "grasp" and "affordance" not in a  # the JSON shown is action.json
    assert page.text_content("#verdict").startswith("Safe")
    assert page.text_content("#p-part") == "handle" and page.text_content("#p-intent").startswith("grasp")
    assert "total" in page.text_content("#timings") and "width" in page.text_content("#action-words")

    code, _, body = call(served["port"], "POST", "/v1/act", {"rgb_png": rgb_b64(served), "instruction": GRASP, "include": ["affordance"]})
    aff = json.loads(body)["affordance"]
    layer = png(aff["png"]).astype(np.int32)  # BGRA
    canvas = np.asarray(page.evaluate("""() => { const c = document.getElementById('heat');
        return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data); }""")).reshape(layer.shape)
    u, v = aff["peak_px"]
    assert canvas[v, u, 3] == 255 and (canvas[..., 3] == 0).any()  # coloured where the map is high, clear where it is low
    # ... and it is the server's layer (overlay.py's colours), pixel for pixel where it is opaque.
    opaque = layer[..., 3] == 255
    assert opaque.sum() > 20 and np.abs(canvas[opaque][:, :3] - layer[opaque][:, 2::-1]).max() <= 1
    assert np.abs(canvas[..., 3] - layer[..., 3]).max() <= 1

    from iga_jax.deploy.overlay import jaw_pixels

    def as_lists(j):
        return json.loads(json.dumps(j))

    rng = np.random.default_rng(0)
    hints = [a["overlay"]] + [{"point": [float(x) for x in rng.uniform(0, 200, 2)], "jaw_dir": [float(np.cos(t)), float(np.sin(t))],
                               "jaw_len_px": float(rng.uniform(2, 90))} for t in rng.uniform(-np.pi, np.pi, 40)]
    hints.append({"point": [10.5, 20.5], "jaw_dir": [1.0, 0.0], "jaw_len_px": 13.0})  # halves: rounding must agree
    js = page.evaluate("hs => hs.map(h => window.igaPage.jawPixels(h))", hints)
    assert js == [as_lists(jaw_pixels(h)) for h in hints]
    # ... and the jaws are drawn there: the action canvas is opaque at the axis's midpoint.
    (x0, y0), (x1, y1) = jaw_pixels(a["overlay"])["axis"]
    mid = page.evaluate(f"Array.from(document.getElementById('action').getContext('2d').getImageData({(x0 + x1) // 2}, {(y0 + y1) // 2}, 1, 1).data)")
    assert mid[3] > 0

    # The camera's frame (3-D): the workspace refuses it, and the page says why, with the map still drawn.
    page.click("#frame-btn")
    page.wait_for_function("document.getElementById('input-state').textContent.startsWith('Camera frame')")
    r = plan(page, GRASP, 2)
    assert r["refused"] is True
    verdict = page.text_content("#verdict")
    assert verdict.startswith("Refused for safety") and "outside the workspace" in verdict
    assert page.evaluate("window.igaPage.peak") is not None

    # An instruction the bundle does not know: refused as bad input, in words.
    plan(page, "juggle the plates", 3)
    assert "the instruction" in page.text_content("#verdict")
    assert errors == []


def test_page_wrong_token_gets_the_login_prompt(browser, served):
    page, errors = open_page(browser, served, token="not-the-token-" + "z" * 20)
    page.wait_for_function("document.getElementById('login-why').textContent.includes('refused')")
    assert page.is_visible("#login") and not page.is_visible("#app") and not page.is_visible("#instruction")
    assert page.evaluate("document.activeElement.id") == "token"
    # The right one then opens the page.
    page.fill("#token", TOKEN)
    page.press("#token", "Enter")
    page.wait_for_selector("#app:not([hidden])")
    assert errors == []

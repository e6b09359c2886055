"""9. `iga serve` under load and abuse, on 127.0.0.1 only: sustained load (no errors, no leak),
saturation (503 + Retry-After, never a hang, health still answers), stalled clients (threads
bounded, real requests still served), and the bearer token (wrong, missing, constant-time).

Each test starts a real `iga serve` process on the tiny table bundle (port 0) and talks to it with
http.client / raw sockets. Every loop is bounded in count and in time. Latencies are recorded
for docs/RELIABILITY.md, never asserted (the machine is shared).
"""

from __future__ import annotations

import ast
import base64
import http.client
import json
import os
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from tests.bundles import scene_files
from tests.conftest import ROOT
from tests.reliability.report import FULL, Row, size

GRASP = "pick up the handle of object 0 (v0)"
HOST = "127.0.0.1"


@pytest.fixture(scope="module")
def payload(tmp_path_factory) -> bytes:
    f = scene_files(tmp_path_factory.mktemp("serve-frame"))
    rgb = base64.b64encode(Path(f["rgb"]).read_bytes()).decode()
    # 2-D with the scene's boxes: at 1000 px/m the blocks are 3 cm, within the default gripper.
    return json.dumps({"rgb_png": rgb, "instruction": GRASP, "scene": json.loads(Path(f["scene"]).read_text())}).encode()


class Server:
    def __init__(self, proc: subprocess.Popen, port: int, log: Path):
        self.proc, self.port, self.log = proc, port, log

    def status(self, field: str) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
        raise KeyError(field)

    def threads(self) -> int:
        return self.status("Threads")

    def rss_kb(self) -> int:
        return self.status("VmRSS")


@contextmanager
def serve(bundle: Path, tmp: Path, *extra: str):
    log = tmp / f"serve-{time.monotonic_ns()}.log"
    with open(log, "w") as err:  # a file, not a pipe: a full pipe would block the server's logging
        proc = subprocess.Popen([sys.executable, "-m", "iga_jax.cli", "serve", "--bundle", str(bundle), "--host", HOST,
                                 "--port", "0", "--threads", "1", *extra],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        line = proc.stdout.readline()
        assert line, f"iga serve exited: {log.read_text()[-2000:]}"
        port = int(json.loads(line)["listening"].rsplit(":", 1)[1])
        yield Server(proc, port, log)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)


def request(port: int, method: str, path: str, body: bytes | None = None, headers: dict | None = None,
            timeout: float = 60.0) -> tuple[int, dict, dict]:
    """(status, headers, JSON body) of one request on a fresh connection."""
    c = http.client.HTTPConnection(HOST, port, timeout=timeout)
    try:
        c.request(method, path, body=body, headers={"Content-Type": "application/json", **(headers or {})})
        r = c.getresponse()
        return r.status, dict(r.getheaders()), json.loads(r.read() or b"{}")
    finally:
        c.close()


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs, np.float64), q)) if xs else float("nan")


def loadavg() -> str:
    return Path("/proc/loadavg").read_text().split(" ")[0]


# --- sustained load ---------------------------------------------------------------------------------


def test_serve_under_load(table_bundle, payload, tmp_path, report):
    clients, per_client = (16, 50) if FULL else (4, 5)
    warm, total = size(20, 100), size(60, 1000)
    lat: list[float] = []
    errors: list[str] = []
    rids: set[str] = set()
    lock = threading.Lock()
    load0 = loadavg()

    def one() -> None:
        t = time.perf_counter()
        try:
            code, h, body = request(srv.port, "POST", "/v1/act", payload)
        except (OSError, http.client.HTTPException) as e:
            with lock:
                errors.append(f"{type(e).__name__}: {e}")
            return
        with lock:
            lat.append((time.perf_counter() - t) * 1e3)
            rids.add(h.get("X-Request-Id", ""))
            if code != 200 or body.get("request_id") != h.get("X-Request-Id"):
                errors.append(f"{code}: {str(body)[:200]}")

    # Every client's request queues for the model here (in flight up to the client count): 0 busy replies.
    def concurrently(n: int) -> None:
        """`n` requests from `clients` threads at once (the last ones take the remainder)."""
        share = [n // clients + (i < n % clients) for i in range(clients)]
        threads = [threading.Thread(target=lambda k=k: [one() for _ in range(k)]) for k in share]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=600)
        assert not any(t.is_alive() for t in threads), "a client hung"

    with serve(table_bundle, tmp_path, "--max-in-flight", str(clients)) as srv:
        # The first requests come from as many threads as the rest, so the baseline RSS already holds
        # what concurrency costs once (a malloc arena per thread); growth after it would be a leak.
        concurrently(warm)
        rss_warm = srv.rss_kb()
        t0 = time.perf_counter()
        concurrently(clients * per_client)
        wall = time.perf_counter() - t0
        concurrent_lat = lat[warm:]
        concurrently(max(total - len(lat) - len(errors), 0))
        rss_end = srv.rss_kb()
        code, _, m = request(srv.port, "GET", "/v1/metrics")
    assert errors == [], errors[:5]
    assert len(lat) == total and len(rids) == total and "" not in rids  # a distinct id on every response
    assert code == 200 and m["act_requests"] == total and m["refusals"] == {}
    assert rss_end <= 1.10 * rss_warm, (rss_warm, rss_end)
    logged = [ln for ln in srv.log.read_text().splitlines() if ln.strip()]
    assert logged and all(" rid=" in ln for ln in logged), [ln for ln in logged if " rid=" not in ln][:3]
    assert sum(f"rid={r} " in "\n".join(logged) for r in list(rids)[:50]) == min(50, len(rids))
    report.add(Row(
        key="serve-load", section="9",
        fault_class=f"serve under load: {warm} requests from {clients} threads (RSS baseline), {clients} concurrent clients x "
        f"{per_client} requests of POST /v1/act (tiny bundle, 2-D, --threads 1), then up to {total} in all",
        trials=total, ok=total - len(errors), lost=f"errors 0; RSS after {total} requests {rss_end / 1024:.1f} MiB vs "
        f"{rss_warm / 1024:.1f} MiB after {warm} ({100 * (rss_end / rss_warm - 1):+.1f}%)",
        test="tests/reliability/test_serve.py::test_serve_under_load",
        detail=f"concurrent phase: {len(concurrent_lat)} requests in {wall:.1f} s ({len(concurrent_lat) / wall:.1f} req/s), "
        f"client latency p50 {pct(concurrent_lat, 50):.0f} ms, p99 {pct(concurrent_lat, 99):.0f} ms; server p50/p99 over its "
        f"last {m['latency_ms']['window']}: {m['latency_ms'].get('p50')}/{m['latency_ms'].get('p99')} ms; load average "
        f"{load0} before, {loadavg()} after (shared machine)",
    ))


# --- saturation -------------------------------------------------------------------------------------


def test_serve_saturation(table_bundle, payload, tmp_path, report):
    clients = size(16, 64)
    in_flight = 2 if not FULL else 4
    results: list[tuple[int, dict]] = []
    failures: list[str] = []
    health: list[tuple[int, float]] = []
    lock = threading.Lock()
    stop = threading.Event()
    go = threading.Barrier(clients + 1)

    rounds = size(3, 25)

    def client() -> None:
        go.wait(timeout=60)
        for _ in range(rounds):  # back to back, ignoring Retry-After: the pressure lasts
            try:
                code, h, _ = request(srv.port, "POST", "/v1/act", payload, timeout=120)
                with lock:
                    results.append((code, h))
            except (OSError, http.client.HTTPException) as e:
                with lock:
                    failures.append(f"{type(e).__name__}: {e}")

    def poll_health() -> None:
        deadline = time.monotonic() + 300
        while not stop.is_set() and time.monotonic() < deadline:
            t = time.perf_counter()
            try:
                code, _, _ = request(srv.port, "GET", "/v1/health", timeout=10)
            except (OSError, http.client.HTTPException):
                code = -1
            health.append((code, time.perf_counter() - t))
            stop.wait(0.05)

    with serve(table_bundle, tmp_path, "--max-in-flight", str(in_flight)) as srv:
        poller = threading.Thread(target=poll_health)
        poller.start()
        workers = [threading.Thread(target=client) for _ in range(clients)]
        for w in workers:
            w.start()
        go.wait(timeout=60)
        for w in workers:
            w.join(timeout=300)
        stop.set()
        poller.join(timeout=30)
        hung = sum(w.is_alive() for w in workers)
        _, _, m = request(srv.port, "GET", "/v1/metrics")
    codes = [c for c, _ in results]
    busy = [h for c, h in results if c == 503]
    assert hung == 0 and failures == [], (hung, failures[:3])
    assert set(codes) <= {200, 503} and codes.count(200) >= 1 and busy, codes
    assert all(int(h["Retry-After"]) >= 1 for h in busy)
    assert health and all(c == 200 for c, _ in health), [c for c, _ in health if c != 200][:5]
    within = sum(t <= 1.0 for _, t in health)
    report.add(Row(
        key="serve-saturation", section="9",
        fault_class=f"serve saturation: {clients} clients POST /v1/act at once, {rounds} requests each back to back, against "
        f"--max-in-flight {in_flight}; GET /v1/health polled every 50 ms throughout",
        trials=clients * rounds, ok=len(results),
        lost=f"hung 0; answered 200: {codes.count(200)}, 503 + Retry-After: {len(busy)}",
        test="tests/reliability/test_serve.py::test_serve_saturation",
        detail=f"health answered {len(health)}/{len(health)} (all 200), within 1 s {within}/{len(health)}, slowest "
        f"{max(t for _, t in health) * 1e3:.0f} ms; server counted busy refusals {m['refusals'].get('busy', 0)}; "
        f"load average {loadavg()} (shared machine)",
    ))


# --- starvation by stalled clients -----------------------------------------------------------------------


def test_serve_starvation(table_bundle, payload, tmp_path, report):
    stalled_n, max_conn, read_timeout = size(24, 200), size(8, 32), 2.0
    socks: list[socket.socket] = []
    served: list[int] = []
    attempts = 0
    with serve(table_bundle, tmp_path, "--max-connections", str(max_conn), "--read-timeout", str(read_timeout)) as srv:
        assert request(srv.port, "POST", "/v1/act", payload)[0] == 200
        base = srv.threads()
        peak = base
        for i in range(stalled_n):
            s = socket.create_connection((HOST, srv.port), timeout=5)
            if i % 3 == 1:
                s.sendall(b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: 50000000\r\n\r\n{")  # a body that never comes
            elif i % 3 == 2:
                s.sendall(b"GET /v1/hea")  # a request line cut short
            socks.append(s)  # i % 3 == 0: connects and says nothing
            if i % 10 == 0:
                peak = max(peak, srv.threads())
        # Real requests while the stalled clients hold every slot: retried on 503 (Retry-After) until served.
        deadline = time.monotonic() + 20 * read_timeout
        for _ in range(size(3, 10)):
            while time.monotonic() < deadline:
                attempts += 1
                peak = max(peak, srv.threads())
                try:
                    code, h, _ = request(srv.port, "POST", "/v1/act", payload, timeout=30)
                except (ConnectionError, http.client.HTTPException):
                    code, h = -1, {}
                if code == 200:
                    served.append(code)
                    break
                time.sleep(min(float(h.get("Retry-After", 0.5)), read_timeout))
        time.sleep(read_timeout + 1.0)  # every stalled client is past its deadline now
        after = srv.threads()
        _, _, m = request(srv.port, "GET", "/v1/metrics")
        for s in socks:
            s.close()
    assert len(served) == size(3, 10), (len(served), attempts)
    # One thread per open connection at most: the stalled clients never pushed past the bound.
    assert peak <= base + max_conn + 1, (base, peak, max_conn)
    assert after <= base + 1, (base, after)  # their threads were freed
    assert m["refusals"].get("read_timeout", 0) + m["refusals"].get("connections_full", 0) >= stalled_n - max_conn
    report.add(Row(
        key="serve-starvation", section="9",
        fault_class=f"serve starvation: {stalled_n} stalled clients (silent, a cut request line, a 50 MB body that never comes) "
        f"against --max-connections {max_conn} --read-timeout {read_timeout:g}, real requests meanwhile",
        trials=stalled_n, ok=stalled_n,
        lost=f"real requests served {len(served)}/{len(served)} (in {attempts} attempts, 503s retried after Retry-After)",
        test="tests/reliability/test_serve.py::test_serve_starvation",
        detail=f"server threads: {base} idle, peak {peak} (bound {base} + {max_conn}), {after} after the deadline; dropped for the "
        f"read deadline {m['refusals'].get('read_timeout', 0)}, refused at accept (connections full) "
        f"{m['refusals'].get('connections_full', 0)}",
    ))


# --- authentication -----------------------------------------------------------------------------------


def test_serve_bearer_token(table_bundle, payload, tmp_path, report):
    token = "s3cr3t-" + "x" * 24
    tf = tmp_path / "token"
    tf.write_text(token + "\n")
    cases = 0
    with serve(table_bundle, tmp_path, "--token-file", str(tf)) as srv:
        for headers in ({}, {"Authorization": "Bearer " + token[:-1] + "y"}, {"Authorization": "Basic " + token},
                        {"Authorization": "Bearer"}, {"Authorization": token}):
            for method, path, body in (("GET", "/v1/health", None), ("GET", "/v1/metrics", None), ("POST", "/v1/act", payload)):
                code, h, b = request(srv.port, method, path, body, headers)
                assert code == 401 and h["WWW-Authenticate"].startswith("Bearer") and b["request_id"] == h["X-Request-Id"], (headers, code)
                cases += 1
        ok = {"Authorization": "Bearer " + token}
        assert request(srv.port, "GET", "/v1/health", None, ok)[0] == 200
        assert request(srv.port, "POST", "/v1/act", payload, ok)[0] == 200
        _, _, m = request(srv.port, "GET", "/v1/metrics", None, ok)
    assert m["refusals"]["unauthorised"] == cases
    # A non-loopback bind without a token refuses to start, in one line, before touching the bundle.
    for host in ("0.0.0.0", "192.168.1.20", "::", "robot-pc.local"):
        r = subprocess.run([sys.executable, "-m", "iga_jax.cli", "serve", "--bundle", str(tmp_path / "no-such-bundle"),
                            "--host", host, "--port", "0"], cwd=ROOT, capture_output=True, text=True, timeout=120)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "--token-file" in lines[0] and "loopback" in lines[0], r.stderr
        cases += 1
    (tmp_path / "short").write_text("abc")
    r = subprocess.run([sys.executable, "-m", "iga_jax.cli", "serve", "--bundle", str(table_bundle), "--token-file",
                        str(tmp_path / "short")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "at least 16" in r.stderr, r.stderr
    cases += 1
    report.add(Row(
        key="serve-auth", section="9",
        fault_class="serve authentication: missing, wrong (last character), wrong scheme, empty and bare tokens on every route; "
        "a non-loopback --host without --token-file; a short token",
        trials=cases, ok=cases, lost="none: 401 (WWW-Authenticate: Bearer) every time; the server refused to start without a token",
        test="tests/reliability/test_serve.py::test_serve_bearer_token",
        detail="the comparison is hmac.compare_digest (test_token_comparison_is_constant_time)",
    ))


def test_token_comparison_is_constant_time(monkeypatch):
    """Structural, not timed: the token goes through hmac.compare_digest, and no `==`/`!=` in
    deploy/serve.py ever has the token (or the client's value) as an operand."""
    from iga_jax.deploy import serve

    seen = []
    real = serve.hmac.compare_digest

    def spy(a, b):
        seen.append((a, b))
        return real(a, b)

    monkeypatch.setattr(serve.hmac, "compare_digest", spy)
    token = "t" * 20
    assert serve.check_token(f"Bearer {token}", token) and not serve.check_token(f"Bearer {token}x", token)
    assert not serve.check_token(None, token) and not serve.check_token(f"Basic {token}", token)
    assert len(seen) == 4 and all(b == token.encode() for _, b in seen)
    tree = ast.parse(Path(serve.__file__).read_text())
    secret = {"token", "given"}
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and any(isinstance(op, ast.Eq | ast.NotEq | ast.Is | ast.IsNot) for op in node.ops):
            names = {n.id for x in [node.left, *node.comparators] for n in ast.walk(x) if isinstance(n, ast.Name)}
            if names & secret and not all(isinstance(c, ast.Constant) and c.value is None for c in node.comparators):
                bad.append(ast.unparse(node))
    assert bad == [], bad
    # The handler authorises through check_token only.
    assert "check_token(self.headers.get(\"Authorization\"), token)" in Path(serve.__file__).read_text()


@pytest.mark.skipif(not hasattr(os, "getpid"), reason="posix")
def test_request_ids_on_errors_from_http_server_itself(table_bundle, tmp_path):
    """Even http.server's own error replies (a garbage request line) are JSON with a request id."""
    with serve(table_bundle, tmp_path) as srv:
        s = socket.create_connection((HOST, srv.port), timeout=10)
        s.sendall(b"BLAH\r\n\r\n")
        data = b""
        while chunk := s.recv(4096):
            data += chunk
        s.close()
        head, _, body = data.partition(b"\r\n\r\n")
        assert b" 400 " in head.split(b"\r\n")[0] and b"X-Request-Id: " in head
        assert json.loads(body)["request_id"] in head.decode()
        code, h, b = request(srv.port, "GET", "/v1/nowhere", headers={"X-Request-Id": "robot-7.step-42"})
        assert code == 404 and h["X-Request-Id"] == b["request_id"] == "robot-7.step-42"
        code, h, b = request(srv.port, "POST", "/v1/act", b"{not json")
        assert code == 400 and len(h["X-Request-Id"]) == 16
    assert "robot-7.step-42" in srv.log.read_text()

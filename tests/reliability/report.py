"""The figures of the reliability suite, collected by the tests and written to docs/RELIABILITY.md.

Every test in tests/reliability/ records one row per fault class it exercised: how many faults it
injected, how many were detected (corruption, bad input) or survived (pre-emption), and what was
lost. The full run (`make reliability`, IGA_RELIABILITY=full) merges its rows into
docs/reliability.json and renders docs/RELIABILITY.md from it; the light run in `make test`
records nothing, so the document always shows full-run figures.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FULL = os.environ.get("IGA_RELIABILITY", "").lower() == "full"
JSON_PATH = ROOT / "docs" / "reliability.json"
MD_PATH = ROOT / "docs" / "RELIABILITY.md"


def size(light: int, full: int) -> int:
    """A trial count: `light` in `make test`, `full` under IGA_RELIABILITY=full."""
    return full if FULL else light


@dataclasses.dataclass
class Row:
    key: str  # stable id, e.g. "train-preemption"
    fault_class: str  # what was injected
    trials: int  # faults injected (or inputs tried)
    ok: int  # faults detected or survived
    lost: str  # data lost, in words ("none", "0 samples", ...)
    test: str  # pytest node id in tests/reliability
    detail: str = ""  # one line: what "ok" means here, extra figures
    section: str = ""  # the numbered class of docs/RELIABILITY.md (1-8)


class Report:
    def __init__(self) -> None:
        self.rows: list[Row] = []
        self.hashes: dict[str, dict[str, str]] = {}

    def add(self, row: Row) -> None:
        self.rows.append(row)

    def add_hashes(self, name: str, hashes: dict[str, str]) -> None:
        self.hashes[name] = dict(hashes)

    def write(self) -> None:
        if not FULL or not (self.rows or self.hashes):
            return
        old = json.loads(JSON_PATH.read_text()) if JSON_PATH.exists() else {"rows": [], "hashes": {}}
        rows = {r["key"]: r for r in old.get("rows", [])}
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
        for r in self.rows:
            rows[r.key] = {**dataclasses.asdict(r), "when": stamp}
        hashes = self.hashes or old.get("hashes", {})  # the latest run's list replaces the old one
        data = {"rows": sorted(rows.values(), key=lambda r: (r["section"], r["key"])), "hashes": hashes}
        from iga_jax import io

        io.atomic_write_json(JSON_PATH, data)
        io.atomic_write_text(MD_PATH, render(data))


_INTRO = """# Reliability

Figures from the fault-injection suite in `tests/reliability/`, full run (`make reliability`, i.e.
`IGA_RELIABILITY=full pytest tests/reliability`) on a 2-core Sapphire Rapids Xeon, shared, noisy.
`make test` runs the same tests with a few trials each. This file and `docs/reliability.json` are
written by `tests/reliability/report.py` at the end of a full run; do not edit them by hand.

*trials*: faults injected (kills, corrupted files, hostile inputs). *ok*: faults detected (named in
a one-line error, the job refusing to start) or survived (the job resumed and its result equals an
uninterrupted run's). *data lost*: what was gone after recovery.
"""

_NOTES = """
## What the rows promise

- **Pre-emption** (training, cache building): SIGKILL at random points, including inside a
  checkpoint save (fault hook `IGA_FAULT_KILL_IN_SAVE=STEP:write|seal` in `train/checkpoint.py`)
  and before or after each file write of a cache shard. After the rerun, the final params and the
  loss log equal an uninterrupted run bit for bit; the cache verifies, with the exact sample count
  and no duplicates. A checkpoint step is committed by its seal (`iga_sha256.json`, sha256 of
  every file, written after orbax commits); a step without a seal is never restored.
- **Corruption**: a flipped byte, a truncation or a deleted file/shard in a feature cache, a
  checkpoint or a bundle is detected by size or sha256 and named in the error, and the job
  refuses to start. Deleting a checkpoint's seal is the one exception by design: the step then
  looks like an interrupted save, and the resume goes back to the previous sealed step.
  The cache manifest carries a hash of itself (`manifest_sha256`), and so does a bundle's
  `model_card.json` (`card_sha256`, over its canonical JSON, and the file must be byte for byte
  what the export wrote), so a flipped byte there, a recorded metric included, is caught too;
  a card from before the seal is refused with "re-export the bundle".
- **Disk full**: a tmpfs of a few hundred kB (mounted by the test; skipped without root) fills
  up; the write fails with one `DiskFullError` line (exit 19) and the previous checkpoint and
  cache still verify. After space is freed, a resumed run ends equal to an uninterrupted one.
  stderr is exactly that one line: orbax's and tensorboardX's writer-thread tracebacks about
  the same full disk are folded into it (`train/writers.py` `quiet_writer_threads`, counted).
- **Untrusted files**: no module in the package can load a pickle (AST scan), and an object
  array planted in a cache shard is refused without running its payload. A bundle file that
  differs from its hash in `model_card.json` is refused, and so is an ONNX file whose input
  names or fixed shapes differ from the card even when its hash was updated to match.
- **Hostile controller inputs**: in the mixed test each hypothesis case combines several inputs
  (image, depth, camera file, instruction, scene file), most of them hostile, so most cases end
  in a refusal. In the single-field test each case holds exactly one hostile field and keeps the
  rest valid, so most cases reach the action geometry (counted by a spy around
  deploy/geometry/). Every emitted action is re-checked in the test, apart from
  deploy/safety.py: finite numbers, inside the workspace (3-D) or image (2-D), grasp width <=
  the gripper's stroke, grasp angle in [-90, 90), push length exactly the configured one and
  horizontal.
- **LLM endpoint**: the planner gives up within its configured timeout and retries, falls back
  to the rules planner and marks `fallback` (and its reason) in the result and in action.json.
- **Determinism**: the same seeds give byte-identical caches and identical trained params and
  losses; the hashes are listed below.
- **`iga serve`** (127.0.0.1 only): the stdlib http.server, kept on purpose: one request is
  one model step under a lock (tens of ms to seconds), so the server's own overhead is noise
  next to it and the robot PC needs no extra dependency. What it lacked is bounded now: a
  total read deadline per request (`--read-timeout`, enforced by a reaper thread, so a client
  trickling bytes is dropped too), one thread per connection up to `--max-connections` (past
  it an immediate 503 from the accept loop), `--max-in-flight` model requests (past it 503 +
  Retry-After), a request id in every reply and log line, `GET /v1/metrics`, and a bearer token
  (`--token-file`, hmac.compare_digest) that a non-loopback `--host` requires. Latencies are
  measured, never asserted (shared machine); RSS and counts are asserted.
"""


# Every row the suite can produce; rows without a full-run figure yet are listed under "Gaps".
EXPECTED = {
    "train-preemption": "1: SIGKILL of `iga train`, in and out of checkpoint saves",
    "cache-build-preemption": "2: SIGKILL of `iga cache build`",
    "cache-preemption-writes": "2: SIGKILL at every write of a cache build",
    "data-synth-preemption": "2: SIGKILL of `iga data synth`",
    "corruption-cache": "3: feature cache corruption",
    "corruption-checkpoint": "3: checkpoint corruption",
    "corruption-bundle": "3: export bundle corruption (needs the bundle)",
    "corruption-card": "3: model_card.json flipped bytes (card_sha256)",
    "disk-full-cache": "4: disk full, cache",
    "disk-full-checkpoint": "4: disk full, checkpoint save",
    "disk-full-training": "4: disk full, training then resume",
    "controller-fuzz": "5: hostile controller inputs (needs `iga control`)",
    "controller-fuzz-single": "5: one hostile controller field per case",
    "llm-endpoint": "6: misbehaving LLM endpoint (needs the LLM planner)",
    "untrusted-pickle-scan": "7: no pickle in the package",
    "untrusted-pickle-cache": "7: pickle planted in a cache",
    "untrusted-bundle-io": "7: tampered bundle, ONNX with unexpected I/O (needs the bundle)",
    "determinism": "8: same seeds, same artefacts",
    "serve-load": "9: iga serve under load",
    "serve-saturation": "9: iga serve saturation",
    "serve-starvation": "9: iga serve starvation by stalled clients",
    "serve-auth": "9: iga serve bearer token",
}

_GAPS = """
## Known gaps

- A tensorboardX writer thread that fails on the full disk after the CLI has printed its line
  is silenced (it is an echo of that error) but no longer counted in the line.
- `iga serve`: a stalled client holds a connection slot until its read deadline; with every
  slot held, real clients get an immediate 503 + Retry-After and are served once the deadline
  frees the slots (row 9, starvation), not at once.
"""


def render(data: dict) -> str:
    lines = [_INTRO, "| # | fault class | trials | detected / survived | data lost | test (command) |", "|---|---|---|---|---|---|"]
    for r in data["rows"]:
        cmd = f"`IGA_RELIABILITY=full .venv/bin/python -m pytest -q {r['test']}`"
        frac = f"{r['ok']}/{r['trials']}" + (f" ({100 * r['ok'] / r['trials']:.0f}%)" if r["trials"] else "")
        detail = f"<br>{r['detail']}" if r.get("detail") else ""
        lines.append(f"| {r['section']} | {r['fault_class']}{detail} | {r['trials']} | {frac} | {r['lost']} | {cmd} |")
    lines.append(_NOTES)
    missing = [desc for key, desc in EXPECTED.items() if key not in {r["key"] for r in data["rows"]}]
    gaps = _GAPS + "".join(f"- No full-run figure yet for {d} (not in the tree, or not passing, when the suite last ran).\n" for d in missing)
    lines.append(gaps)
    if data.get("hashes"):
        lines.append("## Determinism: artefact hashes (sha256, first 16 hex digits) of two runs with the same seeds\n")
        lines.append("| artefact | run A | run B |")
        lines.append("|---|---|---|")
        for name, h in data["hashes"].items():
            lines.append(f"| {name} | `{h.get('a', '')}` | `{h.get('b', '')}` |")
        lines.append("")
    return "\n".join(lines) + "\n"

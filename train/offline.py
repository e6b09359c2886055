"""The offline-metrics file `iga eval --report DIR --name N` writes: DIR/offline.json, format
`iga-offline-eval` v1, one entry per run name (docs/EVAL.md), and its "Offline metrics" markdown
section, which the closed-loop report (closedloop/report.py) includes when it is there.

It imports no jax: the report side reads it without the training stack.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from iga_jax import io
from iga_jax.errors import InputError

OFFLINE_FILE = "offline.json"
OFFLINE_FORMAT = "iga-offline-eval"
OFFLINE_VERSION = 1


def read_offline(report: str | Path) -> dict[str, Any] | None:
    """DIR/offline.json, or None when there is none; a damaged one is an error, not an empty file."""
    path = Path(report) / OFFLINE_FILE
    if not path.exists():
        return None
    doc = io.read_json(path, InputError, hint="; remove it to start the offline metrics afresh")
    if not isinstance(doc, dict) or doc.get("format") != OFFLINE_FORMAT or not isinstance(doc.get("runs"), dict):
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise InputError(f"{path}: format: expected {OFFLINE_FORMAT!r} with a 'runs' object, found {found!r}")
    if doc.get("version") != OFFLINE_VERSION:
        raise InputError(f"{path}: version: expected {OFFLINE_VERSION}, found {doc.get('version')!r}")
    return doc


def write_offline(report: str | Path, name: str, entry: dict[str, Any]) -> Path:
    """Add (or replace) run `name` in DIR/offline.json, keeping the other runs; atomic and locked."""
    import fcntl

    report = Path(report)
    report.mkdir(parents=True, exist_ok=True)
    # Two `iga eval --report DIR` at once must not lose each other's entries: read-merge-write under a lock.
    with open(report / ".offline.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        doc = read_offline(report) or {"format": OFFLINE_FORMAT, "version": OFFLINE_VERSION, "runs": {}}
        doc["runs"] = {**doc["runs"], name: entry}
        io.atomic_write_json(report / OFFLINE_FILE, doc)
    return report / OFFLINE_FILE


def _label(row: str) -> str:
    if "-object/" in row:
        o, i = row.split("/")
        return f"{o.removesuffix('-object')} objects, {i.removesuffix('-instruction')} instructions"
    if row.startswith("intent:"):
        return f"intent {row.removeprefix('intent:')}"
    return row if row == "all" else f"split {row}"


def _num(x: Any, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def offline_table(entry: dict[str, Any]) -> str:
    """One run's rows (all, splits, seen/unseen groups) as a markdown table."""
    lines = ["| group | n | KLD↓ | SIM↑ | NSS↑ | top-1↑ | sensitivity↑ |", "|---|---|---|---|---|---|---|"]
    for row, m in entry["groups"].items():
        pairs = m.get("sensitivity_pairs") or 0
        sens = "–" if not pairs or m.get("instruction_sensitivity") is None else f"{m['instruction_sensitivity']:.3f} ({pairs} pairs)"
        lines.append(f"| {_label(row)} | {m['n']} | {_num(m['kld'])} | {_num(m['sim'])} | {_num(m['nss'])} | {_num(m['top1_hit'])} | {sens} |")
    return "\n".join(lines)


def offline_section(report: str | Path) -> str:
    """The "Offline metrics" markdown section from DIR/offline.json ("" when there is none)."""
    doc = read_offline(report)
    if not doc or not doc["runs"]:
        return ""
    md = [
        "## Offline metrics",
        "",
        "Each run's latest checkpoint on a feature cache (`iga eval --report`): rows are all evaluated samples, each split, "
        "and each group of seen/unseen objects × seen/unseen instructions present in the cache. KLD (lower is better), "
        "SIM, NSS and top-1 hit (the argmax pixel inside the instructed part) are means over the row's samples; "
        "sensitivity is mean TV(predictions) / mean TV(ground truth) over pairs of samples on one image with different "
        "targets, both in the row (– : no such pair). Definitions: docs/EVAL.md, `iga_jax/metrics.py`.",
        "",
    ]
    for name, e in doc["runs"].items():
        md += [
            f"### {name}",
            "",
            f"run `{e['run']}` (config {e.get('config', '?')}, step {e['step']}) on cache `{e['cache']}`, splits {', '.join(e['splits'])}.",
            "",
            offline_table(e),
            "",
        ]
    return "\n".join(md) + "\n"

"""Development draws and report draws of the evaluation scenes (`--eval-seed S`).

    python -m iga_jax.closedloop.draws [--commit HASH] [--n 3]

Development draws are the ones tuned on: every decision about the recipe, the controller or the
executor so far was made looking at them, so a figure measured on them flatters the code. Report
draws are the ones final figures are quoted on. Nobody picks them: their seeds are a pure function
of the commit being measured (sha256 of the commit hash), in a range that holds no development draw,
so they are new to every commit and a commit cannot be tuned to its own report draws without
changing them. docs/EVAL.md ("Development draws") quotes DEVELOPMENT_DRAWS; a test checks that the
two agree.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import subprocess
import sys
from pathlib import Path

# --eval-seed values looked at while tuning (docs/EVAL.md "Development draws" says where each was
# used). The six paper scenes (no --eval-seed) are development scenes too.
DEVELOPMENT_DRAWS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13)
# Report-draw seeds lie in [REPORT_LOW, REPORT_HIGH): far above any hand-typed seed, inside int32
# so every numpy and JSON consumer takes them.
REPORT_LOW, REPORT_HIGH = 1_000_000, 2**31 - 1
N_REPORT_DRAWS = 3

_HASH = re.compile(r"^[0-9a-f]{7,64}$")


def report_draws(commit: str, n: int = N_REPORT_DRAWS) -> list[int]:
    """The n report-draw seeds of a commit: sha256(commit:i) mapped into [REPORT_LOW, REPORT_HIGH),
    skipping development draws and repeats (counter i goes on until n distinct seeds are found)."""
    c = commit.strip().lower()
    if not _HASH.match(c):
        raise ValueError(f"commit: expected a hex commit hash (7-64 digits), found {commit!r}")
    if n < 1:
        raise ValueError(f"n: expected at least 1 report draw, found {n}")
    out: list[int] = []
    i = 0
    while len(out) < n:
        h = int.from_bytes(hashlib.sha256(f"iga-report-draw:{c}:{i}".encode()).digest()[:8], "big")
        s = REPORT_LOW + h % (REPORT_HIGH - REPORT_LOW)
        if s not in DEVELOPMENT_DRAWS and s not in out:
            out.append(s)
        i += 1
    return out


def head_commit(repo: str | Path | None = None) -> str:
    """`git rev-parse HEAD` of the checkout this file is in (or `repo`); a one-line error without git."""
    cwd = Path(repo) if repo else Path(__file__).resolve().parents[1]
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise RuntimeError(f"git rev-parse HEAD in {cwd}: {e} (give the commit with --commit)") from None
    if r.returncode != 0:
        raise RuntimeError(f"git rev-parse HEAD in {cwd}: {r.stderr.strip() or 'failed'} (give the commit with --commit)")
    return r.stdout.strip()


def is_dirty(repo: str | Path | None = None) -> bool:
    """Whether tracked files differ from HEAD: figures from such a tree are not of the commit named."""
    cwd = Path(repo) if repo else Path(__file__).resolve().parents[1]
    r = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd, capture_output=True, text=True, timeout=30)
    return r.returncode == 0 and bool(r.stdout.strip())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m iga_jax.closedloop.draws", description=__doc__.split("\n\n")[0])
    ap.add_argument("--commit", default=None, help="commit hash (default: git rev-parse HEAD of this checkout)")
    ap.add_argument("--n", type=int, default=N_REPORT_DRAWS, help="how many report draws")
    a = ap.parse_args(argv)
    try:
        commit = a.commit or head_commit()
        seeds = report_draws(commit, a.n)
    except (ValueError, RuntimeError) as e:
        print(f"iga_jax.closedloop.draws: error: {e}", file=sys.stderr)
        return 2
    print(f"commit {commit}: report draws --eval-seed {' '.join(map(str, seeds))} (development draws: {', '.join(map(str, DEVELOPMENT_DRAWS))})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

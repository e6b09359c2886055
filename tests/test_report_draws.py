"""Report draws: a pure function of the commit, new per commit, never a development draw; docs/EVAL.md
lists the same development draws as the code."""

from __future__ import annotations

import hashlib
import re
import subprocess
from pathlib import Path

import pytest

from iga_jax.closedloop import draws

ROOT = Path(__file__).resolve().parents[1]


def _commits(k: int) -> list[str]:
    return [hashlib.sha1(f"commit {i}".encode()).hexdigest() for i in range(k)]


def test_pure_function_of_the_commit():
    c = "a291cd6" + "0" * 33
    a = draws.report_draws(c)
    assert a == draws.report_draws(c) == draws.report_draws(c.upper() + "\n")
    assert len(a) == draws.N_REPORT_DRAWS == len(set(a))
    # The first n of a longer list are the same draws: asking for more adds draws, it does not reshuffle.
    assert draws.report_draws(c, 6)[:3] == a
    assert all(isinstance(s, int) and draws.REPORT_LOW <= s < draws.REPORT_HIGH for s in draws.report_draws(c, 6))


def test_differ_across_commits_and_never_a_development_draw():
    seen = [tuple(draws.report_draws(c, 4)) for c in _commits(300)]
    assert len(set(seen)) == len(seen)
    flat = [s for t in seen for s in t]
    assert not set(flat) & set(draws.DEVELOPMENT_DRAWS)
    # Spread over the range rather than bunched: the draws of 300 commits fill all ten deciles.
    width = (draws.REPORT_HIGH - draws.REPORT_LOW) / 10
    assert {int((s - draws.REPORT_LOW) // width) for s in flat} == set(range(10))


def test_a_development_draw_is_skipped(monkeypatch):
    # Make the first hash of a commit land on a development draw: it must be skipped, not returned.
    c = _commits(1)[0]
    first = draws.report_draws(c, 1)[0]
    monkeypatch.setattr(draws, "DEVELOPMENT_DRAWS", (*draws.DEVELOPMENT_DRAWS, first))
    again = draws.report_draws(c, 3)
    assert first not in again and len(set(again)) == 3


@pytest.mark.parametrize("bad", ["", "HEAD", "xyz1234", "12345"])
def test_bad_commit_is_refused(bad):
    with pytest.raises(ValueError, match="commit"):
        draws.report_draws(bad)


def test_eval_md_lists_the_development_draws():
    text = (ROOT / "docs" / "EVAL.md").read_text()
    m = re.search(r"\*\*Development draws\*\*: the six paper scenes \(no `--eval-seed`\) and\s+`--eval-seed` ([0-9, ]+) \(`DEVELOPMENT_DRAWS`", text)
    assert m, "docs/EVAL.md: the 'Development draws' line is missing or reworded"
    assert tuple(int(x) for x in m.group(1).split(",")) == draws.DEVELOPMENT_DRAWS


def test_tests_and_docs_use_only_development_draws():
    # Every --eval-seed a test or a doc names is a development draw: a draw used anywhere in the
    # repository has been looked at, so it must be on the list.
    used = set()
    for p in [*ROOT.glob("tests/**/*.py"), *ROOT.glob("docs/*.md"), ROOT / "README.md", ROOT / "Makefile"]:
        if p.name == "test_report_draws.py":
            continue
        t = p.read_text(errors="replace")
        seeds = {int(x) for x in re.findall(r"--eval-seed[\"', ]+(\d+)", t)}
        seeds |= {int(x) for x in re.findall(r"eval_seed=(\d+)", t)}
        # A figure quoted on a commit's report draws names that commit in full: those seeds are its
        # report draws (measured once, after the code was frozen), not draws anyone picked.
        quoted = {s for c in re.findall(r"\b[0-9a-f]{40}\b", t) for s in draws.report_draws(c)}
        used |= seeds - quoted
    assert used and used <= set(draws.DEVELOPMENT_DRAWS), sorted(used - set(draws.DEVELOPMENT_DRAWS))


def test_head_wrapper_reads_git(tmp_path):
    r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip("not a git checkout")
    assert draws.head_commit() == r.stdout.strip()
    with pytest.raises(RuntimeError, match="--commit"):
        draws.head_commit(tmp_path)
    assert draws.main(["--commit", r.stdout.strip()]) == 0
    assert draws.main(["--commit", "nope"]) == 2

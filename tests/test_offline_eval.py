"""`iga eval --report DIR`: offline metrics per split and per seen/unseen group, into DIR/offline.json and report.md."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from iga_jax.cache import CacheWriter, FeatureCache
from tests.conftest import iga

# How the val images of the tiny synthetic cache are tagged (image k, by k % 4): both samples in
# one group (so the group has instruction pairs), split over two groups (so neither gets a pair),
# or untagged (counted in "all" and their split only). Odd images go to split "test".
SS, UU, SU, US = ("seen", "seen"), ("unseen", "unseen"), ("seen", "unseen"), ("unseen", "seen")
PLAN = {0: (SS, SS), 1: (UU, UU), 2: (SU, US), 3: (("unknown", "unknown"),) * 2}
GROUPS = {"seen-object/seen-instruction", "unseen-object/unseen-instruction", "seen-object/unseen-instruction", "unseen-object/seen-instruction"}


def _tags(k: int, j: int) -> dict[str, str]:
    o, i = PLAN[k % 4][j]
    return {"object_split": o, "instruction_split": i, "split": "test" if k % 2 else "val"}


@pytest.fixture(scope="module")
def tagged_cache(tmp_path_factory, tiny_cache) -> Path:
    """The tiny cache's val samples, re-tagged by PLAN, written through CacheWriter as a builder would."""
    src = FeatureCache(tiny_cache)
    out = tmp_path_factory.mktemp("tagged") / "cache"
    idx = src.indices("val")
    images = sorted(set(src.meta("image_id")[idx].tolist()))
    seen_in_image: dict[str, int] = {}
    with CacheWriter(out, encoders=src.encoders, shapes=src.shapes, shard_size=48) as w:
        for s in src.iter_samples():
            if s["split"] != "val":
                continue
            img = s["image_id"]
            j = seen_in_image.get(img, 0)
            seen_in_image[img] = j + 1
            w.add(**{**s, **_tags(images.index(img), j)})
    return out


@pytest.fixture(scope="module")
def run(tmp_path_factory, tiny_cache) -> Path:
    from tests.bundles import tiny_run

    return tiny_run(tmp_path_factory.mktemp("run") / "run", tiny_cache)


def _direct(run: Path, cache: Path, mask_of) -> dict:
    """metrics.summarize over the samples `mask_of(cache)` selects, predicted one at a time: no grouping code involved."""
    from iga_jax import metrics
    from iga_jax.train.evaluate import load_run

    _, model, _ = load_run(run)
    c = FeatureCache(cache)
    sel = np.flatnonzero(mask_of(c))
    samples = [c[int(i)] for i in sel]
    preds = np.asarray(model(np.stack([s["vision"] for s in samples]).astype(np.float32), np.stack([s["text"] for s in samples]).astype(np.float32)))
    return metrics.summarize(metrics.softmax_map(preds), np.stack([s["target"].astype(np.float32) for s in samples]),
                             np.stack([s["region"].astype(bool) for s in samples]), c.meta("image_id")[sel])


def _same(a: dict, b: dict) -> None:
    for k, v in b.items():
        got = a[k]
        if isinstance(v, float) and math.isnan(v):
            assert got is None, (k, got)
        else:
            assert got == pytest.approx(v, rel=1e-4, abs=1e-6), (k, got, v)


def test_tags_round_trip(tagged_cache):
    c = FeatureCache(tagged_cache)
    assert c.verify()["samples"] == 128
    g = c.manifest["groups"]
    assert g == {"seen-object/seen-instruction": 32, "unseen-object/unseen-instruction": 32, "seen-object/unseen-instruction": 16,
                 "unseen-object/seen-instruction": 16, "unknown-object/unknown-instruction": 32}
    # The manifest's counts are the shards' counts, and those are what the per-sample tags say.
    per_shard: dict[str, int] = {}
    for sh in c.manifest["shards"]:
        for k, v in sh["groups"].items():
            per_shard[k] = per_shard.get(k, 0) + v
    tags = [f"{o}-object/{i}-instruction" for o, i in zip(c.meta("object_split").tolist(), c.meta("instruction_split").tolist(), strict=True)]
    assert per_shard == g == {k: tags.count(k) for k in set(tags)}


def test_groups_equal_summarize_on_the_subset(run, tagged_cache):
    from iga_jax.train.evaluate import offline_eval

    e = offline_eval(run, tagged_cache)
    rows = e["groups"]
    assert list(rows) == ["all", "val", "test", "seen-object/seen-instruction", "seen-object/unseen-instruction",
                          "unseen-object/seen-instruction", "unseen-object/unseen-instruction"]
    assert {k: rows[k]["n"] for k in rows} == {"all": 128, "val": 64, "test": 64, "seen-object/seen-instruction": 32,
                                               "unseen-object/unseen-instruction": 32, "seen-object/unseen-instruction": 16,
                                               "unseen-object/seen-instruction": 16}
    # Groups whose images' two instructions fall in different groups have no pair: no sensitivity.
    assert rows["seen-object/unseen-instruction"]["sensitivity_pairs"] == 0 and rows["seen-object/unseen-instruction"]["instruction_sensitivity"] is None
    assert rows["seen-object/seen-instruction"]["sensitivity_pairs"] == 16 and rows["all"]["sensitivity_pairs"] == 64

    def tag(o, i):
        return lambda c: (c.meta("object_split") == o) & (c.meta("instruction_split") == i)

    _same(rows["unseen-object/unseen-instruction"], _direct(run, tagged_cache, tag("unseen", "unseen")))
    _same(rows["seen-object/unseen-instruction"], _direct(run, tagged_cache, tag("seen", "unseen")))
    _same(rows["test"], _direct(run, tagged_cache, lambda c: c.meta("split") == "test"))
    _same(rows["all"], _direct(run, tagged_cache, lambda c: np.ones(c.count, bool)))
    # The metrics differ between groups (a grouping that mixed samples up would not notice otherwise).
    assert rows["seen-object/seen-instruction"]["kld"] != rows["unseen-object/unseen-instruction"]["kld"]


def _closed_loop_results() -> dict:
    """A results.json as `iga eval sim` writes it (2 tasks of scene 1), to check the re-render."""
    task = {"method": "box-center-gt", "scene": 1, "success": True, "action": "grasp", "reason": "lifted", "task_id": "t00",
            "instruction": "pick up the mug", "part": "handle"}
    return {"format": "iga-sim-eval", "version": 1, "seed": 0, "methods": ["box-center-gt"], "scenes": [1], "tasks_per_scene": 2,
            "workers": 1, "criteria": {"grasp_lift_m": 0.05, "grasp_hold_s": 1.0, "push_min_move_m": 0.06, "push_max_angle_deg": 30.0,
                                       "push_closer_min_m": 0.02, "topple_deg": 30.0},
            "wall_s": 1.0, "tasks_per_s": 2.0, "median_task_s": 0.5,
            "results": [task, {**task, "task_id": "t01", "success": False, "reason": "slipped"}]}


def test_cli_report_writes_offline_json_and_renders(run, tagged_cache, tmp_path):
    from iga_jax.closedloop.report import render, write_report
    from iga_jax.train.evaluate import offline_eval
    from iga_jax.train.offline import write_offline

    rep = tmp_path / "report"
    eval_json = (run / "eval.json").read_text()
    write_report(_closed_loop_results(), rep)  # as `iga eval sim --report` leaves it: no offline section yet
    assert "Offline metrics" not in (rep / "report.md").read_text()
    r = iga("eval", "--run", str(run), "--cache", str(tagged_cache), "--report", str(rep), "--name", "iganet")
    assert r.returncode == 0, r.stderr
    assert "unseen-object/unseen-instruction" in r.stdout and "offline.json" in r.stdout
    doc = json.loads((rep / "offline.json").read_text())
    assert doc["format"] == "iga-offline-eval" and list(doc["runs"]) == ["iganet"]
    e = doc["runs"]["iganet"]
    assert GROUPS <= set(e["groups"]) and e["groups"]["seen-object/seen-instruction"]["n"] == 32 and e["step"] == 10
    assert (run / "eval.json").read_text() == eval_json  # --report leaves RUN/eval.json alone
    md = (rep / "report.md").read_text()
    assert "1/2 (50%)" in md, "the closed-loop table is kept when report.md is re-rendered"
    assert "## Offline metrics" in md and "### iganet" in md and "| unseen objects, unseen instructions | 32 |" in md
    assert "| seen objects, unseen instructions | 16 |" in md and md.count(" – |") >= 2  # no pairs: "–"
    # A second run (here the same one under another name) is merged in, the first kept.
    write_offline(rep, "iganet-noaug", offline_eval(run, tagged_cache, ["test"]))
    render(rep)
    doc = json.loads((rep / "offline.json").read_text())
    assert list(doc["runs"]) == ["iganet", "iganet-noaug"] and doc["runs"]["iganet-noaug"]["groups"]["all"]["n"] == 64
    md = (rep / "report.md").read_text()
    assert "### iganet\n" in md and "### iganet-noaug\n" in md and "1/2 (50%)" in md
    # `iga eval sim` (write_report) keeps the section too.
    write_report(_closed_loop_results(), rep)
    assert "### iganet-noaug" in (rep / "report.md").read_text()


def test_report_without_closed_loop_results(run, tagged_cache, tmp_path):
    from iga_jax.closedloop.report import render
    from iga_jax.train.evaluate import offline_eval
    from iga_jax.train.offline import write_offline

    rep = tmp_path / "only-offline"
    write_offline(rep, "x", offline_eval(run, tagged_cache, ["val"]))
    md = render(rep).read_text()
    assert md.startswith("# Offline evaluation") and "### x" in md and "| split val | 64 |" in md


def _one_line(r) -> str:
    assert r.returncode not in (0, 1), (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr and len(lines) == 1, r.stderr
    return lines[0]


def test_bad_report_and_missing_run_are_one_line(run, tagged_cache, tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    msg = _one_line(iga("eval", "--run", str(run), "--cache", str(tagged_cache), "--report", str(f)))
    assert "--report" in msg and "not a directory" in msg
    msg = _one_line(iga("eval", "--run", str(run), "--cache", str(tagged_cache), "--report", str(f / "sub")))
    assert "is not a directory" in msg and not (f / "sub").exists()
    rep = tmp_path / "rep"
    msg = _one_line(iga("eval", "--run", str(tmp_path / "no-run"), "--cache", str(tagged_cache), "--report", str(rep)))
    assert "not a run directory" in msg and not rep.exists()
    rep.mkdir()
    (rep / "offline.json").write_text("{broken")
    msg = _one_line(iga("eval", "--run", str(run), "--cache", str(tagged_cache), "--report", str(rep)))
    assert "offline.json: not valid JSON" in msg and (rep / "offline.json").read_text() == "{broken"


def test_offline_metrics_are_grouped_by_intent(run, tiny_cache, tmp_path):
    """Each task's intent (the affordance name, not the robot primitive) travels through the cache,
    and offline_eval gives one row per intent equal to summarize on exactly those samples."""
    from iga_jax.train.evaluate import offline_eval
    from iga_jax.train.offline import _label

    src = FeatureCache(tiny_cache)
    out = tmp_path / "cache"
    names = ("contain", "cut", "grasp")
    with CacheWriter(out, encoders=src.encoders, shapes=src.shapes, shard_size=48) as w:
        for k, s in enumerate(x for x in src.iter_samples() if x["split"] == "val"):
            w.add(**{**s, "intent": names[k % 3]})
    c = FeatureCache(out)
    n = len(src.indices("val"))
    assert c.verify()["samples"] == n
    assert sorted(set(c.meta("intent").tolist())) == list(names)
    rows = offline_eval(run, out)["groups"]
    assert [r for r in rows if r.startswith("intent:")] == ["intent:contain", "intent:cut", "intent:grasp"]
    assert sum(rows[f"intent:{n}"]["n"] for n in names) == rows["all"]["n"] == n
    _same(rows["intent:cut"], _direct(run, out, lambda c: c.meta("intent") == "cut"))
    assert _label("intent:cut") == "intent cut"
    # A cache that names no intent (or only one) has no intent rows: they would only repeat "all".
    assert not [r for r in offline_eval(run, tiny_cache)["groups"] if r.startswith("intent:")]

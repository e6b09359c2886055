"""Resume equals an uninterrupted run: SIGKILL after step 2, resume to 4, compare exactly."""

import json
import signal

import numpy as np
from flax import nnx

from iga_jax.train.evaluate import load_run
from iga_jax.train.writers import read_metrics
from tests.conftest import iga

ARGS = ["--config", "tiny", "train.steps=4", "train.ckpt_every=2", "train.log_every=1", "train.eval_every=0", "train.progress=false"]


def _params(run):
    _, model, step = load_run(run)
    flat = nnx.to_flat_state(nnx.state(model, nnx.Param))
    return step, {"/".join(map(str, k)): np.asarray(v[...]) for k, v in flat}


def test_sigkill_then_resume_matches_uninterrupted(tmp_path, tiny_cache):
    full, cut = tmp_path / "full", tmp_path / "cut"
    r = iga("train", "--cache", str(tiny_cache), "--workdir", str(full), *ARGS)
    assert r.returncode == 0, r.stderr

    r = iga("train", "--cache", str(tiny_cache), "--workdir", str(cut), *ARGS, env={"IGA_FAULT_KILL_AFTER_STEP": "2"})
    assert r.returncode == -signal.SIGKILL, (r.returncode, r.stderr[-2000:])
    assert [row["step"] for row in read_metrics(cut / "metrics.jsonl") if "loss" in row] == [1, 2]

    # Without --resume the run directory is refused, and nothing in it changes.
    before = sorted(p.name for p in cut.iterdir())
    r = iga("train", "--cache", str(tiny_cache), "--workdir", str(cut), *ARGS)
    assert r.returncode != 0 and "--resume" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in cut.iterdir()) == before

    r = iga("train", "--cache", str(tiny_cache), "--workdir", str(cut), *ARGS, "--resume")
    assert r.returncode == 0, r.stderr

    starts = json.loads((cut / "runtime.json").read_text())["starts"]
    assert [e["step"] for e in starts] == [0, 2]  # the resume appended its own start
    losses = lambda run: [(row["step"], row["loss"]) for row in read_metrics(run / "metrics.jsonl") if "loss" in row]  # noqa: E731
    assert losses(cut) == losses(full) and len(losses(full)) == 4
    step_a, pa = _params(full)
    step_b, pb = _params(cut)
    assert step_a == step_b == 4
    assert pa.keys() == pb.keys()
    for k in pa:
        np.testing.assert_array_equal(pa[k], pb[k], err_msg=k)


def test_resume_refuses_a_different_config(tmp_path, tiny_cache):
    run = tmp_path / "r"
    assert iga("train", "--cache", str(tiny_cache), "--workdir", str(run), *ARGS).returncode == 0
    r = iga("train", "--cache", str(tiny_cache), "--workdir", str(run), *ARGS, "train.lr=0.1", "--resume")
    assert r.returncode != 0 and "train.lr" in r.stderr
    assert json.loads((run / "config.json").read_text())["train"]["lr"] != 0.1

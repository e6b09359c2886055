"""The CLI as a user meets it: one-line errors, exit codes, refusals that change nothing."""

import json
import os
import subprocess
import sys

import numpy as np

from tests.conftest import ROOT, iga

TINY = ["--config", "tiny", "train.progress=false"]


def _one_line_error(r):
    assert r.returncode not in (0, 1), (r.returncode, r.stderr)  # 1 would be an uncaught traceback
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def test_help_lists_every_config_field():
    r = iga("train", "--help")
    assert r.returncode == 0
    from iga_jax import config

    for key in config.all_fields():
        assert key in r.stdout, key


def test_unknown_config_and_field(tmp_path, tiny_cache):
    msg = _one_line_error(iga("train", "--config", "tinyy", "--cache", str(tiny_cache), "--workdir", str(tmp_path / "r")))
    assert "did you mean 'tiny'" in msg
    msg = _one_line_error(iga("train", *TINY, "--cache", str(tiny_cache), "--workdir", str(tmp_path / "r"), "train.stepz=3"))
    assert "train.steps" in msg
    msg = _one_line_error(iga("train", *TINY, "--cache", str(tiny_cache), "--workdir", str(tmp_path / "r"), "train.steps=x"))
    assert "train.steps: expected int" in msg
    assert not (tmp_path / "r").exists()


def test_missing_and_foreign_cache(tmp_path):
    msg = _one_line_error(iga("train", *TINY, "--cache", str(tmp_path / "nope"), "--workdir", str(tmp_path / "r")))
    assert "no such directory" in msg
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "manifest.json").write_text(json.dumps({"format": "something-else"}))
    msg = _one_line_error(iga("cache", "verify", str(tmp_path / "foreign")))
    assert "format: expected 'iga-feature-cache'" in msg


def test_wrong_shape_cache_for_config(tmp_path, tiny_cache):
    msg = _one_line_error(iga("train", "--config", "b32", "--cache", str(tiny_cache), "--workdir", str(tmp_path / "r")))
    assert "expects (24, 24, 768)" in msg and "(8, 8, 32)" in msg


def test_corrupt_shard_refused_by_verify_and_train(tmp_path, tiny_cache):
    import shutil

    cache = tmp_path / "cache"
    shutil.copytree(tiny_cache, cache)
    f = cache / "shards" / "shard-00001" / "vision.npy"
    arr = np.load(f)
    arr[0, 0, 0, 0] += 1
    np.save(f, arr)  # same size, different bytes
    msg = _one_line_error(iga("cache", "verify", str(cache)))
    assert "shard-00001" in msg and "sha256" in msg
    msg = _one_line_error(iga("train", *TINY, "--cache", str(cache), "--workdir", str(tmp_path / "r")))
    assert "shard-00001" in msg
    assert not (tmp_path / "r").exists()
    f.write_bytes(f.read_bytes()[:100])
    assert "shard-00001" in _one_line_error(iga("cache", "verify", str(cache)))


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, tiny_cache):
    run = tmp_path / "r"
    r = iga("train", *TINY, "--cache", str(tiny_cache), "--workdir", str(run), "train.lr=1e30", "train.warmup_steps=0",
            "train.grad_clip=0", "train.ckpt_every=1", "train.steps=50", "train.eval_every=0")
    msg = _one_line_error(r)
    assert "non-finite loss" in msg and "at step" in msg and "last good checkpoint" in msg
    step = int(msg.split("at step ")[1].split(";")[0])
    kept = int(msg.split("(step ")[1].split(")")[0])
    assert kept == step - 1
    assert (run / "checkpoints" / str(kept)).is_dir()


def test_eval_writes_eval_json(tmp_path, tiny_cache):
    run = tmp_path / "r"
    assert iga("train", *TINY, "--cache", str(tiny_cache), "--workdir", str(run), "train.steps=20", "train.eval_every=0").returncode == 0
    r = iga("eval", "--run", str(run), "--cache", str(tiny_cache))
    assert r.returncode == 0, r.stderr
    result = json.loads((run / "eval.json").read_text())
    assert set(result) >= {"train", "val"} and 0 <= result["val"]["top1_hit"] <= 1
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any(row.get("split") == "val" for row in rows)
    assert any(p.name.startswith("events") for p in (run / "tb").iterdir())


def test_train_off_a_terminal_prints_a_line_per_eval_and_eval_is_quiet(tmp_path, tiny_cache):
    """Output to a pipe: one progress line per eval interval (step, loss, val metrics, rate, ETA),
    and `iga eval` does not repeat orbax's read-only notices at the user."""
    run = tmp_path / "r"
    r = iga("train", "--config", "tiny", "--cache", str(tiny_cache), "--workdir", str(run), "train.steps=20", "train.eval_every=10")
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("train tiny: step ")]
    assert [ln.split()[3] for ln in lines] == ["10/20", "20/20"], r.stderr
    assert all(" loss " in ln and " val_kld " in ln and " steps/s ETA " in ln for ln in lines), lines
    assert "\r" not in r.stderr  # no bar redrawn into a log
    e = iga("eval", "--run", str(run), "--cache", str(tiny_cache))
    assert e.returncode == 0, e.stderr
    assert "read only" not in e.stderr and "read_only" not in e.stderr, e.stderr


def test_light_commands_work_without_jax(tiny_cache):
    # Block the training stack at import time: `iga --help`, `iga cache info/verify` must still work.
    code = (
        "import sys\n"
        "for m in ('jax', 'jaxlib', 'flax', 'optax', 'orbax', 'grain', 'torch', 'tensorflow'):\n"
        "    sys.modules[m] = None\n"
        "from iga_jax.cli import main\n"
        f"assert main(['cache', 'info', {str(tiny_cache)!r}]) == 0\n"
        f"assert main(['cache', 'verify', {str(tiny_cache)!r}]) == 0\n"
        "assert main(['--help']) == 0\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=os.environ)
    assert r.returncode == 0, r.stderr


def test_one_name_for_the_vision_input_size():
    """`--image-size` for `iga cache build` and `iga export` alike; export's old `--vision-size` still parses."""
    import argparse

    from iga_jax.export import cli as export_cli

    p = argparse.ArgumentParser()
    export_cli.add_arguments(p)
    assert p.parse_args(["--run", "r", "--out", "b", "--image-size", "384"]).image_size == 384
    assert p.parse_args(["--run", "r", "--out", "b", "--vision-size", "384"]).image_size == 384
    for cmd in (("export", "--help"), ("cache", "build", "--help")):
        r = iga(*cmd)
        assert r.returncode == 0 and "--image-size" in r.stdout and "--vision-size" not in r.stdout, r.stdout


def test_disk_full_line_counts_the_writer_threads_it_folded(monkeypatch, capsys):
    """The command owns its error note: train/'s writer threads report a full disk to their own
    counter, and `iga train`'s one line says how many it folded, with later reports folded too."""
    import threading
    from collections import Counter

    from iga_jax import cli
    from iga_jax.errors import DiskFullError
    from iga_jax.train import cli as train_cli
    from iga_jax.train import writers

    monkeypatch.setattr(writers, "FOLDED", Counter())
    monkeypatch.setattr(writers, "DISK_FULL", threading.Event())

    def run(args):
        writers.FOLDED["orbax"] += 2  # as _OrbaxDiskFull counts them
        raise DiskFullError("disk full writing run/checkpoints/4")

    monkeypatch.setattr(train_cli, "run", run)
    rc = cli.main(["train", "--config", "tiny", "--cache", "c", "--workdir", "w"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == DiskFullError.exit_code and len(err) == 1, err
    assert err[0] == "iga train: error: disk full writing run/checkpoints/4 (2 writer-thread reports of it folded: {'orbax': 2})"
    assert writers.DISK_FULL.is_set()  # tensorboardX's atexit flush, after this line, is folded as its echo
    from iga_jax.errors import InputError

    assert train_cli.error_note(InputError("bad file")) == ""  # only a full disk has writer-thread echoes

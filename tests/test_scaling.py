"""Data parallelism on JAX's runtime: 2 devices and 2 processes train like 1 at the same global batch."""

import os
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest

from iga_jax.train.writers import read_metrics
from tests.conftest import ROOT, iga

ARGS = ["--config", "tiny", "train.steps=12", "train.log_every=1", "train.eval_every=0", "train.progress=false", "--compile-cache="]


def _losses(run):
    return np.array([r["loss"] for r in read_metrics(run / "metrics.jsonl") if "loss" in r])


@pytest.fixture(scope="module")
def single(tmp_path_factory, tiny_cache):
    run = tmp_path_factory.mktemp("single") / "run"
    r = iga("train", "--cache", str(tiny_cache), "--workdir", str(run), *ARGS)
    assert r.returncode == 0, r.stderr
    return _losses(run)


def test_two_devices_match_one(tmp_path, tiny_cache, single):
    run = tmp_path / "run"
    r = iga("train", "--cache", str(tiny_cache), "--workdir", str(run), "--cpu-devices", "2", *ARGS)
    assert r.returncode == 0, r.stderr
    got = _losses(run)
    assert len(got) == 12
    np.testing.assert_allclose(got, single, rtol=1e-5)
    assert not np.array_equal(got[:1], got[-1:])  # it trained


def test_two_processes_match_one(tmp_path, tiny_cache, single):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    run = tmp_path / "run"
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "iga_jax.cli", "train", "--cache", str(tiny_cache), "--workdir", str(run),
             "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i), *ARGS],
            cwd=ROOT, env=os.environ, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        for i in range(2)
    ]
    try:
        outs = [p.communicate(timeout=240) for p in procs]
    finally:
        for p in procs:  # after jax.distributed.initialize the processes ignore SIGTERM
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-3000:]
    np.testing.assert_allclose(_losses(run), single, rtol=1e-5)
    assert (run / "checkpoints" / "12").is_dir()

"""Shared fixtures: tiny synthetic caches built in tmp dirs (never ../shared, never the network)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Keep XLA from spreading one test over many threads; the suite runs on 2 cores.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


@pytest.fixture(scope="session")
def tiny_cfg():
    from iga_jax import config

    return config.get_config("tiny")


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory, tiny_cfg) -> Path:
    from data.synth_cache import build_synthetic_cache

    return build_synthetic_cache(tiny_cfg, tmp_path_factory.mktemp("cache") / "tiny")


def iga(*args: str, env: dict | None = None, timeout: float = 300, cwd: str | Path | None = None) -> subprocess.CompletedProcess:
    """Run the `iga` CLI in a fresh interpreter, as a user would."""
    full_env = {**os.environ, **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "iga_jax.cli", *args],
        capture_output=True, text=True, env=full_env, timeout=timeout, cwd=cwd or ROOT,
    )

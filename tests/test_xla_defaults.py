"""`import iga_jax` turns on the measured XLA:CPU default flag, unless told not to or told otherwise."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from tests.conftest import ROOT

FLAG = "--xla_cpu_experimental_ynn_fusion_type"
SHOW = "import os, iga_jax; print(os.environ.get('XLA_FLAGS', ''))"


def _flags(env_extra: dict[str, str], code: str = SHOW) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "IGA_XLA_DEFAULTS")}
    env.update(env_extra)
    r = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_default_flag_is_added_once():
    assert _flags({}) == f"{FLAG}=dot"
    # Other user flags are kept, and the default is appended after them.
    assert _flags({"XLA_FLAGS": "--xla_cpu_use_xnnpack=true"}) == f"--xla_cpu_use_xnnpack=true {FLAG}=dot"


def test_user_value_wins_and_opt_out():
    assert _flags({"XLA_FLAGS": f"{FLAG}=individual_dot"}) == f"{FLAG}=individual_dot"
    assert _flags({"IGA_XLA_DEFAULTS": "0"}) == ""


def test_jax_runs_and_trains_with_the_flag():
    # The flag must be one the pinned jaxlib knows (an unknown one aborts the process) and the
    # model's gradients under it must match the flag-free ones.
    code = (
        "import iga_jax, json, numpy as np\n"
        "from flax import nnx\n"
        "from iga_jax import config\n"
        "cfg = config.get_config('tiny').model; m = cfg.create(0); x = cfg.fake_inputs(2)\n"
        "g = nnx.grad(lambda mm: (mm(x['vision'], x['text']) ** 2).mean())(m)\n"
        "print(json.dumps([float(np.abs(v[...]).sum()) for _, v in nnx.to_flat_state(g)]))\n"
    )
    with_flag = json.loads(_flags({}, code).splitlines()[-1])
    without = json.loads(_flags({"IGA_XLA_DEFAULTS": "0"}, code).splitlines()[-1])
    assert len(with_flag) == len(without) > 0
    for a, b in zip(with_flag, without, strict=True):
        assert abs(a - b) <= 1e-4 * max(1.0, abs(b)), (a, b)

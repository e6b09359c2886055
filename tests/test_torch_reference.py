"""The PyTorch benchmark twin computes the same function as the JAX decoder (like-with-like timing)."""

import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "benchmarks"))

from iga_jax import config  # noqa: E402
from iga_jax.loss import cross_entropy  # noqa: E402


@pytest.mark.parametrize("fusion", ["mult", "film", "add", "none"])
def test_forward_and_loss_agree(fusion):
    import torch_reference as tr

    cfg = config.get_config("tiny", [f"model.fusion={fusion}"]).model
    jm = cfg.create(3)
    x = cfg.fake_inputs(4, seed=1)
    tm = tr.from_jax(cfg, jm)
    v, t = torch.from_numpy(np.asarray(x["vision"])), torch.from_numpy(np.asarray(x["text"]))
    with torch.no_grad():
        got = tm(v, t).numpy()
    ref = np.asarray(jm(x["vision"], x["text"]))
    assert got.shape == ref.shape == (4, cfg.map_hw, cfg.map_hw)
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=1e-4)
    target = np.random.default_rng(0).random(ref.shape).astype(np.float32)
    lt = float(tr.cross_entropy(torch.from_numpy(got), torch.from_numpy(target)))
    lj = float(cross_entropy(ref, target).mean())
    assert abs(lt - lj) < 1e-4


def test_b32_forward_agrees():
    import torch_reference as tr

    cfg = config.get_config("b32").model
    jm = cfg.create(0)
    x = cfg.fake_inputs(1)
    with torch.no_grad():
        got = tr.from_jax(cfg, jm)(torch.from_numpy(np.asarray(x["vision"])), torch.from_numpy(np.asarray(x["text"]))).numpy()
    np.testing.assert_allclose(got, np.asarray(jm(x["vision"], x["text"])), atol=1e-4, rtol=1e-4)

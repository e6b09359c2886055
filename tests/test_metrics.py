import numpy as np
import pytest

from iga_jax import metrics


def _blob(r, c, hw=8):
    m = np.zeros((hw, hw))
    m[r, c] = 1.0
    return m


def test_perfect_prediction():
    g = np.random.default_rng(0).random((8, 8))
    assert abs(metrics.kld(g, g)) < 1e-9
    assert abs(metrics.sim(g, g) - 1) < 1e-9


def test_disjoint_prediction():
    p, g = _blob(0, 0), _blob(5, 5)
    assert metrics.sim(p, g) < 1e-9
    assert metrics.kld(p, g) > 10
    region = g > 0
    assert metrics.top1_hit(p[None], region[None])[0] == 0
    assert metrics.top1_hit(g[None], region[None])[0] == 1
    assert metrics.nss(g, region) > metrics.nss(p, region)


def test_nss_hand_value():
    p = np.array([[0.0, 0.0], [0.0, 4.0]])
    region = np.array([[False, False], [False, True]])
    # mean 1, std sqrt(3): z at (1,1) = 3/sqrt(3)
    assert abs(metrics.nss(p, region) - 3 / np.sqrt(3)) < 1e-9


def test_instruction_sensitivity():
    g1, g2 = _blob(1, 1), _blob(6, 6)
    targets = np.stack([g1, g2])
    ids = ["img", "img"]
    follows = metrics.instruction_sensitivity(targets, targets, ids)
    assert abs(follows["score"] - 1) < 1e-9 and follows["argmax_moves"] == 1 and follows["pairs"] == 1
    ignores = metrics.instruction_sensitivity(np.stack([g1, g1]), targets, ids)
    assert ignores["score"] < 1e-9 and ignores["argmax_moves"] == 0
    assert metrics.instruction_sensitivity(targets, targets, ["a", "b"])["pairs"] == 0


def test_instruction_sensitivity_in_chunks_is_the_same_as_at_once(monkeypatch):
    # Pairs are gathered PAIR_CHUNK at a time (bounded memory); the result must not depend on it.
    rng = np.random.default_rng(0)
    ids = [f"img{i % 4}" for i in range(23)]  # 4 images, 5-6 instructions each: 50+ pairs
    pred, target = rng.random((2, 23, 8, 8))
    at_once = metrics.instruction_sensitivity(pred, target, ids)
    monkeypatch.setattr(metrics, "PAIR_CHUNK", 7)
    chunked = metrics.instruction_sensitivity(pred, target, ids)
    assert at_once["pairs"] == chunked["pairs"] > 7
    for k in ("score", "pred_tv", "gt_tv", "argmax_moves"):
        assert chunked[k] == pytest.approx(at_once[k], rel=1e-12), k

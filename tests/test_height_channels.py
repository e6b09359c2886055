"""benchmarks/height_channels.py: the table-relative height channels on the feature grid."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import height_channels as hc  # noqa: E402

from iga_jax import camera


def _top_down(h=48, w=64):
    """A camera 1 m above the table looking straight down (camera z = -base z)."""
    K = camera.Intrinsics(w, h, 60.0, 60.0, w / 2, h / 2)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 1.0
    return K, T


def test_a_flat_table_gives_zeros_and_a_block_its_height():
    K, T = _top_down()
    depth = np.full((48, 64), 1.0)
    assert np.abs(hc.heights(depth, K, T, 4)).max() < 1e-5
    depth[:24, :32] = 0.96  # a 4 cm block over the top-left quarter
    ch = hc.heights(depth, K, T, 4)
    assert ch.shape == (4, 4, hc.FOLD * hc.FOLD)
    np.testing.assert_allclose(ch[:2, :2], 0.04 / hc.SCALE_M, atol=1e-4)
    np.testing.assert_allclose(ch[2:, :], 0.0, atol=1e-4)


def test_holes_count_as_table_and_an_empty_frame_is_refused():
    K, T = _top_down()
    depth = np.full((48, 64), 1.0)
    depth[10:20, 10:20] = 0.0  # a hole (no return) would read as the camera's own height
    assert np.abs(hc.heights(depth, K, T, 4)).max() < 1e-5
    with pytest.raises(ValueError, match="no valid pixel"):
        hc.heights(np.zeros((48, 64)), K, T, 4)

"""The diffusers backend runs for real: a tiny Stable Diffusion inpainting pipeline with random
weights is built from configs in tmp_path, saved, and loaded by `--inpaint diffusers:<dir>`
through AutoPipelineForInpainting.from_pretrained, once per process, then batched."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("diffusers")
pytest.importorskip("pybullet")

from iga_jax.data.augment import Options, augment  # noqa: E402
from iga_jax.data.augment import restyle as restyle_lib  # noqa: E402
from iga_jax.data.dataset import Dataset  # noqa: E402
from iga_jax.data.sim import synth  # noqa: E402
from iga_jax.data.validate import validate  # noqa: E402
from tests.tiny_diffusers import build_tiny_inpaint_pipeline  # noqa: E402


@pytest.mark.slow
def test_tiny_diffusers_pipeline_end_to_end(tmp_path, monkeypatch):
    pipe_dir = build_tiny_inpaint_pipeline(tmp_path / "tiny-sd-inpaint")
    src = tmp_path / "src"
    synth.synthesize(src, scenes=1, seed=2, workers=1, width=96, height=72, val_frac=0.0, test_frac=0.0)
    loads = []
    real_init = restyle_lib.DiffusersBackend.__init__

    def counting_init(self, *a, **kw):
        loads.append(a)
        real_init(self, *a, **kw)

    monkeypatch.setattr(restyle_lib.DiffusersBackend, "__init__", counting_init)
    monkeypatch.setattr("iga_jax.data.augment.pipeline._BACKEND", None)
    out = tmp_path / "out"
    res = augment(src, out, Options(rotations=1, restyle=2, inpaint=f"diffusers:{pipe_dir}", steps=2, batch=2, size=64, seed=0), workers=1)
    assert validate(out) == []
    assert len(loads) == 1  # loaded once for the whole run, not per image
    assert res["counts"]["restyles"] == 2 and res["counts"].get("rotations", 0) == 1
    ds, orig = Dataset(out), Dataset(src).scene("000000")
    rgb0 = orig.load_rgb()
    for sid in ("000000-s0", "000000-s1", "000000-r0"):
        sc = ds.scene(sid)
        fp = sc.raw["source"]["backend"]
        assert fp["backend"] == "diffusers" and fp["pipeline"] == "StableDiffusionInpaintPipeline" and fp["device"] in ("cpu", "cuda")
        assert fp["weights"] == restyle_lib._dir_fingerprint(pipe_dir) and fp["steps"] == 2
    for sid in ("000000-s0", "000000-s1"):
        sc = ds.scene(sid)
        labeled = np.zeros(rgb0.shape[:2], bool)
        for o in sc.objects:
            labeled |= orig.load_mask(o.id)
        rgb = sc.load_rgb()
        assert np.array_equal(rgb[labeled], rgb0[labeled])  # labeled pixels exact
        assert np.abs(rgb.astype(int) - rgb0)[~labeled].mean() > 10  # random weights repaint everything else
    a, b = ds.scene("000000-s0").load_rgb(), ds.scene("000000-s1").load_rgb()
    assert np.abs(a.astype(int) - b).mean() > 1  # two seeds, two images
    # the rotation's vacated pixels were filled by the pipeline too
    r = ds.scene("000000-r0")
    op = r.raw["source"]["ops"][0]
    assert op["op"] == "rotate_object" and op["fill"] == "diffusers"

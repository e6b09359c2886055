"""The numpy OWL-ViT preprocessing equals transformers' OwlViTImageProcessor, EfficientNet-Lite's is
(x - 127) / 128 after OpenCV's resize, the card dispatch finds both, and no heavy stack is imported."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from iga_jax import preprocess
from iga_jax.errors import InputError
from iga_jax.preprocess import (
    CLIP_MEAN,
    CLIP_STD,
    effnet_pixels,
    owlvit_pixels,
    owlvit_pixels_batch,
    resize_bicubic,
)
from tests.conftest import ROOT

# Upsampling, downsampling (the antialiased path), mixed, tiny and odd sizes.
SIZES = [(480, 640), (100, 130), (768, 768), (1100, 900), (1080, 1920), (37, 1000), (1000, 37), (7, 5)]


@pytest.fixture(scope="module")
def processor():
    import transformers
    from transformers import OwlViTImageProcessor

    transformers.utils.logging.set_verbosity_error()  # the "no torchvision, PIL backend" notice
    return OwlViTImageProcessor()


@pytest.mark.parametrize("hw", SIZES)
def test_matches_owlvit_image_processor(processor, hw):
    from transformers.image_utils import OPENAI_CLIP_MEAN, OPENAI_CLIP_STD

    assert CLIP_MEAN == tuple(OPENAI_CLIP_MEAN) and CLIP_STD == tuple(OPENAI_CLIP_STD)
    rng = np.random.default_rng(hw[0] * 7919 + hw[1])
    rgb = rng.integers(0, 256, (*hw, 3), dtype=np.uint8)
    for size in (768, 384):
        want = processor(images=rgb, size={"height": size, "width": size}, input_data_format="channels_last", return_tensors="np")["pixel_values"][0]
        got = owlvit_pixels(rgb, size)
        assert got.shape == (3, size, size) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


def test_resize_is_pillow_bit_exact():
    from PIL import Image

    rng = np.random.default_rng(1)
    # The last four pin Pillow's pass-order rule: vertical first iff the height shrinks by more
    # than twice the width's shrink (124 vs 125 is the boundary for 150 -> 100 high, 100 wide).
    cases = [(64, 80, 768, 768), (900, 700, 384, 384), (50, 51, 49, 200), (3, 4, 12, 1), (1100, 900, 768, 768),
             (150, 124, 100, 100), (150, 125, 100, 100), (1000, 575, 50, 100), (1000, 574, 50, 100)]
    for h, w, oh, ow in cases:
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        want = np.asarray(Image.fromarray(rgb).resize((ow, oh), Image.BICUBIC))
        np.testing.assert_array_equal(resize_bicubic(rgb, oh, ow), want)


def test_batch_and_constant_image():
    grey = np.full((40, 60, 3), 128, np.uint8)
    x = owlvit_pixels_batch([grey, grey[:10]], 64)
    assert x.shape == (2, 3, 64, 64)
    want = (128 / 255 - np.asarray(CLIP_MEAN)) / np.asarray(CLIP_STD)
    np.testing.assert_allclose(x[0, :, 5, 5], want, atol=1e-6)  # a constant image stays constant
    np.testing.assert_array_equal(x[0], x[1])


@pytest.mark.parametrize(
    "bad, why",
    [
        (np.zeros((8, 8), np.uint8), "1 channel"),
        (np.zeros((8, 8, 4), np.uint8), "3 channels"),
        (np.zeros((8, 8, 3), np.float32), "dtype float32"),
        ([[1, 2, 3]], "numpy uint8 array"),
    ],
)
def test_bad_arrays_are_refused(bad, why):
    with pytest.raises(InputError, match=why):
        owlvit_pixels(bad, 32)


def test_importable_without_the_training_stack():
    # deploy/ imports this module on the robot PC: numpy only.
    code = (
        "import sys\n"
        "for m in ('jax', 'flax', 'torch', 'tensorflow', 'transformers', 'PIL'):\n"
        "    sys.modules[m] = None\n"
        "import numpy as np\n"
        "from iga_jax.preprocess import effnet_pixels, owlvit_pixels\n"
        "assert owlvit_pixels(np.zeros((10, 12, 3), np.uint8), 32).shape == (3, 32, 32)\n"
        "assert effnet_pixels(np.zeros((10, 12, 3), np.uint8), 32).shape == (3, 32, 32)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=os.environ)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("hw, size", [((480, 640), 768), ((480, 640), 384), ((768, 768), 768), ((1080, 1920), 512), ((7, 5), 64)])
def test_effnet_pixels_are_opencv_resize_then_minus_127_over_128(hw, size):
    import cv2

    rgb = np.random.default_rng(hw[0] + size).integers(0, 256, (*hw, 3), dtype=np.uint8)
    got = effnet_pixels(rgb, size)
    shrink = size < hw[0] or size < hw[1]
    resized = rgb if hw == (size, size) else cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    want = (resized.astype(np.float64).transpose(2, 0, 1) - 127.0) / 128.0
    assert got.shape == (3, size, size) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    assert got.min() >= -127 / 128 and got.max() <= 1.0
    np.testing.assert_array_equal(preprocess.pixels_batch("effnet", [rgb, rgb], size)[1], got)


def test_card_dispatch_names_the_function_and_refuses_other_constants():
    for name in preprocess.PIXELS:
        card = {**preprocess.preprocessing_spec(name, 64), "function": preprocess.function_name(name)}
        assert preprocess.card_pixels(card, 64) == (name, [])
    # A bundle of an older iga-jax (OWL-ViT only) recorded exactly these keys: it still dispatches.
    old = {"resize": "pil-bicubic-antialias", "size": [64, 64], "keep_aspect": False, "crop": None, "rescale": 1 / 255,
           "mean": list(CLIP_MEAN), "std": list(CLIP_STD), "layout": "CHW", "function": "iga_jax.preprocess.owlvit_pixels"}
    assert preprocess.card_pixels(old, 64) == ("owlvit", [])
    card = {**preprocess.preprocessing_spec("effnet", 64), "function": preprocess.function_name("effnet")}
    _, bad = preprocess.card_pixels({**card, "mean": [0.5, 0.5, 0.5]}, 64)
    assert bad and "mean" in bad[0]
    _, bad = preprocess.card_pixels({**card, "resize": "pil-bicubic-antialias"}, 64)
    assert bad and "resize" in bad[0]
    _, bad = preprocess.card_pixels(card, 96)  # the card's size is not the tower's
    assert bad and "size" in bad[0]
    name, bad = preprocess.card_pixels({**card, "function": "iga_jax.preprocess.clip_pixels"}, 64)
    assert name is None and "clip_pixels" in bad[0]
    with pytest.raises(InputError, match="unknown"):
        preprocess.pixels("nope", np.zeros((4, 4, 3), np.uint8), 8)

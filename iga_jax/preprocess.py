"""OWL-ViT image preprocessing in numpy alone, so the robot (deploy/) runs exactly what the cache used.

    pixels = owlvit_pixels(rgb_uint8_hwc, 768)          # [3, 768, 768] float32
    batch = owlvit_pixels_batch([rgb_a, rgb_b], 384)     # [2, 3, 384, 384] float32

`OwlViTImageProcessor` (transformers, PIL backend) resizes the uint8 image to a square with
PIL's bicubic filter, *without* keeping the aspect ratio and without cropping, then scales to
[0, 1] and normalises with the CLIP mean/std. OpenCV's INTER_CUBIC is a different filter
(a = -0.75 instead of -0.5, and no antialiasing when shrinking), which is off by several grey
levels, so the resize here re-implements Pillow's `ImagingResample` (libImaging/Resample.c)
bit for bit: the separable two-pass filter with support scaled by the shrink factor, 22-bit
fixed-point coefficients, rounding and clipping to uint8 after the horizontal pass and again
after the vertical one. tests/test_preprocess.py checks it against the processor.

Imports numpy only (no PIL, torch, jax or tensorflow).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

from iga_jax.errors import InputError

# OpenAI CLIP normalisation constants (transformers' OPENAI_CLIP_MEAN / OPENAI_CLIP_STD).
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
RESCALE = 1.0 / 255.0

# Pillow's fixed-point precision for 8-bit images: 32 bits - 8 bits of data - 2 bits of headroom.
_PRECISION_BITS = 32 - 8 - 2
_BICUBIC_SUPPORT = 2.0


def preprocessing_spec(size: int) -> dict:
    """The constants that define the pixels: recorded in every vision encoder fingerprint."""
    return {
        "resize": "pil-bicubic-antialias",
        "size": [int(size), int(size)],
        "keep_aspect": False,
        "crop": None,
        "rescale": RESCALE,
        "mean": list(CLIP_MEAN),
        "std": list(CLIP_STD),
        "layout": "CHW",
    }


def _bicubic(x: np.ndarray) -> np.ndarray:
    # Keys' cubic convolution kernel with a = -0.5, as in Pillow.
    a = -0.5
    x = np.abs(x)
    return np.where(
        x < 1.0,
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0,
        np.where(x < 2.0, (((x - 5.0) * x + 8.0) * x - 4.0) * a, 0.0),
    )


@functools.lru_cache(maxsize=64)
def _coefficients(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc`: (indices, int weights), both [out, ksize]."""
    scale = in_size / out_size
    filterscale = max(scale, 1.0)  # shrinking widens the kernel: that is the antialiasing
    support = _BICUBIC_SUPPORT * filterscale
    ksize = int(math.ceil(support)) * 2 + 1
    center = (np.arange(out_size) + 0.5) * scale
    # Pillow rounds with (int)(v + 0.5), i.e. truncation toward zero, then clamps.
    xmin = np.maximum(np.trunc(center - support + 0.5), 0).astype(np.int64)
    xmax = np.minimum(np.trunc(center + support + 0.5), in_size).astype(np.int64) - xmin
    taps = np.arange(ksize)
    valid = taps[None, :] < xmax[:, None]
    w = _bicubic((taps[None, :] + xmin[:, None] - center[:, None] + 0.5) / filterscale)
    w = np.where(valid, w, 0.0)
    total = w.sum(1, keepdims=True)
    w = np.divide(w, total, out=w, where=total != 0)
    # Round half away from zero, as (int)(+-0.5 + w * 2^22) does in C.
    fixed = np.trunc(w * (1 << _PRECISION_BITS) + np.where(w < 0, -0.5, 0.5)).astype(np.int32)
    idx = np.minimum(xmin[:, None] + taps[None, :], in_size - 1)  # padded taps have weight 0
    return idx, fixed


def _resample_axis(img: np.ndarray, out_size: int, axis: int) -> np.ndarray:
    """One pass of Pillow's separable resample along `axis` of a uint8 [H, W, C] image."""
    idx, k = _coefficients(img.shape[axis], out_size)
    acc = np.full(img.shape[:axis] + (out_size,) + img.shape[axis + 1 :], 1 << (_PRECISION_BITS - 1), np.int32)
    src = img.astype(np.int32)
    shape = [1] * img.ndim
    shape[axis] = out_size
    for t in range(k.shape[1]):
        acc += np.take(src, idx[:, t], axis=axis) * k[:, t].reshape(shape)
    return np.clip(acc >> _PRECISION_BITS, 0, 255).astype(np.uint8)


def resize_bicubic(rgb: np.ndarray, height: int, width: int) -> np.ndarray:
    """Pillow's `Image.resize((width, height), BICUBIC)` on a uint8 [H, W, C] array, bit-exact."""
    h0, w0 = rgb.shape[:2]
    # Each pass runs only when its size changes. The order matters (the intermediate is rounded
    # to uint8): Pillow >= 13 (python-pillow/Pillow#9549) runs the vertical pass first when the
    # height shrinks by more than twice what the width does, otherwise horizontal first.
    # tests/test_preprocess.py pins both sides of that rule against Pillow itself.
    vertical_first = height < h0 and (h0 - height) > 2 * (w0 - width)
    passes = [(height, 0), (width, 1)] if vertical_first else [(width, 1), (height, 0)]
    out = rgb
    for size, axis in passes:
        if size != out.shape[axis]:
            out = _resample_axis(out, size, axis=axis)
    return out


def check_rgb(rgb: np.ndarray, where: str = "image") -> np.ndarray:
    """Refuse anything but an 8-bit [H, W, 3] RGB array, naming `where` (a file or a field)."""
    if not isinstance(rgb, np.ndarray):
        raise InputError(f"{where}: expected a numpy uint8 array [H, W, 3], found {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise InputError(f"{where}: expected 8-bit RGB (uint8), found dtype {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        found = "1 channel (grayscale)" if rgb.ndim == 2 else f"shape {rgb.shape}"
        raise InputError(f"{where}: expected 3 channels (RGB, [H, W, 3]), found {found}")
    if rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise InputError(f"{where}: empty image of shape {rgb.shape}")
    return rgb


def owlvit_pixels(rgb: np.ndarray, size: int) -> np.ndarray:
    """uint8 RGB [H, W, 3] -> OWL-ViT pixel values [3, size, size] float32 (OwlViTImageProcessor's)."""
    check_rgb(rgb)
    resized = resize_bicubic(rgb, size, size)
    mean = np.asarray(CLIP_MEAN, np.float32)
    std = np.asarray(CLIP_STD, np.float32)
    x = (resized.astype(np.float32) * np.float32(RESCALE) - mean) / std
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def owlvit_pixels_batch(images: Sequence[np.ndarray], size: int) -> np.ndarray:
    """A list of uint8 RGB images (any sizes) -> [N, 3, size, size] float32."""
    out = np.empty((len(images), 3, size, size), np.float32)
    for i, im in enumerate(images):
        out[i] = owlvit_pixels(im, size)
    return out

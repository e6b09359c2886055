"""Vision-encoder image preprocessing in numpy/OpenCV alone, so the robot (deploy/) runs exactly what the cache used.

    pixels = owlvit_pixels(rgb_uint8_hwc, 768)          # [3, 768, 768] float32
    batch = pixels_batch("effnet", [rgb_a, rgb_b], 384)  # [2, 3, 384, 384] float32
    preprocessing_spec("effnet", 768)                   # the constants, recorded in fingerprints and cards

Each encoder names its preprocessing in `PIXELS` (resize, rescale, mean, std); the exporter records
the name and the constants in the model card, and deploy/runtime.py dispatches on them
(`card_pixels`), so a new encoder with new preprocessing adds one entry here and nothing in deploy/.

"owlvit": `OwlViTImageProcessor` (transformers, PIL backend) resizes the uint8 image to a square with
PIL's bicubic filter, *without* keeping the aspect ratio and without cropping, then scales to
[0, 1] and normalises with the CLIP mean/std. OpenCV's INTER_CUBIC is a different filter
(a = -0.75 instead of -0.5, and no antialiasing when shrinking), which is off by several grey
levels, so the resize here re-implements Pillow's `ImagingResample` (libImaging/Resample.c)
bit for bit: the separable two-pass filter with support scaled by the shrink factor, 22-bit
fixed-point coefficients, rounding and clipping to uint8 after the horizontal pass and again
after the vertical one. tests/test_preprocess.py checks it against the processor.

"effnet": EfficientNet-Lite's own input, (x - 127) / 128 on 0..255 values, after an OpenCV
resize to the square (INTER_AREA when an axis shrinks, so it averages instead of aliasing;
INTER_LINEAR when both grow). No PIL processor to match here: the pretrained weights only fix the
normalisation, and cache and robot run this same function.

Imports numpy and OpenCV only (no PIL, torch, jax or tensorflow).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence

import cv2
import numpy as np

from iga_jax.errors import InputError

# OpenAI CLIP normalisation constants (transformers' OPENAI_CLIP_MEAN / OPENAI_CLIP_STD).
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
RESCALE = 1.0 / 255.0

# Pillow's fixed-point precision for 8-bit images: 32 bits - 8 bits of data - 2 bits of headroom.
_PRECISION_BITS = 32 - 8 - 2
_BICUBIC_SUPPORT = 2.0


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


def resize_cv2(rgb: np.ndarray, height: int, width: int) -> np.ndarray:
    """OpenCV resize of a uint8 [H, W, C] image: area-average when an axis shrinks, bilinear otherwise."""
    if rgb.shape[:2] == (height, width):
        return rgb
    shrink = height < rgb.shape[0] or width < rgb.shape[1]
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


RESIZES: dict[str, Callable[[np.ndarray, int, int], np.ndarray]] = {
    "pil-bicubic-antialias": resize_bicubic,
    "cv2-area-shrink-linear-grow": resize_cv2,
}


@dataclasses.dataclass(frozen=True)
class Pixels:
    """One encoder's preprocessing: squash-resize to a square, then (x * rescale - mean) / std, CHW."""

    resize: str  # a key of RESIZES
    rescale: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def spec(self, size: int) -> dict:
        """The constants that define the pixels: recorded in fingerprints and model cards."""
        return {
            "resize": self.resize,
            "size": [int(size), int(size)],
            "keep_aspect": False,
            "crop": None,
            "rescale": self.rescale,
            "mean": list(self.mean),
            "std": list(self.std),
            "layout": "CHW",
        }

    def __call__(self, rgb: np.ndarray, size: int) -> np.ndarray:
        check_rgb(rgb)
        resized = RESIZES[self.resize](rgb, size, size)
        mean = np.asarray(self.mean, np.float32)
        std = np.asarray(self.std, np.float32)
        x = (resized.astype(np.float32) * np.float32(self.rescale) - mean) / std
        return np.ascontiguousarray(x.transpose(2, 0, 1))


PIXELS: dict[str, Pixels] = {
    "owlvit": Pixels("pil-bicubic-antialias", RESCALE, CLIP_MEAN, CLIP_STD),
    "effnet": Pixels("cv2-area-shrink-linear-grow", 1.0, (127.0, 127.0, 127.0), (128.0, 128.0, 128.0)),
}


def _get(name: str) -> Pixels:
    if name not in PIXELS:
        raise InputError(f"preprocessing {name!r}: unknown (known: {', '.join(PIXELS)})")
    return PIXELS[name]


def preprocessing_spec(name: str, size: int) -> dict:
    """The constants of preprocessing `name` at `size` (fingerprints and model cards record them)."""
    return _get(name).spec(size)


def function_name(name: str) -> str:
    """The dotted name a model card records for preprocessing `name` (deploy dispatches on it)."""
    _get(name)
    return f"iga_jax.preprocess.{name}_pixels"


def pixels(name: str, rgb: np.ndarray, size: int) -> np.ndarray:
    """uint8 RGB [H, W, 3] -> [3, size, size] float32 with preprocessing `name`."""
    return _get(name)(rgb, size)


def pixels_batch(name: str, images: Sequence[np.ndarray], size: int) -> np.ndarray:
    """A list of uint8 RGB images (any sizes) -> [N, 3, size, size] float32."""
    fn = _get(name)
    out = np.empty((len(images), 3, size, size), np.float32)
    for i, im in enumerate(images):
        out[i] = fn(im, size)
    return out


def card_pixels(pp: dict, size: int) -> tuple[str | None, list[str]]:
    """(preprocessing name, mismatches) for a model card's vision.preprocessing entry.

    The card records the function and its constants; a robot running an iga-jax whose constants
    differ would feed the tower the wrong pixels, so every recorded constant is compared.
    """
    fn = str(pp.get("function", ""))
    name = fn.removeprefix("iga_jax.preprocess.").removesuffix("_pixels")
    if name not in PIXELS or function_name(name) != fn:
        return None, [f"function {fn!r} is not one of this iga-jax's ({', '.join(function_name(n) for n in PIXELS)})"]
    want = preprocessing_spec(name, size)
    bad = []
    for key, value in want.items():
        have = pp.get(key)
        if key in ("mean", "std", "rescale"):
            ok = have is not None and np.shape(have) == np.shape(value) and np.allclose(have, value, rtol=0, atol=1e-7)
        else:
            ok = (list(have) if isinstance(have, list | tuple) else have) == value
        if not ok:
            bad.append(f"{key} {have!r} differs from this iga-jax's {value!r}")
    return name, bad


def owlvit_pixels(rgb: np.ndarray, size: int) -> np.ndarray:
    """uint8 RGB [H, W, 3] -> OWL-ViT pixel values [3, size, size] float32 (OwlViTImageProcessor's)."""
    return PIXELS["owlvit"](rgb, size)


def owlvit_pixels_batch(images: Sequence[np.ndarray], size: int) -> np.ndarray:
    return pixels_batch("owlvit", images, size)


def effnet_pixels(rgb: np.ndarray, size: int) -> np.ndarray:
    """uint8 RGB [H, W, 3] -> EfficientNet-Lite input [3, size, size] float32, (x - 127) / 128."""
    return PIXELS["effnet"](rgb, size)

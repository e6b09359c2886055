"""OWL-ViT dense patch features: the map the detection heads read, from a Hub id or a local checkpoint.

    enc = OwlViTEncoder.load("google/owlvit-base-patch32", spec="owlvit:google/owlvit-base-patch32")
    enc.grid                       # (24, 24, 768) at 768 px; (12, 12, 768) with image_size=384
    enc.encode([rgb_uint8, ...])   # [N, 24, 24, 768] float32

The dense map is `OwlViTForObjectDetection.image_embedder`: the vision tower's last hidden
state through post_layernorm, the class token multiplied into every patch token, then the
detection model's own layer_norm, reshaped to [h, w, d]. Other input sizes go through
`interpolate_pos_encoding` (384 px -> 12x12 for B/32, about 4x cheaper: the robot-side mode).
Pixels come from `iga_jax.preprocess.owlvit_pixels`, the numpy re-implementation of
`OwlViTImageProcessor` that deploy/ also uses.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax import io, preprocess
from iga_jax.cache import fingerprint
from iga_jax.encoders import weights
from iga_jax.errors import EncoderError

# Files that define the computation (config + tensors); their hash goes into the fingerprint.
WEIGHT_FILES = ("config.json", "*.safetensors", "*.bin")
# What a Hub download needs (the text tower's tokenizer files are not used here).
HUB_FILES = ["config.json", "*.safetensors", "preprocessor_config.json"]

# Random-weight variants for `owlvit-random:<variant>`. The text tower is unused by the dense
# map, so it is kept minimal in every variant; only the vision tower sets the cost.
RANDOM_VARIANTS: dict[str, dict[str, int]] = {
    # tests: 8x8x32 at 256 px, matching the `tiny` decoder config
    "tiny": dict(image_size=256, patch_size=32, hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64),
    # the embedded default: 24x24x128 at 768 px, tens of ms per image on 2 cores
    "demo": dict(image_size=768, patch_size=32, hidden_size=128, num_hidden_layers=4, num_attention_heads=4, intermediate_size=512),
    # the shape and cost of google/owlvit-base-patch32's vision tower, for benchmarks
    "b32": dict(image_size=768, patch_size=32, hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072),
}
PIXELS = "owlvit"  # iga_jax.preprocess: OwlViTImageProcessor's resize and CLIP mean/std
_TINY_TEXT = dict(vocab_size=1000, hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                  max_position_embeddings=16, pad_token_id=0, bos_token_id=1, eos_token_id=2)


def _hub_download(repo_id: str, spec: str) -> Path:
    """A Hub model id -> local snapshot dir, or a one-line EncoderError saying how to work offline."""
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError, RepositoryNotFoundError

    hint = (
        f"on an offline machine, download it where there is a network (hf download {repo_id} --local-dir DIR), "
        f"copy DIR here and pass owlvit:DIR, or point HF_HOME at a Hub cache that holds it"
    )
    try:
        return Path(snapshot_download(repo_id=repo_id, allow_patterns=HUB_FILES))
    except RepositoryNotFoundError:
        raise EncoderError(f"vision encoder {spec!r}: no model {repo_id!r} on the Hugging Face Hub (or it is private)") from None
    except LocalEntryNotFoundError:
        offline = os.environ.get("HF_HUB_OFFLINE", "").lower() in ("1", "true", "yes", "on")
        why = "HF_HUB_OFFLINE is set and it is not in the local Hub cache" if offline else "the Hub cannot be reached"
        raise EncoderError(f"vision encoder {spec!r}: {why}; {hint}") from None
    except (HfHubHTTPError, OSError, ValueError) as e:
        raise EncoderError(f"vision encoder {spec!r}: download failed ({type(e).__name__}: {str(e).splitlines()[0][:200]}); {hint}") from None


def _check_preprocessor(path: Path, spec: str) -> None:
    """A checkpoint whose own preprocessor disagrees with iga_jax.preprocess is refused, not silently mis-fed."""
    p = path / "preprocessor_config.json"
    if not p.exists():
        return
    try:
        pc = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise EncoderError(f"{p}: not valid JSON ({e})") from None
    for key, ours in (("image_mean", preprocess.CLIP_MEAN), ("image_std", preprocess.CLIP_STD)):
        if key in pc and not np.allclose(pc[key], ours, atol=1e-7):
            raise EncoderError(f"{p}: {key} is {pc[key]}, but iga_jax.preprocess uses {list(ours)} ({spec})")
    if pc.get("do_center_crop") or pc.get("resample", 3) != 3:
        raise EncoderError(f"{p}: expected a bicubic resize without crop (OwlViTImageProcessor), found {pc} ({spec})")


class OwlViTEncoder:
    """A loaded OWL-ViT: `encode(images)` -> dense patch features. Construct with `load`."""

    preprocessing = PIXELS

    def __init__(self, model: Any, *, spec: str, weights_id: str, weights_sha256: str, image_size: int, threads: int):
        vc = model.config.vision_config
        patch = int(vc.patch_size)
        native = int(vc.image_size)
        size = int(image_size) or native
        if size % patch:
            raise EncoderError(f"vision encoder {spec!r}: image_size {size} is not a multiple of the patch size {patch}")
        self.model = model
        self.spec = spec
        self.image_size = size
        self.threads = threads
        # Positional embeddings are learnt for `native`; other sizes interpolate them.
        self.interpolate = size != native
        self.grid = (size // patch, size // patch, int(vc.hidden_size))
        self.fingerprint = fingerprint(
            spec,
            weights_id=weights_id,
            weights_sha256=weights_sha256,
            input_size=[size, size],
            preprocessing={**preprocess.preprocessing_spec(PIXELS, size), "features": "OwlViTForObjectDetection.image_embedder"},
            output_shape=self.grid,
            output_dtype="float32",
        )

    @classmethod
    def load(cls, target: str, *, spec: str, image_size: int = 0, threads: int = 2, weights_id: str | None = None) -> OwlViTEncoder:
        if weights.looks_like_path(target):
            path = Path(target).expanduser()
            if not path.is_dir():
                raise EncoderError(f"vision encoder {spec!r}: {path} is not a directory (expected one written by save_pretrained)")
            weights_id = weights_id or path.resolve().name
        else:
            path = _hub_download(target, spec)
            weights_id = weights_id or target
        if not (path / "config.json").exists():
            raise EncoderError(f"vision encoder {spec!r}: {path} has no config.json (expected a save_pretrained checkpoint)")
        import torch
        import transformers
        from transformers import OwlViTConfig, OwlViTForObjectDetection

        transformers.utils.logging.disable_progress_bar()  # our own bars report the work that matters
        torch.set_num_threads(int(threads))
        try:
            config = OwlViTConfig.from_pretrained(path)
        except (OSError, ValueError, TypeError) as e:
            raise EncoderError(f"vision encoder {spec!r}: {path}/config.json: {str(e).splitlines()[0][:200]}") from None
        if config.model_type != "owlvit":
            raise EncoderError(f"vision encoder {spec!r}: {path}/config.json: model_type: expected 'owlvit', found {config.model_type!r}")
        _check_preprocessor(path, spec)
        try:
            model = OwlViTForObjectDetection.from_pretrained(path, dtype=torch.float32)
        except (OSError, ValueError, RuntimeError) as e:
            raise EncoderError(f"vision encoder {spec!r}: cannot load weights from {path} ({str(e).splitlines()[0][:200]})") from None
        model.eval()
        return cls(model, spec=spec, weights_id=weights_id, weights_sha256=weights.hash_files(path, WEIGHT_FILES), image_size=image_size, threads=threads)

    def encode_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """[N, 3, S, S] float32 pixel values -> [N, h, w, Dv] float32."""
        import torch

        with torch.inference_mode():
            feats, _ = self.model.image_embedder(pixel_values=torch.from_numpy(pixels), interpolate_pos_encoding=self.interpolate)
        return feats.numpy()

    def tower(self):
        """The dense map as a torch module, pixels [N, 3, S, S] -> [N, h, w, D] (export/vision.py exports it).

        `interpolate_pos_encoding` lets one checkpoint run at another input size (384 px -> 12x12 for B/32).
        """
        import torch

        det, interpolate = self.model, self.interpolate

        class DenseMap(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.det = det

            def forward(self, pixel_values):
                return self.det.image_embedder(pixel_values=pixel_values, interpolate_pos_encoding=interpolate)[0]

        return DenseMap().eval()

    def pixels(self, images: list[np.ndarray]) -> np.ndarray:
        """uint8 RGB [H, W, 3] images (any sizes) -> [N, 3, S, S] float32 (numpy; the builder overlaps it)."""
        return preprocess.pixels_batch(PIXELS, images, self.image_size)

    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        """uint8 RGB [H, W, 3] images (any sizes) -> [N, h, w, Dv] float32."""
        return self.encode_pixels(self.pixels(images))


def build_random(out: Path, variant: str, seed: int = 0) -> Path:
    """Generate a random-weight OWL-ViT deterministically from `seed` and `save_pretrained` it to `out`."""
    import tempfile

    import torch
    import transformers
    from transformers import OwlViTConfig, OwlViTForObjectDetection

    transformers.utils.logging.disable_progress_bar()
    vision = RANDOM_VARIANTS[variant]
    config = OwlViTConfig(text_config=_TINY_TEXT, vision_config=vision, projection_dim=32)
    torch.manual_seed(seed)
    model = OwlViTForObjectDetection(config).eval()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{out.name}-", dir=out.parent))
    model.save_pretrained(tmp)
    io.atomic_write_json(tmp / "iga_random.json", {"variant": variant, "seed": seed, "note": "random weights, not pretrained"})
    io.atomic_replace_dir(tmp, out)  # another process may race us: both write identical files
    return out


def random_checkpoint(target: str, *, spec: str, threads: int = 2) -> Path:
    """`<variant>[@seed]` -> its save_pretrained directory under $IGA_HOME/encoders/, generated on first use."""
    variant, _, seed_text = target.partition("@")
    if variant not in RANDOM_VARIANTS:
        raise EncoderError(f"vision encoder {spec!r}: unknown random variant {variant!r} (known: {', '.join(RANDOM_VARIANTS)})")
    try:
        seed = int(seed_text or 0)
    except ValueError:
        raise EncoderError(f"vision encoder {spec!r}: seed after '@' must be an integer, found {seed_text!r}") from None
    path = weights.home() / "encoders" / f"owlvit-random-{variant}-seed{seed}"
    if not (path / "config.json").exists():
        import torch

        torch.set_num_threads(int(threads))
        build_random(path, variant, seed)
    return path


def load_random(target: str, *, spec: str, image_size: int = 0, threads: int = 2) -> OwlViTEncoder:
    """`owlvit-random:<variant>[@seed]`: generated on first use, then loaded like any checkpoint."""
    path = random_checkpoint(target, spec=spec, threads=threads)
    return OwlViTEncoder.load(str(path), spec=spec, image_size=image_size, threads=threads, weights_id=path.name)


# Spec kinds this module serves (iga_jax.encoders discovers them): kind -> (loader, usage, needs_target).
VISION_KINDS = {
    "owlvit": (lambda target, *, spec, image_size=0, threads=2: OwlViTEncoder.load(target, spec=spec, image_size=image_size, threads=threads),
               "owlvit:<hub-id-or-dir>  OwlViTForObjectDetection.from_pretrained (a Hub id or a save_pretrained dir)", True),
    "owlvit-random": (load_random, "owlvit-random:<variant>[@seed]  a random-weight OWL-ViT (tiny | demo | b32), generated on first use", True),
}

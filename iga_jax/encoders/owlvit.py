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
import shutil
import tempfile
from collections.abc import Iterable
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
    pc = io.read_json(p, EncoderError, expect=dict)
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

    import torch
    import transformers
    from transformers import OwlViTConfig, OwlViTForObjectDetection

    transformers.utils.logging.disable_progress_bar()
    vision = RANDOM_VARIANTS[variant]
    config = OwlViTConfig(text_config=_TINY_TEXT, vision_config=vision, projection_dim=32)
    torch.manual_seed(seed)
    model = OwlViTForObjectDetection(config).eval()
    with io.staged_dir(out) as tmp:  # another process may race us: both write identical files
        model.save_pretrained(tmp)
        io.atomic_write_json(tmp / "iga_random.json", {"variant": variant, "seed": seed, "note": "random weights, not pretrained"})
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

# ---------------------------------------------------------------- a processor for random-weight checkpoints
#
# A generated checkpoint is saved without a tokenizer (the dense map the decoder reads needs none).
# A detector on it (closedloop/owl.py) needs OwlViTProcessor.from_pretrained(dir) to work offline:
# `add_processor` writes one beside the weights (which, and whose hash, are untouched): a byte-level
# CLIP BPE whose merges spell the given words whole, with OWL-ViT's image processor.

TOKENIZER_FILES = ("tokenizer.json", "vocab.json")  # either one means the directory has a tokenizer


def bytes_to_unicode() -> list[str]:
    """CLIP's (GPT-2's) byte -> printable character table, in its vocabulary order."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return [chr(c) for c in cs]


def bpe_files(words: Iterable[str]) -> tuple[dict[str, int], list[tuple[str, str]]]:
    """A byte-level CLIP BPE (vocab, merges): every byte, with and without the word-end mark `</w>`,
    plus left-to-right merges that spell each of `words` as one token; the specials last, as in CLIP
    (OWL-ViT's text tower pools at the highest id, the end-of-text token)."""
    chars = bytes_to_unicode()
    vocab = chars + [c + "</w>" for c in chars]
    seen, merges = set(vocab), []
    for w in dict.fromkeys(x for word in words for x in word.lower().split()):
        syms = [*w[:-1], w[-1] + "</w>"]
        while len(syms) > 1:
            merged = syms[0] + syms[1]
            if (syms[0], syms[1]) not in merges:
                merges.append((syms[0], syms[1]))
            if merged not in seen:
                seen.add(merged)
                vocab.append(merged)
            syms = [merged, *syms[2:]]
    vocab += ["<|startoftext|>", "<|endoftext|>"]
    return {t: i for i, t in enumerate(vocab)}, merges


def save_processor(out: Path, words: Iterable[str], *, image_size: int, max_length: int) -> Path:
    """OwlViTProcessor (OWL-ViT's image processor at `image_size`, a tiny CLIP tokenizer over `words`) -> `out`."""
    import transformers

    level = transformers.utils.logging.get_verbosity()
    transformers.utils.logging.set_verbosity_error()  # without torchvision it warns that OwlViTImageProcessor is its PIL twin
    try:
        from transformers import CLIPTokenizer, OwlViTImageProcessor, OwlViTProcessor
    finally:
        transformers.utils.logging.set_verbosity(level)

    vocab, merges = bpe_files(words)
    with tempfile.TemporaryDirectory() as d:
        Path(d, "vocab.json").write_text(json.dumps(vocab))
        Path(d, "merges.txt").write_text("#version: 0.2\n" + "".join(f"{a} {b}\n" for a, b in merges))
        # transformers 5 ignores vocab_file=/merges_file= in the constructor: from_pretrained(dir) reads them.
        # "!" (id 0) pads, as in OWL-ViT's own tokenizer, so the end-of-text token stays the highest id.
        tok = CLIPTokenizer.from_pretrained(d, model_max_length=max_length, pad_token="!")
    size = {"height": image_size, "width": image_size}
    OwlViTProcessor(image_processor=OwlViTImageProcessor(size=size, crop_size=size), tokenizer=tok).save_pretrained(out)
    return out


def has_processor(path: Path) -> bool:
    return any((path / f).is_file() for f in TOKENIZER_FILES)


def add_processor(path: Path, words: Iterable[str]) -> None:
    """Save an OwlViTProcessor over `words` into the checkpoint directory `path` (its config's image
    size and text length), the tokenizer files last: their presence marks the processor complete."""
    from iga_jax.errors import ConfigError

    cfg = json.loads((path / "config.json").read_text())
    tc, vc = cfg.get("text_config", {}), cfg.get("vision_config", {})
    words = list(words)
    vocab, _ = bpe_files(words)
    if len(vocab) > int(tc.get("vocab_size", 49408)):
        raise ConfigError(f"{path}/config.json: text_config.vocab_size {tc.get('vocab_size')} < the {len(vocab)} tokens of the generated tokenizer")
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-processor-", dir=path))
    try:
        save_processor(tmp, words, image_size=int(vc.get("image_size", 768)), max_length=int(tc.get("max_position_embeddings", 16)))
        # Racing writers write equal files.
        for f in sorted(tmp.iterdir(), key=lambda p: p.name in TOKENIZER_FILES):
            os.replace(f, path / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)



# Spec kinds this module serves (iga_jax.encoders discovers them): kind -> (loader, usage, needs_target).
VISION_KINDS = {
    "owlvit": (lambda target, *, spec, image_size=0, threads=2: OwlViTEncoder.load(target, spec=spec, image_size=image_size, threads=threads),
               "owlvit:<hub-id-or-dir>  OwlViTForObjectDetection.from_pretrained (a Hub id or a save_pretrained dir)", True),
    "owlvit-random": (load_random, "owlvit-random:<variant>[@seed]  a random-weight OWL-ViT (tiny | demo | b32), generated on first use", True),
}

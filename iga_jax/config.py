"""Named, frozen configs in one registry, with command-line overrides.

    from iga_jax import config
    cfg = config.get_config("tiny", ["model.fusion=none", "train.steps=50"])

Every field carries a one-line comment; `field_docs` reads those comments back so that
`iga train --help` lists every field with its meaning (the comment is the documentation).
This module imports no jax: the CLI builds its help from it on machines without the
training stack. The model-specific helpers (`create`, `inputs_spec`, `fake_inputs`)
import jax lazily.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import inspect
import math
import re
import typing
from collections.abc import Sequence
from typing import Any

from iga_jax.errors import ConfigError
from iga_jax.instructions import PUSH_GOAL_MODES

FUSIONS = ("mult", "film", "add", "none")
CONV_IMPLS = ("lax", "patches", "taps", "auto", "shift", "onednn")  # how iga_jax.ops computes a convolution (same function, other kernels); shift: flat-offset dots, no im2col (ops.reference.conv2d_shift); onednn: oneDNN via XLA FFI on CPU (iga_jax/ops/onednn.py)
WIDTHS = ("feat_hw", "feat_dim", "text_dim")  # model widths a feature cache records (0 in a config: take the cache's)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The IGANet decoder: vision patch features + instruction embedding -> affordance logits."""

    feat_hw: int = 24  # side of the square vision feature grid (OWL-ViT B/32 at 768 px: 24); 0: the cache's
    feat_dim: int = 768  # channels of each vision patch feature (OWL-ViT B/32 and B/16: 768); 0: the cache's
    text_dim: int = 512  # size of the instruction embedding (USE: 512, MiniLM: 384); 0: the cache's
    stem_width: int = 256  # channels of the 1x1 projection applied to the vision features first
    widths: tuple[int, ...] = (256, 128, 64, 32)  # output channels of each 3x3 conv block
    upsample: tuple[int, ...] = (1, 2, 2, 1)  # nearest-neighbour upsampling factor before each block
    fuse_blocks: tuple[int, ...] = (0, 1, 2)  # blocks whose output is fused with the instruction
    fusion: str = "mult"  # language fusion: mult (Hadamard, the paper) | film | add | none
    upsample_impl: str = "subpixel"  # x2 upsample+conv as folded 2x2 convs (subpixel, same function) | repeat
    dtype: str = "float32"  # compute dtype of convs and dense layers: float32 | bfloat16 (params and logits stay float32)
    pointwise_dot: bool = False  # 1x1 convs (stem, head) as dots (iga_jax.ops.reference.pointwise), whose kernel gradient is a YNNPACK dot, not an Eigen convolution: the stem 1.1-1.3x faster, the step within noise (docs/BENCHMARKS.md)
    conv_impl: str = "onednn"  # a runtime choice, not the model's identity (resume and export ignore it): convolutions as XLA FFI calls into oneDNN on CPU, forward and backward, the lax reference on other platforms (onednn: iga_jax/ops/onednn.py; lax where the kernel is not built, or with bfloat16) | lax convs (lax) | patches then one dot (patches) | one dot per tap, summed (taps) | auto (patches where >= 64 outputs, else lax) | one dot per tap over row offsets of the flattened padded map, no copies (shift)

    def __post_init__(self):
        if self.fusion not in FUSIONS:
            raise ConfigError(f"model.fusion: expected one of {'|'.join(FUSIONS)}, found {self.fusion!r}")
        if self.upsample_impl not in ("subpixel", "repeat"):
            raise ConfigError(f"model.upsample_impl: expected subpixel|repeat, found {self.upsample_impl!r}")
        if self.conv_impl not in CONV_IMPLS:
            raise ConfigError(f"model.conv_impl: expected {'|'.join(CONV_IMPLS)}, found {self.conv_impl!r}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ConfigError(f"model.dtype: expected float32|bfloat16, found {self.dtype!r}")
        if len(self.widths) != len(self.upsample):
            raise ConfigError(
                f"model.widths and model.upsample: expected the same length, found "
                f"{len(self.widths)} and {len(self.upsample)}"
            )
        if not self.widths:
            raise ConfigError("model.widths: expected at least one block, found none")
        for name in ("feat_hw", "feat_dim", "text_dim"):
            if getattr(self, name) < 0:
                raise ConfigError(f"model.{name}: expected a positive integer (or 0: from the cache), found {getattr(self, name)}")
        if self.stem_width <= 0:
            raise ConfigError(f"model.stem_width: expected a positive integer, found {self.stem_width}")
        if any(w <= 0 for w in self.widths) or any(u < 1 for u in self.upsample):
            raise ConfigError(
                f"model.widths/upsample: expected positive values, found {self.widths} / {self.upsample}"
            )
        bad = [b for b in self.fuse_blocks if not 0 <= b < len(self.widths)]
        if bad:
            raise ConfigError(
                f"model.fuse_blocks: expected indices in [0, {len(self.widths)}), found {list(bad)}"
            )

    @property
    def map_hw(self) -> int:
        """Side of the predicted affordance map (0 while feat_hw is still to come from the cache)."""
        return self.feat_hw * math.prod(self.upsample)

    @property
    def unresolved(self) -> tuple[str, ...]:
        """The widths left to the cache (0)."""
        return tuple(n for n in WIDTHS if getattr(self, n) == 0)

    def with_widths(self, feat_hw: int, feat_dim: int, text_dim: int) -> ModelConfig:
        """The widths left at 0 filled in (a cache manifest's); the given ones are kept (and checked by the caller)."""
        have = {"feat_hw": feat_hw, "feat_dim": feat_dim, "text_dim": text_dim}
        return dataclasses.replace(self, **{n: int(have[n]) for n in self.unresolved})

    def _resolved(self) -> None:
        if self.unresolved:
            raise ConfigError(f"model.{self.unresolved[0]}=0 (from the cache) is not resolved yet; train on a cache, or give it")

    def create(self, seed: int = 0):
        """A freshly initialised `iga_jax.model.IGANet`."""
        from iga_jax import model

        self._resolved()
        return model.IGANet.from_config(self, seed=seed)

    def inputs_spec(self, batch: int = 1) -> dict[str, Any]:
        """`jax.ShapeDtypeStruct`s of the decoder's inputs (export, benchmarks and tests reuse these)."""
        import jax
        import jax.numpy as jnp

        self._resolved()
        return {
            "vision": jax.ShapeDtypeStruct((batch, self.feat_hw, self.feat_hw, self.feat_dim), jnp.float32),
            "text": jax.ShapeDtypeStruct((batch, self.text_dim), jnp.float32),
        }

    def fake_inputs(self, batch: int = 1, seed: int = 0) -> dict[str, Any]:
        """Random inputs matching `inputs_spec`."""
        import jax

        spec = self.inputs_spec(batch)
        keys = jax.random.split(jax.random.key(seed), len(spec))
        return {k: jax.random.normal(r, s.shape, s.dtype) for r, (k, s) in zip(keys, spec.items(), strict=True)}


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The feature cache the trainer reads, and the synthetic cache used before real encoders."""

    synth_train: int = 2048  # samples in the synthetic cache's train split
    synth_val: int = 256  # samples in the synthetic cache's val split
    synth_categories: int = 8  # object categories in the synthetic task (each with its own feature prototype)
    synth_parts: int = 2  # functional parts per synthetic object (e.g. handle, body)
    synth_seed: int = 0  # seed of the synthetic cache generator
    shard_size: int = 256  # samples per cache shard
    verify_on_start: bool = True  # hash every shard before training starts (refuse a corrupt cache)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The optimiser, schedule and bookkeeping of `train.train`."""

    batch_size: int = 8  # samples per optimiser step
    steps: int = 2000  # total optimiser steps (the cosine schedule spans these)
    lr: float = 1e-3  # peak learning rate of the warmup-cosine schedule
    warmup_steps: int = 100  # linear warmup steps before the cosine decay
    end_lr_frac: float = 0.01  # final learning rate as a fraction of the peak
    weight_decay: float = 1e-4  # AdamW decoupled weight decay
    grad_clip: float = 1.0  # global gradient-norm clip (0 disables)
    seed: int = 0  # seed of the parameter init and of the data shuffle
    log_every: int = 10  # steps between metrics.jsonl / TensorBoard scalar writes
    eval_every: int = 200  # steps between evaluations on the val split (0: only at the end)
    ckpt_every: int = 200  # steps between checkpoints (the last step is always saved)
    keep_ckpts: int = 3  # checkpoints kept on disk (older ones are deleted)
    eval_images: int = 4  # val samples drawn as predicted-vs-ground-truth heatmaps at each eval
    eval_batch: int = 32  # batch size of evaluation passes
    progress: bool = True  # show a tqdm progress bar with steps/s and ETA

    def __post_init__(self):
        for name in ("batch_size", "steps", "log_every", "ckpt_every", "keep_ckpts", "eval_batch"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"train.{name}: expected a positive integer, found {getattr(self, name)}")
        if self.lr <= 0:
            raise ConfigError(f"train.lr: expected a positive float, found {self.lr}")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """The frozen encoders `iga cache build` runs (specs: see iga_jax/encoders/__init__.py)."""

    vision: str = "owlvit:google/owlvit-base-patch32"  # vision encoder spec: owlvit:<hub-id-or-dir> | owlvit-random:<variant> | effnet-lite0[:<weights>]
    text: str = "use:https://tfhub.dev/google/universal-sentence-encoder/4"  # text encoder spec: use:<handle-or-dir> | minilm
    image_size: int = 0  # square input size in px (0: the checkpoint's own, 768 for B/32; 384 gives a 12x12 grid)
    threads: int = 2  # torch CPU threads for the encoders
    batch: int = 4  # images per vision forward pass in `iga cache build`
    push_goal: str = "drop"  # a push's goal clause ("toward the bowl") in the text the decoder reads: drop (the planner reads it; the decoder is told only what to act on) | keep (the paper's: the whole instruction)

    def __post_init__(self):
        if self.push_goal not in PUSH_GOAL_MODES:
            raise ConfigError(f"encoders.push_goal: expected {'|'.join(PUSH_GOAL_MODES)}, found {self.push_goal!r}")
        if self.image_size < 0 or self.threads <= 0 or self.batch <= 0:
            raise ConfigError(
                f"encoders: expected image_size >= 0, threads > 0 and batch > 0, found "
                f"{self.image_size}, {self.threads}, {self.batch}"
            )


@dataclasses.dataclass(frozen=True)
class Config:
    """A complete experiment: model, data and training."""

    name: str = "b32"  # registry name this config was built from
    model: ModelConfig = ModelConfig()  # the decoder
    data: DataConfig = DataConfig()  # the feature cache and the synthetic task
    train: TrainConfig = TrainConfig()  # optimisation and bookkeeping
    encoders: EncoderConfig = EncoderConfig()  # the frozen encoders the cache builder runs


def _tiny() -> Config:
    # Small enough that the CI smoke test learns the synthetic task in well under a minute on
    # 2 cores, but with the same structure as b32: stem, 3 fused blocks, upsampling between them.
    return Config(
        name="tiny",
        model=ModelConfig(
            feat_hw=8,
            feat_dim=32,
            text_dim=16,
            stem_width=32,
            widths=(32, 32, 16),
            upsample=(1, 2, 1),
            fuse_blocks=(0, 1, 2),
        ),
        data=DataConfig(synth_train=512, synth_val=128, synth_categories=4, shard_size=128),
        train=TrainConfig(
            batch_size=16, steps=300, lr=3e-3, warmup_steps=20, log_every=10, eval_every=100,
            ckpt_every=100, eval_batch=64, eval_images=2,
        ),
        # An 8x8x32 random OWL-ViT matches the decoder; MiniLM needs model.text_dim=384.
        encoders=EncoderConfig(vision="owlvit-random:tiny", text="minilm"),
    )


def _b32() -> Config:
    # OWL-ViT B/32 at 768 px: 24x24x768 patch features, USE 512-d text, 96x96 maps.
    return Config(name="b32")


def _b16() -> Config:
    # OWL-ViT B/16 at 768 px: 48x48x768. One 2x upsampling keeps the map at 96x96 and the
    # FLOPs per sample close to b32's (the grid is already 4x denser).
    return Config(
        name="b16",
        model=ModelConfig(
            feat_hw=48, stem_width=128, widths=(128, 64, 64, 32), upsample=(1, 2, 1, 1)
        ),
    )


def _demo() -> Config:
    # The embedded default: ImageNet-pretrained EfficientNet-Lite0 (the pip package's weights,
    # offline; 24x24x432 at 768 px) and the real MiniLM (384-d). The widths are the cache's (0), so
    # `iga cache build --vision owlvit:google/owlvit-base-patch32` (or owlvit-random:demo) trains
    # with this config unchanged.
    return Config(
        name="demo",
        model=ModelConfig(feat_hw=0, feat_dim=0, text_dim=0, stem_width=128, widths=(128, 64, 32, 32)),
        data=DataConfig(shard_size=128),
        train=TrainConfig(batch_size=16, steps=600, lr=2e-3, warmup_steps=50, eval_every=200, ckpt_every=200),
        encoders=EncoderConfig(vision="effnet-lite0", text="minilm", image_size=768, batch=8),
    )


REGISTRY: dict[str, typing.Callable[[], Config]] = {"tiny": _tiny, "b32": _b32, "b16": _b16, "demo": _demo}


def names() -> list[str]:
    return sorted(REGISTRY)


def _suggest(word: str, options: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def get_config(name: str, overrides: Sequence[str] = ()) -> Config:
    """The registry entry `name`, with `section.field=value` overrides applied."""
    if name not in REGISTRY:
        raise ConfigError(f"unknown config {name!r}{_suggest(name, names())} (known: {', '.join(names())})")
    return apply_overrides(REGISTRY[name](), overrides)


# --- overrides -------------------------------------------------------------------------------

_SECTIONS = {"model": ModelConfig, "data": DataConfig, "train": TrainConfig, "encoders": EncoderConfig}


def all_fields() -> list[str]:
    return [f"{s}.{f.name}" for s, cls in _SECTIONS.items() for f in dataclasses.fields(cls)]


def _parse_value(key: str, field_type: Any, text: str) -> Any:
    text = text.strip()
    try:
        if field_type is bool:
            low = text.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if field_type is int:
            return int(text)
        if field_type is float:
            return float(text)
        if field_type is str:
            return text
        if typing.get_origin(field_type) is tuple:
            inner = typing.get_args(field_type)[0]
            parts = [p for p in text.strip("()[] ").split(",") if p.strip()]
            return tuple(inner(p.strip()) for p in parts)
    except ValueError:
        pass
    else:
        raise ConfigError(f"{key}: unsupported field type {field_type}")
    tname = getattr(field_type, "__name__", str(field_type))
    if typing.get_origin(field_type) is tuple:
        tname = "comma-separated " + typing.get_args(field_type)[0].__name__ + "s"
    raise ConfigError(f"{key}: expected {tname}, found {text!r}")


def override_sections(sections: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply `section.field=value` strings (a leading `--` is accepted) to dataclass instances by
    section name; the one parser of overrides (the training config's, `iga eval sim`'s criteria).

    A value must parse as its field's type (`true`/`false`/`1`/`0`/`yes`/`no`/`on`/`off` for a
    bool); anything else is a one-line ConfigError naming the field, as is an unknown field."""
    out = dict(sections)
    known = [f"{s}.{f.name}" for s, obj in sections.items() for f in dataclasses.fields(obj)]
    shape = "|".join(sections) + ".<field>=value"
    for raw in overrides:
        item = raw[2:] if raw.startswith("--") else raw
        if "=" not in item:
            raise ConfigError(f"override {raw!r}: expected {shape}, e.g. {known[0]}=...")
        key, value = item.split("=", 1)
        section, _, fname = key.partition(".")
        hints = typing.get_type_hints(type(out[section])) if section in out else {}
        if fname not in hints:
            raise ConfigError(f"override {key!r}: unknown field{_suggest(key, known)} (expected {shape})")
        out[section] = dataclasses.replace(out[section], **{fname: _parse_value(key, hints[fname], value)})
    return out


def apply_overrides(cfg: Config, overrides: Sequence[str]) -> Config:
    """Apply `section.field=value` strings (a leading `--` is accepted) to a config."""
    return dataclasses.replace(cfg, **override_sections({s: getattr(cfg, s) for s in _SECTIONS}, overrides))


# --- serialisation ---------------------------------------------------------------------------


def to_dict(cfg: Config) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def from_dict(d: dict[str, Any]) -> Config:
    """Inverse of `to_dict` (config.json in a run directory). Unknown keys are an error."""
    try:
        sections = {}
        for s, cls in _SECTIONS.items():
            hints = typing.get_type_hints(cls)
            values = dict(d.get(s, {}))
            unknown = set(values) - set(hints)
            if unknown:
                raise ConfigError(f"config.json: unknown field(s) {sorted(f'{s}.{u}' for u in unknown)}")
            for k, v in values.items():
                if typing.get_origin(hints[k]) is tuple:
                    values[k] = tuple(v)
            sections[s] = cls(**values)
        return Config(name=d.get("name", "custom"), **sections)
    except TypeError as e:
        raise ConfigError(f"config.json: {e}") from None


# --- documentation from comments -------------------------------------------------------------

_FIELD_RE = re.compile(r"^\s+(\w+):[^#]*#\s*(.+?)\s*$")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The trailing comment of every field of a config dataclass, by field name."""
    docs = {}
    for line in inspect.getsource(cls).splitlines():
        m = _FIELD_RE.match(line)
        if m:
            docs[m.group(1)] = m.group(2)
    return docs


def describe(cfg: Config) -> str:
    """Every overridable field with its value in `cfg` and its comment (used by --help)."""
    lines = []
    for s, cls in _SECTIONS.items():
        docs = field_docs(cls)
        section = getattr(cfg, s)
        for f in dataclasses.fields(cls):
            value = getattr(section, f.name)
            if isinstance(value, tuple):
                value = ",".join(map(str, value))
            lines.append(f"  {s}.{f.name}={value}\n      {docs.get(f.name, '')}")
    return "\n".join(lines)

"""Evaluation of a model on a cache split: predictions and the metrics of iga_jax.metrics.

    iga eval --run RUN --cache CACHE          # writes RUN/eval.json: {"val": {"top1_hit": ...}}
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx

from data.loader import eval_batches
from iga_jax import config as config_lib
from iga_jax import io, metrics
from iga_jax.errors import CacheError, RunDirError
from iga_jax.features import FeatureCache


@nnx.jit
def _forward(model, vision, text):
    return model(vision, text)


def predict(model: nnx.Module, cache: FeatureCache, split: str, batch_size: int) -> dict[str, np.ndarray]:
    """Logits [N, H, W] for every sample of `split`, with targets and regions."""
    logits, targets, regions = [], [], []
    for batch in eval_batches(cache, split, batch_size):
        n = len(batch["vision"])
        pad = batch_size - n
        # Pad the last batch to a full one so the forward pass compiles once.
        v = np.concatenate([batch["vision"], np.zeros((pad, *batch["vision"].shape[1:]), np.float32)]) if pad else batch["vision"]
        t = np.concatenate([batch["text"], np.zeros((pad, *batch["text"].shape[1:]), np.float32)]) if pad else batch["text"]
        logits.append(np.asarray(_forward(model, v, t))[:n])
        targets.append(batch["target"])
        regions.append(batch["region"])
    return {"logits": np.concatenate(logits), "target": np.concatenate(targets), "region": np.concatenate(regions)}


def evaluate(model: nnx.Module, cache: FeatureCache, split: str, batch_size: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    out = predict(model, cache, split, batch_size)
    pred = metrics.softmax_map(out["logits"])
    image_ids = cache.meta("image_id")[cache.indices(split)]
    return metrics.summarize(pred, out["target"], out["region"], image_ids), out


def load_run(run: str | Path, compute_dtype: str | None = None) -> tuple[config_lib.Config, nnx.Module, int]:
    """The config and the newest readable inference params of a run directory.

    `compute_dtype` overrides `model.dtype` (params are float32 either way): the exporter asks
    for float32 so that a model trained with bfloat16 compute ships as a float32 ONNX graph.
    """
    from train.checkpoint import Checkpointer

    run = Path(run)
    cfg_path = run / "config.json"
    if not cfg_path.exists():
        raise RunDirError(f"{run}: not a run directory (no config.json)")
    cfg = config_lib.from_dict(json.loads(cfg_path.read_text()))
    if compute_dtype is not None:
        cfg = config_lib.apply_overrides(cfg, [f"model.dtype={compute_dtype}"])
    model = cfg.model.create(cfg.train.seed)
    params = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    ckpt = Checkpointer(run / "checkpoints", read_only=True)
    if not ckpt.steps():
        raise RunDirError(f"{run}: no checkpoint in {run / 'checkpoints'}")
    step, restored = ckpt.restore_params(params)
    state = nnx.state(model, nnx.Param)
    nnx.replace_by_pure_dict(state, restored)
    nnx.update(model, state)
    return cfg, model, step


def eval_run(run: str | Path, cache_dir: str | Path, splits: list[str] | None = None) -> dict[str, Any]:
    """Evaluate a run's latest checkpoint on every split of a cache; writes RUN/eval.json."""
    cfg, model, step = load_run(run)
    cache = FeatureCache(cache_dir)
    m = cfg.model
    cache.check_model(m.feat_hw, m.feat_dim, m.text_dim, m.map_hw, where=f"run {run}")
    splits = splits or [s for s in ("train", "val", "test") if cache.manifest.get("splits", {}).get(s)]
    if not splits:
        raise CacheError(f"{cache_dir}: no samples in any split")
    result: dict[str, Any] = {"step": step}
    for split in splits:
        result[split], _ = evaluate(model, cache, split, cfg.train.eval_batch)
    result = {k: result[k] for k in [*splits, "step"]}
    io.atomic_write_json(Path(run) / "eval.json", jax.tree.map(lambda x: x, result))
    return result

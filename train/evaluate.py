"""Evaluation of a model on a cache split: predictions and the metrics of iga_jax.metrics.

    iga eval --run RUN --cache CACHE          # writes RUN/eval.json: {"val": {"top1_hit": ...}}
    iga eval --run RUN --cache CACHE --report DIR [--name NAME]   # DIR/offline.json, per group

`offline_eval` computes the metrics of every evaluated split, of all of them together, and of
each (object seen/unseen, instruction seen/unseen) group present in the cache's per-sample tags
(iga_jax/cache/format.py). Each row is `metrics.summarize` of exactly its samples, so instruction
sensitivity only pairs samples of one image that fall in the same group (None: no such pair).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx

from iga_jax import config as config_lib
from iga_jax import io, metrics
from iga_jax.cache import TAGS, UNKNOWN, FeatureCache, group_name
from iga_jax.data.loader import eval_batches
from iga_jax.errors import CacheError, RunDirError
from iga_jax.fingerprints import encoders_differ
from iga_jax.instructions import push_goal_mode

# Group rows in reading order: the 2x2 seen/unseen table first, partial tags after.
GROUPS = [group_name(o, i) for o in TAGS for i in TAGS if (o, i) != (UNKNOWN, UNKNOWN)]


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
    from iga_jax.train.checkpoint import Checkpointer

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


def check_encoders(run: str | Path, cache: FeatureCache) -> None:
    """Refuse a cache whose vision or text fingerprint differs from the training cache's (RUN/cache.json).

    Equal shapes are not enough: another encoder of the same width gives features the decoder has
    never seen, and its metrics would be garbage that looks like a result.
    """
    saved = Path(run) / "cache.json"
    if not saved.exists():
        return  # a run from before cache.json: shapes are all there is to check
    trained = json.loads(saved.read_text()).get("encoders", {})
    if bad := encoders_differ(trained, cache.encoders, ("vision", "text")):
        role, diff = bad
        raise CacheError(
            f"{cache.root}: its {role} encoder is {_fp_name(cache.encoders.get(role) or {}, role)}, the run {run} was trained on "
            f"{_fp_name(trained.get(role) or {}, role)} (fingerprints differ: {diff[:300]})"
        )


def _fp_name(fp: dict[str, Any], role: str) -> str:
    sha = str(fp.get("weights_sha256") or "")[:12]
    # Two text caches of the same weights differ in what they embedded (encoders.push_goal).
    goal = f", push_goal {push_goal_mode(fp)}" if role == "text" else ""
    return f"{fp.get('name')!r} (weights sha256 {sha or '-'}, output {fp.get('output_shape')}{goal})"


def _open(run: str | Path, cache_dir: str | Path, splits: list[str] | None) -> tuple[config_lib.Config, nnx.Module, int, FeatureCache, list[str]]:
    """The run's config, model and step, the cache (checked against the model and its encoders) and the splits to evaluate."""
    cache = FeatureCache(cache_dir)
    check_encoders(run, cache)  # before the checkpoint is restored: a wrong cache costs nothing
    cfg, model, step = load_run(run)
    m = cfg.model
    cache.check_model(m.feat_hw, m.feat_dim, m.text_dim, m.map_hw, where=f"run {run}")
    present = cache.manifest.get("splits", {})
    splits = splits or [s for s in ("train", "val", "test") if present.get(s)]
    if not splits:
        raise CacheError(f"{cache_dir}: no samples in any split")
    empty = [s for s in splits if not present.get(s)]
    if empty:
        raise CacheError(f"{cache_dir}: split {empty[0]!r} is empty (splits: {present})")
    return cfg, model, step, cache, splits


def _json_number(x: Any) -> Any:
    """NaN (a metric with nothing to average, e.g. sensitivity without pairs) -> None: strict JSON."""
    return None if isinstance(x, float) and not np.isfinite(x) else x


def group_metrics(pred: np.ndarray, target: np.ndarray, region: np.ndarray, image_ids: np.ndarray,
                  splits: np.ndarray, object_split: np.ndarray, instruction_split: np.ndarray,
                  intents: np.ndarray | None = None) -> dict[str, dict[str, Any]]:
    """Rows "all", each split, each seen/unseen group present and each intent named ("intent:<name>",
    when the cache names more than one), each `metrics.summarize` of its samples.

    pred/target/region are [N, H, W]; the rest are [N] per-sample tags. Samples whose tags are
    both unknown are in "all" and their split's row only.
    """
    rows: dict[str, np.ndarray] = {"all": np.ones(len(pred), bool)}
    for s in dict.fromkeys(splits.tolist()):
        rows[str(s)] = splits == s
    groups = np.array([group_name(o, i) for o, i in zip(object_split.tolist(), instruction_split.tolist(), strict=True)])
    for g in GROUPS:
        if (groups == g).any():
            rows[g] = groups == g
    named = sorted({str(x) for x in (intents.tolist() if intents is not None else ()) if x})
    if len(named) > 1:  # one intent would only repeat "all"
        for name in named:
            rows[f"intent:{name}"] = intents == name
    out = {}
    for name, mask in rows.items():
        summary = metrics.summarize(pred[mask], target[mask], region[mask], image_ids[mask])
        out[name] = {k: _json_number(v) for k, v in summary.items()}
    return out


def offline_eval(run: str | Path, cache_dir: str | Path, splits: list[str] | None = None) -> dict[str, Any]:
    """Metrics of a run's latest checkpoint per split and per seen/unseen group (an offline.json entry)."""
    cfg, model, step, cache, splits = _open(run, cache_dir, splits)
    preds, targets, regions, index = [], [], [], []
    for split in splits:
        out = predict(model, cache, split, cfg.train.eval_batch)
        preds.append(metrics.softmax_map(out["logits"]))
        targets.append(out["target"])
        regions.append(out["region"])
        index.append(cache.indices(split))  # predict reads a split in cache order, as indices() lists it
    idx = np.concatenate(index)
    tags = {f: cache.meta(f)[idx] for f in ("image_id", "split", "object_split", "instruction_split", "intent")}
    groups = group_metrics(np.concatenate(preds), np.concatenate(targets), np.concatenate(regions), tags["image_id"],
                           tags["split"], tags["object_split"], tags["instruction_split"], tags["intent"])
    return {
        "run": str(Path(run).resolve()),
        "step": int(step),
        "config": cfg.name,
        "cache": str(Path(cache_dir).resolve()),
        "cache_manifest_sha256": cache.manifest.get("manifest_sha256"),
        "splits": list(splits),
        "groups": groups,
    }


def eval_run(run: str | Path, cache_dir: str | Path, splits: list[str] | None = None) -> dict[str, Any]:
    """Evaluate a run's latest checkpoint on every split of a cache; writes RUN/eval.json."""
    cfg, model, step, cache, splits = _open(run, cache_dir, splits)
    result: dict[str, Any] = {"step": step}
    for split in splits:
        result[split], _ = evaluate(model, cache, split, cfg.train.eval_batch)
    result = {k: result[k] for k in [*splits, "step"]}
    io.atomic_write_json(Path(run) / "eval.json", jax.tree.map(lambda x: x, result))
    return result

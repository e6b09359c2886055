"""The one trainer: `train(config, workdir, cache_dir)`.

    iga train --config tiny --cache /tmp/cache --workdir /tmp/run

Run directory:
  config.json        the full config, model widths resolved from the cache (resume reads it back and refuses a
                     different one; model.conv_impl, a runtime choice, may change: the checkpoints are the same)
  cache.json         the cache's path and encoder fingerprints (export and control check them)
  metrics.jsonl      one JSON row per logged step and per evaluation
  runtime.json       how each start of the run computed: the conv_impl it resolved to (onednn falls back to
                     lax where its kernel is not built, and off CPU), devices, jax version; a resume appends one entry
  tb/                TensorBoard events (scalars, predicted-vs-ground-truth heatmaps)
  checkpoints/       orbax steps (train/checkpoint.py)
  eval.json          written by `iga eval`

Exact resume: params, optimizer state and the grain iterator state are all restored, and the
step is deterministic given them, so a run killed at any point and resumed produces the same
losses and parameters as an uninterrupted one (tests/test_resume.py).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import os
import shutil
import signal
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import optax
from flax import nnx

from iga_jax import config as config_lib
from iga_jax import io, ops
from iga_jax.cache import FeatureCache
from iga_jax.data.loader import train_dataset
from iga_jax.errors import CacheError, RunDirError, TrainingDiverged
from iga_jax.loss import cross_entropy
from iga_jax.train import parallel
from iga_jax.train.checkpoint import Checkpointer
from iga_jax.train.evaluate import evaluate
from iga_jax.train.writers import MetricWriter, heatmap_panel

# Fault injection for the resume and reliability tests: SIGKILL this process right after the
# checkpoint of the given step is on disk. Real pre-emption, not a clean exit.
_KILL_AFTER_STEP = "IGA_FAULT_KILL_AFTER_STEP"


def make_optimizer(cfg: config_lib.TrainConfig) -> tuple[optax.GradientTransformation, optax.Schedule]:
    warmup = min(cfg.warmup_steps, max(cfg.steps - 1, 0))
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.lr,
        warmup_steps=warmup,
        decay_steps=max(cfg.steps, warmup + 1),
        end_value=cfg.lr * cfg.end_lr_frac,
    )
    parts = [optax.clip_by_global_norm(cfg.grad_clip)] if cfg.grad_clip > 0 else []
    parts.append(optax.adamw(schedule, weight_decay=cfg.weight_decay))
    return optax.chain(*parts), schedule


def loss_fn(model: nnx.Module, batch: dict[str, jax.Array]) -> jax.Array:
    return cross_entropy(model(batch["vision"], batch["text"]), batch["target"]).mean()


@nnx.jit(donate_argnums=(0, 1))
def train_step(model: nnx.Module, optimizer: nnx.Optimizer, batch: dict[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
    """One AdamW step; model and optimizer state are donated (updated in place)."""
    loss, grads = nnx.value_and_grad(loss_fn)(model, batch)
    optimizer.update(model, grads)
    return loss, optax.tree.norm(grads)


def _mesh_context(mesh):
    return jax.set_mesh(mesh) if mesh is not None else contextlib.nullcontext()


def _prepare_workdir(cfg: config_lib.Config, workdir: Path, resume: bool, overwrite: bool) -> None:
    exists = workdir.exists() and any(workdir.iterdir())
    if resume and overwrite:
        raise RunDirError("--resume and --overwrite are mutually exclusive")
    if exists and not (resume or overwrite):
        raise RunDirError(f"{workdir} exists; pass --resume to continue that run or --overwrite to replace it")
    if exists and overwrite:
        shutil.rmtree(workdir)
    if resume and exists:
        saved_path = workdir / "config.json"
        if not saved_path.exists():
            raise RunDirError(f"{workdir}: cannot resume, no config.json")
        saved = config_lib.to_dict(config_lib.from_dict(json.loads(saved_path.read_text())))
        given = config_lib.to_dict(cfg)
        # Bookkeeping fields may change on resume; anything that changes the numbers may not.
        # model.conv_impl only picks the kernels of the same function (iga_jax.ops).
        free = {"train": {"progress", "log_every", "eval_every", "eval_images"}, "model": {"conv_impl"}}
        diffs = [
            f"{s}.{k}: run has {saved[s][k]!r}, given {given[s][k]!r}"
            for s in ("model", "data", "train")
            for k in saved[s]
            if saved[s][k] != given[s][k] and k not in free.get(s, ())
        ]
        if diffs:
            raise RunDirError(f"{workdir}: cannot resume with a different config: " + "; ".join(diffs))
    workdir.mkdir(parents=True, exist_ok=True)
    io.atomic_write_json(workdir / "config.json", config_lib.to_dict(cfg))


def _check_same_encoders(workdir: Path, cache: FeatureCache, resume: bool) -> None:
    """A resumed run must keep reading features of the encoders it started with (same dims is not enough)."""
    saved = workdir / "cache.json"
    if not (resume and saved.exists()):
        return
    from iga_jax.fingerprints import encoders_differ

    old = json.loads(saved.read_text()).get("encoders", {})
    if bad := encoders_differ(old, cache.encoders):
        raise RunDirError(f"{workdir}: cannot resume on {cache.root}: its {bad[0]} encoder fingerprint differs from the run's ({bad[1]})")


def _record_start(workdir: Path, cfg: config_lib.Config, mesh, start: int) -> None:
    """Appends this start to runtime.json. config.json keeps what was asked for (resume compares it);
    this says what ran, so a run that silently fell back from onednn to lax shows it."""
    path = workdir / "runtime.json"
    starts = io.read_json(path, RunDirError, expect=dict).get("starts", []) if path.exists() else []
    devices = list(mesh.devices.flat) if mesh is not None else jax.local_devices()[:1]
    resolved = ops.resolve(cfg.model.conv_impl, cfg.model.dtype, devices[0].platform)
    starts.append({
        "step": start,
        "time_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "conv_impl": {"configured": cfg.model.conv_impl, "resolved": resolved},
        "devices": len(devices),
        "platform": devices[0].platform,
        "jax": jax.__version__,
    })
    io.atomic_write_json(path, {"starts": starts})


def widths_from_cache(cfg: config_lib.Config, cache: FeatureCache) -> config_lib.Config:
    """`cfg` with the model widths it leaves at 0 taken from the cache manifest (one home for them).

    Widths the config does give are kept, and `check_model` then refuses any that disagree.
    """
    h, w, dv = cache.shapes.vision
    if cfg.model.unresolved and h != w:
        raise CacheError(f"{cache.root}: vision features are {h}x{w}, the decoder needs a square grid")
    return dataclasses.replace(cfg, model=cfg.model.with_widths(h, dv, cache.shapes.text_dim))


def _open_cache(cfg: config_lib.Config, cache_dir: str | Path) -> tuple[config_lib.Config, FeatureCache]:
    cache = FeatureCache(cache_dir)
    cfg = widths_from_cache(cfg, cache)
    m = cfg.model
    cache.check_model(m.feat_hw, m.feat_dim, m.text_dim, m.map_hw, where=f"config {cfg.name!r}")
    if cfg.data.verify_on_start:
        cache.verify()
    if not cache.manifest.get("splits", {}).get("train"):
        raise CacheError(f"{cache_dir}: the cache has no 'train' split (splits: {cache.manifest.get('splits')})")
    return cfg, cache


def _eval_and_log(model, cache, cfg, writer: MetricWriter | None, step: int) -> dict[str, Any] | None:
    # Every process evaluates its local copy (cheap at val size); only the primary one writes.
    if not cache.manifest.get("splits", {}).get("val"):
        return None
    result, out = evaluate(model, cache, "val", cfg.train.eval_batch)
    if writer is None:
        return result
    writer.write({"step": step, "split": "val", **result})
    k = min(cfg.train.eval_images, len(out["logits"]))
    panels = [heatmap_panel(out["target"][i], out["logits"][i]) for i in range(k)]
    writer.images("val/gt_vs_pred", panels, step)
    return result


def train(
    cfg: config_lib.Config,
    workdir: str | Path,
    cache_dir: str | Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Train `cfg` on the cache at `cache_dir`; returns the final val metrics (or {})."""
    # A full disk anywhere in the run directory (metrics, TensorBoard, checkpoints) is one clear
    # DiskFullError; checkpoints already sealed stay intact (tests/reliability/test_disk_full.py).
    with io.no_space_as_error(workdir, "writing the run directory"):
        return _train(cfg, Path(workdir), cache_dir, resume=resume, overwrite=overwrite)


def _train(cfg: config_lib.Config, workdir: Path, cache_dir: str | Path, *, resume: bool, overwrite: bool) -> dict[str, Any]:
    cfg, cache = _open_cache(cfg, cache_dir)  # before touching the run directory: a bad cache changes nothing
    tc = cfg.train
    primary = jax.process_index() == 0
    if primary:
        _prepare_workdir(cfg, workdir, resume, overwrite)
        _check_same_encoders(workdir, cache, resume)
        io.atomic_write_json(workdir / "cache.json", {"path": str(Path(cache_dir).absolute()), "encoders": cache.encoders, "shapes": cache.manifest["shapes"]})
    parallel.barrier("workdir")

    mesh = parallel.make_mesh()
    if mesh is not None and tc.batch_size % mesh.size:
        raise RunDirError(f"train.batch_size={tc.batch_size} is not divisible by the {mesh.size} devices")
    model = cfg.model.create(tc.seed)
    tx, schedule = make_optimizer(tc)
    optimizer = nnx.Optimizer(model, tx, wrt=nnx.Param)
    parallel.replicate(model, mesh)
    parallel.replicate(optimizer, mesh)
    dataset = train_dataset(cache, "train", tc.batch_size, tc.seed, jax.process_index(), jax.process_count())
    data_iter = iter(dataset)

    ckpt = Checkpointer(workdir / "checkpoints", keep=tc.keep_ckpts)
    start = 0
    if resume:
        params_like = nnx.to_pure_dict(nnx.state(model, nnx.Param))
        opt_like = nnx.to_pure_dict(nnx.state(optimizer))
        restored = ckpt.restore(params_like, opt_like)
        if restored is not None:
            start, params, opt_state, data_state, _ = restored
            for obj, tree, filt in ((model, params, nnx.Param), (optimizer, opt_state, None)):
                state = nnx.state(obj, filt) if filt is not None else nnx.state(obj)
                nnx.replace_by_pure_dict(state, tree)
                nnx.update(obj, state)
            data_iter.set_state(data_state)
    writer = MetricWriter(workdir, resume_step=start if resume else None) if primary else None
    if primary:
        _record_start(workdir, cfg, mesh, start)
    kill_after = int(os.environ.get(_KILL_AFTER_STEP, "0") or 0)

    bar = None
    if tc.progress and start < tc.steps and primary:
        from iga_jax.progress import Reporter

        bar = Reporter(tc.steps, start, f"train {cfg.name}")
    last_val: dict[str, Any] = {}
    t0 = time.perf_counter()
    try:
        for step in range(start + 1, tc.steps + 1):
            batch = next(data_iter)
            inputs = parallel.shard_batch({k: batch[k] for k in ("vision", "text", "target")}, mesh)
            with _mesh_context(mesh):  # the ops' oneDNN calls run per device under it (iga_jax.ops)
                loss, gnorm = train_step(model, optimizer, inputs)
            loss = float(loss)  # syncs every step: cheap next to the step, and needed for the NaN guard
            if not np.isfinite(loss):
                ckpt.wait()
                kept = ckpt.steps()
                raise TrainingDiverged(
                    f"non-finite loss ({loss}) at step {step}; stopped. "
                    + (f"The last good checkpoint (step {kept[-1]}) is kept in {ckpt.directory}." if kept else "No checkpoint was written yet.")
                )
            if writer is not None and (step % tc.log_every == 0 or step == tc.steps):
                writer.write({"step": step, "loss": loss, "grad_norm": float(gnorm), "lr": float(schedule(step - 1)), "time": time.perf_counter() - t0})
            if bar is not None:
                bar.update(step, loss)
            if tc.eval_every and step % tc.eval_every == 0 and step != tc.steps:
                last_val = _eval_and_log(parallel.local_model(model, mesh), cache, cfg, writer, step) or last_val
                if bar is not None:  # off a terminal: one line per eval interval
                    bar.line(last_val)
            elif bar is not None and not tc.eval_every and step % tc.ckpt_every == 0:
                bar.line(last_val)  # no evaluations: a line per checkpoint instead
            if step % tc.ckpt_every == 0 or step == tc.steps:
                ckpt.save(
                    step,
                    params=nnx.to_pure_dict(nnx.state(model, nnx.Param)),
                    opt=nnx.to_pure_dict(nnx.state(optimizer)),
                    data=data_iter.get_state(),
                    meta={"step": step, "loss": loss, "config": cfg.name},
                )
                if kill_after and step == kill_after:
                    ckpt.wait()
                    os.kill(os.getpid(), signal.SIGKILL)
        if start < tc.steps:
            last_val = _eval_and_log(parallel.local_model(model, mesh), cache, cfg, writer, tc.steps) or last_val
            if bar is not None:
                bar.line(last_val)
    finally:
        if bar is not None:
            bar.close()
        ckpt.close()
        if writer is not None:
            writer.close()
    return last_val

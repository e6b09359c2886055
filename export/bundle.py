"""`iga export`: a trained run -> a self-contained bundle directory (iga_jax/bundle.py format).

    iga export --run RUN --out BUNDLE [--vision-size PX]

Which encoders go into the bundle follows the run's `cache.json` fingerprints (the encoders the
decoder was trained on). A run trained on the synthetic cache has no image encoder to export,
so it needs `--vision-encoder DIR` (a transformers OWL-ViT directory of matching width); its
text table is the cache's. Every ONNX file is checked against its reference at batch 1 and 4
before the bundle exists: the bundle is written to a temporary directory and renamed at the
end, so a failed export leaves nothing behind and an old bundle is replaced only by a complete one.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax import bundle as bundle_fmt
from iga_jax import config as config_lib
from iga_jax import io
from iga_jax.errors import BundleError, ExportError, RunDirError
from iga_jax.features import fingerprint


def _weights_sha256(model_dir: Path) -> str:
    for name in ("model.safetensors", "pytorch_model.bin"):
        if (model_dir / name).exists():
            return io.sha256_file(model_dir / name)
    return ""


def _is_local_dir(ref: str | None) -> bool:
    return bool(ref) and Path(ref).is_dir()


def vision_preprocessing(size: int) -> dict[str, Any]:
    """The constants the robot needs to reproduce training's pixels (iga_jax.preprocess)."""
    from iga_jax import preprocess

    return {
        "function": "iga_jax.preprocess.owlvit_pixels",
        "size": int(size),
        "resize": "bicubic, whole image to size x size, no crop",
        "mean": [float(x) for x in preprocess.CLIP_MEAN],
        "std": [float(x) for x in preprocess.CLIP_STD],
        "input": "RGB uint8 [H, W, 3]",
        "layout": "NCHW float32",
    }


def _load_owlvit(ref: str):
    from transformers import OwlViTForObjectDetection

    try:
        return OwlViTForObjectDetection.from_pretrained(ref).eval()
    except (OSError, ValueError) as e:
        raise ExportError(f"vision encoder {ref!r}: cannot load an OWL-ViT detection model ({str(e).splitlines()[0]})") from None


def _resolve_vision(train_fp: dict[str, Any], override: str | None) -> str:
    if override:
        return override
    ref = train_fp.get("weights_id")
    if str(train_fp.get("name", "")).lower().startswith("owl") and ref:
        return ref
    raise ExportError(
        f"the run was trained on {train_fp.get('name')!r} vision features, which have no image encoder to export; "
        "pass --vision-encoder DIR (an OWL-ViT directory whose width matches model.feat_dim)"
    )


def _read_table(cache_path: Path) -> tuple[list[str], np.ndarray]:
    from iga_jax.features import FeatureCache

    cache = FeatureCache(cache_path)
    return list(cache.instructions), np.asarray(cache.text_table, np.float32)


def build_bundle(
    run: str | os.PathLike,
    out: str | os.PathLike,
    *,
    vision_size: int | None = None,
    vision_encoder: str | None = None,
    text_encoder: str | None = None,
    instructions: Sequence[str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Export `run` into the bundle directory `out`; returns the model card."""
    from train.evaluate import load_run

    run, out = Path(run), Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise BundleError(f"{out} exists; pass --overwrite to replace it")
    cfg, model, step = load_run(run)
    cache_info_path = run / "cache.json"
    if not cache_info_path.exists():
        raise RunDirError(f"{run}: no cache.json (which encoders was this run trained on?)")
    cache_info = json.loads(cache_info_path.read_text())
    train_enc = cache_info.get("encoders", {})
    metrics = json.loads((run / "eval.json").read_text()) if (run / "eval.json").exists() else None

    steps = ["vision", "text", "decoder", "card"]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(steps), desc="export", unit="part", disable=None)

    def advance(name: str) -> None:
        if bar is not None:
            bar.set_postfix_str(name)
            bar.update(1)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{out.name}-", dir=out.parent))
    try:
        # --- vision tower ----------------------------------------------------------------------
        from export.vision import export_vision

        v_fp_train = train_enc.get("vision", {})
        v_ref = _resolve_vision(v_fp_train, vision_encoder)
        owl = _load_owlvit(v_ref)
        vcfg = owl.config.vision_config
        if int(vcfg.hidden_size) != cfg.model.feat_dim:
            raise ExportError(
                f"vision encoder {v_ref}: width {vcfg.hidden_size}, but the decoder was trained on "
                f"{cfg.model.feat_dim}-channel features (model.feat_dim)"
            )
        size = int(vision_size or _train_size(v_fp_train) or vcfg.image_size)
        vision = export_vision(owl, size, tmp / "vision.onnx")
        vision["preprocessing"] = vision_preprocessing(size)
        v_fp = fingerprint(
            "owlvit",
            weights_id=str(Path(v_ref).absolute()) if _is_local_dir(v_ref) else v_ref,
            weights_sha256=_weights_sha256(Path(v_ref)) if _is_local_dir(v_ref) else "",
            input_size=[size, size],
            preprocessing={k: vision["preprocessing"][k] for k in ("size", "mean", "std")},
            output_shape=vision["output_shape"][1:],
            output_dtype="float32",
        )
        del owl
        advance("vision")

        # --- text --------------------------------------------------------------------------------
        t_fp_train = train_enc.get("text", {})
        t_ref = text_encoder or (t_fp_train.get("weights_id") if "minilm" in str(t_fp_train.get("name", "")).lower() else None)
        if t_ref:
            from export.text import export_minilm

            text = export_minilm(t_ref, tmp)
            t_fp = fingerprint(
                "minilm",
                weights_id=str(Path(t_ref).absolute()) if _is_local_dir(t_ref) else t_ref,
                weights_sha256=_weights_sha256(Path(t_ref)) if _is_local_dir(t_ref) else "",
                input_size={"max_length": text["max_length"]},
                preprocessing={"tokenizer": "tokenizer.json", "pooling": "mean", "normalize": True},
                output_shape=[text["dim"]],
                output_dtype="float32",
            )
        else:
            from export.text import export_table

            if instructions:
                raise ExportError(
                    "--instructions needs the run's text encoder to embed them; this run's text table is "
                    f"{t_fp_train.get('name')!r}, export its own instructions instead (omit --instructions)"
                )
            cache_path = Path(cache_info.get("path", ""))
            if not (cache_path / "manifest.json").exists():
                raise ExportError(f"{run}/cache.json: the training cache {cache_path} is gone; its text table is needed for instructions.npz")
            names, table = _read_table(cache_path)
            text = export_table(names, table, tmp)
            t_fp = dict(t_fp_train) if t_fp_train else fingerprint(
                "table", weights_id="", weights_sha256="", input_size=None, preprocessing={}, output_shape=[table.shape[1]], output_dtype="float32"
            )
        if int(text["dim"]) != cfg.model.text_dim:
            raise ExportError(f"text encoder gives {text['dim']}-d embeddings, the decoder was trained on {cfg.model.text_dim} (model.text_dim)")
        advance("text")

        # --- decoder -----------------------------------------------------------------------------
        from export.decoder import export_decoder

        grid = vision["output_shape"][1]
        decoder = export_decoder(model, cfg.model, tmp / "decoder.onnx", feat_hw=grid)
        advance("decoder")

        # --- card ---------------------------------------------------------------------------------
        import iga_jax

        card: dict[str, Any] = {
            "format": bundle_fmt.FORMAT,
            "version": bundle_fmt.VERSION,
            "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "iga_jax": iga_jax.__version__,
            "run": str(run.absolute()),
            "step": int(step),
            "encoders": {"vision": v_fp, "text": t_fp},
            "vision": vision,
            "text": text,
            "decoder": decoder,
            "map": {"size": decoder["outputs"][decoder["output_name"]][1:], "activation": "relu"},
            "training": {
                "config": config_lib.to_dict(cfg),
                "encoders": train_enc,
                "feat_hw": cfg.model.feat_hw,
                "fast_mode": grid != cfg.model.feat_hw,
            },
            "metrics": metrics,
        }
        card["files"] = {
            p.name: bundle_fmt.file_entry(p) for p in sorted(tmp.iterdir()) if p.is_file() and not p.name.startswith(".")
        }
        bundle_fmt.check_consistency(card, where=f"export of {run}")
        io.atomic_write_json(tmp / bundle_fmt.CARD, card)
        advance("card")
        if bar is not None:
            bar.close()
        io.atomic_replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return card


def _train_size(fp: dict[str, Any]) -> int | None:
    s = fp.get("input_size")
    if isinstance(s, int):
        return s
    if isinstance(s, list | tuple) and s and isinstance(s[0], int) and fp.get("name", "").lower().startswith("owl"):
        return int(s[0])
    return None

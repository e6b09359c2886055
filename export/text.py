"""The instruction encoder of a bundle, one of two kinds.

- "onnx": MiniLM (sentence-transformers layout: BERT, mean pooling, L2 normalisation) exported
  with torch.onnx.export as text.onnx, plus its tokenizer.json; the robot tokenises with the
  `tokenizers` package and needs no torch.
- "table": instructions.npz, precomputed embeddings for a fixed list of instructions. This is
  the only option for USE, whose TF string ops (regex, split, hash buckets) do not convert to
  ONNX, and the natural one for a run trained on a cache's text table.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax.errors import ExportError
from iga_jax.export.parity import TOLERANCE, write_checked

INPUT_NAMES = ("input_ids", "attention_mask", "token_type_ids")
OUTPUT_NAME = "sentence_embedding"  # not "embedding": that collides with a node name under dynamo
OPSET = 17
_PARITY_SENTENCES = (
    "pick up the mug by its handle",
    "push the red block to the left",
    "grab the pan",
    "hold the knife by the handle, carefully, and then put it down next to the cutting board",
)


def _max_seq_length(model_dir: Path, default: int = 256) -> int:
    p = model_dir / "sentence_bert_config.json"
    if p.exists():
        return int(json.loads(p.read_text()).get("max_seq_length", default))
    return default


def _pooled(bert: Any):
    import torch

    class MeanPoolNormalize(torch.nn.Module):
        """BERT -> mean over the attention mask -> L2 normalise (all-MiniLM-L6-v2's modules.json)."""

        def __init__(self, bert):
            super().__init__()
            self.bert = bert

        def forward(self, input_ids, attention_mask, token_type_ids):
            h = self.bert(input_ids=input_ids, attention_mask=attention_mask, token_type_ids=token_type_ids)[0]
            m = attention_mask.unsqueeze(-1).to(h.dtype)
            mean = (h * m).sum(1) / m.sum(1).clamp(min=1e-9)
            return torch.nn.functional.normalize(mean, p=2.0, dim=1)

    return MeanPoolNormalize(bert).eval()


def tokenize(tokenizer: Any, sentences: Sequence[str], max_length: int) -> dict[str, np.ndarray]:
    """int64 [B, T] feeds for text.onnx, padded to the longest sentence (the robot does the same)."""
    tokenizer.enable_truncation(max_length)
    tokenizer.enable_padding(pad_id=tokenizer.token_to_id("[PAD]") or 0, pad_token="[PAD]")
    enc = tokenizer.encode_batch(list(sentences))
    return {
        "input_ids": np.asarray([e.ids for e in enc], np.int64),
        "attention_mask": np.asarray([e.attention_mask for e in enc], np.int64),
        "token_type_ids": np.asarray([e.type_ids for e in enc], np.int64),
    }


def export_minilm(
    model_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    opset: int = OPSET,
    tolerance: float = TOLERANCE,
) -> dict[str, Any]:
    """text.onnx + tokenizer.json in `out_dir` from a sentence-transformers MiniLM directory."""
    import torch
    from tokenizers import Tokenizer
    from transformers import AutoModel

    model_dir, out_dir = Path(model_dir), Path(out_dir)
    tok_src = model_dir / "tokenizer.json"
    if not tok_src.exists():
        raise ExportError(f"{model_dir}: no tokenizer.json (a fast-tokenizer file is needed on the robot)")
    bert = AutoModel.from_pretrained(str(model_dir)).eval()
    pooled = _pooled(bert)
    max_len = min(_max_seq_length(model_dir), int(bert.config.max_position_embeddings))
    tokenizer = Tokenizer.from_file(str(tok_src))
    path = out_dir / "text.onnx"
    dummy = tokenize(tokenizer, _PARITY_SENTENCES[:1], max_len)

    def write(tmp: Path) -> None:
        with torch.no_grad():
            torch.onnx.export(
                pooled,
                tuple(torch.from_numpy(dummy[k]) for k in INPUT_NAMES),
                str(tmp),
                input_names=list(INPUT_NAMES),
                output_names=[OUTPUT_NAME],
                dynamic_axes={**{k: {0: "B", 1: "T"} for k in INPUT_NAMES}, OUTPUT_NAME: {0: "B"}},
                opset_version=opset,
                dynamo=False,
                external_data=False,
            )

    def reference(feeds):
        with torch.no_grad():
            return pooled(*(torch.from_numpy(feeds[k]) for k in INPUT_NAMES)).numpy()

    def make_inputs(batch: int, seed: int):
        return tokenize(tokenizer, _PARITY_SENTENCES[:batch] if batch > 1 else _PARITY_SENTENCES[seed : seed + 1], max_len)

    parity, _ = write_checked(path, write, reference, make_inputs, tolerance=tolerance)
    shutil.copyfile(tok_src, out_dir / "tokenizer.json")
    return {
        "kind": "onnx",
        "file": path.name,
        "tokenizer": "tokenizer.json",
        "input_names": list(INPUT_NAMES),
        "output_name": OUTPUT_NAME,
        "dim": int(bert.config.hidden_size),
        "max_length": max_len,
        "pad_token": "[PAD]",
        "pooling": "mean",
        "normalize": True,
        "opset": opset,
        "exporter": f"torch.onnx.export (legacy) torch {torch.__version__}",
        "parity": parity,
    }


def export_table(instructions: Sequence[str], embeddings: np.ndarray, out_dir: str | os.PathLike) -> dict[str, Any]:
    """instructions.npz: `instructions` [N] unicode and `embeddings` [N, D] float32 (no pickle)."""
    from iga_jax import io

    emb = np.asarray(embeddings, np.float32)
    if emb.ndim != 2 or emb.shape[0] != len(instructions) or not len(instructions):
        raise ExportError(f"instruction table: expected [N, D] embeddings for N={len(instructions)} instructions, found {emb.shape}")
    if not np.isfinite(emb).all():
        raise ExportError("instruction table: embeddings have non-finite values")
    import io as _io

    buf = _io.BytesIO()
    np.savez(buf, instructions=np.asarray(list(instructions), dtype=np.str_), embeddings=emb)
    path = Path(out_dir) / "instructions.npz"
    io.atomic_write_bytes(path, buf.getvalue())
    return {"kind": "table", "file": path.name, "dim": int(emb.shape[1]), "count": int(emb.shape[0])}

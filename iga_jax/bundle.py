"""Export bundle format v1: what `iga export` writes and `iga control` reads.

    BUNDLE/
      model_card.json     format/version, encoders, preprocessing, I/O names and shapes, opset,
                          training config, eval metrics, and the sha256 + size of every file below;
                          sealed by `card_sha256`, the sha256 of its own canonical JSON (`seal_card`)
      decoder.onnx        IGANet decoder (jax2onnx), symbolic batch "B"
      vision.onnx         OWL-ViT dense-map tower (torch.onnx.export), pixels -> [B, h, w, Dv]
      text.onnx + tokenizer.json     MiniLM sentence embedding (text kind "onnx"), or
      instructions.npz               precomputed embeddings for known instructions (text kind "table")

The card is the single source of truth on the robot: the controller takes every size,
constant and tensor name from it, never from defaults of its own, and refuses the bundle when a
file's hash differs or when the parts do not fit together (`check_bundle`). numpy + json only.

The card hashes every file, and `card_sha256` hashes the card itself (like the feature cache's
`manifest_sha256`), so a flipped byte anywhere in the bundle, a recorded metric included, is
refused. The file must also be byte for byte the JSON that `seal_card` + io.atomic_write_json
write: a byte edit that leaves the parsed content equal (`1e-05` -> `1E-05`) is refused too.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from iga_jax import io
from iga_jax.errors import BundleError

FORMAT = "iga-bundle"
VERSION = 1
CARD = "model_card.json"
TEXT_KINDS = ("onnx", "table")
SEAL_FIELD = "card_sha256"

# How the robot turns the decoder's logits into the affordance map it acts on (the card's
# map.activation). Training minimises a spatial softmax cross-entropy, which adding a constant to
# every logit leaves unchanged, so the logits' zero is arbitrary: relu(logits), the paper's head,
# can be zero everywhere on a map whose argmax is right, and the controller then refuses (17 of
# 120 tasks of the trained demo model, docs/BENCHMARKS.md "The map head").
# - "relu_softmax_fallback" (new exports): the paper's relu(logits), and where that is zero
#   everywhere the spatial softmax exp(logits - max) instead (the distribution training fits,
#   scaled to a peak of 1). Measured side by side it beat both pure heads in closed loop.
# - "spatial_softmax": always exp(logits - max). Its 0.5-of-peak component is far smaller than
#   relu's (median 0.78k against 3.6k px, the part 3.4k; benchmarks/map_head_components.py), and
#   the map grasp rule then takes the rest of the part for another one.
# - "relu": exactly relu(logits), what bundles exported before the field was read ran.
MAP_ACTIVATIONS = ("relu_softmax_fallback", "spatial_softmax", "relu")
DEFAULT_MAP_ACTIVATION = "relu_softmax_fallback"


def card_digest(card: dict[str, Any]) -> str:
    """sha256 of a card's canonical JSON (sorted keys, no spaces) without its own `card_sha256`."""
    body = {k: v for k, v in card.items() if k != SEAL_FIELD}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def seal_card(card: dict[str, Any]) -> dict[str, Any]:
    """The card with `card_sha256` set (last, so the file reads top-down); write it as it is returned."""
    body = {k: v for k, v in card.items() if k != SEAL_FIELD}
    return {**body, SEAL_FIELD: card_digest(body)}


def _written_form(card: dict[str, Any]) -> str:
    # What io.atomic_write_json writes; kept in step with it by tests/test_control.py's card tests.
    return json.dumps(card, indent=2, sort_keys=False) + "\n"


def check_seal(card: dict[str, Any], text: str, path: Path) -> None:
    """Refuse a card whose content or bytes differ from what was sealed at export."""
    found = card.get(SEAL_FIELD)
    if found is None:
        raise BundleError(f"{path}: {SEAL_FIELD}: missing; the card is unsealed (written by an older iga export): re-export the bundle")
    digest = card_digest(card)
    if found != digest:
        changed = _first_difference(text, _written_form(card))
        raise BundleError(
            f"{path}: {SEAL_FIELD}: the card says {str(found)[:12]}…, its content hashes to {digest[:12]}…: "
            f"model_card.json was altered after export{changed}; re-export the bundle"
        )
    if text != _written_form(card):
        at = _first_difference(text, _written_form(card))
        raise BundleError(f"{path}: the bytes differ from the sealed card's written form{at} (edited after export); re-export the bundle")


def _first_difference(a: str, b: str) -> str:
    """' (first difference at line L)' or '' (the content changed but the layout did not move)."""
    for i, (x, y) in enumerate(zip(a, b, strict=False)):
        if x != y:
            return f" (first difference at line {a.count(chr(10), 0, i) + 1})"
    return f" (first difference at line {a.count(chr(10)) + 1})" if len(a) != len(b) else ""


def read_card(bundle: str | os.PathLike) -> dict[str, Any]:
    """The parsed model card of a bundle directory (structure checked, files not yet hashed)."""
    root = Path(bundle)
    path = root / CARD
    if not root.is_dir():
        raise BundleError(f"bundle {root}: no such directory")
    if not path.exists():
        raise BundleError(f"{root} is not an iga bundle: it has no {CARD}")
    raw = path.read_bytes()
    card = io.parse_json(raw, BundleError, str(path), hint="; the card was altered or truncated, re-export the bundle")
    text = raw.decode()  # valid UTF-8: parse_json decoded it
    if not isinstance(card, dict) or card.get("format") != FORMAT:
        found = card.get("format") if isinstance(card, dict) else type(card).__name__
        raise BundleError(f"{path}: format: expected {FORMAT!r}, found {found!r}")
    if card.get("version") != VERSION:
        raise BundleError(f"{path}: version: expected {VERSION}, found {card.get('version')!r} (re-export the bundle)")
    check_seal(card, text, path)
    for key in ("files", "decoder", "vision", "text", "encoders"):
        if key not in card:
            raise BundleError(f"{path}: missing field {key!r}")
    return card


def verify_files(bundle: str | os.PathLike, card: dict[str, Any]) -> None:
    """Every listed file exists with its recorded size and sha256, and every referenced file is listed."""
    root = Path(bundle)
    files = card["files"]
    for name, info in files.items():
        # Names are plain file names: a card cannot point the controller outside its bundle.
        if Path(name).name != name or name in (".", ".."):
            raise BundleError(f"{root / CARD}: files: {name!r} is not a plain file name")
        io.verify_entry(root / name, info, BundleError, f"bundle {root}", name, recorded="the card says", fix="; re-export the bundle")
    for name in referenced_files(card):
        if name not in files:
            raise BundleError(f"{root / CARD}: {name} is used but has no hash in files")


def referenced_files(card: dict[str, Any]) -> list[str]:
    out = [card["decoder"]["file"], card["vision"]["file"]]
    text = card["text"]
    out += [text["file"]] + ([text["tokenizer"]] if text.get("kind") == "onnx" else [])
    return out


def affordance_map(logits, activation: str):
    """The card's map head on decoder logits [..., H, W] (numpy; the robot has no jax)."""
    import numpy as np

    logits = np.asarray(logits, np.float32)
    top = logits.max(axis=(-2, -1), keepdims=True)
    if activation == "relu":
        return np.maximum(logits, 0.0)
    if activation == "spatial_softmax":
        return np.exp(logits - top)
    if activation == "relu_softmax_fallback":
        return np.where(top > 0, np.maximum(logits, 0.0), np.exp(logits - top))
    raise BundleError(f"map.activation: expected one of {', '.join(MAP_ACTIVATIONS)}, found {activation!r}")


def map_activation(card: dict[str, Any]) -> str:
    """The card's map.activation (cards that don't name one are relu: they predate the field's use)."""
    return (card.get("map") or {}).get("activation", "relu")


def text_push_goal(text_entry: dict[str, Any]) -> str:
    """The card's text.push_goal: what the decoder read of a push's goal clause (drop | keep).
    Cards that predate the field were trained on whole instructions: keep."""
    from iga_jax.instructions import PUSH_GOAL_MODES

    mode = text_entry.get("push_goal", "keep")
    if mode not in PUSH_GOAL_MODES:
        raise BundleError(f"text.push_goal: expected one of {'|'.join(PUSH_GOAL_MODES)}, found {mode!r}")
    return mode


def check_consistency(card: dict[str, Any], where: str = "bundle") -> None:
    """The parts fit together: vision output = decoder vision input, text size = decoder text input."""
    dec_in = card["decoder"]["inputs"]
    names = card["decoder"]["input_names"]
    v_in, t_in = dec_in[names[0]], dec_in[names[1]]
    v_out = card["vision"]["output_shape"]
    if list(v_out[1:]) != list(v_in[1:]):
        raise BundleError(
            f"{where}: vision.onnx gives features {v_out[1:]}, decoder.onnx expects {v_in[1:]} (mismatched bundle)"
        )
    t_dim = int(card["text"]["dim"])
    if t_dim != int(t_in[1]):
        raise BundleError(f"{where}: the text encoder gives {t_dim}-d embeddings, decoder.onnx expects {t_in[1]} (mismatched bundle)")
    act = map_activation(card)
    if act not in MAP_ACTIVATIONS:
        raise BundleError(f"{where}: map.activation: expected one of {', '.join(MAP_ACTIVATIONS)}, found {act!r}")
    kind = card["text"].get("kind")
    if kind not in TEXT_KINDS:
        raise BundleError(f"{where}: text.kind: expected one of {TEXT_KINDS}, found {kind!r}")
    try:
        text_push_goal(card["text"])
    except BundleError as e:
        raise BundleError(f"{where}: {e}") from None
    for role in ("vision", "text"):
        fp = card["encoders"].get(role)
        if not isinstance(fp, dict) or "name" not in fp:
            raise BundleError(f"{where}: encoders.{role}: missing fingerprint")


def check_bundle(bundle: str | os.PathLike) -> dict[str, Any]:
    """read_card + verify_files + check_consistency: the card of a bundle that is safe to run."""
    card = read_card(bundle)
    verify_files(bundle, card)
    check_consistency(card, where=f"bundle {bundle}")
    return card

"""iga export --run RUN --out BUNDLE [--image-size PX] [--slim]"""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Export a trained run as a self-contained bundle for the robot: decoder.onnx (jax2onnx), "
        "vision.onnx (OWL-ViT dense map), text.onnx + tokenizer.json (MiniLM) or instructions.npz "
        "(table), and model_card.json with the sha256 of every file. Each ONNX file must match its "
        "reference at batch 1 and 4 (max relative error 1e-4) or nothing is written."
    )
    p.add_argument("--run", required=True, help="run directory written by 'iga train'")
    p.add_argument("--out", required=True, metavar="BUNDLE", help="bundle directory to write (replaced atomically with --overwrite)")
    p.add_argument(
        "--image-size", type=int, default=None, metavar="PX",
        help="vision input size of vision.onnx in px, as for `iga cache build` and encoders.image_size "
        "(default: the training encoder's, e.g. 768; 384 is the fast mode)",
    )
    p.add_argument("--vision-size", type=int, dest="image_size", help=argparse.SUPPRESS)  # the old spelling, kept working
    p.add_argument(
        "--vision-encoder", default=None, metavar="SPEC",
        help="vision encoder spec (effnet-lite0, owlvit:DIR, owlvit-random:tiny, or a save_pretrained DIR) to export instead of the run's; "
        "needed for runs on synthetic features",
    )
    p.add_argument(
        "--text-encoder", default=None, metavar="DIR",
        help="sentence-transformers MiniLM directory to export as text.onnx (default: the run's text encoder, "
        "or its cache's instruction table)",
    )
    p.add_argument(
        "--instructions", default=None, metavar="FILE",
        help="table bundles (USE): the instructions the robot may receive, one per line or a JSON list; embedded now "
        "with the run's text encoder into instructions.npz (default: the training cache's instruction table)",
    )
    p.add_argument(
        "--slim", action="store_true",
        help="run decoder.onnx through onnxslim (124 -> 89 nodes for b32, about half the session-creation time; run time unchanged, "
        "docs/BENCHMARKS.md) and check the slimmed file against JAX again; recorded as decoder.slimmed in model_card.json",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing bundle directory")


def run(args: argparse.Namespace) -> int:
    from iga_jax.export.bundle import build_bundle, read_instructions

    card = build_bundle(
        args.run, args.out, image_size=args.image_size, vision_encoder=args.vision_encoder,
        text_encoder=args.text_encoder, overwrite=args.overwrite, slim=args.slim,
        instructions=read_instructions(args.instructions) if args.instructions else None,
    )
    sizes = {k: v["bytes"] for k, v in card["files"].items()}
    print(json.dumps({"bundle": str(args.out), "files": sizes, "parity": {
        "decoder": card["decoder"]["parity"], "vision": card["vision"]["parity"], "text": card["text"].get("parity"),
    }, **({"slimmed": card["decoder"]["slimmed"]} if "slimmed" in card["decoder"] else {})}, indent=2))
    return 0

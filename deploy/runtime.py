"""The bundle on onnxruntime: RGB + instruction -> affordance map at image resolution.

Everything (tensor names, sizes, preprocessing constants, the text kind) comes from the
bundle's model card, which `Perception.open` checks first: the sha256 of every file and the
fit of the parts (iga_jax.bundle.check_bundle). numpy, onnxruntime, OpenCV and tokenizers only.
"""

from __future__ import annotations

import dataclasses
import difflib
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax import bundle as bundle_fmt
from iga_jax.errors import BundleError, ConfigError, InstructionError
from iga_jax.instructions import decoder_text, instruction_key

OPT_LEVELS = ("disable", "basic", "extended", "all")
SPINNING_KEY = "session.intra_op.allow_spinning"


@dataclasses.dataclass(frozen=True)
class SessionSettings:
    """The onnxruntime session options of every ONNX part of a bundle.

    Measured side by side in benchmarks/onnx_options.py (docs/BENCHMARKS.md, "ONNX Runtime options
    and slimming"): graph optimisation level "all" is the fastest (disable/basic/extended
    0.6-0.9x on the decoder) and sequential execution beats parallel (0.6-0.8x), so both are set
    explicitly rather than left to onnxruntime's defaults. Threads default to all cores and
    spinning stays on: on the quiet 2 cores the vision -> decoder path ran 0.89x with spinning
    off and 0.58x on 1 thread, while on the loaded machine both were faster (1.16x, 1.28x), so
    `spinning=False` (`--ort-spinning off`) is the choice for a robot PC whose cores are busy
    with other processes, not the default.
    """

    threads: int | None = None  # intra-op threads; None: all cores (onnxruntime's default)
    opt_level: str = "all"  # graph optimisation level: disable | basic | extended | all
    spinning: bool = True  # idle intra-op threads busy-wait between kernels (onnxruntime's default)

    def __post_init__(self):
        if self.opt_level not in OPT_LEVELS:
            raise ConfigError(f"onnxruntime optimisation level {self.opt_level!r}: expected one of {', '.join(OPT_LEVELS)}")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"onnxruntime threads: expected a positive count, found {self.threads}")

    def session_options(self):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        if self.threads:
            opts.intra_op_num_threads = int(self.threads)
        opts.graph_optimization_level = {
            "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
            "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
            "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
            "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
        }[self.opt_level]
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL  # parallel: 0.6-0.8x on the decoder
        opts.add_session_config_entry(SPINNING_KEY, "1" if self.spinning else "0")
        opts.log_severity_level = 3
        return opts

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _session(path: Path, settings: SessionSettings):
    import onnxruntime as ort

    try:
        return ort.InferenceSession(str(path), sess_options=settings.session_options(), providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - onnxruntime raises its own exception types
        raise BundleError(f"{path}: onnxruntime cannot load it ({str(e).splitlines()[0]})") from None


def _check_io(sess, path: Path, inputs: dict[str, list], outputs: dict[str, list]) -> None:
    """The ONNX file's tensor names and shapes agree with the card.

    Only dimensions the file fixes are compared: exporters leave some symbolic (the batch, and
    every output dim of an OWL-ViT traced with interpolated position embeddings).
    """
    for kind, declared, args in (("input", inputs, sess.get_inputs()), ("output", outputs, sess.get_outputs())):
        actual = {a.name: list(a.shape) for a in args}
        for name, shape in declared.items():
            if name not in actual:
                raise BundleError(f"{path}: model_card.json names {kind} {name!r}, the ONNX file has {sorted(actual)} (mismatched bundle)")
            have = actual[name]
            if len(have) != len(shape) or any(isinstance(a, int) and a != d for a, d in zip(have, shape, strict=True)):
                raise BundleError(f"{path}: {kind} {name!r} is {have} in the ONNX file, {shape} in model_card.json (mismatched bundle)")


class TextTable:
    """instructions.npz: exact (case- and whitespace-insensitive) lookup, nearest names on a miss."""

    def __init__(self, path: Path, push_goal: str = "keep"):
        with np.load(path, allow_pickle=False) as z:
            self.instructions = [str(s) for s in z["instructions"]]
            self.embeddings = np.asarray(z["embeddings"], np.float32)
        self._rows: dict[str, int] = {}
        for i, s in enumerate(self.instructions):
            j = self._rows.setdefault(instruction_key(s), i)
            if j != i:  # export refuses this; a hand-made table must not pick a row silently
                raise BundleError(f"{path}: rows {j} {self.instructions[j]!r} and {i} {s!r} are the same instruction (key {instruction_key(s)!r})")
        # A table embedded without push goals (text.push_goal=drop) holds one vector for every goal
        # of "move the mug toward ...": an instruction with a goal the table never saw finds its row
        # by what the decoder reads of it.
        self._read_as: dict[str, int] = {}
        if push_goal == "drop":
            for i, s in enumerate(self.instructions):
                self._read_as.setdefault(instruction_key(decoder_text(s, "drop")), i)

    def __call__(self, instruction: str) -> np.ndarray:
        row = self._rows.get(instruction_key(instruction))
        if row is None and self._read_as:
            row = self._read_as.get(instruction_key(decoder_text(instruction, "drop")))
        if row is None:
            near = difflib.get_close_matches(instruction_key(instruction), list(self._rows), n=3, cutoff=0.0)
            names = [self.instructions[self._rows[k]] for k in near]
            raise InstructionError(
                f"instruction {instruction!r} is not in this bundle's table ({len(self.instructions)} known, the text "
                f"encoder cannot run on the robot); nearest: {'; '.join(repr(n) for n in names)}"
            )
        return self.embeddings[row : row + 1]


class TextOnnx:
    """text.onnx + tokenizer.json, tokenised with the `tokenizers` package (no torch)."""

    def __init__(self, root: Path, entry: dict[str, Any], threads: int | None = None, settings: SessionSettings | None = None):
        from tokenizers import Tokenizer

        self.tok = Tokenizer.from_file(str(root / entry["tokenizer"]))
        self.tok.enable_truncation(int(entry["max_length"]))
        self.tok.no_padding()
        self.sess = _session(root / entry["file"], settings if settings is not None else SessionSettings(threads=threads))
        self.names = list(entry["input_names"])
        self.output = entry["output_name"]
        self.push_goal = bundle_fmt.text_push_goal(entry)

    def __call__(self, instruction: str) -> np.ndarray:
        # The decoder was trained on what this reads of the instruction (a push's goal clause dropped or kept).
        enc = self.tok.encode(decoder_text(instruction, self.push_goal))
        feeds = {
            "input_ids": np.asarray([enc.ids], np.int64),
            "attention_mask": np.asarray([enc.attention_mask], np.int64),
            "token_type_ids": np.asarray([enc.type_ids], np.int64),
        }
        return self.sess.run([self.output], {k: feeds[k] for k in self.names})[0]


class Perception:
    """The three ONNX parts of a bundle, ready to run.

    `threads` sets the intra-op threads only; `settings` (SessionSettings) every session option,
    and wins over `threads` when both are given.
    """

    def __init__(self, root: str | Path, threads: int | None = None, settings: SessionSettings | None = None):
        self.root = Path(root)
        self.settings = settings if settings is not None else SessionSettings(threads=threads)
        t0 = time.perf_counter()
        self.card = bundle_fmt.check_bundle(self.root)
        self.verify_ms = (time.perf_counter() - t0) * 1e3
        c = self.card
        self.vision_entry, self.decoder_entry = c["vision"], c["decoder"]
        self.map_activation = bundle_fmt.map_activation(c)
        self.size = int(c["vision"]["input_size"])
        v, d = c["vision"], c["decoder"]
        self.vision = _session(self.root / v["file"], self.settings)
        _check_io(self.vision, self.root / v["file"], {v["input_name"]: v["input_shape"]}, {v["output_name"]: v["output_shape"]})
        # After the file's own shapes: a card edited to another size is named by what the ONNX file says.
        self.preprocessing = self._preprocessing(v.get("preprocessing") or {})
        self.decoder = _session(self.root / d["file"], self.settings)
        _check_io(self.decoder, self.root / d["file"], d["inputs"], d["outputs"])
        text = c["text"]
        self.text_kind = text["kind"]
        self.text = TextTable(self.root / text["file"], bundle_fmt.text_push_goal(text)) if text["kind"] == "table" else TextOnnx(self.root, text, settings=self.settings)

    def _preprocessing(self, pp: dict[str, Any]) -> str:
        """The iga_jax.preprocess function the card names, refused when its constants differ from this iga-jax's.

        A robot running another iga-jax version whose constants differ would feed the tower the wrong pixels.
        """
        from iga_jax import preprocess

        name, bad = preprocess.card_pixels(pp, self.size)
        if bad:
            raise BundleError(f"bundle {self.root}: vision.preprocessing: {bad[0]}")
        return name

    def pixels(self, rgb: np.ndarray) -> np.ndarray:
        """[1, 3, S, S] float32: training's own preprocessing function (iga_jax.preprocess), as the card names it."""
        from iga_jax import preprocess

        return np.asarray(preprocess.pixels(self.preprocessing, rgb, self.size), np.float32)[None]

    def vision_features(self, pixels: np.ndarray) -> np.ndarray:
        e = self.vision_entry
        feats = self.vision.run([e["output_name"]], {e["input_name"]: pixels})[0]
        want = self.decoder_entry["inputs"][self.decoder_entry["input_names"][0]][1:]
        if list(feats.shape[1:]) != list(want):
            # The tower's output dims can be symbolic in the file, so this is the first point to see them.
            raise BundleError(f"bundle {self.root}: vision.onnx gave features {list(feats.shape[1:])}, decoder.onnx expects {want}")
        return feats

    def text_embedding(self, instruction: str) -> np.ndarray:
        return np.asarray(self.text(instruction), np.float32)

    def affordance(self, features: np.ndarray, text: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
        """The card's map head on the decoder logits (iga_jax.bundle.affordance_map), resized to the
        image (the square map covers the whole image)."""
        e = self.decoder_entry
        names = e["input_names"]
        logits = self.decoder.run([e["output_name"]], {names[0]: features, names[1]: text})[0][0]
        aff = bundle_fmt.affordance_map(logits, self.map_activation).astype(np.float32)
        h, w = image_hw
        return cv2.resize(aff, (w, h), interpolation=cv2.INTER_LINEAR)

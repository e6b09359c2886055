# ruff: noqa: I001 - import order differs until the controller is in the tree
"""3 and 7 for export bundles: a flipped bit, truncation or deletion of any bundle file is refused
by its sha256 in model_card.json, a bundle whose hashes do not match is refused, and so is an
ONNX file with unexpected input/output names or shapes even when its hash was updated to match.
"""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path

import pytest

pytest.importorskip("iga_jax.deploy.runtime", reason="the bundle and the controller are not in this tree yet")

from iga_jax.errors import BundleError  # noqa: E402
from tests.reliability.report import FULL, Row, size  # noqa: E402
from tests.reliability.test_corruption import KINDS, damage  # noqa: E402


def _load(bundle: Path):
    from iga_jax.deploy.runtime import Perception

    return Perception(bundle)


def test_bundle_corruption_refused_and_named(table_bundle, tmp_path, report):
    rng = random.Random(9)
    card = json.loads((table_bundle / "model_card.json").read_text())
    files = sorted(card["files"])
    every = [(f, k) for f in files for k in KINDS]
    trials = every + [(rng.choice(files), "flip") for _ in range(20)] if FULL else rng.sample(every, size(3, 0))
    named = 0
    for t, (name, kind) in enumerate(trials):
        b = tmp_path / f"b{t}"
        shutil.copytree(table_bundle, b)
        what = damage(b / name, kind, rng)
        with pytest.raises(BundleError) as e:
            _load(b)
        assert name in str(e.value), (what, str(e.value))
        named += 1
        shutil.rmtree(b)
    report.add(Row(
        key="corruption-bundle", section="3",
        fault_class="export bundle corruption: flipped bit / truncation / deletion of every file the card hashes (ONNX files, instruction table)",
        trials=len(trials), ok=named, lost="none used: the controller refused to load the bundle every time",
        test="tests/reliability/test_untrusted_bundle.py::test_bundle_corruption_refused_and_named",
        detail=f"{len(files)} files ({', '.join(files)}); the file named in the error {named}/{len(trials)}. "
        "model_card.json itself is sealed by card_sha256 (its own row)",
    ))


def _rehash(b: Path, name: str) -> None:
    from iga_jax import io

    card = json.loads((b / "model_card.json").read_text())
    from iga_jax.bundle import seal_card

    card["files"][name] = {"sha256": io.sha256_file(b / name), "bytes": (b / name).stat().st_size}
    io.atomic_write_json(b / "model_card.json", seal_card(card))  # re-sealed: only the ONNX checks can catch it


def test_onnx_with_unexpected_io_is_refused(table_bundle, tmp_path, report):
    import onnx

    card = json.loads((table_bundle / "model_card.json").read_text())
    dec = card["decoder"]["file"]
    cases = 0
    # 1. An input renamed (hash updated to match, as a careless re-export would leave it).
    b = tmp_path / "renamed"
    shutil.copytree(table_bundle, b)
    m = onnx.load(str(b / dec), load_external_data=False)
    old = m.graph.input[0].name
    m.graph.input[0].name = "pixels_in"
    for node in m.graph.node:
        node.input[:] = ["pixels_in" if i == old else i for i in node.input]
    onnx.save(m, str(b / dec))
    _rehash(b, dec)
    with pytest.raises(BundleError, match="pixels_in|names input"):
        _load(b)
    cases += 1
    # 2. A fixed dimension changed (e.g. a decoder exported for other features).
    b = tmp_path / "reshaped"
    shutil.copytree(table_bundle, b)
    m = onnx.load(str(b / dec), load_external_data=False)
    dims = m.graph.input[0].type.tensor_type.shape.dim
    fixed = next(d for d in dims if d.HasField("dim_value"))
    fixed.dim_value += 1
    onnx.save(m, str(b / dec))
    _rehash(b, dec)
    with pytest.raises(BundleError, match="mismatched bundle|in the ONNX file"):
        _load(b)
    cases += 1
    # 3. A hash in the card that does not match its file (a tampered card or file).
    b = tmp_path / "tampered"
    shutil.copytree(table_bundle, b)
    c = json.loads((b / "model_card.json").read_text())
    c["files"][dec]["sha256"] = "0" * 64
    from iga_jax import io
    from iga_jax.bundle import seal_card

    io.atomic_write_json(b / "model_card.json", seal_card(c))
    with pytest.raises(BundleError, match="sha256 mismatch"):
        _load(b)
    cases += 1
    report.add(Row(
        key="untrusted-bundle-io", section="7",
        fault_class="untrusted bundle: decoder.onnx with a renamed input or a changed fixed dimension (hash updated to match), "
        "a card hash that does not match its file",
        trials=cases, ok=cases, lost="none: refused at load (BundleError naming the file and the tensor)",
        test="tests/reliability/test_untrusted_bundle.py::test_onnx_with_unexpected_io_is_refused",
    ))


def test_card_flipped_byte_refused_and_named(table_bundle, tmp_path, report):
    """model_card.json seals itself (card_sha256): one flipped bit anywhere in it, a recorded metric
    included, is refused with the card named; an unsealed card asks for a re-export."""
    from iga_jax import bundle as bundle_fmt
    from iga_jax import io

    raw = (table_bundle / bundle_fmt.CARD).read_bytes()
    bundle_fmt.check_bundle(table_bundle)  # the pristine card passes
    rng = random.Random(16)
    positions = list(range(len(raw))) if FULL else sorted(rng.sample(range(len(raw)), size(40, 0)))
    b = tmp_path / "b"
    shutil.copytree(table_bundle, b)
    card_path = b / bundle_fmt.CARD
    refused = named = 0
    for pos in positions:
        data = bytearray(raw)
        data[pos] ^= 1 << rng.randrange(8)
        card_path.write_bytes(bytes(data))
        try:
            bundle_fmt.check_bundle(b)
        except BundleError as e:
            refused += 1
            named += bundle_fmt.CARD in str(e) and "\n" not in str(e)
    # A recorded metric edited by hand and the file rewritten cleanly: the seal alone catches it.
    card = json.loads(raw)
    card["metrics"]["val"]["top1_hit"] = 1.0
    io.atomic_write_json(card_path, card)
    with pytest.raises(BundleError, match="card_sha256.*altered after export"):
        bundle_fmt.check_bundle(b)
    # An old, unsealed card: a clear re-export message.
    io.atomic_write_json(card_path, {k: v for k, v in json.loads(raw).items() if k != "card_sha256"})
    with pytest.raises(BundleError, match="unsealed.*re-export"):
        bundle_fmt.check_bundle(b)
    assert refused == named == len(positions), (refused, named, len(positions))
    report.add(Row(
        key="corruption-card", section="3",
        fault_class="model_card.json corruption: one flipped bit at every byte of the card (random bit), a metric edited and "
        "the file rewritten cleanly, the seal removed (an old card)",
        trials=len(positions) + 2, ok=named + 2, lost="none used: refused at load, the card named (exit 8)",
        test="tests/reliability/test_untrusted_bundle.py::test_card_flipped_byte_refused_and_named",
        detail=f"card of {len(raw)} bytes; flips refused and named {named}/{len(positions)}; the edited metric refused by "
        "card_sha256; the unsealed card refused with 're-export'",
    ))

"""ONNX performance options: `iga export --slim` (export/slim.py) and the controller's session options."""

from __future__ import annotations

import argparse
import json
import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from iga_jax.errors import ExportError
from iga_jax.export.decoder import export_decoder
from iga_jax.export.parity import rel_error
from iga_jax.export.slim import slim_onnx


@pytest.fixture(scope="module")
def tiny_model(tiny_cfg):
    return tiny_cfg.model.create(5)


@pytest.fixture(scope="module")
def exported(tiny_model, tiny_cfg, tmp_path_factory):
    path = tmp_path_factory.mktemp("dec") / "decoder.onnx"
    export_decoder(tiny_model, tiny_cfg.model, path)
    return path


def _run(path, feeds):
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(["logits"], feeds)[0]


def test_slimmed_decoder_equals_the_original(exported, tiny_cfg, tmp_path):
    slim = tmp_path / "decoder.onnx"
    shutil.copy(exported, slim)
    record = slim_onnx(slim)
    before, after = onnx.load(str(exported)), onnx.load(str(slim))
    assert record["tool"] == "onnxslim" and record["nodes_before"] == len(before.graph.node)
    assert record["nodes_after"] == len(after.graph.node) < len(before.graph.node)
    # Same names, and the batch is still symbolic: any batch runs on the slimmed file.
    for a, b in zip([*before.graph.input, *before.graph.output], [*after.graph.input, *after.graph.output], strict=True):
        assert a.name == b.name and a.type == b.type
    rng = np.random.default_rng(11)
    m = tiny_cfg.model
    for batch in (1, 3):
        feeds = {"vision": rng.normal(size=(batch, m.feat_hw, m.feat_hw, m.feat_dim)).astype(np.float32),
                 "text": rng.normal(size=(batch, m.text_dim)).astype(np.float32)}
        ref, got = _run(exported, feeds), _run(slim, feeds)
        assert got.shape == ref.shape == (batch, m.map_hw, m.map_hw)
        assert np.abs(got - ref).max() <= 1e-5 * max(1.0, float(np.abs(ref).max()))


def test_export_with_slim_ships_the_slimmed_file_and_records_it(tiny_model, tiny_cfg, tmp_path):
    import onnxslim

    path = tmp_path / "decoder.onnx"
    entry = export_decoder(tiny_model, tiny_cfg.model, path, slim=True)
    s = entry["slimmed"]
    assert s["tool"] == "onnxslim" and s["version"] == onnxslim.__version__
    # (nodes_before is not compared with another export: jax2onnx's second export in a process
    # writes a larger graph than its first, 157 against 84 nodes for this model.)
    assert s["nodes_after"] == len(onnx.load(str(path)).graph.node) < s["nodes_before"]
    assert entry["parity"]["batch1"] <= 1e-4 and entry["parity"]["batch4"] <= 1e-4
    assert s["parity_before"]["batch1"] <= 1e-4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["decoder.onnx"]  # no temporary left behind


def test_the_parity_gate_runs_on_the_slimmed_file(tiny_model, tiny_cfg, tmp_path, monkeypatch):
    """A slimmer that breaks the numbers fails the export, and nothing is written."""
    import onnxslim
    from onnx import numpy_helper

    real = onnxslim.slim

    def broken(model, *a, **k):
        out = real(model, *a, **k)
        init = max(out.graph.initializer, key=lambda t: int(np.prod(t.dims)))  # the largest weight
        w = numpy_helper.to_array(init) * 1.01
        init.CopyFrom(numpy_helper.from_array(w.astype(np.float32), init.name))
        return out

    monkeypatch.setattr(onnxslim, "slim", broken)
    with pytest.raises(ExportError, match=r"decoder.onnx \(slimmed\): ONNX output differs"):
        export_decoder(tiny_model, tiny_cfg.model, tmp_path / "decoder.onnx", slim=True)
    assert list(tmp_path.iterdir()) == []


def test_slim_refuses_a_changed_interface(exported, tmp_path, monkeypatch):
    import onnxslim

    real = onnxslim.slim

    def renaming(model, *a, **k):
        out = real(model, *a, **k)
        old = out.graph.output[0].name
        out.graph.output[0].name = "renamed"
        for n in out.graph.node:
            n.output[:] = ["renamed" if o == old else o for o in n.output]
        return out

    monkeypatch.setattr(onnxslim, "slim", renaming)
    path = tmp_path / "decoder.onnx"
    shutil.copy(exported, path)
    data = path.read_bytes()
    with pytest.raises(ExportError, match="changed the model's inputs/outputs"):
        slim_onnx(path)
    assert path.read_bytes() == data and sorted(p.name for p in tmp_path.iterdir()) == ["decoder.onnx"]


def test_iga_export_slim_bundle_runs_in_the_controller(table_bundle, tiny_owlvit_dir, tmp_path):
    """`iga export --slim`: the card records it, the bundle verifies, and its maps equal the unslimmed bundle's."""
    from iga_jax.deploy.runtime import Perception
    from iga_jax.export import cli as export_cli
    from iga_jax.export.bundle import build_bundle

    p = argparse.ArgumentParser()
    export_cli.add_arguments(p)
    args = p.parse_args(["--run", "R", "--out", "B", "--slim"])
    assert args.slim is True and "--slim" in p.format_help()

    bundle = tmp_path / "bundle"
    card = build_bundle(table_bundle.parent / "run", bundle, vision_encoder=str(tiny_owlvit_dir), progress=False, slim=True)
    on_disk = json.loads((bundle / "model_card.json").read_text())
    assert on_disk["decoder"]["slimmed"] == card["decoder"]["slimmed"]
    assert on_disk["decoder"]["slimmed"]["nodes_after"] < on_disk["decoder"]["slimmed"]["nodes_before"]
    plain, slim = Perception(table_bundle), Perception(bundle)
    v_shape = [2 if d == "B" else d for d in card["decoder"]["inputs"]["vision"]]
    rng = np.random.default_rng(4)
    feats = rng.normal(size=v_shape).astype(np.float32)[:1]
    text = plain.text_embedding(plain.text.instructions[0])
    feeds = {"vision": feats, "text": text}
    a, b = plain.decoder.run(["logits"], feeds)[0], slim.decoder.run(["logits"], feeds)[0]
    assert rel_error(b, a) <= 1e-5
    np.testing.assert_allclose(slim.affordance(feats, text, (60, 80)), plain.affordance(feats, text, (60, 80)), rtol=0, atol=1e-5)


# --- the controller's onnxruntime session options (deploy/runtime.py SessionSettings) -------------


def _options(sess):
    o = sess.get_session_options()
    return (o.graph_optimization_level, o.intra_op_num_threads, o.execution_mode,
            o.get_session_config_entry("session.intra_op.allow_spinning"))


def test_session_settings_are_applied_to_every_session(table_bundle):
    from iga_jax.deploy.runtime import Perception, SessionSettings

    L = ort.GraphOptimizationLevel
    seq = ort.ExecutionMode.ORT_SEQUENTIAL
    default = Perception(table_bundle)
    assert default.settings == SessionSettings()
    for sess in (default.vision, default.decoder):
        assert _options(sess) == (L.ORT_ENABLE_ALL, 0, seq, "1")  # 0 threads: all cores
    custom = Perception(table_bundle, settings=SessionSettings(threads=1, opt_level="basic", spinning=False))
    for sess in (custom.vision, custom.decoder):
        assert _options(sess) == (L.ORT_ENABLE_BASIC, 1, seq, "0")
    # The older threads= argument still sets the threads alone.
    assert _options(Perception(table_bundle, threads=2).decoder) == (L.ORT_ENABLE_ALL, 2, seq, "1")


def test_text_onnx_session_gets_the_settings(minilm_bundle):
    from iga_jax.deploy.runtime import Perception, SessionSettings

    p = Perception(minilm_bundle, settings=SessionSettings(threads=1, opt_level="extended"))
    assert _options(p.text.sess) == (ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED, 1, ort.ExecutionMode.ORT_SEQUENTIAL, "1")


def test_session_flags_of_control_and_serve():
    from iga_jax.deploy import cli as control_cli
    from iga_jax.deploy import cli_serve, flags
    from iga_jax.deploy.runtime import SessionSettings
    from iga_jax.errors import ConfigError

    for mod, base in ((control_cli, ["--bundle", "B", "--rgb", "x.png", "--instruction", "i", "--out", "a.json"]),
                      (cli_serve, ["--bundle", "B"])):
        p = argparse.ArgumentParser()
        mod.add_arguments(p)
        assert flags.session_settings(p.parse_args(base)) == SessionSettings()
        args = p.parse_args([*base, "--threads", "1", "--ort-opt-level", "basic", "--ort-spinning", "off"])
        assert flags.session_settings(args) == SessionSettings(threads=1, opt_level="basic", spinning=False)
        with pytest.raises(SystemExit):
            p.parse_args([*base, "--ort-opt-level", "fast"])
    with pytest.raises(ConfigError, match="optimisation level 'fast'"):
        SessionSettings(opt_level="fast")
    with pytest.raises(ConfigError, match="positive"):
        SessionSettings(threads=0)

import json
import shutil

import numpy as np
import pytest

from iga_jax.errors import CacheError
from iga_jax.features import CacheWriter, FeatureCache, Shapes, fingerprint


def _fp(name="enc", shape=(2, 2, 3)):
    return fingerprint(name, weights_id="w", weights_sha256="0" * 64, input_size=[4, 4], preprocessing={}, output_shape=shape, output_dtype="float16")


def _write(root, n=5, shard_size=2, fp=None):
    shapes = Shapes(vision=(2, 2, 3), text_dim=4, map=(4, 4))
    rng = np.random.default_rng(0)
    with CacheWriter(root, encoders={"vision": fp or _fp(), "text": _fp("t", (4,))}, shapes=shapes, shard_size=shard_size) as w:
        for i in range(n):
            instr = f"instr {i % 2}"
            w.add(vision=rng.normal(size=(2, 2, 3)), instruction=instr, text_embedding=np.full(4, i % 2, np.float32),
                  target=rng.random((4, 4)), region=rng.random((4, 4)) > 0.5, sample_id=f"s{i}", image_id=f"im{i // 2}",
                  split="train" if i < 4 else "val")
    return root


def test_roundtrip_and_dedup(tmp_path):
    root = _write(tmp_path / "c")
    c = FeatureCache(root)
    assert c.count == 5 and c.manifest["splits"] == {"train": 4, "val": 1}
    assert len(c.manifest["shards"]) == 3
    assert c.instructions == ["instr 0", "instr 1"]  # stored once per unique instruction
    assert c.text_table.shape == (2, 4)
    s = c[3]
    assert s["vision"].dtype == np.float16 and s["vision"].shape == (2, 2, 3)
    np.testing.assert_array_equal(s["text"], np.ones(4))
    assert list(c.indices("val")) == [4]
    assert c.verify()["samples"] == 5


def test_altered_shard_is_named(tmp_path):
    root = _write(tmp_path / "c")
    f = root / "shards" / "shard-00001" / "vision.npy"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
    c = FeatureCache(root)  # same size: only the hash can tell
    with pytest.raises(CacheError, match="shard shard-00001.*sha256 mismatch"):
        c.verify()


def test_truncated_shard_is_named(tmp_path):
    root = _write(tmp_path / "c")
    f = root / "shards" / "shard-00002" / "target.npy"
    f.write_bytes(f.read_bytes()[:-10])
    with pytest.raises(CacheError, match="shard shard-00002: file target.npy has .* bytes"):
        FeatureCache(root)


def test_deleted_shard_is_named(tmp_path):
    root = _write(tmp_path / "c")
    shutil.rmtree(root / "shards" / "shard-00000")
    with pytest.raises(CacheError, match="shard shard-00000: file .* is missing"):
        FeatureCache(root)


def test_other_version_and_foreign_dir(tmp_path):
    root = _write(tmp_path / "c")
    m = json.loads((root / "manifest.json").read_text())
    m["version"] = 2
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CacheError, match="version: expected 1, found 2"):
        FeatureCache(root)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CacheError, match="not a feature cache"):
        FeatureCache(tmp_path / "empty")


def test_wrong_shape_for_config(tmp_path):
    c = FeatureCache(_write(tmp_path / "c"))
    with pytest.raises(CacheError, match=r"vision features .* expects \(24, 24, 768\), the cache holds \(2, 2, 3\)"):
        c.check_model(24, 768, 4, 4)
    with pytest.raises(CacheError, match="text embedding size"):
        c.check_model(2, 3, 512, 4)
    c.check_model(2, 3, 4, 4)


def test_append_continues_and_refuses_other_fingerprint(tmp_path):
    root = _write(tmp_path / "c", n=3)
    shapes = Shapes(vision=(2, 2, 3), text_dim=4, map=(4, 4))
    with CacheWriter(root, encoders={"vision": _fp(), "text": _fp("t", (4,))}, shapes=shapes, shard_size=2) as w:
        assert w.sample_ids == {"s0", "s1", "s2"}
        w.add(vision=np.zeros((2, 2, 3)), instruction="new", text_embedding=np.zeros(4), target=np.ones((4, 4)),
              region=np.ones((4, 4)), sample_id="s9", image_id="x", split="val")
    c = FeatureCache(root)
    assert c.count == 4 and c.verify()["samples"] == 4 and c.instructions[-1] == "new"
    with pytest.raises(CacheError, match="fingerprint differs.*weights_id"):
        CacheWriter(root, encoders={"vision": {**_fp(), "weights_id": "other"}, "text": _fp("t", (4,))}, shapes=shapes)


def test_interrupted_writer_keeps_complete_shards(tmp_path):
    shapes = Shapes(vision=(2, 2, 3), text_dim=4, map=(4, 4))
    with pytest.raises(RuntimeError):
        with CacheWriter(tmp_path / "c", encoders={"vision": _fp()}, shapes=shapes, shard_size=2) as w:
            for i in range(3):
                w.add(vision=np.zeros((2, 2, 3)), instruction="a", text_embedding=np.zeros(4), target=np.ones((4, 4)),
                      region=np.ones((4, 4)), sample_id=f"s{i}", image_id="x", split="train")
            raise RuntimeError("killed")
    c = FeatureCache(tmp_path / "c")
    assert c.count == 2 and c.verify()["samples"] == 2


def _make_old_style(root):
    """Rewrite a cache as one written before the seen/unseen tags: no tag files, no group counts."""
    from iga_jax.features import manifest_digest

    m = json.loads((root / "manifest.json").read_text())
    for sh in m["shards"]:
        for f in ("object_split.npy", "instruction_split.npy"):
            (root / "shards" / sh["name"] / f).unlink()
            del sh["files"][f]
        del sh["groups"]
    del m["groups"]
    m["manifest_sha256"] = manifest_digest(m)
    (root / "manifest.json").write_text(json.dumps(m))


def test_tags_old_shards_read_as_unknown_and_resume_adds_tagged_ones(tmp_path):
    root = _write(tmp_path / "c", n=3)
    _make_old_style(root)
    c = FeatureCache(root)
    assert c.verify()["samples"] == 3
    assert c.meta("object_split").tolist() == ["unknown"] * 3 and c.meta("instruction_split").tolist() == ["unknown"] * 3
    assert c.info()["groups"] == {"unknown-object/unknown-instruction": 3}
    shapes = Shapes(vision=(2, 2, 3), text_dim=4, map=(4, 4))
    with CacheWriter(root, encoders={"vision": _fp(), "text": _fp("t", (4,))}, shapes=shapes, shard_size=2) as w:
        for i, tags in enumerate([("seen", "unseen"), ("unseen", "unseen")]):
            w.add(vision=np.zeros((2, 2, 3)), instruction="new", text_embedding=np.zeros(4), target=np.ones((4, 4)),
                  region=np.ones((4, 4)), sample_id=f"t{i}", image_id="y", split="test", object_split=tags[0], instruction_split=tags[1])
        with pytest.raises(CacheError, match="sample bad: object_split: expected one of .*found 'maybe'"):
            w.add(vision=np.zeros((2, 2, 3)), instruction="new", text_embedding=np.zeros(4), target=np.ones((4, 4)),
                  region=np.ones((4, 4)), sample_id="bad", image_id="y", split="test", object_split="maybe")
    c = FeatureCache(root)
    assert c.verify()["samples"] == 5
    assert c.meta("object_split").tolist() == ["unknown"] * 3 + ["seen", "unseen"]
    assert c.meta("instruction_split").tolist() == ["unknown"] * 3 + ["unseen", "unseen"]
    assert c.manifest["groups"] == {"seen-object/unseen-instruction": 1, "unknown-object/unknown-instruction": 3,
                                    "unseen-object/unseen-instruction": 1}


def test_verify_refuses_a_bad_tag_value(tmp_path):
    from iga_jax import io
    from iga_jax.features import manifest_digest

    root = _write(tmp_path / "c", n=3)
    m = json.loads((root / "manifest.json").read_text())
    sh = m["shards"][1]
    path = root / "shards" / sh["name"] / "instruction_split.npy"
    np.save(path, np.array(["maybe"] * sh["count"]))
    sh["files"]["instruction_split.npy"] = {"sha256": io.sha256_file(path), "bytes": path.stat().st_size}
    m["manifest_sha256"] = manifest_digest(m)
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CacheError, match="shard shard-00001: instruction_split.npy: expected values in .*found 'maybe'"):
        FeatureCache(root).verify()

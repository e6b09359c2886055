import json
import shutil

import numpy as np
import pytest

from iga_jax.cache import CacheWriter, FeatureCache, Shapes, fingerprint, manifest_digest
from iga_jax.errors import CacheError


def _fp(name="enc", shape=(2, 2, 3)):
    return fingerprint(name, weights_id="w", weights_sha256="0" * 64, input_size=[4, 4], preprocessing={}, output_shape=shape, output_dtype="float16")


def _write(root, n=5, shard_size=2, fp=None):
    shapes = Shapes(vision=(2, 2, 3), text_dim=4, map=(4, 4))
    rng = np.random.default_rng(0)
    images = rng.normal(size=(n, 2, 2, 3))  # two samples per image share its features
    with CacheWriter(root, encoders={"vision": fp or _fp(), "text": _fp("t", (4,))}, shapes=shapes, shard_size=shard_size) as w:
        for i in range(n):
            instr = f"instr {i % 2}"
            w.add(vision=images[i // 2], instruction=instr, text_embedding=np.full(4, i % 2, np.float32),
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
    m["version"] = 3
    m["manifest_sha256"] = manifest_digest(m)
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CacheError, match="version: expected 2, found 3 .*rebuild"):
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
                w.add(vision=np.full((2, 2, 3), i), instruction="a", text_embedding=np.zeros(4), target=np.ones((4, 4)),
                      region=np.ones((4, 4)), sample_id=f"s{i}", image_id=f"x{i}", split="train")
            raise RuntimeError("killed")
    c = FeatureCache(tmp_path / "c")
    assert c.count == 2 and c.verify()["samples"] == 2


def test_verify_refuses_a_bad_tag_value(tmp_path):
    from iga_jax import io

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


# --- v2: vision features once per image ---------------------------------------------------------

SHAPES = Shapes(vision=(2, 2, 3), text_dim=4, map=(4, 4))


def _write_images(root, tasks=(3, 1, 4, 2, 5), shard_size=4):
    """Images with distinct features (image k: all k) and `tasks[k]` samples each; returns [(sample_id, k)]."""
    rng = np.random.default_rng(1)
    order = []
    with CacheWriter(root, encoders={"vision": _fp(), "text": _fp("t", (4,))}, shapes=SHAPES, shard_size=shard_size) as w:
        for k, n in enumerate(tasks):
            for j in range(n):
                sid = f"im{k}-t{j}"
                w.add(vision=np.full((2, 2, 3), k, np.float32), instruction=f"instr {j}", text_embedding=np.full(4, j, np.float32),
                      target=rng.random((4, 4)), region=rng.random((4, 4)) > 0.5, sample_id=sid, image_id=f"im{k}",
                      split="val" if k == 3 else "train", object_split=("seen", "unseen")[k % 2], instruction_split="seen")
                order.append((sid, k))
    return root, order


def test_features_are_stored_once_per_image_and_every_sample_reads_its_own(tmp_path):
    root, order = _write_images(tmp_path / "c")
    c = FeatureCache(root)
    assert c.verify()["samples"] == 15 and c.images == 5 and c.manifest["images"] == 5
    # Shards close at image boundaries: 3+1 | 4 | 2+5 (shard_size 4), one feature row per image.
    assert [(sh["count"], sh["images"]) for sh in c.manifest["shards"]] == [(4, 2), (4, 1), (7, 2)]
    rows = sum(np.load(root / "shards" / sh["name"] / "vision.npy").shape[0] for sh in c.manifest["shards"])
    assert rows == 5
    assert c.sample_ids() == [sid for sid, _ in order]
    for i, (_, k) in enumerate(order):
        np.testing.assert_array_equal(c[i]["vision"], np.full((2, 2, 3), k, np.float16))
        np.testing.assert_array_equal(c[i]["text"], np.full(4, int(order[i][0][-1]), np.float32))
    # Batched reads across shards, in any order, equal the one-by-one reads.
    idx = np.random.default_rng(0).permutation(15)[:9]
    b = c.take(idx)
    for j, i in enumerate(idx):
        for key in ("vision", "text", "target", "region"):
            np.testing.assert_array_equal(b[key][j], c[i][key], err_msg=key)


def _rewrite(root, shard, field, arr):
    """Replace one shard file and re-sign the manifest (an altered cache whose hashes all match)."""
    from iga_jax import io

    m = json.loads((root / "manifest.json").read_text())
    sh = m["shards"][shard]
    path = root / "shards" / sh["name"] / f"{field}.npy"
    np.save(path, arr)
    sh["files"][f"{field}.npy"] = {"sha256": io.sha256_file(path), "bytes": path.stat().st_size}
    m["manifest_sha256"] = manifest_digest(m)
    (root / "manifest.json").write_text(json.dumps(m))


def test_verify_refuses_a_wrong_image_row(tmp_path):
    root, _ = _write_images(tmp_path / "c")
    rows = np.load(root / "shards" / "shard-00000" / "image_row.npy")
    assert rows.tolist() == [0, 0, 0, 1]
    _rewrite(root, 0, "image_row", np.array([0, 0, 1, 1], np.int32))  # sample 2 now reads image 1's features
    with pytest.raises(CacheError, match="shard shard-00000: image_row.npy: expected one image per feature row, row 1"):
        FeatureCache(root).verify()
    _rewrite(root, 0, "image_row", np.array([0, 0, 0, 0], np.int32))
    with pytest.raises(CacheError, match="feature row 1 of vision.npy is used by no sample"):
        FeatureCache(root).verify()
    _rewrite(root, 0, "image_row", np.array([0, 0, 0, 2], np.int32))
    with pytest.raises(CacheError, match=r"expected rows in \[0, 2\), found 0..2"):
        FeatureCache(root).verify()


def test_one_image_id_with_two_feature_sets_is_refused(tmp_path):
    with CacheWriter(tmp_path / "c", encoders={"vision": _fp()}, shapes=SHAPES, shard_size=8) as w:
        kw = dict(instruction="a", text_embedding=np.zeros(4), target=np.ones((4, 4)), region=np.ones((4, 4)), image_id="x", split="train")
        w.add(vision=np.zeros((2, 2, 3)), sample_id="a", **kw)
        with pytest.raises(CacheError, match="sample b: image_id 'x': expected the vision features of the earlier samples"):
            w.add(vision=np.ones((2, 2, 3)), sample_id="b", **kw)
        assert w.sample_ids == {"a"}


def _as_v1(root, tags=True):
    """Rewrite a v2 cache on disk as format v1 wrote it: vision once per sample, no image_row (no tag files if not `tags`)."""
    from iga_jax import io

    m = json.loads((root / "manifest.json").read_text())
    m["version"] = 1
    del m["images"]
    for sh in m["shards"]:
        d = root / "shards" / sh["name"]
        rows = np.load(d / "image_row.npy")
        np.save(d / "vision.npy", np.load(d / "vision.npy")[rows])
        (d / "image_row.npy").unlink()
        del sh["files"]["image_row.npy"], sh["images"]
        if not tags:
            for f in ("object_split.npy", "instruction_split.npy"):
                (d / f).unlink()
                del sh["files"][f]
            del sh["groups"]
        sh["files"]["vision.npy"] = {"sha256": io.sha256_file(d / "vision.npy"), "bytes": (d / "vision.npy").stat().st_size}
    if not tags:
        del m["groups"]
    m["manifest_sha256"] = manifest_digest(m)
    (root / "manifest.json").write_text(json.dumps(m))
    return root


def test_v1_cache_is_refused_with_the_migrate_command(tmp_path):
    root = _as_v1(_write_images(tmp_path / "old")[0])
    with pytest.raises(CacheError) as e:
        FeatureCache(root)
    msg = str(e.value)
    assert "\n" not in msg and str(root / "manifest.json") in msg and "version: expected 2, found 1" in msg
    assert f"iga cache migrate {root} --out" in msg


@pytest.mark.parametrize("tags", [True, False])
def test_migrate_v1_keeps_every_sample_and_stores_images_once(tmp_path, tags):
    from iga_jax.cache.migrate import migrate

    ref_root, order = _write_images(tmp_path / "ref")
    ref = FeatureCache(ref_root)
    want = [ref[i] for i in range(ref.count)]
    old = _as_v1(_write_images(tmp_path / "old")[0], tags=tags)
    v1_vision = sum(np.load(p).shape[0] for p in (old / "shards").glob("*/vision.npy"))
    assert v1_vision == 15  # v1: one row per sample
    info = migrate(old, tmp_path / "new", progress=False)
    assert info["format"] == "iga-feature-cache v2" and info["samples"] == 15 and info["images"] == 5
    new = FeatureCache(tmp_path / "new")
    assert new.verify()["samples"] == 15 and new.sample_ids() == ref.sample_ids()
    assert new.manifest["splits"] == ref.manifest["splits"] and new.instructions == ref.instructions
    for i, w in enumerate(want):
        for key in w:
            np.testing.assert_array_equal(new[i][key], w[key], err_msg=f"{order[i]} {key}")
    for f in ("object_split", "instruction_split"):
        want_tags = ref.meta(f).tolist() if tags else ["unknown"] * 15  # shards from before the tags read as unknown
        assert new.meta(f).tolist() == want_tags, f
    assert "unseen-object/seen-instruction" in new.manifest["groups"] if tags else new.manifest["groups"] == {"unknown-object/unknown-instruction": 15}
    assert new.manifest["meta"]["migrated_from"]["version"] == 1
    with pytest.raises(CacheError, match="exists; migrate writes a new cache"):
        migrate(old, tmp_path / "new", progress=False)
    with pytest.raises(CacheError, match="already format v2"):
        migrate(tmp_path / "new", tmp_path / "again", progress=False)


def test_migrate_refuses_a_corrupt_v1_cache(tmp_path):
    from iga_jax.cache.migrate import migrate

    old = _as_v1(_write_images(tmp_path / "old")[0])
    f = old / "shards" / "shard-00001" / "target.npy"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(CacheError, match="shard shard-00001: file target.npy: sha256 mismatch"):
        migrate(old, tmp_path / "new", progress=False)
    assert not (tmp_path / "new").exists()


def test_cli_refuses_v1_in_one_line_and_migrates_it(tmp_path):
    from tests.conftest import iga

    old = _as_v1(_write_images(tmp_path / "old")[0])
    r = iga("cache", "info", str(old))
    lines = r.stderr.strip().splitlines()
    assert r.returncode not in (0, 1) and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "found 1" in lines[0] and f"iga cache migrate {old} --out" in lines[0]
    r = iga("cache", "migrate", str(old), "--out", str(tmp_path / "new"))
    assert r.returncode == 0, r.stderr
    assert "15 samples on 5 feature rows" in r.stdout
    r = iga("cache", "verify", str(tmp_path / "new"))
    assert r.returncode == 0 and "15 samples" in r.stdout, r.stderr


def test_one_instruction_key_one_text_row_and_the_intent_round_trips(tmp_path):
    """Two spellings of one instruction (case, spacing) are one embedding row, as on the robot
    (iga_jax.instructions.instruction_key); each sample's intent is stored with it."""
    shapes = Shapes(vision=(2, 2, 3), text_dim=4, map=(4, 4))
    rng = np.random.default_rng(0)
    spellings = ["Pick up the mug", "pick up  the mug", "PICK UP THE MUG", "pour from the kettle"]
    with CacheWriter(tmp_path / "c", encoders={"vision": _fp(), "text": _fp("t", (4,))}, shapes=shapes) as w:
        for i, s in enumerate(spellings):
            assert w.has_instruction(s) == (0 < i < 3)
            w.add(vision=rng.normal(size=(2, 2, 3)), instruction=s, text_embedding=np.full(4, i, np.float32),
                  target=rng.random((4, 4)), region=rng.random((4, 4)) > 0.5, sample_id=f"s{i}", image_id=f"im{i}",
                  split="train", intent=("grasp", "grasp", None, "contain")[i])
    c = FeatureCache(tmp_path / "c")
    assert c.instructions == ["Pick up the mug", "pour from the kettle"]
    for i in range(3):
        np.testing.assert_array_equal(c[i]["text"], np.zeros(4))  # the first spelling's embedding
    assert c.meta("intent").tolist() == ["grasp", "grasp", "", "contain"]
    assert c.verify()["samples"] == 4


def test_a_shard_missing_a_field_is_named(tmp_path):
    root = _write(tmp_path / "c")
    name = FeatureCache(root).manifest["shards"][0]["name"]
    (root / "shards" / name / "intent.npy").unlink()
    with pytest.raises(CacheError, match=r"file intent\.npy is missing"):
        FeatureCache(root).verify()
    # A manifest that doesn't list the field (a cache of an older layout) reaches the reader's own check.
    from iga_jax.cache.reader import load_npy

    with pytest.raises(CacheError, match=r"intent\.npy: missing"):
        load_npy(root / "shards" / name / "intent.npy")

"""`iga cache build / merge` over a small image dataset with a random OWL-ViT and the real MiniLM."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from iga_jax.cache import FeatureCache
from tests.conftest import iga

# The tiny decoder config with MiniLM's width: 8x8x32 features, 384-d text, 16x16 maps.
TINY = ["--config", "tiny", "model.text_dim=384"]
INSTRUCTIONS = ["pick up the mug by its handle", "push the box to the left", "grab the pan's handle"]


def make_dataset(root: Path, n_images: int = 6, per_image: int = 2, seed: int = 0) -> Path:
    """Images of assorted sizes with affordance maps (.npy and PNG) and optional region masks."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    (root / "maps").mkdir()
    lines = []
    for i in range(n_images):
        h, w = int(rng.integers(40, 120)), int(rng.integers(40, 160))
        cv2.imwrite(str(root / "images" / f"im{i}.png"), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        for k in range(per_image):
            amap = np.zeros((h, w), np.float32)
            y, x = int(rng.integers(0, h - 10)), int(rng.integers(0, w - 10))
            amap[y : y + 10, x : x + 10] = 1.0
            rec = {"image": f"images/im{i}.png", "instruction": INSTRUCTIONS[(i + k) % len(INSTRUCTIONS)], "split": "val" if i == 0 else "train"}
            if k % 2 == 0:
                np.save(root / "maps" / f"a{i}_{k}.npy", amap * 3.0)  # any scale
                rec["affordance"] = f"maps/a{i}_{k}.npy"
            else:
                cv2.imwrite(str(root / "maps" / f"a{i}_{k}.png"), (amap * 255).astype(np.uint8))
                cv2.imwrite(str(root / "maps" / f"r{i}_{k}.png"), (amap > 0).astype(np.uint8) * 255)
                rec.update(affordance=f"maps/a{i}_{k}.png", region=f"maps/r{i}_{k}.png")
            lines.append(json.dumps(rec))
    (root / "records.jsonl").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    # The random OWL-ViT is generated once per module into this IGA_HOME, then reused.
    return {"IGA_HOME": str(tmp_path_factory.mktemp("iga_home"))}


@pytest.fixture(scope="module")
def encs(env):
    """The tiny random OWL-ViT and MiniLM, loaded once in this process (the CLI tests load their own)."""
    from iga_jax import encoders

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("IGA_HOME", env["IGA_HOME"])
        # push_goal="drop": what `iga cache build` embeds by default (encoders.push_goal)
        yield encoders.load_vision("owlvit-random:tiny"), encoders.load_text("minilm", push_goal="drop")


def _build(dataset, out, encs, **kw):
    from iga_jax.data.cache_build import build_cache, read_records

    vision, text = encs
    kw.setdefault("shard_size", 5)
    return build_cache(read_records(dataset), out, vision=vision, text=text, map_hw=16, progress=False, **kw)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "ds")


@pytest.fixture(scope="module")
def built(tmp_path_factory, dataset, env):
    out = tmp_path_factory.mktemp("caches") / "full"
    r = iga("cache", "build", *TINY, "--data", str(dataset), "--out", str(out), "--batch", "4", "data.shard_size=5", env=env)
    assert r.returncode == 0, r.stderr
    return out


def _one_line_error(r):
    assert r.returncode not in (0, 1), (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip() and not ln.startswith(("cache build", "\r"))]
    assert "Traceback" not in r.stderr and len(lines) == 1, r.stderr
    return lines[0]


def test_build_contents(built, dataset, env, encs):
    from iga_jax.cache import FeatureCache
    from iga_jax.data.cache_build import load_rgb, read_records

    c = FeatureCache(built)
    assert c.verify()["samples"] == 12
    assert c.manifest["splits"] == {"train": 10, "val": 2}
    assert sorted(c.instructions) == sorted(INSTRUCTIONS)  # one row per unique instruction
    assert c.shapes.vision == (8, 8, 32) and c.shapes.text_dim == 384 and c.shapes.map == (16, 16)
    fp = c.encoders["vision"]
    assert fp["name"] == "owlvit-random:tiny" and fp["input_size"] == [256, 256] and len(fp["weights_sha256"]) == 64
    assert fp["preprocessing"]["mean"] == [0.48145466, 0.4578275, 0.40821073]
    assert c.encoders["text"]["name"] == "minilm" and c.encoders["text"]["output_shape"] == [384]

    # Each sample holds its own image's features, its own instruction's embedding and its own map.
    vision, text = encs
    records = list(read_records(dataset))
    ids = c.sample_ids()
    for r in (records[0], records[7]):
        s = c[ids.index(r.sample_id)]
        want = vision.encode([load_rgb(r.image)])[0]
        np.testing.assert_allclose(s["vision"].astype(np.float32), want, rtol=2e-3, atol=2e-3)
        np.testing.assert_allclose(s["text"], text.encode([r.instruction])[0], atol=1e-5)
        assert s["target"].shape == (16, 16) and s["target"].max() > 0
        assert s["region"].any() and s["target"][s["region"].astype(bool)].mean() > s["target"][~s["region"].astype(bool)].mean()

    info = iga("cache", "info", str(built), env=env)
    assert info.returncode == 0 and "kB per sample" in info.stdout and "owlvit-random:tiny" in info.stdout


def test_rerun_skips_everything(built, dataset, encs, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(built, out)
    before = json.loads((out / "manifest.json").read_text())
    r = _build(dataset, out, encs)
    assert r["added"] == 0 and r["skipped"] == 12
    assert json.loads((out / "manifest.json").read_text())["shards"] == before["shards"]


def test_a_cache_of_whole_instructions_is_not_appended_to_with_goal_free_ones(built, dataset, encs, tmp_path):
    """encoders.push_goal changes what each text row means: the writer refuses to mix the two."""
    from iga_jax import encoders
    from iga_jax.errors import CacheError

    out = tmp_path / "mixed"
    shutil.copytree(built, out)
    with pytest.raises(CacheError, match="text encoder fingerprint differs .*'push_goal': 'drop'"):
        _build(dataset, out, (encs[0], encoders.load_text("minilm")))


def test_sigkill_mid_build_then_rerun(dataset, env, tmp_path):
    from iga_jax.cache import FeatureCache

    out = tmp_path / "killed"
    args = ("cache", "build", *TINY, "--data", str(dataset), "--out", str(out), "--batch", "2", "data.shard_size=3")
    r = iga(*args, env={**env, "IGA_FAULT_KILL_AFTER_SAMPLES": "7"})
    assert r.returncode == -9, (r.returncode, r.stderr)  # SIGKILL: no cleanup ran
    partial = FeatureCache(out)
    # One whole shard: shards close at image boundaries (images 0-1, 4 samples); samples 5-7 died pending.
    assert partial.count == 4 and partial.verify()["samples"] == 4 and partial.images == 2
    r = iga(*args, env=env)
    assert r.returncode == 0, r.stderr
    assert "added 8 samples" in r.stdout
    assert iga("cache", "verify", str(out), env=env).returncode == 0
    c = FeatureCache(out)
    ids = c.sample_ids()
    assert c.count == 12 and len(set(ids)) == 12
    from iga_jax.data.cache_build import read_records

    assert set(ids) == {r.sample_id for r in read_records(dataset)}


def test_shards_and_merge(built, dataset, encs, env, tmp_path):
    from iga_jax.cache import FeatureCache

    parts = []
    for i in range(2):
        out = tmp_path / f"part{i}"
        _build(dataset, out, encs, shard=(i, 2))
        parts.append(out)
    a, b = (set(FeatureCache(p).sample_ids()) for p in parts)
    assert a and b and not a & b
    merged = tmp_path / "merged"
    r = iga("cache", "merge", "--out", str(merged), *map(str, parts), env=env)
    assert r.returncode == 0, r.stderr
    m, full = FeatureCache(merged), FeatureCache(built)
    assert m.verify()["samples"] == 12 and set(m.sample_ids()) == set(full.sample_ids())
    assert m.manifest["splits"] == full.manifest["splits"] and sorted(m.instructions) == sorted(full.instructions)
    k = m.sample_ids().index(full.sample_ids()[3])
    np.testing.assert_array_equal(m[k]["vision"], full[3]["vision"])
    np.testing.assert_array_equal(m[k]["text"], full[3]["text"])
    # The same part twice: duplicated samples are refused, and nothing is written.
    msg = _one_line_error(iga("cache", "merge", "--out", str(tmp_path / "dup"), str(parts[0]), str(parts[0]), env=env))
    assert "is in both" in msg and not (tmp_path / "dup").exists()


def test_refusals_other_fingerprint(built, dataset, encs, env, tmp_path):
    from iga_jax import encoders
    from iga_jax.errors import CacheError

    out = tmp_path / "c"
    shutil.copytree(built, out)
    before = (out / "manifest.json").read_text()
    # Same architecture, other weights (seed 1): appending is refused, the cache is untouched.
    msg = _one_line_error(iga("cache", "build", *TINY, "--data", str(dataset), "--out", str(out), "--vision", "owlvit-random:tiny@1", env=env))
    assert "refusing to append" in msg and "vision encoder fingerprint differs" in msg and "weights_sha256" in msg
    assert (out / "manifest.json").read_text() == before
    # Another input size is another fingerprint as well (same weights, other features).
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("IGA_HOME", env["IGA_HOME"])
        other_size = encoders.load_vision("owlvit-random:tiny", image_size=288)
    with pytest.raises(CacheError, match="fingerprint differs.*input_size"):
        _build(dataset, out, (other_size, encs[1]))
    # Merging caches of different fingerprints is refused too.
    other = tmp_path / "other"
    _build(dataset, other, (other_size, encs[1]), shard=(0, 3))
    msg = _one_line_error(iga("cache", "merge", "--out", str(tmp_path / "m"), str(built), str(other), env=env))
    assert "fingerprint differs" in msg
    # Training with a config that expects other dims is refused before the run dir is made.
    msg = _one_line_error(iga("train", "--config", "b32", "--cache", str(built), "--workdir", str(tmp_path / "run"), env=env))
    assert "expects (24, 24, 768)" in msg and "(8, 8, 32)" in msg and not (tmp_path / "run").exists()


def test_trains_on_built_cache(built, tmp_path):
    from iga_jax import config
    from iga_jax.errors import CacheError
    from iga_jax.train.trainer import train

    cfg = config.get_config("tiny", ["model.text_dim=384", "train.steps=3", "train.batch_size=4", "train.eval_every=0", "train.progress=false"])
    train(cfg, tmp_path / "run", built)
    assert json.loads((tmp_path / "run" / "cache.json").read_text())["encoders"]["vision"]["name"] == "owlvit-random:tiny"
    with pytest.raises(CacheError, match="text embedding size: the config 'tiny' expects 16, the cache holds 384"):
        train(config.get_config("tiny"), tmp_path / "run2", built)


def test_resume_refuses_other_encoders(built, dataset, env, encs, tmp_path):
    # Same dims, other vision weights: resuming a run on it would mix two feature spaces.
    from iga_jax import config, encoders
    from iga_jax.errors import RunDirError
    from iga_jax.train.trainer import train

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("IGA_HOME", env["IGA_HOME"])
        other = encoders.load_vision("owlvit-random:tiny@1")
    _build(dataset, tmp_path / "other", (other, encs[1]))
    cfg = config.get_config("tiny", ["model.text_dim=384", "train.steps=2", "train.batch_size=4", "train.eval_every=0", "train.progress=false"])
    train(cfg, tmp_path / "run", built)
    with pytest.raises(RunDirError, match="cannot resume.*vision encoder fingerprint differs.*weights_sha256"):
        train(cfg, tmp_path / "run", tmp_path / "other", resume=True)


def test_bad_records_and_specs(dataset, encs, env, tmp_path):
    from iga_jax.cache import FeatureCache
    from iga_jax.data.cache_build import read_records
    from iga_jax.errors import InputError

    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    out = tmp_path / "c"
    (ds / "images" / "im3.png").unlink()
    msg = _one_line_error(iga("cache", "build", *TINY, "--data", str(ds), "--out", str(out), env=env))
    assert "im3.png" in msg and "missing" in msg and "records.jsonl:7" in msg and not out.exists()
    # A corrupt image deep in the run: a one-line error naming it, the shards before it kept.
    (ds / "images" / "im3.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    msg = _one_line_error(iga("cache", "build", *TINY, "--data", str(ds), "--out", str(out), "--batch", "1", "data.shard_size=2", env=env))
    assert "im3.png" in msg and "cannot decode" in msg
    assert FeatureCache(out).verify()["samples"] == 6  # images 0-2 committed, nothing half-written
    with open(ds / "records.jsonl", "a") as f:
        f.write('{"image": "images/im1.png", "instruction": 3}\n')
    with pytest.raises(InputError, match="records.jsonl:13: field 'instruction'"):
        list(read_records(ds))
    (ds / "bad.jsonl").write_text('{"image": "a.png", "instruction": "x", "affordance": "a.npy", "split": "dev"}\n{not json\n')
    with pytest.raises(InputError, match="bad.jsonl:1: field 'split'"):
        list(read_records(ds / "bad.jsonl"))
    msg = _one_line_error(iga("cache", "build", *TINY, "--data", str(dataset), "--out", str(out), "--vision", "owlvitt:x", env=env))
    assert "unknown vision encoder spec 'owlvitt:x'" in msg and "did you mean 'owlvit'" in msg
    # A Hub id with no network (HF_HUB_OFFLINE, empty Hub cache): how to supply a local directory.
    msg = _one_line_error(iga("cache", "build", *TINY, "--data", str(dataset), "--out", str(out), "--vision", "owlvit:google/owlvit-base-patch32",
                              env={**env, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")}))
    assert "owlvit:DIR" in msg and "HF_HUB_OFFLINE" in msg


def test_seen_unseen_tags_carried_through_build_and_merge(dataset, encs, tmp_path):
    from iga_jax.data.cache_build import merge_caches, read_records
    from iga_jax.errors import InputError

    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    lines = (ds / "records.jsonl").read_text().splitlines()
    cycle = [("seen", "seen"), ("seen", "unseen"), ("unseen", "seen"), ("unseen", "unseen"), None]  # None: no tags
    recs = []
    for k, line in enumerate(lines):
        rec = json.loads(line)
        if cycle[k % 5]:
            rec["object_split"], rec["instruction_split"] = cycle[k % 5]
        recs.append(rec)
    (ds / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    want = {r.sample_id: (r.object_split, r.instruction_split) for r in read_records(ds)}
    assert sorted(set(want.values())) == sorted([("seen", "seen"), ("seen", "unseen"), ("unseen", "seen"), ("unseen", "unseen"), ("unknown", "unknown")])

    def tags(path):
        c = FeatureCache(path)
        assert c.verify()["samples"] == len(want)
        return dict(zip(c.sample_ids(), zip(c.meta("object_split").tolist(), c.meta("instruction_split").tolist(), strict=True), strict=True))

    _build(ds, tmp_path / "full", encs)
    assert tags(tmp_path / "full") == want
    assert FeatureCache(tmp_path / "full").manifest["groups"]["unseen-object/seen-instruction"] == sum(v == ("unseen", "seen") for v in want.values())
    for i in range(2):
        _build(ds, tmp_path / f"part{i}", encs, shard=(i, 2))
    merge_caches([tmp_path / "part0", tmp_path / "part1"], tmp_path / "merged", progress=False)
    assert tags(tmp_path / "merged") == want
    recs[2]["instruction_split"] = "held-out"
    (ds / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    with pytest.raises(InputError, match="records.jsonl:3: field 'instruction_split': expected one of .*found 'held-out'"):
        list(read_records(ds))


@pytest.mark.parametrize(
    "image, why",
    [
        (np.zeros((20, 30), np.uint8), "1 channel"),
        (np.zeros((20, 30, 4), np.uint8), "3 channels"),
        (np.zeros((20, 30, 3), np.uint16), "dtype uint16"),
    ],
)
def test_wrong_dtype_or_channels_named(tmp_path, image, why):
    from iga_jax.data.cache_build import load_rgb
    from iga_jax.errors import InputError

    path = tmp_path / "bad.png"
    cv2.imwrite(str(path), image)
    with pytest.raises(InputError, match=f"bad.png.*{why}"):
        load_rgb(path)
    np.save(tmp_path / "bad.npy", image.astype(np.float32))
    with pytest.raises(InputError, match="bad.npy: expected 8-bit RGB"):
        load_rgb(tmp_path / "bad.npy")


def test_build_from_dataset_v1(tmp_path, env, encs):
    """`iga cache build --data` reads dataset format v1: one sample per task, regions = part masks."""
    pytest.importorskip("pybullet")
    from iga_jax.data.cache_build import read_records, resize_map, sample_maps
    from iga_jax.data.dataset import Dataset
    from iga_jax.data.sim.synth import synthesize

    ds_dir = tmp_path / "ds"
    synthesize(ds_dir, scenes=2, seed=3, width=160, height=120)
    ds = Dataset(ds_dir)
    records = list(read_records(ds_dir))
    tasks = [(sc, t) for sc in ds.scenes() for t in sc.tasks]
    assert len(records) == len(tasks) > 0
    assert {r.sample_id for r in records} == {f"{sc.id}/{t.id}" for sc, t in tasks}
    sc, t = tasks[0]
    rec = next(r for r in records if r.sample_id == f"{sc.id}/{t.id}")
    assert rec.image_id == sc.id and rec.split == sc.split and rec.instruction == t.instruction
    target, region = sample_maps(rec, 16)
    np.testing.assert_array_equal(region, resize_map(sc.load_region(t), 16, mask=True))
    assert target.argmax() in np.flatnonzero(resize_map(sc.load_affordance(t), 16, mask=False) > 0)
    info = _build(ds_dir, tmp_path / "cache", encs)
    assert info["added"] == len(tasks)
    c = FeatureCache(tmp_path / "cache")
    assert c.count == len(tasks)
    # Every task's seen/unseen tags are in the cache, per sample.
    cached = dict(zip(c.sample_ids(), zip(c.meta("object_split").tolist(), c.meta("instruction_split").tolist(), strict=True), strict=True))
    assert cached == {f"{sc.id}/{t.id}": (t.object_split, t.instruction_split) for sc, t in tasks}

"""The Universal Sentence Encoder code path: a SavedModel with USE v4's signature, loaded like the real one.

TensorFlow takes seconds to import, so everything that needs it is in this one module.
"""

from __future__ import annotations

import hashlib
import shutil

import numpy as np
import pytest

USE_HANDLE = "https://tfhub.dev/google/universal-sentence-encoder/4"


@pytest.fixture(scope="module")
def use_dir(tmp_path_factory):
    """A tiny SavedModel with USE v4's interface: a batch of strings [N] -> float32 [N, 512].

    Words are hashed into buckets of a random table and averaged, so equal sentences get
    equal embeddings and sentences sharing words get correlated ones: enough to tell rows apart.
    """
    tf = pytest.importorskip("tensorflow")

    class TinyUSE(tf.Module):
        def __init__(self):
            super().__init__()
            self.table = tf.Variable(tf.random.stateless_normal([1000, 512], seed=[1, 2]), trainable=False)

        @tf.function(input_signature=[tf.TensorSpec([None], tf.string)])
        def __call__(self, inputs):
            words = tf.strings.split(tf.strings.lower(inputs))
            ids = tf.strings.to_hash_bucket_fast(words, 1000)
            emb = tf.reduce_mean(tf.gather(self.table, ids), axis=1)
            return tf.math.l2_normalize(emb.to_tensor() if hasattr(emb, "to_tensor") else emb, axis=1)

    path = tmp_path_factory.mktemp("use") / "tiny_use"
    tf.saved_model.save(TinyUSE(), str(path))
    return path


def test_use_from_local_dir(use_dir):
    from iga_jax import encoders

    enc = encoders.load_text(f"use:{use_dir}")
    assert enc.dim == 512
    texts = ["pick up the mug", "push the box left", "pick up the mug"]
    out = enc.encode(texts)
    assert out.shape == (3, 512) and out.dtype == np.float32
    np.testing.assert_array_equal(out[0], out[2])
    assert not np.allclose(out[0], out[1])
    fp = enc.fingerprint
    assert fp["name"] == f"use:{use_dir}" and fp["output_shape"] == [512] and len(fp["weights_sha256"]) == 64


def test_use_real_handle_resolved_offline(use_dir, tmp_path, monkeypatch):
    from iga_jax import encoders

    # tensorflow_hub caches a handle at $TFHUB_CACHE_DIR/<sha1(handle)>; a full dir is used as is.
    cache = tmp_path / "tfhub"
    shutil.copytree(use_dir, cache / hashlib.sha1(USE_HANDLE.encode()).hexdigest())
    monkeypatch.setenv("TFHUB_CACHE_DIR", str(cache))
    enc = encoders.load_text(f"use:{USE_HANDLE}")
    local = encoders.load_text(f"use:{use_dir}")
    texts = ["grab the cup's handle", "open the drawer"]
    np.testing.assert_allclose(enc.encode(texts), local.encode(texts), atol=1e-6)
    assert enc.fingerprint["weights_id"] == USE_HANDLE
    assert enc.fingerprint["weights_sha256"] == local.fingerprint["weights_sha256"]  # same files, same hash


def test_use_unreachable_handle_explains_offline_use(tmp_path, monkeypatch):
    from iga_jax import encoders
    from iga_jax.errors import EncoderError

    monkeypatch.setenv("TFHUB_CACHE_DIR", str(tmp_path / "empty"))
    handle = "http://127.0.0.1:9/google/universal-sentence-encoder/4"  # nothing listens on port 9
    sha1 = hashlib.sha1(handle.encode()).hexdigest()
    with pytest.raises(EncoderError, match=f"TFHUB_CACHE_DIR/{sha1}/.*use:/path/to/saved_model_dir"):
        encoders.load_text(f"use:{handle}")
    with pytest.raises(EncoderError, match="has no saved_model.pb"):
        encoders.load_text(f"use:{tmp_path}")


def test_cache_built_with_use(use_dir, tmp_path, monkeypatch):
    # The builder with the USE path end to end: a 512-d text table in the cache.
    from iga_jax import encoders
    from iga_jax.cache import FeatureCache
    from iga_jax.data.cache_build import build_cache, read_records
    from tests.test_cache_build import make_dataset

    monkeypatch.setenv("IGA_HOME", str(tmp_path / "home"))
    ds = make_dataset(tmp_path / "ds", n_images=2, per_image=2)
    vision, text = encoders.load_vision("owlvit-random:tiny"), encoders.load_text(f"use:{use_dir}")
    build_cache(read_records(ds), tmp_path / "c", vision=vision, text=text, map_hw=16, progress=False)
    c = FeatureCache(tmp_path / "c")
    assert c.verify()["samples"] == 4 and c.text_table.shape == (len(c.instructions), 512)
    assert c.encoders["text"]["name"] == f"use:{use_dir}"


def test_cli_offline_handle_is_one_line(tmp_path):
    # TensorFlow's import-time C++ logging must not bury the error a user sees.
    from tests.conftest import iga
    from tests.test_cache_build import TINY, make_dataset

    ds = make_dataset(tmp_path / "ds", n_images=1, per_image=1)
    r = iga("cache", "build", *TINY, "--data", str(ds), "--out", str(tmp_path / "c"), "--text", "use:http://127.0.0.1:9/use/4",
            env={"IGA_HOME": str(tmp_path / "home"), "TFHUB_CACHE_DIR": str(tmp_path / "tfhub"), "TF_CPP_MIN_LOG_LEVEL": "0"})
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 7 and len(lines) == 1, r.stderr
    assert "TFHUB_CACHE_DIR" in lines[0] and "use:/path/to/saved_model_dir" in lines[0]

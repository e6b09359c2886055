"""7. Untrusted files: nothing in the package can load a pickle, and a pickle planted in a feature
cache is refused without running it. (Bundles and ONNX files: test_untrusted_bundle.py.)
"""

from __future__ import annotations

import ast
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from iga_jax.errors import CacheError
from tests.conftest import ROOT
from tests.reliability.report import Row

PACKAGES = ("iga_jax", "data", "train", "export", "deploy")
PICKLE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal", "pandas.io.pickle"}


def unsafe_loads(source: str, filename: str = "<src>") -> list[str]:
    """Places in `source` that import a pickle-based module or ask a loader to unpickle."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        where = f"{filename}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Import):
            found += [f"{where}: import {a.name}" for a in node.names if a.name.split(".")[0] in PICKLE_MODULES or a.name in PICKLE_MODULES]
        elif isinstance(node, ast.ImportFrom) and node.module and (node.module.split(".")[0] in PICKLE_MODULES or node.module in PICKLE_MODULES):
            found.append(f"{where}: from {node.module} import ...")
        elif isinstance(node, ast.Call):
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            kw = {k.arg: k.value for k in node.keywords if k.arg}
            const = {k: v.value for k, v in kw.items() if isinstance(v, ast.Constant)}
            if const.get("allow_pickle") is True:
                found.append(f"{where}: {name}(allow_pickle=True)")
            if name in ("read_pickle", "unsafe_load", "full_load"):
                found.append(f"{where}: {name}(...)")
            if name == "load" and const.get("weights_only") is False:
                found.append(f"{where}: load(weights_only=False)")
            if name == "load" and isinstance(node.func, ast.Attribute) and getattr(node.func.value, "id", "") == "yaml" and "Loader" not in kw:
                found.append(f"{where}: yaml.load without a safe Loader")
            if name == "load_model" and const.get("safe_mode") is False:
                found.append(f"{where}: load_model(safe_mode=False)")
    return found


def test_the_scanner_finds_what_it_looks_for():
    bad = (
        "import pickle\nfrom joblib import load\nimport numpy as np\nnp.load('x', allow_pickle=True)\n"
        "import torch\ntorch.load('m', weights_only=False)\nimport yaml\nyaml.load(open('c'))\nimport pandas\npandas.read_pickle('p')\n"
    )
    assert [f.split(": ", 1)[1] for f in unsafe_loads(bad)] == [
        "import pickle", "from joblib import ...", "load(allow_pickle=True)", "load(weights_only=False)",
        "yaml.load without a safe Loader", "read_pickle(...)",
    ]
    assert unsafe_loads("import numpy as np\nnp.load('x', allow_pickle=False)\nnp.load('y', mmap_mode='r')\nimport json\n") == []


def test_no_module_can_load_a_pickle(report):
    files = sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))
    assert len(files) > 10
    found = [f for p in files for f in unsafe_loads(p.read_text(), str(p.relative_to(ROOT)))]
    assert found == [], found
    report.add(Row(
        key="untrusted-pickle-scan", section="7",
        fault_class="pickle anywhere in the package (AST scan: pickle/dill/joblib/marshal/shelve imports, "
        "allow_pickle=True, weights_only=False, read_pickle, unsafe yaml)",
        trials=len(files), ok=len(files), lost="n/a", detail=f"{len(files)} modules of {', '.join(PACKAGES)}; 0 call sites found",
        test="tests/reliability/test_untrusted.py::test_no_module_can_load_a_pickle",
    ))


class _Payload:
    """Unpickling this creates a marker file: the proof that a loader ran code from a data file."""

    marker = ""

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def test_pickle_planted_in_a_cache_is_refused_unrun(small_cache, tmp_path, report):
    from iga_jax import io
    from iga_jax.cache import FeatureCache, manifest_digest
    from iga_jax.train.trainer import train
    from tests.reliability.conftest import tiny_config

    trials = 0
    for field in ("vision", "sample_id"):
        root = tmp_path / f"cache-{field}"
        shutil.copytree(small_cache, root)
        marker = tmp_path / f"ran-{field}"
        payload = _Payload()
        payload.marker = str(marker)
        path = root / "shards" / "shard-00000" / f"{field}.npy"
        np.save(path, np.array([payload] * 16, dtype=object), allow_pickle=True)
        # The attacker rewrites the manifest too, so sizes and hashes all match.
        m = json.loads((root / "manifest.json").read_text())
        m["shards"][0]["files"][f"{field}.npy"] = {"sha256": io.sha256_file(path), "bytes": path.stat().st_size}
        m["manifest_sha256"] = manifest_digest(m)
        (root / "manifest.json").write_text(json.dumps(m))
        with pytest.raises(CacheError, match=f"{field}.npy"):
            c = FeatureCache(root)
            c.verify()
            c.sample_ids()
        with pytest.raises(CacheError):
            train(tiny_config(), tmp_path / f"run-{field}", root)
        assert not marker.exists(), "a pickle in the cache was executed"
        trials += 1
    report.add(Row(
        key="untrusted-pickle-cache", section="7",
        fault_class="a pickle payload planted in a cache shard (object .npy, manifest rewritten to match)",
        trials=trials, ok=trials, lost="none: refused (CacheError naming the file), payload never ran",
        test="tests/reliability/test_untrusted.py::test_pickle_planted_in_a_cache_is_refused_unrun",
    ))

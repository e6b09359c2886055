"""The robot PC: a fresh venv with only the base install runs `iga control` on an exported bundle.

The venv gets `pip install <repo>` and nothing else (numpy, onnxruntime, OpenCV, tokenizers),
and runs from a directory outside the repository, so nothing can come from the source tree or
the development venv. It asserts that no training-stack module was imported.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import venv

import pytest

from tests.bundles import scene_files
from tests.conftest import ROOT

HEAVY = ("jax", "jaxlib", "flax", "optax", "orbax", "grain", "torch", "tensorflow", "transformers", "jax2onnx", "onnx")

RUNNER = """
import json, sys
from iga_jax.cli import main
rc = main(sys.argv[1:])
heavy = sorted(m for m in sys.modules if m.split(".")[0] in {heavy!r})
print(json.dumps({{"rc": rc, "heavy": heavy, "iga_jax": sys.modules["iga_jax"].__file__}}))
"""


@pytest.fixture(scope="module")
def light_python(tmp_path_factory):
    d = tmp_path_factory.mktemp("light-venv")
    venv.create(d / "venv", with_pip=True)
    py = d / "venv" / "bin" / "python"
    # pip builds the wheel in the source tree's build/, and setuptools copies whatever an earlier
    # build left there into it (a module since moved would be installed again): build from a copy
    # holding only the sources, which also keeps build/ out of the checkout.
    src = d / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "__pycache__", ".*_cache",
                                                             ".hypothesis", "demo_out*"))
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", "-c", str(src / "constraints.txt"), str(src)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return py


@pytest.mark.slow
def test_base_install_runs_the_controller_without_the_training_stack(light_python, minilm_bundle, table_bundle, effnet_built, tmp_path):
    frame = scene_files(tmp_path / "frame")
    r = subprocess.run([str(light_python), "-c", "import sys; import importlib.util as u; "
                        f"print([m for m in {HEAVY!r} if u.find_spec(m)])"], capture_output=True, text=True, cwd=tmp_path)
    assert r.stdout.strip() == "[]", f"the base install pulled in {r.stdout}"
    cases = [
        (minilm_bundle, "push the red block to the left", ["--safety", str(_safety(tmp_path))]),
        # (Grasps: the paper rule, since this frame's depth is one flat plane the map rule finds nothing on.)
        (table_bundle, "pick up the handle of object 0 (v0)", ["--safety", str(_safety(tmp_path)), "--grasp-rule", "paper"]),
        # The demo's encoder: EfficientNet-Lite0's tower and its own preprocessing (iga_jax.preprocess.effnet_pixels).
        (effnet_built["bundle"], "pick up the red block", ["--safety", str(_safety(tmp_path)), "--grasp-rule", "paper"]),
    ]
    for i, (bundle, instruction, extra) in enumerate(cases):
        out = tmp_path / f"action{i}.json"
        args = ["control", "--bundle", str(bundle), "--rgb", frame["rgb"], "--depth", frame["depth"], "--camera", frame["camera"],
                "--scene", frame["scene"], "--instruction", instruction, "--out", str(out), "--overlay", str(tmp_path / f"o{i}.png")]
        r = subprocess.run([str(light_python), "-c", RUNNER.format(heavy=set(HEAVY)), *args, *extra],
                           capture_output=True, text=True, cwd=tmp_path, timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        report = json.loads(r.stdout.strip().splitlines()[-1])
        assert report["rc"] == 0 and report["heavy"] == []
        assert str(ROOT) not in report["iga_jax"]  # the installed copy, not the source tree
        action = json.loads(out.read_text())
        assert action["mode"] == "3d" and action["refused"] is False
        assert action["action"]["primitive"] == ("push" if i == 0 else "grasp")
        assert (tmp_path / f"o{i}.png").stat().st_size > 0


def _safety(d):
    p = d / "safety.json"
    # A wide gripper: the frame's blocks are 14 cm across at its camera (tests/test_control.py `wide`).
    p.write_text(json.dumps({"workspace": {"x": [-0.5, 0.5], "y": [-0.5, 0.5], "z": [-0.05, 0.5]}, "gripper": {"stroke_m": 0.3}}))
    return p


@pytest.mark.slow
def test_base_install_adds_one_top_level_name(light_python, tmp_path):
    """One namespace: the installed distribution holds `iga_jax` and nothing else at the top level,
    so no `data`, `train`, `export`, `deploy` or `closedloop` of ours can shadow (or be shadowed by)
    another package on the robot PC; the stages are importable as iga_jax.<stage>."""
    code = (
        "import importlib.metadata as md, importlib.util as u, json\n"
        "d = md.distribution('iga-jax')\n"
        "top = sorted({f.parts[0] for f in d.files if f.parts[0] != '..' and not f.parts[0].endswith('.dist-info')})\n"
        "stages = [s for s in ('data', 'train', 'export', 'deploy', 'closedloop') if u.find_spec(s)]\n"
        "import iga_jax.deploy.controller, iga_jax.data\n"
        "print(json.dumps({'top': top, 'old_names': stages, 'schema': (d.locate_file('iga_jax/data/schema/dataset-v1.schema.json')).is_file()}))\n"
    )
    r = subprocess.run([str(light_python), "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got == {"top": ["iga_jax"], "old_names": [], "schema": True}, got


@pytest.mark.slow
def test_base_install_carries_the_page(light_python, tmp_path):
    """The wheel ships deploy/web/ (package-data): `iga serve` on the robot PC serves its page, and
    loading it imports none of the training stack."""
    code = ("import json, sys\nfrom iga_jax.deploy import serve\npage = serve.load_page()\n"
            f"heavy = sorted(m for m in sys.modules if m.split('.')[0] in {set(HEAVY)!r})\n"
            "print(json.dumps({'routes': sorted(page), 'sizes': [len(b) for b, _ in page.values()], 'heavy': heavy}))\n")
    r = subprocess.run([str(light_python), "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["routes"] == ["/", "/app.js", "/style.css"] and min(got["sizes"]) > 100 and got["heavy"] == [], got


def test_package_list_matches_the_folders():
    """pyproject.toml lists every package folder (setuptools cannot find mapped subpackages itself)."""
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = cfg["package-dir"]
    listed = set(cfg["packages"])
    found = set()
    for name, folder in dirs.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            found.add(".".join((name, *init.parent.relative_to(ROOT / folder).parts)))
    assert listed == found, (sorted(listed - found), sorted(found - listed))


def test_deploy_modules_import_no_training_stack():
    """Fast check in this venv: importing every deploy module pulls in none of the heavy packages."""
    code = (
        "import sys, pkgutil, importlib, iga_jax.deploy, iga_jax.deploy.robots, iga_jax.deploy.cameras\n"
        "for pkg in (iga_jax.deploy, iga_jax.deploy.robots, iga_jax.deploy.cameras):\n"
        "    for m in pkgutil.iter_modules(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(m.name)\n"
        "import iga_jax.cli, iga_jax.bundle\n"
        f"print(sorted(m for m in sys.modules if m.split('.')[0] in {set(HEAVY)!r}))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"

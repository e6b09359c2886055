"""Stages import one way: iga_jax (core) -> data -> train -> export -> deploy -> closedloop.

Read from the source, not by importing it (ast): a lazy import inside a function counts as much as
one at the top of a module. The stage packages `iga_jax.<stage>` are top-level folders mapped into
the namespace by pyproject.toml's `package-dir`; in a checkout, iga_jax/__init__.py also adds the
repository root to `iga_jax.__path__` (without it, a checkout on PYTHONPATH would take its stages
from whatever editable install the venv has). Static readers see neither, so this test resolves
every `iga_jax.*` import through that same mapping to a file, and fails on any it cannot.
"""

from __future__ import annotations

import ast
import functools
import tomllib
from pathlib import Path

import pytest

from tests.conftest import ROOT

# The design order; a stage may import the ones before it. A new stage has to be placed here.
ORDER = ("iga_jax", "iga_jax.data", "iga_jax.train", "iga_jax.export", "iga_jax.deploy", "iga_jax.closedloop")
# What "the training stack" means for the robot side (tests/test_light_env.py checks the same at run time).
HEAVY = {"jax", "jaxlib", "flax", "optax", "orbax", "grain", "torch", "tensorflow", "tensorflow_hub", "transformers",
         "jax2onnx", "onnx", "onnxslim", "tensorboardX", "diffusers", "pybullet"}
PACKAGE_DIR: dict[str, str] = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]


def stage_of(module: str) -> str | None:
    """The mapped package a dotted name lives in (the longest package-dir prefix), None if outside iga_jax."""
    hits = [p for p in PACKAGE_DIR if module == p or module.startswith(p + ".")]
    return max(hits, key=len) if hits else None


def resolve(module: str) -> Path | None:
    """The file a dotted `iga_jax.*` name is, through package-dir alone (no __path__, no sys.path)."""
    pkg = stage_of(module)
    if pkg is None:
        return None
    rest = module[len(pkg) + 1:].split(".") if module != pkg else []
    base = (ROOT / PACKAGE_DIR[pkg]).joinpath(*rest)
    for candidate in ((base / "__init__.py"), *((base.with_suffix(".py"),) if rest else ())):
        if candidate.is_file():
            return candidate
    return None


def module_of(path: Path) -> str:
    """The dotted name of a source file under one of the mapped folders."""
    for pkg, folder in sorted(PACKAGE_DIR.items(), key=lambda kv: -len(Path(kv[1]).parts)):
        try:
            rel = path.relative_to(ROOT / folder)
        except ValueError:
            continue
        parts = rel.with_suffix("").parts
        return ".".join((pkg, *(parts[:-1] if parts[-1] == "__init__" else parts)))
    raise ValueError(f"{path} is in no package-dir folder")


def _statements(body: list, guarded: bool = False):
    """(statement, under `except ImportError:`) for every statement at any depth. Imports are
    statements, so expressions (most of a tree's nodes) need no visit."""
    for node in body:
        yield node, guarded
        for field in ("body", "orelse", "finalbody", "handlers", "cases"):
            for child in getattr(node, field, ()):
                inner = guarded or (isinstance(child, ast.ExceptHandler) and isinstance(child.type, ast.Name)
                                    and child.type.id in ("ImportError", "ModuleNotFoundError"))
                yield from _statements(child.body if isinstance(child, ast.ExceptHandler | ast.match_case) else [child], inner)


@functools.cache  # each file is read once for all the tests
def imports(path: Path, fallbacks: bool = True) -> list[tuple[int, str]]:
    """(line, dotted name) of every import in the file, at any depth; `from m import x` gives m and m.x
    (x may be a submodule). fallbacks=False leaves out those under `except ImportError:` (the name of
    an older tree or an optional package, tried when the first one is missing). Relative imports would
    need their package: the tree uses none."""
    out = []
    for node, guarded in _statements(ast.parse(path.read_text(), str(path)).body):
        if guarded and not fallbacks:
            continue
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}:{node.lineno}: a relative import; write it absolute (iga_jax.<stage>...)"
            out += [(node.lineno, node.module)] + [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return out


def _sources(*folders: str) -> list[Path]:
    return sorted(p for f in folders for p in (ROOT / f).rglob("*.py") if "__pycache__" not in p.parts)


PACKAGE_FILES = _sources(*PACKAGE_DIR.values())


def test_order_names_every_mapped_package():
    assert set(ORDER) == set(PACKAGE_DIR), "place the new stage in ORDER (docs/ARCHITECTURE.md says where it sits)"


def test_every_iga_jax_import_resolves_through_package_dir():
    """Every `iga_jax.*` import, in the packages, tests and benchmarks alike, names a file that the
    package-dir mapping finds; none uses a stage folder's bare name (`import train`), which the
    installed wheel does not have."""
    bare = {Path(f).name for p, f in PACKAGE_DIR.items() if p != "iga_jax"}
    bad = []
    for path in PACKAGE_FILES + _sources("tests", "benchmarks"):
        for line, name in imports(path, fallbacks=False):
            top = name.split(".")[0]
            where = f"{path.relative_to(ROOT)}:{line}"
            if top in bare:
                bad.append(f"{where}: {name} (a stage is iga_jax.{top}, not {top})")
            elif top == "iga_jax" and resolve(name) is None:
                parent = name.rpartition(".")[0]  # `from iga_jax.m import attr`: m must resolve, attr is its name
                if resolve(parent) is None:
                    bad.append(f"{where}: {name} resolves to no file")
    assert not bad, "\n".join(bad)


def test_the_cli_table_names_modules_that_resolve():
    """iga_jax/cli.py, the entry point, names each command's module as a string (imported when that
    command runs): the one place the core names the stages, so these are checked by hand."""
    from iga_jax.cli import COMMANDS, SUBCOMMANDS

    for name, (module, _) in {**COMMANDS, **SUBCOMMANDS}.items():
        assert resolve(module) is not None, f"iga {name}: {module} resolves to no file"


def test_no_stage_imports_a_later_one():
    back = []
    for path in PACKAGE_FILES:
        here = stage_of(module_of(path))
        for line, name in imports(path):
            there = stage_of(name)
            if there is not None and ORDER.index(there) > ORDER.index(here):
                back.append(f"{path.relative_to(ROOT)}:{line}: {here} imports {there}")
    assert not back, "a stage imports a later one:\n" + "\n".join(dict.fromkeys(back))


def test_deploy_reaches_no_training_stack():
    """Everything deploy/ can import, followed through iga_jax (lazy imports inside functions too),
    names no training-stack package and no stage but the core: the robot PC has only the base install."""
    seen: dict[Path, list[tuple[int, str]]] = {}
    todo = [p for p in PACKAGE_FILES if stage_of(module_of(p)) == "iga_jax.deploy"]
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen[path] = imports(path)
        for _, name in seen[path]:
            parts = name.split(".")
            # a module imports its parent packages' __init__ too
            todo += [q for i in range(1, len(parts) + 1) if (q := resolve(".".join(parts[:i]))) is not None]
    bad = [f"{p.relative_to(ROOT)}:{line}: {name}" for p, names in seen.items() for line, name in names
           if name.split(".")[0] in HEAVY or stage_of(name) not in (None, "iga_jax", "iga_jax.deploy")]
    assert not bad, "deploy/ reaches the training stack:\n" + "\n".join(bad)
    assert ROOT / "iga_jax" / "bundle.py" in seen  # the walk follows iga_jax (the bundle check is core)


@pytest.mark.parametrize("source, expected", [
    ("import iga_jax.train.writers\n", []),
    ("def f():\n    from iga_jax.closedloop.report import render\n", ["closedloop"]),
    ("from iga_jax import deploy\n", ["deploy"]),
])
def test_the_checks_see_lazy_and_from_imports(tmp_path, source, expected):
    """The walk is only as good as what it reads: a lazy import in a function and `from iga_jax import
    <stage>` are both seen as naming that stage (so a backward one in train/ would fail)."""
    f = tmp_path / "m.py"
    f.write_text(source)
    later = [stage_of(n).rpartition(".")[2] for _, n in imports(f) if stage_of(n) and ORDER.index(stage_of(n)) > ORDER.index("iga_jax.train")]
    assert sorted(set(later)) == expected

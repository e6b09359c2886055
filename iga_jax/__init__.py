"""iga-jax core: configs, the IGANet decoder, loss, metrics and the feature-cache format.

Importing `iga_jax` itself stays light (no jax): `iga_jax.config`, `iga_jax.cache` and
`iga_jax.metrics` need only numpy; `iga_jax.model` and `iga_jax.loss` need jax/flax.
"""

import os as _os

__version__ = "0.1.0"

# XLA:CPU flags iga-jax turns on unless the user says otherwise. YNNPACK's dot fusion made the
# b32/b16 train step 1.6-2.3x faster on this CPU with gradients closer to float64 than the
# default (docs/BENCHMARKS.md, "XLA CPU flags"). XLA reads XLA_FLAGS once, when the first jax
# backend starts, so this runs at `import iga_jax`, before any jax computation of ours. It is
# tied to the pinned jaxlib (an unknown flag aborts the process): recheck with
# benchmarks/xla_flags.py --grad-check on every jaxlib upgrade. IGA_XLA_DEFAULTS=0 turns it off;
# a value the user already gives for the same flag in XLA_FLAGS wins.
DEFAULT_XLA_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=dot",)


def _apply_default_xla_flags() -> None:
    if _os.environ.get("IGA_XLA_DEFAULTS", "1") == "0":
        return
    current = _os.environ.get("XLA_FLAGS", "")
    add = [f for f in DEFAULT_XLA_FLAGS if f.split("=")[0] not in current]
    if add:
        _os.environ["XLA_FLAGS"] = " ".join([current, *add]).strip()


_apply_default_xla_flags()


def _stage_path() -> None:
    """One namespace: the stage folders data/, train/, export/, deploy/ and closedloop/ are the
    packages iga_jax.data, ... (pyproject.toml `package-dir`). An installed wheel has them inside
    this folder; in a checkout (`make test` from the repository root, an editable install) they
    sit beside it, so the repository root joins this package's search path (docs/ARCHITECTURE.md).

    setuptools' editable finder maps them too, but it is asked only after this `__path__`: without
    this line a checkout run from its root or PYTHONPATH takes its core from itself and its stages
    from whichever checkout the venv has installed, and one with no install has no stages at all.
    Static readers see neither mapping: tests/test_stages.py resolves every import through
    package-dir and checks the stage order."""
    here = _os.path.dirname(_os.path.abspath(__file__))
    root = _os.path.dirname(here)
    if not _os.path.isdir(_os.path.join(here, "deploy")) and _os.path.isfile(_os.path.join(root, "deploy", "__init__.py")):
        __path__.append(root)  # noqa: F821 - a package's own __path__


_stage_path()

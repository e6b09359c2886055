"""The decoder's ops on CPU as oneDNN kernels inside the jitted step: model.conv_impl "onednn" (the default).

iga_jax.ops chooses these on CPU and iga_jax/ops/reference.py elsewhere, when the step is
lowered (jax.lax.platform_dependent), so the same jitted step compiles for a GPU or TPU.

XLA:CPU in the pinned jaxlib runs convolutions in Eigen (or, without our flag, YNNPACK), and
their backward passes are where JAX lost to PyTorch on this CPU: the kernel gradient of the
narrow 96x96 layers ran at 0.25-0.45x of oneDNN's (benchmarks/conv_layers.py). No XLA flag
routes a convolution to oneDNN, so `iga_jax/ops/csrc/onednn_conv.cc` does: three XLA FFI handlers
(forward, input gradient, kernel gradient) that call oneDNN (the library PyTorch's CPU
convolutions use) on the XLA buffers in place. `conv` is the same function as
`jax.lax.conv_general_dilated` (tests/test_onednn.py checks values and gradients against it and
against float64), with a custom VJP whose two backward passes are those handlers. `conv_bias`
adds the bias and ReLU inside the forward call and the bias gradient to the kernel-gradient call,
and `interleave_phases` is the folded x2 layers' phase interleave as row copies (two more
handlers in the same library): the model's oneDNN path uses both.
`conv_relu_gate` is a Hadamard-gated layer: conv_bias's convolution, then the gate (and the
interleave, for an x2 layer) as one C++ pass forward, and the gate's gradient, the interleave's
transpose and the ReLU's mask as one pass backward. The kernel gradient of a 3x3 or
2x2 convolution is one oneDNN sgemm per kernel tap over zero-padded rows (DwTaps in the C++), not
oneDNN's backward-weights convolution, which is jit:avx2 on AVX2 CPUs, at half the forward rate:
kernel_ab.py (docs/history/). IGA_ONEDNN_DW=conv keeps the
convolution, for A/B runs.

The handler library is compiled once per environment, at install time, with the C++ compiler
(`$CXX`, else `c++`) against the headers of `onednn-devel-cpu-gomp` and the XLA FFI headers of the
installed jaxlib, and kept under `kernel_dir()` with a name that hashes all of those, so a new
jaxlib or oneDNN needs a new one (the KEEP_KERNELS newest are kept). `python -m iga_jax.ops.onednn
build` compiles it (`make venv` runs it after the install); `python -m iga_jax.ops.onednn check`
says what is missing where it cannot. Nothing at run time compiles: where the kernel is not built
(or cannot be: no compiler, no oneDNN wheel, not x86-64 Linux), `available()` says why and the ops
fall back to the reference with one warning (iga_jax.ops.resolve): the same function, slower.

Batching: every FFI call is `vmap_method="sequential"` (a loop over the vmapped axis), the one
correct choice for handlers that read fixed-rank NHWC buffers. Data parallelism: iga_jax.ops
wraps these calls in a shard_map over the batch axis of the current mesh, so each device runs
its own shard (the kernel and bias gradients are summed across devices by shard_map's transpose).

Threads: oneDNN's OpenMP team, OMP_NUM_THREADS if set, else every core.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.metadata
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from iga_jax.errors import IgaError

SOURCE = Path(__file__).with_name("csrc") / "onednn_conv.cc"
STEM = "libiga_onednn_conv"  # kernel file names: STEM-<hash of source, jaxlib, oneDNN, compiler, flags>.so
DIST, DEVEL = "onednn-cpu-gomp", "onednn-devel-cpu-gomp"  # the runtime and the headers (same version)
FLAGS = ("-O2", "-fno-trapping-math", "-std=c++17", "-shared", "-fPIC", "-fopenmp")
# OpenMP: the phase copies and gates run on oneDNN's GNU OpenMP runtime. No trapping math: without it GCC will
# not vectorise the gate's masked multiply (it may not evaluate s * g where the mask is 0), and no code here traps.
TARGETS = {"iga_conv_fwd": "IgaConvFwd", "iga_conv_dx": "IgaConvDx", "iga_conv_dw": "IgaConvDw",
           "iga_phase_interleave": "IgaPhaseInterleave", "iga_phase_deinterleave": "IgaPhaseDeinterleave",
           "iga_gate_fwd": "IgaGateFwd", "iga_gate_bwd": "IgaGateBwd"}


class OneDNNUnavailable(IgaError):
    """The oneDNN convolution kernel cannot be built or loaded here (the message says why)."""

    exit_code = 2


def kernel_dir() -> Path:
    """Where compiled kernels are kept: $IGA_KERNEL_DIR, else this environment's share/iga-jax/kernels
    (it depends on this environment's jaxlib and oneDNN), else ~/.cache/iga-jax/kernels if that is not writable."""
    if os.environ.get("IGA_KERNEL_DIR"):
        return Path(os.environ["IGA_KERNEL_DIR"])
    env = Path(sys.prefix) / "share" / "iga-jax" / "kernels"
    try:
        env.mkdir(parents=True, exist_ok=True)
        if os.access(env, os.W_OK):
            return env
    except OSError:
        pass
    return Path.home() / ".cache" / "iga-jax" / "kernels"


def _dist_file(dist: str, suffix: str) -> Path:
    try:
        files = importlib.metadata.files(dist) or []
    except importlib.metadata.PackageNotFoundError:
        raise OneDNNUnavailable(
            f"the Python package {dist!r} is not installed (pip install '.[train]' brings it on x86-64 Linux)"
        ) from None
    for f in files:
        if ("/" + str(f).replace("\\", "/")).endswith("/" + suffix):
            return Path(f.locate()).resolve()
    raise OneDNNUnavailable(f"package {dist!r} has no file ending in {suffix!r}")


def _paths() -> tuple[Path, Path, Path]:
    """(oneDNN include dir, libdnnl.so.3, XLA FFI include dir) of this environment."""
    if sys.platform != "linux" or platform.machine() not in ("x86_64", "AMD64"):
        raise OneDNNUnavailable(f"the {DIST} wheel is x86-64 Linux only, this is {sys.platform}/{platform.machine()}")
    header = _dist_file(DEVEL, "include/oneapi/dnnl/dnnl.hpp")
    lib = _dist_file(DIST, "libdnnl.so.3")
    return header.parents[2], lib, Path(jax.ffi.include_dir())


def _compiler() -> str:
    cxx = os.environ.get("CXX") or "c++"
    path = shutil.which(cxx)
    if path is None:
        raise OneDNNUnavailable(f"no C++ compiler: {cxx!r} is not on PATH (install g++, or set CXX)")
    return path


def _toolchain() -> tuple[str, Path, Path, Path]:
    """(C++ compiler, oneDNN include dir, libdnnl.so.3, XLA FFI include dir): what a build uses, and what its name hashes."""
    return (_compiler(), *_paths())


def _library_path(toolchain: tuple[str, Path, Path, Path]) -> Path:
    import jaxlib

    h = hashlib.sha256(SOURCE.read_bytes())
    for part in (jaxlib.__version__, importlib.metadata.version(DIST), *map(str, toolchain), *FLAGS):
        h.update(part.encode())
    return kernel_dir() / f"{STEM}-{h.hexdigest()[:16]}.so"


def library_path() -> Path:
    """The compiled kernel for this source, jaxlib, oneDNN and compiler (built or not)."""
    return _library_path(_toolchain())


def compile_library(source: Path, out: Path, toolchain: tuple[str, Path, Path, Path] | None = None) -> None:
    """Compiles `source` (this kernel's C++, or another revision of it: benchmarks/kernel_ab.py)
    into the shared library `out`, with FLAGS; OneDNNUnavailable with the compiler's last line."""
    cxx, include, lib, ffi_include = toolchain or _toolchain()
    cmd = [cxx, *FLAGS, f"-I{include}", f"-I{ffi_include}", str(source), str(lib), f"-Wl,-rpath,{lib.parent}", "-o", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise OneDNNUnavailable(f"compiling {source.name} failed ({cmd[0]} exit {proc.returncode}): {last}")


def build(force: bool = False) -> Path:
    """Compile the kernel if it is not there yet (atomic: a temporary file, then rename); returns its path."""
    toolchain = _toolchain()
    out = _library_path(toolchain)
    if out.is_file() and not force:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=out.parent)
    os.close(fd)
    try:
        compile_library(SOURCE, Path(tmp), toolchain)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    _prune(out)
    return out


KEEP_KERNELS = 4  # builds kept per kernel dir: this one and the three before it (another jaxlib, compiler, source)


def _prune(keep: Path) -> None:
    """Deletes all but the KEEP_KERNELS newest kernels beside `keep`: each source edit or jaxlib
    upgrade builds a new one (~0.2 MB), and nothing else ever removes the old ones. A pruned kernel
    that another environment sharing the dir still wants is rebuilt there on its next load; one
    already loaded stays mapped after its file is unlinked."""
    def mtime(p: Path) -> float:
        try:
            return p.stat().st_mtime
        except OSError:
            return 0.0

    built = sorted(keep.parent.glob(f"{STEM}-*.so"), key=mtime, reverse=True)
    for old in [p for p in built if p != keep][KEEP_KERNELS - 1:]:
        try:
            old.unlink()
        except OSError:  # read-only or raced by another build: harmless, it is only disk
            pass


@functools.cache
def _load() -> ctypes.CDLL:
    """Loads the kernel built at install time and registers its FFI targets (TARGETS) with jax (once); never compiles."""
    path = library_path()
    if not path.is_file():
        raise OneDNNUnavailable(f"the kernel is not built for this source, jaxlib and oneDNN ({path.name}): run `python -m iga_jax.ops.onednn build`")
    lib = ctypes.CDLL(str(path))
    for target, symbol in TARGETS.items():
        jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return lib


@functools.cache
def available() -> str | None:
    """None if the kernel loads here, else why not (one line)."""
    try:
        _load()
    except (IgaError, OSError, AttributeError) as e:
        return str(e)
    return None


def implementation(pass_: str, x_shape, k_shape, pad: int) -> str:
    """The oneDNN implementation chosen for one pass ("fwd", "dx", "dw") at one shape, e.g. "brg:avx512_core"."""
    lib = _load()
    n, h, w, c = x_shape
    kh, kw, _, o = k_shape
    buf = ctypes.create_string_buffer(256)
    args = [ctypes.c_int64(v) for v in (("fwd", "dx", "dw").index(pass_), n, h, w, c, o, kh, kw, pad)]
    rc = lib.iga_onednn_impl(*args, buf, ctypes.c_int64(len(buf)))
    if rc != 0:
        raise OneDNNUnavailable(f"oneDNN has no {pass_} convolution for x {tuple(x_shape)}, kernel {tuple(k_shape)}: {buf.value.decode()}")
    return buf.value.decode()


def _out_shape(x_shape, k_shape, pad: int) -> tuple[int, int, int, int]:
    n, h, w, _ = x_shape
    kh, kw, _, o = k_shape
    return (n, h + 2 * pad - kh + 1, w + 2 * pad - kw + 1, o)


def _call(target: str, shapes, *args, **attrs):
    _load()
    out = [jax.ShapeDtypeStruct(tuple(sh), jnp.float32) for sh in shapes]
    # sequential: the handlers take fixed-rank buffers, so a vmapped call is a loop of them.
    res = jax.ffi.ffi_call(target, out, vmap_method="sequential")(*args, **{k: np.int64(v) for k, v in attrs.items()})
    return res if len(shapes) > 1 else res[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _conv(x, kernel, bias, pad, relu):
    return _call("iga_conv_fwd", [_out_shape(x.shape, kernel.shape, pad)], x, kernel, bias, pad=pad, relu=int(relu))


def _conv_fwd(x, kernel, bias, pad, relu):
    y = _conv(x, kernel, bias, pad, relu)
    return y, (x, kernel, y if relu else None)


def _conv_bwd(pad, relu, res, dy):
    x, kernel, y = res
    if relu:  # the ReLU's mask; XLA fuses it into whatever computed dy
        dy = jnp.where(y > 0, dy, jnp.zeros_like(dy))
    dx = _call("iga_conv_dx", [x.shape], dy, kernel, pad=pad)
    dk, db = _call("iga_conv_dw", [kernel.shape, kernel.shape[-1:]], x, dy, pad=pad)
    return dx, dk, db


_conv.defvjp(_conv_fwd, _conv_bwd)


def _check(x, kernel, bias=None):
    if x.dtype != jnp.float32 or kernel.dtype != jnp.float32 or (bias is not None and bias.dtype != jnp.float32):
        raise ValueError(f"conv_impl onednn computes in float32, found x {x.dtype}, kernel {kernel.dtype}"
                         + (f", bias {bias.dtype}" if bias is not None else ""))


def conv(x: jax.Array, kernel: jax.Array, pad: int) -> jax.Array:
    """Stride-1 convolution of x [B,H,W,C] (float32) with kernel [kh,kw,C,O], `pad` zeros on every side, by oneDNN.

    The same function as iga_jax.ops.reference.conv2d's lax path (without its jnp.pad: oneDNN pads inside
    the primitive). Differentiable; both backward passes are oneDNN's too. CPU and float32 only.
    """
    _check(x, kernel)
    return _conv(x, kernel, jnp.zeros(kernel.shape[-1:], jnp.float32), int(pad), False)


def conv_bias(x: jax.Array, kernel: jax.Array, bias: jax.Array, pad: int, relu: bool = False) -> jax.Array:
    """conv(x, kernel, pad) + bias [O], then max(., 0) if `relu`: one oneDNN call each way.

    The bias and ReLU are applied by the convolution itself (a post-op) and the bias gradient is
    summed by the kernel-gradient pass, instead of each being an XLA pass over the activation."""
    _check(x, kernel, bias)
    return _conv(x, kernel, bias, int(pad), bool(relu))


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _interleave(y, h, w):
    b, _, _, o4 = y.shape
    return _call("iga_phase_interleave", [(b, 2 * h, 2 * w, o4 // 4)], y)


def _interleave_fwd(y, h, w):
    return _interleave(y, h, w), None


def _interleave_bwd(h, w, _, d):
    b, _, _, o = d.shape
    return (_call("iga_phase_deinterleave", [(b, h + 1, w + 1, 4 * o)], d),)


_interleave.defvjp(_interleave_fwd, _interleave_bwd)


def interleave_phases(y: jax.Array, h: int, w: int) -> jax.Array:
    """iga_jax.ops.reference.interleave_phases (the folded x2 conv's [B, h+1, w+1, 4*O] -> [B, 2h, 2w, O]) as row copies in C++.

    The same function, and its gradient the transpose (a copy back, zeros where no output reads)."""
    if y.dtype != jnp.float32:
        raise ValueError(f"the phase interleave copies float32, found {y.dtype}")
    if y.ndim != 4 or y.shape[1] != h + 1 or y.shape[2] != w + 1 or y.shape[3] % 4:
        raise ValueError(f"phase interleave: expected y [B, {h + 1}, {w + 1}, 4*O], found {tuple(y.shape)}")
    return _interleave(y, int(h), int(w))


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _conv_relu_gate(x, kernel, bias, gate, pad, phases):
    return _conv_relu_gate_fwd(x, kernel, bias, gate, pad, phases)[0]


def _gate_out_shape(z_shape, phases):
    n, h, w, o = z_shape
    return (n, 2 * (h - 1), 2 * (w - 1), o // 4) if phases == 4 else (n, h, w, o)


def _conv_relu_gate_fwd(x, kernel, bias, gate, pad, phases):
    z = _call("iga_conv_fwd", [_out_shape(x.shape, kernel.shape, pad)], x, kernel, bias, pad=pad, relu=1)
    return _call("iga_gate_fwd", [_gate_out_shape(z.shape, phases)], z, gate, phases=phases), (x, kernel, z, gate)


def _conv_relu_gate_bwd(pad, phases, res, d):
    x, kernel, z, gate = res
    dz, dgate = _call("iga_gate_bwd", [z.shape, gate.shape], d, z, gate, phases=phases)  # the ReLU's mask included
    dx = _call("iga_conv_dx", [x.shape], dz, kernel, pad=pad)
    dk, db = _call("iga_conv_dw", [kernel.shape, kernel.shape[-1:]], x, dz, pad=pad)
    return dx, dk, db, dgate


_conv_relu_gate.defvjp(_conv_relu_gate_fwd, _conv_relu_gate_bwd)


def conv_relu_gate(x: jax.Array, kernel: jax.Array, bias: jax.Array, gate: jax.Array, pad: int, interleave: bool = False) -> jax.Array:
    """A gated decoder layer: max(conv(x, kernel, pad) + bias, 0) * gate [B, O] tiled over space (the Hadamard fusion).

    With `interleave`, the convolution is the folded x2 layer's (kernel [2, 2, C, 4*O], bias [4*O])
    and its phases are interleaved (interleave_phases) before the gate: the layer's
    [B, 2h, 2w, O] output. The convolution is conv_bias's; the gate (with the interleave) is one C++
    pass forward, and its gradient, the interleave's transpose and the ReLU's mask are one pass
    backward (iga_gate_fwd / iga_gate_bwd), instead of five XLA passes over the activation."""
    _check(x, kernel, bias)
    n, o = x.shape[0], kernel.shape[-1] // (4 if interleave else 1)
    if gate.dtype != jnp.float32 or gate.shape != (n, o):
        raise ValueError(f"gated layer: expected a float32 gate [{n}, {o}], found {gate.dtype} {tuple(gate.shape)}")
    if interleave and kernel.shape[-1] % 4:
        raise ValueError(f"gated x2 layer: expected 4*O kernel outputs (the folded phases), found {kernel.shape[-1]}")
    return _conv_relu_gate(x, kernel, bias, gate, int(pad), 4 if interleave else 1)


def layer(x, kernel, bias, gate, *, pad: int, relu: bool, phases: int) -> jax.Array:
    """iga_jax.ops.reference.layer by oneDNN: bias [O] is the output's (tiled over the 4 phases here when `phases` == 4)."""
    if phases == 4:
        bias = jnp.tile(bias, 4)  # each phase's channels carry the same bias: the interleave commutes with it and the ReLU
    if gate is not None:
        if not relu:
            raise ValueError("a gate is fused into the convolution only after its ReLU")
        return conv_relu_gate(x, kernel, bias, gate, pad, interleave=phases == 4)
    y = conv_bias(x, kernel, bias, pad, relu)
    return interleave_phases(y, x.shape[1], x.shape[2]) if phases == 4 else y


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m iga_jax.ops.onednn",
        description="Build or check the oneDNN convolution kernel of model.conv_impl=onednn (iga_jax/ops/csrc/onednn_conv.cc).",
    )
    p.add_argument("action", choices=["build", "check", "path"], help="build: compile it now if needed (make venv runs this after the install; nothing else compiles it); "
                   "check: say whether it loads here and, if not, why (exit 1); path: print where it is or would be")  # fmt: skip
    p.add_argument("--force", action="store_true", help="with build: recompile even if a kernel for this source, jaxlib and oneDNN exists")
    args = p.parse_args(argv)
    try:
        if args.action == "path":
            print(library_path())
        elif args.action == "build":
            print(build(force=args.force))
        else:
            reason = available()
            if reason is not None:
                print(f"oneDNN convolutions unavailable: {reason}; model.conv_impl=onednn falls back to lax", file=sys.stderr)
                return 1
            print(f"oneDNN convolutions available: {library_path()}")
    except IgaError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The compute layer: the decoder's layers (convolution + bias, ReLU, Hadamard gate, x2 phase interleave).

    y = ops.conv(x, kernel, bias, impl, relu=True, gate=g)               # SAME, stride 1
    y = ops.upsample2_conv3x3(x, kernel, bias, impl, relu=True, gate=g)  # nearest x2, then 3x3 SAME

Each layer has a reference implementation in jax.lax/jnp (reference.py, every platform) and, on
CPU, the oneDNN kernels (onednn.py, float32). `impl` (model.conv_impl) is a runtime choice, not
part of the model: the parameters and the function are the same, so checkpoints are too.
With impl "onednn" the choice between the two is made when the step is lowered
(`jax.lax.platform_dependent`): a CPU lowering calls oneDNN, a CUDA or TPU lowering of the same
jitted function holds only the reference (tests/test_ops.py exports both). The backward pass
goes through the same switch, so it dispatches per platform as well. Under a mesh (`jax.set_mesh`,
as the trainer does), the oneDNN calls run per device in a shard_map over the batch axis.
Any other impl is a form of the reference (reference.DOT_IMPLS), on every platform.

`reference_only()` makes everything traced inside it the reference (ONNX export traces that).
"""

from __future__ import annotations

import contextlib
import functools
import threading
import warnings

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec

from iga_jax.config import CONV_IMPLS as IMPLS  # model.conv_impl: the reference's forms, or oneDNN on CPU
from iga_jax.ops import reference

_state = threading.local()
_warned: set[str] = set()


@contextlib.contextmanager
def reference_only():
    """Trace the reference, whatever impl is asked for (ONNX export: no custom calls, no platform switch).

    It applies to what is traced inside it: a jitted function already traced outside keeps its trace."""
    prev = getattr(_state, "reference_only", False)
    _state.reference_only = True
    try:
        yield
    finally:
        _state.reference_only = prev


def resolve(impl: str, dtype=jnp.float32, platform: str = "cpu") -> str:
    """The impl a layer asked for `impl` computes with on `platform`: "onednn" is "lax" off CPU, for
    a non-float32 dtype (the kernel is float32 only), or where the kernel is not built (one warning,
    once per process, says why). Loads the installed kernel; never compiles it."""
    if impl not in IMPLS:
        raise ValueError(f"conv impl: expected {'|'.join(IMPLS)}, found {impl!r}")
    if impl != "onednn":
        return impl
    if platform != "cpu" or jnp.dtype(dtype) != jnp.float32:
        return "lax"
    from iga_jax.ops import onednn

    reason = onednn.available()
    if reason is None:
        return "onednn"
    if reason not in _warned and jax.default_backend() == "cpu":  # elsewhere lax is what runs anyway
        _warned.add(reason)
        warnings.warn(f"model.conv_impl=onednn is unavailable here ({reason}); using lax, the same function, slower",
                      RuntimeWarning, stacklevel=2)
    return "lax"


def _per_device(f, n_sharded: int):
    """f over the batch shards of the current mesh's devices (a shard_map), or f itself without a mesh.

    The first `n_sharded` arguments carry the batch (x, gate); the rest (kernel, bias) are
    replicated. Without this XLA cannot partition a custom call and gathers the batch onto every
    device. check_vma=False: ffi_call does not track varying axes; shard_map's transpose then sums
    the replicated arguments' gradients over the devices, the data-parallel all-reduce."""

    def run(*args):
        mesh = jax.sharding.get_abstract_mesh()
        axes = tuple(mesh.axis_names) if not mesh.empty else ()
        if not axes or args[0].shape[0] % mesh.size:
            return f(*args)
        specs = tuple(PartitionSpec(axes) if i < n_sharded else PartitionSpec() for i in range(len(args)))
        return jax.shard_map(f, in_specs=specs, out_specs=PartitionSpec(axes), check_vma=False)(*args)

    return run


def _layer(x, kernel, bias, gate, *, pad: int, relu: bool, phases: int, impl: str, pointwise_dot: bool = False):
    kernel, bias = kernel.astype(x.dtype), bias.astype(x.dtype)
    ref_only = getattr(_state, "reference_only", False)
    ref = functools.partial(reference.layer, pad=pad, relu=relu, phases=phases, pointwise_dot=pointwise_dot)
    if ref_only or resolve(impl, x.dtype) != "onednn":
        return ref(x, kernel, bias, gate, impl="lax" if ref_only or impl == "onednn" else impl)
    from iga_jax.ops import onednn

    fast = functools.partial(onednn.layer, pad=pad, relu=relu, phases=phases)
    if gate is None:  # platform_dependent's branches take arrays only
        return jax.lax.platform_dependent(x, kernel, bias, cpu=_per_device(lambda x, k, b: fast(x, k, b, None), 1),
                                          default=lambda x, k, b: ref(x, k, b, None))
    return jax.lax.platform_dependent(x, gate, kernel, bias, cpu=_per_device(lambda x, g, k, b: fast(x, k, b, g), 2),
                                      default=lambda x, g, k, b: ref(x, k, b, g))


def conv(x: jax.Array, kernel: jax.Array, bias: jax.Array, impl: str = "lax", relu: bool = False,
         gate: jax.Array | None = None, pointwise_dot: bool = False) -> jax.Array:
    """A SAME, stride-1 convolution of x [B,H,W,C] with kernel [k,k,C,O] (odd k) + bias [O], then
    ReLU if `relu`, then times `gate` [B, O] tiled over space (the Hadamard fusion): [B,H,W,O].

    `pointwise_dot` (model.pointwise_dot): a reference 1x1 conv as a dot (reference.pointwise)."""
    return _layer(x, kernel, bias, gate, pad=kernel.shape[0] // 2, relu=relu, phases=1, impl=impl, pointwise_dot=pointwise_dot)


def upsample2_conv3x3(x: jax.Array, kernel: jax.Array, bias: jax.Array, impl: str = "lax", relu: bool = False,
                      gate: jax.Array | None = None) -> jax.Array:
    """conv3x3_SAME(upsample_nearest(x, 2)) + bias (then ReLU, then gate, as `conv`) without materialising the upsampled input.

    x [B,h,w,C], kernel [3,3,C,O] -> [B,2h,2w,O]: four folded 2x2 convs on the low-resolution grid,
    interleaved (reference.fold_upsample2_kernel); 2.25x fewer FLOPs, the same function."""
    # Fold in float32 (the params' dtype), then compute in x's dtype (bfloat16 with model.dtype).
    folded = reference.fold_upsample2_kernel(kernel.astype(jnp.float32))
    return _layer(x, folded, bias, gate, pad=1, relu=relu, phases=4, impl=impl)


tile_hw = reference.tile_hw  # the gate's spatial tiling, for the fusions the layers do not fuse (film, add)

"""Device operators on fixed-capacity sparse voxel arrays: pure functions for jit/grad/vmap.

Features are ``[N, C]`` arrays whose first rows are the valid voxels of a batch and whose
remaining rows are padding. Convolutions touch only the neighbour pairs listed in a
:class:`Rulebook`; padding rows never feed a valid row, forward or backward. Reductions
(BatchNorm statistics, per-frame pooling) take an explicit validity mask.

The core is :func:`sparse_conv`, one gather -> matmul -> scatter per rulebook tile, in one of
four lowerings, a module each under :mod:`sfpnet_jax.sparse.lowering`:

* ``"scan"`` (default on CPU, :mod:`~sfpnet_jax.sparse.lowering.scan`): a loop over tiles with
  the output accumulated in the carry (no ``[pairs, C]`` intermediate) and a hand-written
  backward that computes the input and weight gradients in one sweep over the tiles.
* ``"flat"`` (:mod:`~sfpnet_jax.sparse.lowering.flat`): all tiles at once under plain autodiff,
  which saves every gathered ``[pairs, C]`` block and per-tile weight copy for the backward pass
  (kept for comparison and for export).
* ``"chunked"`` (default on GPU/TPU, alias ``"accelerator"``,
  :mod:`~sfpnet_jax.sparse.lowering.chunked`): a custom VJP whose residuals are only the conv's
  inputs; forward and backward run over chunks of tiles whose temporaries are bounded by
  ``chunk_bytes`` (default: from the device, :mod:`sfpnet_jax.sparse.devices`).
* ``"grouped"`` (:mod:`~sfpnet_jax.sparse.lowering.grouped`): ``"chunked"`` with the per-tile
  weight copies replaced by ``jax.lax.ragged_dot`` over the chunk's tiles sorted by kernel
  offset. Opt-in only: XLA:CPU and (by default) XLA:GPU expand ``ragged_dot`` into a dense
  zero-padded product over all K offsets (K times the FLOPs; see docs/memory.md).

Selection (here): the ``impl`` argument; ``"auto"`` reads the environment variable
``SFPNET_CONV_IMPL`` when set, else picks ``"scan"`` on CPU and ``"accelerator"`` elsewhere.
The names are :data:`IMPLS` (:mod:`sfpnet_jax.sparse.lowering`'s one list).
"""

from __future__ import annotations

import os
from typing import Literal

import chex
import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.sparse.lowering import IMPLS, LOWERINGS, chunked, flat, grouped, scan
# Re-exported: the shared helpers (lean_grad, nn, the train step and evaluator use them) and the
# lowerings' constants (the jit cache keys on them; tests read them).
from sfpnet_jax.sparse.lowering.chunked import DEFAULT_CHUNK_BYTES, chunk_tiles  # noqa: F401
from sfpnet_jax.sparse.lowering.common import acc_dtype, vary_like, zero_after  # noqa: F401
from sfpnet_jax.sparse.lowering.scan import (_CHUNK_MIN_MACS, _PER_OFFSET_MIN_WEIGHT,  # noqa: F401
                                             _chunk_rows, _sub_tile)
from sfpnet_jax.sparse.tables import KernelSpec

Impl = Literal["scan", "flat", "chunked", "grouped", "accelerator", "auto"]
ENV_IMPL = "SFPNET_CONV_IMPL"
# What "accelerator" (and "auto" off CPU) means: the chunked custom-VJP lowering.
ACCELERATOR_IMPL = "chunked"
assert set(Impl.__args__) == set(IMPLS) and ACCELERATOR_IMPL in LOWERINGS


class ConvImplError(UserInputError):
    """A bad sparse-convolution lowering name or chunk size (argument, config or environment)."""


@struct.dataclass
class Rulebook:
    """Tiled pairs of a sparse convolution (see ``tables.HostRulebook``).

    in_rows, out_rows: [num_tiles, tile] int32; kernel: [num_tiles] int32.
    Padding pairs at tile position p point at rows ``num_in + p`` / ``num_out + p``.
    """

    in_rows: jax.Array
    out_rows: jax.Array
    kernel: jax.Array

    @property
    def tile(self) -> int:
        return self.in_rows.shape[-1]

    def transpose(self) -> "Rulebook":
        """The same pairs with input and output swapped (the transposed/inverse convolution)."""
        return Rulebook(in_rows=self.out_rows, out_rows=self.in_rows, kernel=self.kernel)


def resolve_impl(impl: Impl = "auto") -> str:
    """The concrete lowering (``scan``, ``flat``, ``chunked`` or ``grouped``) that ``impl``
    selects: ``auto`` defers to ``$SFPNET_CONV_IMPL`` when set, then to the backend (CPU ->
    ``scan``, GPU/TPU -> ``accelerator``); ``accelerator`` is :data:`ACCELERATOR_IMPL`."""
    source = "impl"
    if impl == "auto":
        env = os.environ.get(ENV_IMPL, "").strip()
        if env:
            impl, source = env, f"environment variable {ENV_IMPL}"
    if impl not in IMPLS:
        raise ConvImplError(f"{source} must be one of {', '.join(IMPLS)}; got {impl!r}")
    if impl == "auto":
        impl = "scan" if jax.default_backend() == "cpu" else "accelerator"
    return ACCELERATOR_IMPL if impl == "accelerator" else impl


def _check_chunk_bytes(chunk_bytes: int | None) -> int:
    """``chunk_bytes`` checked; None or 0 (auto): chosen from the default backend's first device
    (:func:`sfpnet_jax.sparse.devices.chunk_bytes_for`)."""
    if chunk_bytes is None or (chunk_bytes == 0 and not isinstance(chunk_bytes, bool)):
        from sfpnet_jax.sparse.devices import chunk_bytes_for

        return chunk_bytes_for(jax.devices()[:1])
    if isinstance(chunk_bytes, bool) or not isinstance(chunk_bytes, int) or chunk_bytes < 0:
        raise ConvImplError(f"chunk_bytes must be a positive number of bytes (0: auto), got {chunk_bytes!r}")
    return chunk_bytes


# The two lowerings that share the chunked custom VJP (both take a centre tap and chunk_bytes).
_CHUNKED = {"chunked": chunked.conv, "grouped": grouped.conv}


def _check_rulebook(rulebook: Rulebook) -> None:
    """The rulebook's layout (``in_rows``, ``out_rows`` ``[T, tile]``, ``kernel`` ``[T]``, all
    integers), checked with chex while tracing (Python only: nothing is added to the program)."""
    chex.assert_rank(rulebook.in_rows, 2)
    chex.assert_equal_shape([rulebook.in_rows, rulebook.out_rows])
    chex.assert_shape(rulebook.kernel, rulebook.in_rows.shape[:1])
    chex.assert_type([rulebook.in_rows, rulebook.out_rows, rulebook.kernel], int)


def sparse_conv(x: jax.Array, weight: jax.Array, rulebook: Rulebook, num_out: int,
                *, impl: Impl = "auto", chunk_bytes: int | None = None) -> jax.Array:
    """``out[o] = sum over pairs (i, o, k) of x[i] @ weight[k]``.

    x: [N_in, C]; weight: [K, C, D]; returns [num_out, D]. ``impl`` picks the lowering (see the
    module docstring); ``chunk_bytes`` bounds one chunk's temporaries in the chunked/grouped
    lowerings (None or 0: chosen from the default backend's device, :mod:`sfpnet_jax.sparse.devices`).
    """
    if x.ndim != 2 or weight.ndim != 3 or weight.shape[1] != x.shape[1]:
        raise ValueError(f"sparse_conv: x {x.shape} and weight {weight.shape} do not agree "
                         "(expected x [N, C], weight [K, C, D])")
    _check_rulebook(rulebook)
    kind = resolve_impl(impl)
    chunk_bytes = _check_chunk_bytes(chunk_bytes)
    if rulebook.in_rows.shape[0] == 0:
        return jnp.zeros((num_out, weight.shape[-1]), x.dtype)
    if kind != "flat":      # custom VJPs: dx and dW must come back typed as x and weight
        x, weight = vary_like((x, weight), x, weight, rulebook)
    args = (x, weight, rulebook.in_rows, rulebook.out_rows, rulebook.kernel, num_out)
    if kind == "scan":
        return scan.conv(*args)
    if kind == "flat":
        return flat.conv(*args)
    return _CHUNKED[kind](*args, -1, chunk_bytes)


def subm_conv(x: jax.Array, weight: jax.Array, rulebook: Rulebook, spec: KernelSpec,
              bias: jax.Array | None = None, *, impl: Impl = "auto",
              chunk_bytes: int | None = None) -> jax.Array:
    """Submanifold convolution of kernel ``spec``: output rows = input rows.

    weight: [K, C, D] (K = ``spec.volume``, C-order kernel index); the zero offset
    (``spec.center``) is applied as one dense matmul (the rulebook excludes it).
    """
    if not isinstance(spec, KernelSpec):
        raise TypeError(f"subm_conv: spec must be a KernelSpec, got {spec!r}")
    if weight.shape[0] != spec.volume:
        raise ValueError(f"subm_conv: weight {weight.shape} has {weight.shape[0]} taps, kernel "
                         f"{spec.name} has {spec.volume}")
    _check_rulebook(rulebook)
    center = spec.center
    kind = resolve_impl(impl)
    chunk_bytes = _check_chunk_bytes(chunk_bytes)
    fused = (weight.shape[0] > 1 and rulebook.in_rows.shape[0] > 0 and x.ndim == 2
             and weight.ndim == 3 and weight.shape[1] == x.shape[1])
    if fused and kind != "flat":   # custom VJPs: dx and dW must come back typed as x and weight
        x, weight = vary_like((x, weight), x, weight, rulebook)
    if fused and kind == "scan":
        out = scan.subm(x, weight, rulebook.in_rows, rulebook.out_rows, rulebook.kernel,
                         int(center))
    elif fused and kind in ("chunked", "grouped"):
        out = _CHUNKED[kind](x, weight, rulebook.in_rows, rulebook.out_rows, rulebook.kernel,
                             x.shape[0], int(center), chunk_bytes)
    else:      # centre tap and the rest summed in the accumulation dtype, rounded once
        dt = acc_dtype(x)
        out = jnp.dot(x, weight[center].astype(x.dtype), preferred_element_type=dt)
        if weight.shape[0] > 1 and kind == "flat" and fused:
            out = out + flat.conv(x, weight, rulebook.in_rows, rulebook.out_rows, rulebook.kernel,
                                  x.shape[0], rounded=False)
        elif weight.shape[0] > 1:
            out = out + sparse_conv(x, weight, rulebook, x.shape[0], impl=kind,
                                    chunk_bytes=chunk_bytes).astype(dt)
        out = out.astype(x.dtype)
    if bias is not None:
        out = out + bias
    return out


def dense_matmul(x: jax.Array, weight: jax.Array) -> jax.Array:
    """``x @ weight`` in ``x``'s dtype: the weight cast to it, products summed in
    :func:`acc_dtype` (float32 for bfloat16 inputs), the result rounded once."""
    return jnp.dot(x, weight.astype(x.dtype), preferred_element_type=acc_dtype(x)).astype(x.dtype)


def pointwise_conv(x: jax.Array, weight: jax.Array, bias: jax.Array | None = None) -> jax.Array:
    """1x1x1 submanifold convolution: ``x @ weight`` (weight [C, D]) plus bias, in ``x``'s
    dtype (:func:`dense_matmul`)."""
    out = dense_matmul(x, weight)
    return out if bias is None else out + bias.astype(out.dtype)


def down_conv(x: jax.Array, weight: jax.Array, rulebook: Rulebook, num_coarse: int,
              *, impl: Impl = "auto", chunk_bytes: int | None = None) -> jax.Array:
    """Stride-2 kernel-2 convolution fine -> coarse. weight: [8, C, D]."""
    return sparse_conv(x, weight, rulebook, num_coarse, impl=impl, chunk_bytes=chunk_bytes)


def up_conv(x: jax.Array, weight: jax.Array, rulebook: Rulebook, num_fine: int,
            *, impl: Impl = "auto", chunk_bytes: int | None = None) -> jax.Array:
    """Inverse of :func:`down_conv` (its transpose pattern) coarse -> fine. ``rulebook`` is the
    down rulebook; weight: [8, C_coarse, D_fine]."""
    return sparse_conv(x, weight, rulebook.transpose(), num_fine, impl=impl,
                       chunk_bytes=chunk_bytes)


# --------------------------------------------------------------------------------------------
# Normalisation and pooling


def batch_norm(x: jax.Array, mean: jax.Array, var: jax.Array, scale: jax.Array | None,
               bias: jax.Array | None, eps: float) -> jax.Array:
    y = (x - mean) * lax.rsqrt(var + eps)
    if scale is not None:
        y = y * scale
    if bias is not None:
        y = y + bias
    return y


def layer_norm(x: jax.Array, scale: jax.Array | None, bias: jax.Array | None,
               eps: float = 1e-5) -> jax.Array:
    """LayerNorm over the channel axis (rows are independent, padding is harmless)."""
    mean = x.mean(axis=-1, keepdims=True)
    var = jnp.square(x - mean).mean(axis=-1, keepdims=True)
    y = (x - mean) * lax.rsqrt(var + eps)
    if scale is not None:
        y = y * scale
    if bias is not None:
        y = y + bias
    return y


def segment_mean(x: jax.Array, segment_ids: jax.Array, num_segments: int) -> jax.Array:
    """Per-frame mean of rows: [N, C] -> [num_segments, C]. Rows whose id is outside
    ``[0, num_segments)`` (padding) are ignored; empty segments give 0."""
    sums = jax.ops.segment_sum(x, segment_ids, num_segments)
    counts = jax.ops.segment_sum(jnp.ones(x.shape[:1], x.dtype), segment_ids, num_segments)
    return sums / jnp.maximum(counts, 1.0)[:, None]


def broadcast_segments(values: jax.Array, segment_ids: jax.Array) -> jax.Array:
    """Row-wise lookup of a per-frame value: [S, C] -> [N, C] (padding rows get zeros)."""
    return jnp.take(values, segment_ids, axis=0, mode="fill", fill_value=0)

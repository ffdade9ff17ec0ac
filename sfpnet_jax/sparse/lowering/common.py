"""What the sparse-convolution lowerings share: the accumulation dtype, scheduling anchors
(:func:`zero_after`), ``shard_map`` varying-axis casts (:func:`vary_like`) and the row gathers
and scatter-adds of a rulebook's pairs."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax


def acc_dtype(*xs) -> jnp.dtype:
    """The accumulation dtype of products of ``xs``: float32 for 16-bit floats (bfloat16
    inputs, float32 sums, as mixed precision is done), else their result type."""
    dt = jnp.result_type(*xs)
    return jnp.dtype(jnp.float32) if jnp.issubdtype(dt, jnp.floating) and jnp.dtype(dt).itemsize < 4 else dt


def zero_after(after: jax.Array, dtype) -> jax.Array:
    """A scalar +0 of ``dtype`` that XLA cannot compute before ``after`` exists.

    XLA:CPU's scheduler computes whatever depends on nothing (a ``jnp.zeros``), or only on
    values of the forward pass (a backward pass's recomputation), as early as it can, and the
    buffer is then held through the forward pass: every conv's ``dW`` accumulator and its loop
    copy (paper step at 32.5k voxels: 0.7 GB at the peak), and the normalisations'
    recomputed ``x_hat``. Made from one element of ``after`` (a layer's incoming gradient, or
    its input), a buffer is made when the layer runs. (An optimisation barrier does not do it:
    XLA:CPU expands barriers to control dependencies, which fusion drops.) The value is +0
    whatever that element is (``inf``/NaN included); XLA cannot fold ``|a| * 0`` for floats,
    so the dependence survives."""
    if math.prod(after.shape) == 0:
        return jnp.zeros((), dtype)
    a = after.reshape(-1)[0].astype(jnp.float32)
    return jnp.where(jnp.isfinite(a), jnp.abs(a) * 0.0, 0.0).astype(dtype)


def zeros_after(shape, dtype, after) -> jax.Array:
    """Zeros of ``shape`` made when ``after`` exists (:func:`zero_after`)."""
    return jnp.broadcast_to(zero_after(after, dtype), shape)


def varying_axes(x) -> frozenset:
    """The manual mesh axes ``x`` varies over inside ``shard_map(check_vma=True)`` (empty
    elsewhere): the abstract value's ``mat.varying`` (JAX 0.10), ``vma`` in older releases."""
    aval = jax.typeof(x)
    mat = getattr(aval, "mat", None)
    return frozenset(mat.varying if mat is not None else getattr(aval, "vma", ()))


def vary_like(tree, *refs):
    """``tree`` typed as varying over every mesh axis that any leaf of ``refs`` varies over.

    A loop carry that starts as constants (``zeros``) but accumulates values computed from
    device-local inputs must enter the loop with the type the body gives it, or
    ``shard_map(check_vma=True)`` refuses the loop ("carry input and carry output must have
    equal types"). The cast only changes the type: no data moves, the values are unchanged.
    Outside ``shard_map`` nothing varies and ``tree`` is returned as it is."""
    axes = frozenset().union(*(varying_axes(r) for r in jax.tree_util.tree_leaves(refs)))
    if not axes:
        return tree

    def cast(a):
        missing = tuple(sorted(axes - varying_axes(a), key=str))
        if not missing:
            return a
        if hasattr(lax, "pcast"):
            return lax.pcast(a, missing, to="varying")
        return lax.pvary(a, missing)               # JAX < 0.8: pcast's predecessor

    return jax.tree_util.tree_map(cast, tree)


# Row gather / scatter-add with 1-D row indices (unique rows: the scan lowering's tiles; any
# rows, repeated ones summed: the chunked lowering's chunks). Out-of-range rows (the padding sentinels
# ``num_in + p`` / ``num_out + p``) read as zero and their updates are dropped, so neither the
# input nor the accumulator needs padding rows (no pad copy, no final slice copy).
ROW_GATHER = lax.GatherDimensionNumbers(offset_dims=(1,), collapsed_slice_dims=(0,),
                                         start_index_map=(0,))
ROW_SCATTER = lax.ScatterDimensionNumbers(update_window_dims=(1,), inserted_window_dims=(0,),
                                           scatter_dims_to_operand_dims=(0,))
FILL = lax.GatherScatterMode.FILL_OR_DROP


def gather_rows(src, rows):
    return lax.gather(src, rows[:, None], ROW_GATHER, (1, src.shape[1]), mode=FILL,
                      fill_value=0, unique_indices=True, indices_are_sorted=False)


def scatter_add_rows(dst, rows, upd, sorted_rows=False):
    return lax.scatter_add(dst, rows[:, None], upd, ROW_SCATTER, mode=FILL,
                           unique_indices=True, indices_are_sorted=sorted_rows)


ROW_GATHER_ANY = dict(mode=FILL, fill_value=0, unique_indices=False, indices_are_sorted=False)


def gather_any(src, rows):
    """Rows ``src[rows]`` (rows may repeat; out-of-range rows read as zero)."""
    return lax.gather(src, rows[:, None], ROW_GATHER, (1, src.shape[1]), **ROW_GATHER_ANY)


def scatter_add_any(dst, rows, upd):
    """``dst[rows] += upd`` with repeated rows summed and out-of-range rows dropped."""
    return lax.scatter_add(dst, rows[:, None], upd, ROW_SCATTER, mode=FILL,
                           unique_indices=False, indices_are_sorted=False)

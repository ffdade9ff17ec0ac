"""The ``"flat"`` lowering: all tiles at once (gather, batched matmul with per-tile weights,
scatter-add) under plain autodiff, which saves every gathered ``[pairs, C]`` block and per-tile
weight copy for the backward pass (kept for comparison and for export).

Entry (selected by :func:`sfpnet_jax.sparse.ops.sparse_conv` / ``subm_conv``): :func:`conv`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sfpnet_jax.sparse.lowering.common import acc_dtype


def _pad_rows(x: jax.Array, n: int) -> jax.Array:
    return jnp.concatenate([x, jnp.zeros((n,) + x.shape[1:], x.dtype)], axis=0)


def conv(x, w, in_rows, out_rows, kernel, num_out, rounded: bool = True):
    """All tiles at once under plain autodiff; ``rounded=False`` returns the accumulator."""
    tile = in_rows.shape[1]
    # bf16 inputs: the rounded values multiplied in float32 (exact products, float32 sums), so
    # that autodiff's transposed products (dx, dW) sum in float32 too; a preferred float32
    # result alone would leave them bfloat16 (dW error 3.5x one rounding, measured).
    dt = acc_dtype(x)
    xp = _pad_rows(x, tile).astype(dt)
    xg = xp[in_rows]                                        # [T, tile, C]
    y = jnp.einsum("tnc,tcd->tnd", xg, w.astype(x.dtype).astype(dt)[kernel])
    acc = jnp.zeros((num_out + tile, w.shape[-1]), dt)     # [T, tile, D] summed in dt
    acc = acc.at[out_rows.reshape(-1)].add(y.reshape(-1, y.shape[-1]))
    return acc[:num_out].astype(x.dtype) if rounded else acc[:num_out]

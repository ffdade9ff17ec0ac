"""The ``"grouped"`` lowering: :mod:`~sfpnet_jax.sparse.lowering.chunked` with the per-tile
weight copies replaced by ``jax.lax.ragged_dot`` over the chunk's tiles sorted by kernel offset
(each offset's weight read once). Opt-in only: XLA:CPU and (by default) XLA:GPU expand
``ragged_dot`` into a dense zero-padded product over all K offsets (K times the FLOPs; see
docs/memory.md).

Entry (selected by :func:`sfpnet_jax.sparse.ops.sparse_conv` / ``subm_conv``): :func:`conv`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from sfpnet_jax.sparse.lowering.chunked import chunked_conv


def _group_sizes(k, tile: int, num_kernels: int):
    """Rows per kernel offset of one chunk (its tiles are sorted by offset)."""
    return jax.ops.segment_sum(jnp.full(k.shape, tile, jnp.int32), k, num_kernels)


class RaggedProducts:
    """A chunk's products as one ``lax.ragged_dot`` over its tiles grouped by kernel offset
    (the interface of :class:`sfpnet_jax.sparse.lowering.chunked.TileProducts`)."""

    @staticmethod
    def visit(kernel, in_rows, num_in: int, num_kernels: int):
        """Tiles in kernel-offset order (a stable sort of the ``[T]`` kernel ids, padding tiles
        counted under the last offset), so every chunk is grouped for ragged_dot."""
        kernel = jnp.where(in_rows[:, 0] < num_in, kernel.astype(jnp.int32), num_kernels - 1)
        return kernel, jnp.argsort(kernel, stable=True).astype(jnp.int32)

    @staticmethod
    def forward(xg, w, k, m: int, tile: int, dt):
        return lax.ragged_dot(xg, w, _group_sizes(k, tile, w.shape[0]), preferred_element_type=dt)

    @staticmethod
    def backward(xg, gg, w, k, m: int, tile: int, dt, dw):
        gs = _group_sizes(k, tile, w.shape[0])
        _, vjp = jax.vjp(lambda xg, w: lax.ragged_dot(xg, w, gs, preferred_element_type=dt), xg, w)
        dxg, dwc = vjp(gg.astype(dt))
        return dxg, dw + dwc.astype(dw.dtype)


def conv(x, w, in_rows, out_rows, kernel, num_out, center, chunk_bytes):
    """The grouped sparse conv (:func:`~sfpnet_jax.sparse.lowering.chunked.chunked_conv` with
    ragged_dot products)."""
    return chunked_conv(x, w, in_rows, out_rows, kernel, num_out, center, chunk_bytes, RaggedProducts)

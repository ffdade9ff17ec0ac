"""The ``"chunked"`` lowering (default on GPU/TPU, alias ``"accelerator"``): a custom VJP whose
residuals are only the conv's inputs; forward and backward run a ``lax.scan`` over chunks of
tiles, each a flat gather -> batched matmul (per-tile weights ``w[kernel]`` of the chunk only)
-> scatter-add, with a chunk's temporaries bounded by ``chunk_bytes`` (default: from the device,
:mod:`sfpnet_jax.sparse.devices`; a conv that fits one chunk runs without a loop); the backward
recomputes each chunk's gathers and produces dx and dW.

Entry (selected by :func:`sfpnet_jax.sparse.ops.sparse_conv` / ``subm_conv``): :func:`conv`;
:func:`chunked_conv` is the same with the chunk's products as an argument (the ``"grouped"``
lowering passes ``lax.ragged_dot`` ones, :mod:`sfpnet_jax.sparse.lowering.grouped`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from sfpnet_jax.sparse.lowering.common import (acc_dtype, gather_any, scatter_add_any, vary_like,
                                               zero_after, zeros_after)

# Bound on one chunk's working set in the chunked / grouped lowerings (measured, paper step at 32.5k
# voxels: 256 MiB chunks cost 1.1 GB more temporaries than 64 MiB ones; see docs/memory.md).
DEFAULT_CHUNK_BYTES = 64 << 20

# The accelerator lowering ("chunked" / "grouped"): a custom VJP over chunks of tiles.
#
# ``flat`` under autodiff keeps, for the backward pass, the gathered ``[T, tile, C]`` inputs and
# the per-tile weight copies ``w[kernel]`` ``[T, C, D]`` of every conv of the network at once
# (16.9 GB of temporaries for the paper step at 114k voxels on one frame). Here the residuals are
# the conv's inputs only (x, w, the rulebook, all alive anyway), and forward and backward visit
# the tiles in chunks of ``m`` tiles whose temporaries (gathered rows, products, the chunk's
# weight copies, its dW terms) fit ``chunk_bytes``: a conv's working set is one chunk, and the
# scan's body buffers are reused from chunk to chunk. Output rows repeat across the tiles of a
# chunk (a voxel receives pairs of several offsets), so the scatter-adds are not unique.


def chunk_tiles(num_tiles: int, tile: int, c: int, d: int, itemsize: int,
                chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> int:
    """Tiles per chunk: as many as keep one chunk's temporaries within ``chunk_bytes`` (at
    least 1, at most ``num_tiles``). Per tile the backward, the larger of the two passes, holds
    the gathered inputs ``[tile, C]``, gathered output gradients ``[tile, D]``, the input
    gradient terms ``[tile, C]``, the weight copy and the dW term (``[C, D]`` each)."""
    per_tile = itemsize * (tile * (2 * c + d) + 2 * c * d)
    return int(max(1, min(num_tiles, chunk_bytes // per_tile)))


class TileProducts:
    """A chunk's products with per-tile weight copies ``w[kernel]`` (the ``"chunked"``
    lowering; :class:`sfpnet_jax.sparse.lowering.grouped.RaggedProducts` is the other kind).
    Tiles are visited in rulebook order."""

    @staticmethod
    def visit(kernel, in_rows, num_in: int, num_kernels: int):
        """The tiles' kernel ids as the chunks read them and the order the tiles are visited
        in (None: rulebook order)."""
        return kernel.astype(jnp.int32), None

    @staticmethod
    def forward(xg, w, k, m: int, tile: int, dt):
        """``xg [m * tile, C]`` (chunk ``k``'s gathered rows) times each tile's ``w[k]``:
        ``[m * tile, D]`` in ``dt``."""
        return jnp.einsum("tnc,tcd->tnd", xg.reshape(m, tile, -1), w[k],
                          preferred_element_type=dt).reshape(m * tile, -1)

    @staticmethod
    def backward(xg, gg, w, k, m: int, tile: int, dt, dw):
        """The chunk's input-gradient rows ``[m * tile, C]`` (in ``dt``) and ``dw`` plus its
        weight gradient terms."""
        dxg = jnp.einsum("tnd,tcd->tnc", gg.reshape(m, tile, -1), w[k],
                         preferred_element_type=dt).reshape(m * tile, -1)
        dwk = jnp.einsum("tnc,tnd->tcd", xg.reshape(m, tile, -1), gg.reshape(m, tile, -1),
                         preferred_element_type=dt)
        return dxg, dw.at[k].add(dwk.astype(dw.dtype))


class _Chunks:
    """The rulebook read chunk by chunk, without copying it: chunk ``i`` is tiles
    ``[start, start + m)`` with ``start = min(i m, T - m)`` (the last chunk overlaps the one
    before; its tiles already done there get sentinel rows: zero inputs, dropped outputs).
    The tiles are visited in the order ``products.visit`` gives (rulebook order, or for
    ragged_dot kernel-offset order)."""

    def __init__(self, in_rows, out_rows, kernel, num_in: int, num_out: int, m: int,
                 num_kernels: int, products):
        t, tile = in_rows.shape
        self.in_rows, self.out_rows, self.m, self.t = in_rows, out_rows, m, t
        self.num_in, self.num_out, self.num_chunks = num_in, num_out, -(-t // m)
        self.pad = jnp.arange(tile, dtype=in_rows.dtype)
        self.kernel, self.order = products.visit(kernel, in_rows, num_in, num_kernels)

    def __call__(self, i):
        """Chunk ``i``: in rows, out rows ``[m, tile]``, kernel ids ``[m]``."""
        m = self.m
        start = jnp.minimum(i * m, self.t - m)
        if self.order is None:
            ir = lax.dynamic_slice_in_dim(self.in_rows, start, m)
            orr = lax.dynamic_slice_in_dim(self.out_rows, start, m)
            k = lax.dynamic_slice_in_dim(self.kernel, start, m)
        else:
            idx = lax.dynamic_slice_in_dim(self.order, start, m)
            ir, orr, k = self.in_rows[idx], self.out_rows[idx], self.kernel[idx]
        if self.t % m:
            fresh = (start + jnp.arange(m)) >= i * m
            ir = jnp.where(fresh[:, None], ir, self.num_in + self.pad)
            orr = jnp.where(fresh[:, None], orr, self.num_out + self.pad)
        return ir, orr, k


def _chunked_setup(x, w, in_rows, out_rows, kernel, num_out, chunk_bytes, products) -> _Chunks:
    t, tile = in_rows.shape
    m = chunk_tiles(t, tile, w.shape[1], w.shape[2], jnp.dtype(x.dtype).itemsize, chunk_bytes)
    return _Chunks(in_rows, out_rows, kernel, x.shape[0], num_out, m, w.shape[0], products)


def _chunked_forward(x, w, in_rows, out_rows, kernel, acc0, chunk_bytes, products):
    """acc0 + sum over chunks of scatter(gather(x, in) @ w[k], out)."""
    dt = acc0.dtype
    x = jnp.asarray(x)
    w = jnp.asarray(w).astype(x.dtype)          # products in the compute dtype, sums in dt
    tile = in_rows.shape[1]
    chunks = _chunked_setup(x, w, in_rows, out_rows, kernel, acc0.shape[0], chunk_bytes, products)
    m = chunks.m

    def body(acc, i):
        ir, orr, k = chunks(i)
        xg = gather_any(x, ir.reshape(-1))                                      # [m * tile, C]
        y = products.forward(xg, w, k, m, tile, dt)
        return scatter_add_any(acc, orr.reshape(-1), y), None

    acc0 = vary_like(acc0, x, w, in_rows, out_rows, kernel)
    return _over_chunks(body, acc0, chunks.num_chunks)


def _over_chunks(body, carry, num_chunks: int):
    """``carry = body(carry, i)`` for every chunk ``i``; one chunk runs without a loop (no
    while loop, no per-iteration predicate copy on accelerators)."""
    if num_chunks == 1:
        return body(carry, jnp.zeros((), jnp.int32))[0]
    carry, _ = lax.scan(body, carry, jnp.arange(num_chunks, dtype=jnp.int32))
    return carry


def _chunked_backward(x, w, in_rows, out_rows, kernel, g, dx0, dw0, chunk_bytes, products):
    """(dx0, dw0) + the input and weight gradients of :func:`_chunked_forward`, recomputing
    each chunk's gathers."""
    tile = in_rows.shape[1]
    x = jnp.asarray(x)
    w = jnp.asarray(w).astype(x.dtype)
    g = g.astype(x.dtype)
    dt = dx0.dtype                               # the accumulation dtype (float32 for bf16)
    chunks = _chunked_setup(x, w, in_rows, out_rows, kernel, g.shape[0], chunk_bytes, products)
    m = chunks.m
    # The gathers of x depend only on the forward pass; made from rows that depend on g, they
    # cannot be scheduled (and held) before this layer's gradient exists (zero_after).
    anchor = zero_after(g, in_rows.dtype)

    def body(carry, i):
        dx, dw = carry
        ir, orr, k = chunks(i)
        rows_in = ir.reshape(-1) + anchor
        xg = gather_any(x, rows_in)                                             # [m * tile, C]
        gg = gather_any(g, orr.reshape(-1))                                     # [m * tile, D]
        dxg, dw = products.backward(xg, gg, w, k, m, tile, dt, dw)
        # dx (what the layers below wait for) made after this chunk's dW: the scheduler cannot
        # put a layer's dW off, holding its gathered rows while the layers below run.
        dxg = dxg + zero_after(dw, dxg.dtype)
        dx = scatter_add_any(dx, rows_in, dxg.astype(dx.dtype))
        return (dx, dw), None

    carry = vary_like((dx0, dw0), x, w, in_rows, out_rows, kernel, g)
    return _over_chunks(body, carry, chunks.num_chunks)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7, 8))
def chunked_conv(x, w, in_rows, out_rows, kernel, num_out, center, chunk_bytes, products):
    """Sparse conv of the chunked lowering; ``center >= 0``: submanifold (output rows = input
    rows), the centre tap applied densely first (the rulebook excludes it)."""
    dt = acc_dtype(x)
    if center >= 0:
        acc0 = jnp.dot(x, w[center].astype(x.dtype), preferred_element_type=dt)
    else:
        acc0 = zeros_after((num_out, w.shape[-1]), dt, x)
    return _chunked_forward(x, w, in_rows, out_rows, kernel, acc0, chunk_bytes, products).astype(x.dtype)


def _chunked_conv_fwd(x, w, in_rows, out_rows, kernel, num_out, center, chunk_bytes, products):
    y = chunked_conv(x, w, in_rows, out_rows, kernel, num_out, center, chunk_bytes, products)
    return y, (x, w, in_rows, out_rows, kernel)


def _chunked_conv_bwd(num_out, center, chunk_bytes, products, res, g):
    x, w, in_rows, out_rows, kernel = res
    gx = g.astype(x.dtype)
    dt = acc_dtype(x)                            # dx and dW accumulate in this dtype
    dw0 = zeros_after(w.shape, jnp.promote_types(w.dtype, dt), gx)
    if center >= 0:
        dx0 = lax.dot_general(gx, w[center].astype(x.dtype), (((1,), (1,)), ((), ())),
                              preferred_element_type=dt)
        dwc = lax.dot_general(x, gx, (((0,), (0,)), ((), ())), preferred_element_type=dt)
        dw0 = dw0.at[center].set(dwc.astype(dw0.dtype))
    else:
        dx0 = zeros_after(x.shape, dt, gx)
    dx, dw = _chunked_backward(x, w, in_rows, out_rows, kernel, gx, dx0, dw0, chunk_bytes, products)
    return dx.astype(x.dtype), dw.astype(w.dtype), None, None, None


chunked_conv.defvjp(_chunked_conv_fwd, _chunked_conv_bwd)


def conv(x, w, in_rows, out_rows, kernel, num_out, center, chunk_bytes):
    """The chunked sparse conv (:func:`chunked_conv` with per-tile weight copies)."""
    return chunked_conv(x, w, in_rows, out_rows, kernel, num_out, center, chunk_bytes, TileProducts)

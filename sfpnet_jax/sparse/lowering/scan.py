"""The ``"scan"`` lowering (default on CPU): a loop over the rulebook's real sub-tiles with the
output accumulated in the carry, so no ``[pairs, C]`` intermediate is ever materialised (on CPU
the page faults of large temporaries cost more than the arithmetic), and a hand-written backward
pass that computes the input and weight gradients in one sweep over the tiles.

Entries (selected by :func:`sfpnet_jax.sparse.ops.sparse_conv` / ``subm_conv``): :func:`conv`
and :func:`subm` (submanifold: the centre tap dense, the rest from the rulebook).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from sfpnet_jax.sparse.lowering.common import (acc_dtype, gather_rows, scatter_add_rows, vary_like,
                                               zeros_after)


# Design notes for the CPU ("scan") lowering, measured on a 2-core AVX-512 CPU with
# scripts/bench_sparse.py:
#
# * XLA:CPU splits every loop fusion whose *estimated* bytes exceed 512 KB into two tasks on the
#   intra-op thread pool. A row gather from the full feature array is estimated at the size of
#   that array, so the per-tile gather (32 KB of real traffic) was handed to two threads on every
#   tile, and the hand-off cost more than the gather (the gathers ran 2x slower on 2 cores than
#   pinned to 1). Fusions that may run as an in-place dynamic-update-slice are never split, so
#   every gather here writes into a loop-carried staging buffer with ``dynamic_update_slice``.
# * The staging buffer has one spare row (``tile + 1`` rows, never written, so zero); its product
#   is scattered to an out-of-range (dropped) row, so the matmul reads the buffer itself and no
#   slice copy is made.
# * Independent while loops are not run concurrently by XLA:CPU (measured: two independent loops
#   take the sum of their times), so splitting the tiles into two loops buys nothing; the loops
#   here are effectively single-threaded and everything in them is tile-sized (no [pairs, C]
#   temporary: large fresh temporaries cost page faults on CPU).
# * ``subm_conv`` starts the accumulators from the dense centre tap (forward ``x @ W[c]``,
#   backward ``g @ W[c].T``) and adds ``x.T @ g`` into ``dW[c]`` in place, instead of separate
#   dense terms that autodiff would add (and zero-pad to [K, C, D]) afterwards.


# * Work on real pairs only. The rulebook's tiles are padded twice: every kernel offset's pairs
#   to a whole tile, and the tile count to a capacity ladder (so shapes repeat across frames).
#   At the deep levels (few pairs per offset, 256 channels) that padding was half or more of
#   the slots. So the loops run over *sub-tiles* of ``_sub_tile`` rows (a tile's real pairs
#   are a prefix, so a sub-tile is real iff its first pair is) and only over the real ones: the
#   real sub-tiles are listed once, on device, and the loop's trip count is their number
#   (dynamic, so shapes stay static). Products of padding rows were exact zeros sent to dropped
#   rows, so skipping them changes nothing.
# * Tried and not kept (paper frame, 2 cores): two sub-tiles per loop step (two independent
#   gather -> matmul chains, which XLA:CPU may run on two threads in a body of many ops): 1.02x
#   the step time, level-3 k7 slower. Sub-tiles of 32 rows at 256 channels: 1.6-1.8x slower
#   (a [32, 256] @ [256, 256] matmul is overhead-bound); of 128 rows: backward faster, forward
#   slower, level 5 slower. The loops' matmuls stay on one thread: XLA:CPU's matmul library
#   uses a second one only from about [256, 256] @ [256, 256] (94 GFLOP/s at 64 rows in a
#   loop, 163 at 256 here).
# * Under ``vmap`` over model variants (stacked weights, one shared rulebook) the loops are
#   batched by JAX: each step gathers, multiplies and scatters all variants' rows. Tried and not
#   kept: a ``custom_vmap`` rule folding the variants into the channel axis (features
#   ``[N, V * C]``, one wide row gather per sub-tile, a batched or block-diagonal matmul): 1.2-1.45x
#   slower per layer than the batched loop at C = 16-48, V = 4, and slower than four separate
#   loops, because the wide rows make every gather and scatter miss cache four times as often.
#   Stacked runs get their speed from splitting the variants over devices instead
#   (``sfpnet_jax.train.parallel``).
# * Tried and not kept: one model's convs split by channels over two CPU devices (forward: half
#   the output channels per device, backward: half the input channels, all-gathered; exact).
#   One conv alone: k7 forward + backward 0.58-0.73x at C = 32-128 but 1.42x at C = 256; the
#   whole step slower (paper 5.50 s vs 4.86 s, default 0.44 vs 0.37 s), since everything
#   outside the convs then runs on both devices and already uses both cores in one program.


def _spare_slot(rows, sentinel):
    """[T, tile] -> [T, tile + 1]: one extra (dropped) row per tile for the staging buffer's spare row."""
    return jnp.concatenate([rows, jnp.full((rows.shape[0], 1), sentinel, rows.dtype)], axis=1)


def _sub_tile(tile: int, c: int, d: int) -> int:
    """Rows per loop step: the tile, halved while a step keeps >= 2**22 multiply-adds (below
    that the per-iteration overhead of the loop costs more than the padding it saves)."""
    sub = tile
    while sub % 2 == 0 and (sub // 2) * c * d >= 1 << 22:
        sub //= 2
    return sub


def _real_subtiles(in_rows, out_rows, kernel, num_in, sub, num_kernels):
    """The rulebook cut into sub-tiles ``[T * tile / sub, sub]`` and the real ones grouped by
    kernel offset: ``order`` lists the real sub-tiles in rulebook order (so the sub-tiles of
    offset ``k`` are ``order[start[k]:start[k] + count[k]]``), ``active[:num_active]`` the
    offsets that have any."""
    t, tile = in_rows.shape
    f = tile // sub
    in_s = in_rows.reshape(t * f, sub)
    out_s = out_rows.reshape(t * f, sub)
    k_s = jnp.repeat(kernel, f, total_repeat_length=t * f)
    real = in_s[:, 0] < num_in
    (order,) = jnp.nonzero(real, size=t * f, fill_value=0)
    count = jax.ops.segment_sum(real.astype(jnp.int32), k_s, num_kernels)
    start = jnp.cumsum(count) - count
    (active,) = jnp.nonzero(count > 0, size=num_kernels, fill_value=0)
    groups = dict(order=order.astype(jnp.int32), start=start.astype(jnp.int32),
                  count=count.astype(jnp.int32), active=active.astype(jnp.int32),
                  num_active=(count > 0).sum(dtype=jnp.int32), kernel=k_s,
                  num_real=real.sum(dtype=jnp.int32))
    return in_s, out_s, groups


# Loop per kernel offset when a weight slice is at least this many elements (128 x 128): there
# slicing w[k] and adding into dW[k] on every sub-tile cost more than the matmuls' padding
# (measured at C = 256: level-4 k7 forward + backward 473 -> 288 ms). Below it one flat loop
# over the sub-tiles is as fast and compiles in less time (the default model: same step time,
# the nested loops added ~12 s of compilation).
_PER_OFFSET_MIN_WEIGHT = 128 * 128


def _per_offset(w) -> bool:
    return w.shape[1] * w.shape[2] >= _PER_OFFSET_MIN_WEIGHT


# Per kernel offset (wide layers), the bulk of its pairs runs in chunks of ``_chunk_rows`` rows
# and only the rest in sub-tiles: XLA:CPU's matmul library spreads a loop's matmul over the
# cores only from about 2**24 multiply-adds (measured in a gather -> matmul -> scatter loop on
# 2 cores: C = 256 rows of 64 / 128 / 256 / 512: 73 / 144 / 146 / 111 GFLOP/s; C = 128 rows of
# 256 / 1024: 67 / 112 GFLOP/s), while sub-tiles keep the padding of each offset's last pairs
# small. A chunk is consecutive real sub-tiles of one offset (an offset's pairs are consecutive
# rulebook rows, real ones first), so it is read with one slice of the flat row lists.
_CHUNK_MIN_MACS = 1 << 24


def _chunk_rows(sub: int, c: int, d: int, total: int | None = None) -> int:
    """Rows per chunk: ``sub`` doubled until a chunk's matmul has ``_CHUNK_MIN_MACS``, and at
    most the ``total`` rows of the rulebook (``sub`` itself: no chunks)."""
    rows = sub
    while rows * c * d < _CHUNK_MIN_MACS and (total is None or 2 * rows <= total):
        rows *= 2
    return rows


def _for_each_offset(groups, outer_init, inner_body, outer_finish, carry, chunk_body=None,
                     chunk_subtiles: int = 1):
    """``for k in active offsets: state, c = outer_init(k, carry); for each chunk of
    chunk_subtiles of k's real sub-tiles: c = chunk_body(first sub-tile, state, c); for j in
    the rest: c = inner_body(j, state, c); carry = outer_finish(k, state, c)`` as nested
    fori_loops (trip counts: the active offsets, then each one's chunks and sub-tiles)."""
    order, start, count, active = groups["order"], groups["start"], groups["count"], groups["active"]

    def outer(a, carry):
        k = active[a]
        state, c = outer_init(k, carry)
        lo, hi = start[k], start[k] + count[k]
        if chunk_body is not None and chunk_subtiles > 1:
            first = order[lo]                         # k's real sub-tiles are first .. first + count - 1
            num_chunks = count[k] // chunk_subtiles
            c = lax.fori_loop(0, num_chunks,
                              lambda i, c: chunk_body(first + i * chunk_subtiles, state, c), c)
            lo = lo + num_chunks * chunk_subtiles
        c = lax.fori_loop(lo, hi, lambda t, c: inner_body(order[t], state, c), c)
        return outer_finish(k, state, c)

    return lax.fori_loop(0, groups["num_active"], outer, carry)


def _chunk_plan(sub: int, w, in_s, out_s):
    """Chunk rows, sub-tiles per chunk and the flat row lists a per-offset loop reads chunks from."""
    rows = _chunk_rows(sub, w.shape[1], w.shape[2], in_s.size)
    return rows, rows // sub, in_s.reshape(-1), out_s.reshape(-1)


def _chunk(flat, j, sub, rows, spare=None):
    """Rows ``[j * sub, j * sub + rows)`` of a flat row list, plus the (dropped) ``spare`` row
    of the staging buffer when given (as :func:`_spare_slot` does for sub-tiles)."""
    out = lax.dynamic_slice_in_dim(flat, j * sub, rows)
    return out if spare is None else jnp.concatenate([out, jnp.full((1,), spare, out.dtype)])


def _scan_forward(x, w, in_rows, out_rows, kernel, acc0):
    """acc0 [num_out, D] + sum over tiles of scatter(gather(x, in) @ w[k], out).

    Wide layers: one outer step per kernel offset that has pairs (``w[k]`` is sliced once
    there), then its pairs in chunks and sub-tiles. Narrow ones: one flat loop over sub-tiles."""
    dt = acc0.dtype
    w = w.astype(x.dtype)                      # products in the compute dtype, sums in dt
    num_out = acc0.shape[0]
    sub = _sub_tile(in_rows.shape[1], w.shape[1], w.shape[2])
    in_s, out_s, groups = _real_subtiles(in_rows, out_rows, kernel, x.shape[0], sub, w.shape[0])
    out_ext = _spare_slot(out_s, num_out)  # ascending within a tile (sentinel last)
    buf0 = zeros_after((sub + 1, x.shape[1]), x.dtype, x)

    def step(rows_in, rows_out_ext, wk, acc, buf):
        buf = lax.dynamic_update_slice(buf, gather_rows(x, rows_in), (0, 0))
        y = jnp.dot(buf, wk, preferred_element_type=dt)
        return scatter_add_rows(acc, rows_out_ext, y, sorted_rows=True), buf

    if _per_offset(w):
        rows, m, in_flat, out_flat = _chunk_plan(sub, w, in_s, out_s)
        big0 = zeros_after((rows + 1, x.shape[1]), x.dtype, x)

        def init(k, carry):
            return _materialize(lax.dynamic_index_in_dim(w, k, 0, keepdims=False)), carry

        def body(j, wk, carry):
            acc, buf, big = carry
            acc, buf = step(in_s[j], out_ext[j], wk, acc, buf)
            return acc, buf, big

        def chunk_body(j, wk, carry):
            acc, buf, big = carry
            acc, big = step(_chunk(in_flat, j, sub, rows), _chunk(out_flat, j, sub, rows, num_out),
                            wk, acc, big)
            return acc, buf, big

        carry = vary_like((acc0, buf0, big0), x, w, in_rows, out_rows, kernel)
        acc, _, _ = _for_each_offset(groups, init, body, lambda k, wk, c: c, carry, chunk_body, m)
    else:
        order, k_s = groups["order"], groups["kernel"]

        def flat_body(t, carry):
            j = order[t]
            return step(in_s[j], out_ext[j], w[k_s[j]], *carry)

        carry = vary_like((acc0, buf0), x, w, in_rows, out_rows, kernel)
        acc, _ = lax.fori_loop(0, groups["num_real"], flat_body, carry)
    return acc


def _materialize(a):
    """Force ``a`` to exist as its own buffer (XLA may not fold it into the consumer)."""
    return lax.optimization_barrier(a)


def _scan_backward(x, w, in_rows, out_rows, kernel, g, dx0):
    """Input and weight gradients of :func:`_scan_forward` in one sweep over the tiles. Per
    kernel offset (wide layers), ``w[k].T`` is laid out once and ``dW[k]`` is summed in a
    ``[C, D]`` carry and written once."""
    sub = _sub_tile(in_rows.shape[1], w.shape[1], w.shape[2])
    g = g.astype(x.dtype)
    dt = acc_dtype(x)                           # dx0's and dW's accumulation dtype
    dw_dtype = jnp.promote_types(w.dtype, dt)
    w = w.astype(x.dtype)
    num_in = x.shape[0]
    in_s, out_s, groups = _real_subtiles(in_rows, out_rows, kernel, num_in, sub, w.shape[0])
    in_ext = _spare_slot(in_s, num_in)
    dw0 = zeros_after(w.shape, dw_dtype, g)
    refs = (x, w, in_rows, out_rows, kernel, g)

    def buffers(rows):
        return (zeros_after((rows + 1, x.shape[1]), x.dtype, g),
                zeros_after((rows + 1, w.shape[-1]), x.dtype, g))

    def step(rows_in_ext, rows_out, wkt, dwk, dx, bx, bg):
        """One sub-tile or chunk: its dx scattered into ``dx``, its dW[k] term added to ``dwk``."""
        bg = lax.dynamic_update_slice(bg, gather_rows(g, rows_out), (0, 0))          # [S+1, D], last row 0
        bx = lax.dynamic_update_slice(bx, gather_rows(x, rows_in_ext[:-1]), (0, 0))  # [S+1, C], last row 0
        dxt = jnp.dot(bg, wkt, preferred_element_type=dt)                               # g @ W[k].T  [S+1, C]
        dx = scatter_add_rows(dx, rows_in_ext, dxt.astype(dx.dtype))
        # x.T @ g [C, D]: a dot contracting over the rows of both operands runs at half the
        # speed of a row-major [C, R] @ [R, D] on XLA:CPU; the barrier keeps the transpose from
        # being folded back into the dot's dimension numbers (a physical 128 KB copy at C=128).
        dwk = dwk + jnp.dot(_materialize(bx.T), bg, preferred_element_type=dt).astype(dwk.dtype)
        return dwk, dx, bx, bg

    if _per_offset(w):
        rows, m, in_flat, out_flat = _chunk_plan(sub, w, in_s, out_s)

        def init(k, carry):
            dx, dw, bufs = carry
            wkt = _materialize(lax.dynamic_index_in_dim(w, k, 0, keepdims=False).T)   # [D, C]
            return wkt, (vary_like(zeros_after(w.shape[1:], dw_dtype, g), refs), dx, bufs, dw)

        def inner(j, wkt, carry):
            dwk, dx, (bx, bg, bxc, bgc), dw = carry
            dwk, dx, bx, bg = step(in_ext[j], out_s[j], wkt, dwk, dx, bx, bg)
            return dwk, dx, (bx, bg, bxc, bgc), dw

        def chunk_body(j, wkt, carry):
            dwk, dx, (bx, bg, bxc, bgc), dw = carry
            dwk, dx, bxc, bgc = step(_chunk(in_flat, j, sub, rows, num_in), _chunk(out_flat, j, sub, rows),
                                     wkt, dwk, dx, bxc, bgc)
            return dwk, dx, (bx, bg, bxc, bgc), dw

        def finish(k, wkt, carry):
            dwk, dx, bufs, dw = carry
            return dx, lax.dynamic_update_index_in_dim(dw, dwk, k, 0), bufs

        carry = vary_like((dx0, dw0, buffers(sub) + buffers(rows)), refs)
        dx, dw, _ = _for_each_offset(groups, init, inner, finish, carry, chunk_body, m)
    else:
        order, k_s = groups["order"], groups["kernel"]

        def flat_body(t, carry):
            dw, dx, bx, bg = carry
            j = order[t]
            k = k_s[j]
            dwk, dx, bx, bg = step(in_ext[j], out_s[j], w[k].T, dw[k], dx, bx, bg)
            return dw.at[k].set(dwk), dx, bx, bg

        carry = vary_like((dw0, dx0) + buffers(sub), refs)
        dw, dx, _, _ = lax.fori_loop(0, groups["num_real"], flat_body, carry)
    return dx, dw


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def conv(x, w, in_rows, out_rows, kernel, num_out):
    acc0 = zeros_after((num_out, w.shape[-1]), acc_dtype(x), x)
    return _scan_forward(x, w, in_rows, out_rows, kernel, acc0).astype(x.dtype)


def _scan_conv_fwd(x, w, in_rows, out_rows, kernel, num_out):
    y = conv(x, w, in_rows, out_rows, kernel, num_out)
    return y, (x, w, in_rows, out_rows, kernel)


def _scan_conv_bwd(num_out, res, g):
    x, w, in_rows, out_rows, kernel = res
    dx, dw = _scan_backward(x, w, in_rows, out_rows, kernel, g, zeros_after(x.shape, acc_dtype(x), g))
    return dx.astype(x.dtype), dw.astype(w.dtype), None, None, None


conv.defvjp(_scan_conv_fwd, _scan_conv_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def subm(x, w, in_rows, out_rows, kernel, center):
    """Submanifold conv (output rows = input rows): centre tap dense, the rest from the rulebook."""
    acc0 = jnp.dot(x, w[center].astype(x.dtype), preferred_element_type=acc_dtype(x))
    return _scan_forward(x, w, in_rows, out_rows, kernel, acc0).astype(x.dtype)


def _scan_subm_fwd(x, w, in_rows, out_rows, kernel, center):
    y = subm(x, w, in_rows, out_rows, kernel, center)
    return y, (x, w, in_rows, out_rows, kernel)


def _scan_subm_bwd(center, res, g):
    x, w, in_rows, out_rows, kernel = res
    gx = g.astype(x.dtype)
    dt = acc_dtype(x)
    dx0 = lax.dot_general(gx, w[center].astype(x.dtype), (((1,), (1,)), ((), ())),
                          preferred_element_type=dt)
    dx, dw = _scan_backward(x, w, in_rows, out_rows, kernel, gx, dx0)
    dwc = lax.dot_general(x, gx, (((0,), (0,)), ((), ())), preferred_element_type=dt)
    dw = dw.at[center].add(dwc.astype(dw.dtype))
    return dx.astype(x.dtype), dw.astype(w.dtype), None, None, None


subm.defvjp(_scan_subm_fwd, _scan_subm_bwd)

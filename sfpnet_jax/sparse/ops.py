"""Device operators on fixed-capacity sparse voxel arrays: pure functions for jit/grad/vmap.

Features are ``[N, C]`` arrays whose first rows are the valid voxels of a batch and whose
remaining rows are padding. Convolutions touch only the neighbour pairs listed in a
:class:`Rulebook`; padding rows never feed a valid row, forward or backward. Reductions
(BatchNorm statistics, per-frame pooling) take an explicit validity mask.

The core is :func:`sparse_conv`, one gather -> matmul -> scatter per rulebook tile. Two lowerings:

* ``"scan"`` (default on CPU): a ``lax.scan`` over tiles with the output accumulated in the
  carry, so no ``[pairs, C]`` intermediate is ever materialised (on CPU the page faults of
  large temporaries cost more than the arithmetic), and a hand-written backward pass that
  computes the input and weight gradients in one sweep over the tiles.
* ``"flat"``: all tiles at once (gather, batched matmul with per-tile weights, scatter-add)
  under plain autodiff, which saves every gathered ``[pairs, C]`` block and per-tile weight copy
  for the backward pass (kept for comparison and for export).
* ``"chunked"`` (default on GPU/TPU, alias ``"accelerator"``): a custom VJP whose residuals are
  only the conv's inputs; forward and backward run a ``lax.scan`` over chunks of tiles, each a
  flat gather -> batched matmul (per-tile weights ``w[kernel]`` of the chunk only) ->
  scatter-add, with a chunk's temporaries bounded by ``chunk_bytes`` (default: from the device,
  :mod:`sfpnet_jax.sparse.devices`; a conv that fits one chunk runs without a loop); the
  backward recomputes each chunk's gathers and produces dx and dW.
* ``"grouped"``: ``"chunked"`` with the per-tile weight copies replaced by
  ``jax.lax.ragged_dot`` over the chunk's tiles sorted by kernel offset (each offset's weight
  read once). Opt-in only: XLA:CPU and (by default) XLA:GPU expand ``ragged_dot`` into a dense
  zero-padded product over all K offsets (K times the FLOPs; see docs/memory.md).

Selection: the ``impl`` argument; ``"auto"`` reads the environment variable
``SFPNET_CONV_IMPL`` when set, else picks ``"scan"`` on CPU and ``"accelerator"`` elsewhere.
"""

from __future__ import annotations

import functools
import math
import os
from typing import Literal

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.sparse.tables import KernelSpec

Impl = Literal["scan", "flat", "chunked", "grouped", "accelerator", "auto"]
IMPLS: tuple[str, ...] = ("scan", "flat", "chunked", "grouped", "accelerator", "auto")  # = config.CONV_IMPLS
ENV_IMPL = "SFPNET_CONV_IMPL"
# What "accelerator" (and "auto" off CPU) means: the chunked custom-VJP lowering.
ACCELERATOR_IMPL = "chunked"
# Bound on one chunk's working set in the chunked / grouped lowerings (measured, paper step at 32.5k
# voxels: 256 MiB chunks cost 1.1 GB more temporaries than 64 MiB ones; see docs/memory.md).
DEFAULT_CHUNK_BYTES = 64 << 20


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


def _zeros_after(shape, dtype, after) -> jax.Array:
    """Zeros of ``shape`` made when ``after`` exists (:func:`zero_after`)."""
    return jnp.broadcast_to(zero_after(after, dtype), shape)


def _pad_rows(x: jax.Array, n: int) -> jax.Array:
    return jnp.concatenate([x, jnp.zeros((n,) + x.shape[1:], x.dtype)], axis=0)


def _varying_axes(x) -> frozenset:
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
    axes = frozenset().union(*(_varying_axes(r) for r in jax.tree_util.tree_leaves(refs)))
    if not axes:
        return tree

    def cast(a):
        missing = tuple(sorted(axes - _varying_axes(a), key=str))
        if not missing:
            return a
        if hasattr(lax, "pcast"):
            return lax.pcast(a, missing, to="varying")
        return lax.pvary(a, missing)               # JAX < 0.8: pcast's predecessor

    return jax.tree_util.tree_map(cast, tree)

# Row gather / scatter-add with 1-D row indices. Out-of-range rows (the padding sentinels
# ``num_in + p`` / ``num_out + p``) read as zero and their updates are dropped, so neither the
# input nor the accumulator needs padding rows (no pad copy, no final slice copy).
_ROW_GATHER = lax.GatherDimensionNumbers(offset_dims=(1,), collapsed_slice_dims=(0,),
                                         start_index_map=(0,))
_ROW_SCATTER = lax.ScatterDimensionNumbers(update_window_dims=(1,), inserted_window_dims=(0,),
                                           scatter_dims_to_operand_dims=(0,))
_FILL = lax.GatherScatterMode.FILL_OR_DROP


def _gather_rows(src, rows):
    return lax.gather(src, rows[:, None], _ROW_GATHER, (1, src.shape[1]), mode=_FILL,
                      fill_value=0, unique_indices=True, indices_are_sorted=False)


def _scatter_add_rows(dst, rows, upd, sorted_rows=False):
    return lax.scatter_add(dst, rows[:, None], upd, _ROW_SCATTER, mode=_FILL,
                           unique_indices=True, indices_are_sorted=sorted_rows)


def _spare_slot(rows, sentinel):
    """[T, tile] -> [T, tile + 1]: one extra (dropped) row per tile for the staging buffer's spare row."""
    return jnp.concatenate([rows, jnp.full((rows.shape[0], 1), sentinel, rows.dtype)], axis=1)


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
    buf0 = _zeros_after((sub + 1, x.shape[1]), x.dtype, x)

    def step(rows_in, rows_out_ext, wk, acc, buf):
        buf = lax.dynamic_update_slice(buf, _gather_rows(x, rows_in), (0, 0))
        y = jnp.dot(buf, wk, preferred_element_type=dt)
        return _scatter_add_rows(acc, rows_out_ext, y, sorted_rows=True), buf

    if _per_offset(w):
        rows, m, in_flat, out_flat = _chunk_plan(sub, w, in_s, out_s)
        big0 = _zeros_after((rows + 1, x.shape[1]), x.dtype, x)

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
    dw0 = _zeros_after(w.shape, dw_dtype, g)
    refs = (x, w, in_rows, out_rows, kernel, g)

    def buffers(rows):
        return (_zeros_after((rows + 1, x.shape[1]), x.dtype, g),
                _zeros_after((rows + 1, w.shape[-1]), x.dtype, g))

    def step(rows_in_ext, rows_out, wkt, dwk, dx, bx, bg):
        """One sub-tile or chunk: its dx scattered into ``dx``, its dW[k] term added to ``dwk``."""
        bg = lax.dynamic_update_slice(bg, _gather_rows(g, rows_out), (0, 0))          # [S+1, D], last row 0
        bx = lax.dynamic_update_slice(bx, _gather_rows(x, rows_in_ext[:-1]), (0, 0))  # [S+1, C], last row 0
        dxt = jnp.dot(bg, wkt, preferred_element_type=dt)                               # g @ W[k].T  [S+1, C]
        dx = _scatter_add_rows(dx, rows_in_ext, dxt.astype(dx.dtype))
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
            return wkt, (vary_like(_zeros_after(w.shape[1:], dw_dtype, g), refs), dx, bufs, dw)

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
def _scan_conv(x, w, in_rows, out_rows, kernel, num_out):
    acc0 = _zeros_after((num_out, w.shape[-1]), acc_dtype(x), x)
    return _scan_forward(x, w, in_rows, out_rows, kernel, acc0).astype(x.dtype)


def _scan_conv_fwd(x, w, in_rows, out_rows, kernel, num_out):
    y = _scan_conv(x, w, in_rows, out_rows, kernel, num_out)
    return y, (x, w, in_rows, out_rows, kernel)


def _scan_conv_bwd(num_out, res, g):
    x, w, in_rows, out_rows, kernel = res
    dx, dw = _scan_backward(x, w, in_rows, out_rows, kernel, g, _zeros_after(x.shape, acc_dtype(x), g))
    return dx.astype(x.dtype), dw.astype(w.dtype), None, None, None


_scan_conv.defvjp(_scan_conv_fwd, _scan_conv_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _scan_subm(x, w, in_rows, out_rows, kernel, center):
    """Submanifold conv (output rows = input rows): centre tap dense, the rest from the rulebook."""
    acc0 = jnp.dot(x, w[center].astype(x.dtype), preferred_element_type=acc_dtype(x))
    return _scan_forward(x, w, in_rows, out_rows, kernel, acc0).astype(x.dtype)


def _scan_subm_fwd(x, w, in_rows, out_rows, kernel, center):
    y = _scan_subm(x, w, in_rows, out_rows, kernel, center)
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


_scan_subm.defvjp(_scan_subm_fwd, _scan_subm_bwd)


# --------------------------------------------------------------------------------------------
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

_ROW_GATHER_ANY = dict(mode=_FILL, fill_value=0, unique_indices=False, indices_are_sorted=False)


def _gather_any(src, rows):
    """Rows ``src[rows]`` (rows may repeat; out-of-range rows read as zero)."""
    return lax.gather(src, rows[:, None], _ROW_GATHER, (1, src.shape[1]), **_ROW_GATHER_ANY)


def _scatter_add_any(dst, rows, upd):
    """``dst[rows] += upd`` with repeated rows summed and out-of-range rows dropped."""
    return lax.scatter_add(dst, rows[:, None], upd, _ROW_SCATTER, mode=_FILL,
                           unique_indices=False, indices_are_sorted=False)


def chunk_tiles(num_tiles: int, tile: int, c: int, d: int, itemsize: int,
                chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> int:
    """Tiles per chunk: as many as keep one chunk's temporaries within ``chunk_bytes`` (at
    least 1, at most ``num_tiles``). Per tile the backward, the larger of the two passes, holds
    the gathered inputs ``[tile, C]``, gathered output gradients ``[tile, D]``, the input
    gradient terms ``[tile, C]``, the weight copy and the dW term (``[C, D]`` each)."""
    per_tile = itemsize * (tile * (2 * c + d) + 2 * c * d)
    return int(max(1, min(num_tiles, chunk_bytes // per_tile)))


class _Chunks:
    """The rulebook read chunk by chunk, without copying it: chunk ``i`` is tiles
    ``[start, start + m)`` with ``start = min(i m, T - m)`` (the last chunk overlaps the one
    before; its tiles already done there get sentinel rows: zero inputs, dropped outputs).
    ``grouped``: tiles are visited in kernel-offset order (a stable sort of the ``[T]`` kernel
    ids, padding tiles counted under the last offset), so every chunk is grouped for ragged_dot."""

    def __init__(self, in_rows, out_rows, kernel, num_in: int, num_out: int, m: int,
                 num_kernels: int, grouped: bool):
        t, tile = in_rows.shape
        self.in_rows, self.out_rows, self.m, self.t = in_rows, out_rows, m, t
        self.num_in, self.num_out, self.num_chunks = num_in, num_out, -(-t // m)
        self.pad = jnp.arange(tile, dtype=in_rows.dtype)
        self.order = None
        self.kernel = kernel.astype(jnp.int32)
        if grouped:
            self.kernel = jnp.where(in_rows[:, 0] < num_in, self.kernel, num_kernels - 1)
            self.order = jnp.argsort(self.kernel, stable=True).astype(jnp.int32)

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


def _group_sizes(k, tile: int, num_kernels: int):
    """Rows per kernel offset of one chunk (its tiles are sorted by offset)."""
    return jax.ops.segment_sum(jnp.full(k.shape, tile, jnp.int32), k, num_kernels)


def _chunked_setup(x, w, in_rows, out_rows, kernel, num_out, chunk_bytes, grouped) -> _Chunks:
    t, tile = in_rows.shape
    m = chunk_tiles(t, tile, w.shape[1], w.shape[2], jnp.dtype(x.dtype).itemsize, chunk_bytes)
    return _Chunks(in_rows, out_rows, kernel, x.shape[0], num_out, m, w.shape[0], grouped)


def _chunked_forward(x, w, in_rows, out_rows, kernel, acc0, chunk_bytes, grouped):
    """acc0 + sum over chunks of scatter(gather(x, in) @ w[k], out)."""
    dt = acc0.dtype
    x = jnp.asarray(x)
    w = jnp.asarray(w).astype(x.dtype)          # products in the compute dtype, sums in dt
    tile = in_rows.shape[1]
    chunks = _chunked_setup(x, w, in_rows, out_rows, kernel, acc0.shape[0], chunk_bytes, grouped)
    m = chunks.m

    def body(acc, i):
        ir, orr, k = chunks(i)
        xg = _gather_any(x, ir.reshape(-1))                                      # [m * tile, C]
        if grouped:
            y = lax.ragged_dot(xg, w, _group_sizes(k, tile, w.shape[0]), preferred_element_type=dt)
        else:
            y = jnp.einsum("tnc,tcd->tnd", xg.reshape(m, tile, -1), w[k],
                           preferred_element_type=dt).reshape(m * tile, -1)
        return _scatter_add_any(acc, orr.reshape(-1), y), None

    acc0 = vary_like(acc0, x, w, in_rows, out_rows, kernel)
    return _over_chunks(body, acc0, chunks.num_chunks)


def _over_chunks(body, carry, num_chunks: int):
    """``carry = body(carry, i)`` for every chunk ``i``; one chunk runs without a loop (no
    while loop, no per-iteration predicate copy on accelerators)."""
    if num_chunks == 1:
        return body(carry, jnp.zeros((), jnp.int32))[0]
    carry, _ = lax.scan(body, carry, jnp.arange(num_chunks, dtype=jnp.int32))
    return carry


def _chunked_backward(x, w, in_rows, out_rows, kernel, g, dx0, dw0, chunk_bytes, grouped):
    """(dx0, dw0) + the input and weight gradients of :func:`_chunked_forward`, recomputing
    each chunk's gathers."""
    tile = in_rows.shape[1]
    x = jnp.asarray(x)
    w = jnp.asarray(w).astype(x.dtype)
    g = g.astype(x.dtype)
    dt = dx0.dtype                               # the accumulation dtype (float32 for bf16)
    chunks = _chunked_setup(x, w, in_rows, out_rows, kernel, g.shape[0], chunk_bytes, grouped)
    m = chunks.m
    # The gathers of x depend only on the forward pass; made from rows that depend on g, they
    # cannot be scheduled (and held) before this layer's gradient exists (zero_after).
    anchor = zero_after(g, in_rows.dtype)

    def body(carry, i):
        dx, dw = carry
        ir, orr, k = chunks(i)
        rows_in = ir.reshape(-1) + anchor
        xg = _gather_any(x, rows_in)                                             # [m * tile, C]
        gg = _gather_any(g, orr.reshape(-1))                                     # [m * tile, D]
        if grouped:
            gs = _group_sizes(k, tile, w.shape[0])
            _, vjp = jax.vjp(lambda xg, w: lax.ragged_dot(xg, w, gs, preferred_element_type=dt),
                             xg, w)
            dxg, dwc = vjp(gg.astype(dt))
            dw = dw + dwc.astype(dw.dtype)
        else:
            dxg = jnp.einsum("tnd,tcd->tnc", gg.reshape(m, tile, -1), w[k],
                             preferred_element_type=dt).reshape(m * tile, -1)
            dwk = jnp.einsum("tnc,tnd->tcd", xg.reshape(m, tile, -1), gg.reshape(m, tile, -1),
                             preferred_element_type=dt)
            dw = dw.at[k].add(dwk.astype(dw.dtype))
        # dx (what the layers below wait for) made after this chunk's dW: the scheduler cannot
        # put a layer's dW off, holding its gathered rows while the layers below run.
        dxg = dxg + zero_after(dw, dxg.dtype)
        dx = _scatter_add_any(dx, rows_in, dxg.astype(dx.dtype))
        return (dx, dw), None

    carry = vary_like((dx0, dw0), x, w, in_rows, out_rows, kernel, g)
    return _over_chunks(body, carry, chunks.num_chunks)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7, 8))
def _chunked_conv(x, w, in_rows, out_rows, kernel, num_out, center, chunk_bytes, grouped):
    """Sparse conv of the chunked lowering; ``center >= 0``: submanifold (output rows = input
    rows), the centre tap applied densely first (the rulebook excludes it)."""
    dt = acc_dtype(x)
    if center >= 0:
        acc0 = jnp.dot(x, w[center].astype(x.dtype), preferred_element_type=dt)
    else:
        acc0 = _zeros_after((num_out, w.shape[-1]), dt, x)
    return _chunked_forward(x, w, in_rows, out_rows, kernel, acc0, chunk_bytes, grouped).astype(x.dtype)


def _chunked_conv_fwd(x, w, in_rows, out_rows, kernel, num_out, center, chunk_bytes, grouped):
    y = _chunked_conv(x, w, in_rows, out_rows, kernel, num_out, center, chunk_bytes, grouped)
    return y, (x, w, in_rows, out_rows, kernel)


def _chunked_conv_bwd(num_out, center, chunk_bytes, grouped, res, g):
    x, w, in_rows, out_rows, kernel = res
    gx = g.astype(x.dtype)
    dt = acc_dtype(x)                            # dx and dW accumulate in this dtype
    dw0 = _zeros_after(w.shape, jnp.promote_types(w.dtype, dt), gx)
    if center >= 0:
        dx0 = lax.dot_general(gx, w[center].astype(x.dtype), (((1,), (1,)), ((), ())),
                              preferred_element_type=dt)
        dwc = lax.dot_general(x, gx, (((0,), (0,)), ((), ())), preferred_element_type=dt)
        dw0 = dw0.at[center].set(dwc.astype(dw0.dtype))
    else:
        dx0 = _zeros_after(x.shape, dt, gx)
    dx, dw = _chunked_backward(x, w, in_rows, out_rows, kernel, gx, dx0, dw0, chunk_bytes, grouped)
    return dx.astype(x.dtype), dw.astype(w.dtype), None, None, None


_chunked_conv.defvjp(_chunked_conv_fwd, _chunked_conv_bwd)


def _flat_conv(x, w, in_rows, out_rows, kernel, num_out, rounded: bool = True):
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
    kind = resolve_impl(impl)
    chunk_bytes = _check_chunk_bytes(chunk_bytes)
    if rulebook.in_rows.shape[0] == 0:
        return jnp.zeros((num_out, weight.shape[-1]), x.dtype)
    if kind != "flat":      # custom VJPs: dx and dW must come back typed as x and weight
        x, weight = vary_like((x, weight), x, weight, rulebook)
    args = (x, weight, rulebook.in_rows, rulebook.out_rows, rulebook.kernel, num_out)
    if kind == "scan":
        return _scan_conv(*args)
    if kind == "flat":
        return _flat_conv(*args)
    return _chunked_conv(*args, -1, chunk_bytes, kind == "grouped")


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
    center = spec.center
    kind = resolve_impl(impl)
    chunk_bytes = _check_chunk_bytes(chunk_bytes)
    fused = (weight.shape[0] > 1 and rulebook.in_rows.shape[0] > 0 and x.ndim == 2
             and weight.ndim == 3 and weight.shape[1] == x.shape[1])
    if fused and kind != "flat":   # custom VJPs: dx and dW must come back typed as x and weight
        x, weight = vary_like((x, weight), x, weight, rulebook)
    if fused and kind == "scan":
        out = _scan_subm(x, weight, rulebook.in_rows, rulebook.out_rows, rulebook.kernel,
                         int(center))
    elif fused and kind in ("chunked", "grouped"):
        out = _chunked_conv(x, weight, rulebook.in_rows, rulebook.out_rows, rulebook.kernel,
                            x.shape[0], int(center), chunk_bytes, kind == "grouped")
    else:      # centre tap and the rest summed in the accumulation dtype, rounded once
        dt = acc_dtype(x)
        out = jnp.dot(x, weight[center].astype(x.dtype), preferred_element_type=dt)
        if weight.shape[0] > 1 and kind == "flat" and fused:
            out = out + _flat_conv(x, weight, rulebook.in_rows, rulebook.out_rows, rulebook.kernel,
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

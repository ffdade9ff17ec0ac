"""Host-side neighbour tables and rulebooks (NumPy, vectorized; no per-voxel Python loops).

Conventions (those of spconv, so the authors' weights apply unchanged):

* Coordinates are ``[N, 4]`` int32 rows ``(frame, c0, c1, c2)``. Neighbours never cross frames.
* A kernel of size ``(k0, k1, k2)`` and dilation ``(d0, d1, d2)`` has ``K = k0*k1*k2`` kernel
  indices in C order; kernel index ``(i0, i1, i2)`` is the offset ``d * (i - k // 2)``.
  A submanifold convolution's output at voxel ``c`` sums ``W[kidx] @ x[c + offset(kidx)]``.
* The stride-2 kernel-2 convolution sends input voxel ``c`` to output voxel ``c // 2``
  (floor division, so negative coordinates work) through kernel index ``c % 2``.

A **rulebook** lists the (input row, output row, kernel index) pairs that exist, grouped by
kernel index and padded to tiles of ``tile`` pairs, so that the device operator runs one small
gather -> matmul -> scatter per tile with no work on pairs that do not exist. Padding pairs at tile position
``p`` use the sentinel rows ``num_in + p`` / ``num_out + p`` (past the end), which the device
operator maps to zero input rows and discarded output rows. Within a tile, output rows are then
unique and ascending, and input rows are unique, which lets the device scatter be race-free.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Sequence

import numpy as np

from sfpnet_jax.errors import UserInputError

DEFAULT_TILE = 256


class TableError(UserInputError):
    """Bad input to the table builders (coordinates, kernel sizes: the caller's input)."""


@dataclasses.dataclass(frozen=True, order=True)
class KernelSpec:
    """A submanifold kernel: per-axis size (odd) and dilation."""

    size: tuple[int, int, int] = (3, 3, 3)
    dilation: tuple[int, int, int] = (1, 1, 1)

    def __post_init__(self):
        size = tuple(int(s) for s in np.broadcast_to(np.asarray(self.size), (3,)))
        dil = tuple(int(d) for d in np.broadcast_to(np.asarray(self.dilation), (3,)))
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "dilation", dil)
        if any(s < 1 or s % 2 == 0 for s in size):
            raise TableError(f"submanifold kernel sizes must be odd and >= 1, got {size}")
        if any(d < 1 for d in dil):
            raise TableError(f"dilations must be >= 1, got {dil}")

    @classmethod
    def cubic(cls, k: int, dilation: int = 1) -> "KernelSpec":
        return cls((k, k, k), (dilation, dilation, dilation))

    @property
    def volume(self) -> int:
        return int(np.prod(self.size))

    @property
    def center(self) -> int:
        """Kernel index of the zero offset."""
        k0, k1, k2 = self.size
        return ((k0 // 2) * k1 + k1 // 2) * k2 + k2 // 2

    @property
    def name(self) -> str:
        s, d = self.size, self.dilation
        size = f"k{s[0]}" if len(set(s)) == 1 else "k" + "x".join(map(str, s))
        dil = "" if d == (1, 1, 1) else ("_d" + (str(d[0]) if len(set(d)) == 1 else "x".join(map(str, d))))
        return size + dil

    def offsets(self) -> np.ndarray:
        """[K, 3] int64 offsets in kernel-index (C) order."""
        grids = [np.arange(k) - k // 2 for k in self.size]
        off = np.array(list(itertools.product(*grids)), np.int64).reshape(-1, 3)
        return off * np.asarray(self.dilation, np.int64)


@dataclasses.dataclass(frozen=True)
class HostRulebook:
    """Pairs of one sparse convolution, tiled. All int32.

    in_rows:  [num_tiles, tile] input row per pair (``num_in + p`` for padding at position p).
    out_rows: [num_tiles, tile] output row per pair (``num_out + p`` for padding).
    kernel:   [num_tiles] kernel index of every pair of the tile.
    num_pairs: real pairs (padding excluded).
    """

    in_rows: np.ndarray
    out_rows: np.ndarray
    kernel: np.ndarray
    num_pairs: int

    @property
    def num_tiles(self) -> int:
        return int(self.kernel.shape[0])


# --------------------------------------------------------------------------------------------
# Keys and neighbour search


def _check_coords(coords: np.ndarray) -> np.ndarray:
    coords = np.asarray(coords)
    if coords.ndim != 2 or coords.shape[1] != 4:
        raise TableError(f"coords must be [N, 4] (frame, c0, c1, c2), got {coords.shape}")
    if coords.shape[0] == 0:
        raise TableError("coords are empty")
    if not np.issubdtype(coords.dtype, np.integer):
        raise TableError(f"coords must be integers, got {coords.dtype}")
    if coords[:, 0].min() < 0:
        raise TableError("frame column (coords[:, 0]) must be >= 0")
    return coords.astype(np.int64)


class _KeyIndex:
    """Sorted linear keys of a coordinate set, for vectorized lookups of shifted coordinates."""

    def __init__(self, coords: np.ndarray, margin: np.ndarray):
        coords = _check_coords(coords)
        self.lo = coords[:, 1:].min(axis=0) - margin
        ext = coords[:, 1:].max(axis=0) + margin - self.lo + 1
        self.ext = ext
        nb = int(coords[:, 0].max()) + 1
        if float(nb) * float(np.prod(ext.astype(np.float64))) >= 2.0**62:
            raise TableError(f"coordinate extent {ext.tolist()} x {nb} frames overflows int64 keys")
        self.mult = np.array([ext[1] * ext[2], ext[2], 1], np.int64)
        self.keys = self.key(coords)
        self.order = np.argsort(self.keys, kind="stable")
        self.sorted = self.keys[self.order]
        if self.sorted.shape[0] > 1 and (self.sorted[1:] == self.sorted[:-1]).any():
            raise TableError("coords contain duplicate voxels")

    def key(self, coords: np.ndarray) -> np.ndarray:
        c = coords[:, 1:] - self.lo
        return coords[:, 0] * (self.ext[0] * self.mult[0]) + c @ self.mult

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """Row of each key, -1 where absent."""
        pos = np.searchsorted(self.sorted, keys)
        pos = np.minimum(pos, self.sorted.shape[0] - 1)
        hit = self.sorted[pos] == keys
        return np.where(hit, self.order[pos], -1)


def _window_hits(index: "_KeyIndex", spec: KernelSpec):
    """Neighbour hits of the positive half of ``spec``'s offsets, in sorted-key space.

    Yields ``(k, i, nb)``: kernel index ``k`` (> centre), sorted positions ``i`` (ascending) and
    ``nb`` with ``sorted[nb] == sorted[i] + key(offset(k))``. ``nb`` is then ascending as well
    (a constant shift of a sorted key array stays sorted), and the mirror kernel ``K - 1 - k``
    has the pairs ``(nb -> i)``.

    The offsets of one (o0, o1) column differ only along the last (fastest) key axis, so the
    keys they can hit are consecutive in the sorted array: one ``searchsorted`` per column
    (instead of one per offset) finds the first candidate, and the next ``W`` sorted keys
    (W = span of the column) are the only other candidates.
    """
    srt = index.sorted
    n = srt.shape[0]
    k0, k1, k2 = spec.size
    d0, d1, d2 = spec.dilation
    r0, r1, r2 = k0 // 2, k1 // 2, k2 // 2
    m0, m1 = int(index.mult[0]), int(index.mult[1])
    idx = np.arange(n, dtype=np.int64)
    for a in range(k0):
        for b in range(k1):
            o0, o1 = d0 * (a - r0), d1 * (b - r1)
            if (o0, o1) < (0, 0):
                continue
            first = r2 + 1 if (o0, o1) == (0, 0) else 0      # kernel index along the last axis
            if first >= k2:
                continue
            lo = d2 * (first - r2)
            span = d2 * (k2 - 1 - first) + 1                   # key values the column can hit
            base = srt + (o0 * m0 + o1 * m1 + lo)              # sorted
            if (o0, o1) == (0, 0) and d2 == 1:
                pos = idx + 1                                  # the next keys after one's own
            else:
                pos = np.searchsorted(srt, base)
            # res[t, i]: sorted position of the key base[i] + t, or -1. The j-th candidate of
            # voxel i is srt[pos[i] + j]; only voxels whose (j-1)-th candidate fell inside the
            # window can have a j-th one, so the active set shrinks fast (sparse neighbourhoods).
            res = np.full((span, n), -1, np.int32)
            flat = res.reshape(-1)
            act = idx
            p = pos
            for _ in range(min(span, n)):
                ok = p < n
                if not ok.all():
                    act, p = act[ok], p[ok]
                diff = srt[p] - base[act]
                hit = diff < span
                act, p, diff = act[hit], p[hit], diff[hit]
                if act.size == 0:
                    break
                if d2 > 1:
                    m = diff % d2 == 0
                    flat[diff[m] * n + act[m]] = p[m]
                else:
                    flat[diff * n + act] = p
                p = p + 1
            kb = (a * k1 + b) * k2
            for t in range(0, span, d2):
                row = res[t]
                i = np.flatnonzero(row >= 0)
                if i.size:
                    yield kb + first + t // d2, i, row[i]


def _identity(order: np.ndarray) -> bool:
    return bool((order == np.arange(order.shape[0])).all())


def neighbor_table(coords: np.ndarray, spec: KernelSpec) -> np.ndarray:
    """Dense neighbour table ``[K, N]`` int32: ``table[k, j]`` is the row at ``coords[j] +
    offset(k)`` in the same frame, or -1.

    Uses the symmetry of the relation: only half of the offsets are searched; the other half is
    the inverse permutation (``table[-o][table[o][j]] = j``).
    """
    coords = _check_coords(coords)
    offsets = spec.offsets()
    index = _KeyIndex(coords, np.abs(offsets).max(axis=0))
    n, kvol = coords.shape[0], offsets.shape[0]
    table = np.full((kvol, n), -1, np.int32)
    table[spec.center] = np.arange(n)
    order = index.order.astype(np.int32)
    ident = _identity(order)
    for k, i, nb in _window_hits(index, spec):
        if not ident:
            i, nb = order[i], order[nb]
        table[k, i] = nb
        table[kvol - 1 - k, nb] = i
    return table


def sub_table(table: np.ndarray, big: KernelSpec, small: KernelSpec) -> np.ndarray:
    """Rows of ``big``'s neighbour table that form ``small``'s table (a smaller window)."""
    big_off = {tuple(o): i for i, o in enumerate(big.offsets().tolist())}
    try:
        idx = [big_off[tuple(o)] for o in small.offsets().tolist()]
    except KeyError as e:
        raise TableError(f"{small.name} is not contained in {big.name}") from e
    return table[np.asarray(idx)]


def covering_spec(specs: Sequence[KernelSpec]) -> KernelSpec | None:
    """A kernel whose window contains all ``specs`` (all must share one dilation), or None."""
    if not specs:
        return None
    dils = {s.dilation for s in specs}
    if len(dils) != 1:
        return None
    return KernelSpec(tuple(max(s.size[a] for s in specs) for a in range(3)), specs[0].dilation)


def neighbor_tables(coords: np.ndarray, specs: Sequence[KernelSpec]) -> dict[KernelSpec, np.ndarray]:
    """Neighbour tables for several kernels, deriving smaller windows from the largest one."""
    specs = sorted(set(specs))
    out: dict[KernelSpec, np.ndarray] = {}
    by_dil: dict[tuple, list[KernelSpec]] = {}
    for s in specs:
        by_dil.setdefault(s.dilation, []).append(s)
    for group in by_dil.values():
        cover = covering_spec(group)
        big = neighbor_table(coords, cover)
        for s in group:
            out[s] = big if s == cover else sub_table(big, cover, s)
    return out


# --------------------------------------------------------------------------------------------
# Rulebooks


def _tile_pairs(in_rows: np.ndarray, out_rows: np.ndarray, kernel: np.ndarray, num_kernels: int,
                num_in: int, num_out: int, tile: int) -> HostRulebook:
    """Group pairs by kernel index and pad every group to a multiple of ``tile``."""
    if kernel.shape[0] > 1 and (kernel[1:] < kernel[:-1]).any():
        # stable sort of small integers: numpy radix-sorts 16-bit keys
        small = kernel.astype(np.uint16) if num_kernels <= 1 << 16 else kernel
        order = np.argsort(small, kind="stable")
        in_rows, out_rows, kernel = in_rows[order], out_rows[order], kernel[order]
    counts = np.bincount(kernel, minlength=num_kernels)
    tiles_per_k = -(-counts // tile)
    num_tiles = int(tiles_per_k.sum())
    start_pad = np.concatenate([[0], np.cumsum(tiles_per_k * tile)[:-1]])
    start_raw = np.concatenate([[0], np.cumsum(counts)[:-1]])
    dest = start_pad[kernel] + (np.arange(kernel.shape[0]) - start_raw[kernel])
    pos = np.tile(np.arange(tile, dtype=np.int64), num_tiles)
    flat_in = num_in + pos
    flat_out = num_out + pos
    flat_in[dest] = in_rows
    flat_out[dest] = out_rows
    tile_kernel = np.repeat(np.arange(num_kernels), tiles_per_k)
    return HostRulebook(in_rows=flat_in.reshape(num_tiles, tile).astype(np.int32),
                        out_rows=flat_out.reshape(num_tiles, tile).astype(np.int32),
                        kernel=tile_kernel.astype(np.int32), num_pairs=int(kernel.shape[0]))


def subm_rulebook(table: np.ndarray, spec: KernelSpec, tile: int = DEFAULT_TILE) -> HostRulebook:
    """Rulebook of a submanifold convolution from its neighbour table, centre offset excluded
    (the device operator applies the centre tap as one dense matmul)."""
    kvol, n = table.shape
    groups_in, groups_out = [], []
    for k in range(kvol):
        if k == spec.center:
            groups_in.append(np.zeros(0, np.int32))
            groups_out.append(np.zeros(0, np.int32))
            continue
        row = table[k]
        js = np.flatnonzero(row >= 0)
        groups_in.append(row[js])
        groups_out.append(js)
    return _tile_groups(groups_in, groups_out, n, n, tile)


def _tile_groups(groups_in: Sequence[np.ndarray], groups_out: Sequence[np.ndarray],
                 num_in: int, num_out: int, tile: int) -> HostRulebook:
    """:func:`_tile_pairs` for pairs already split by kernel index (``groups_*[k]``)."""
    counts = np.array([g.shape[0] for g in groups_out], np.int64)
    tiles_per_k = -(-counts // tile)
    num_tiles = int(tiles_per_k.sum())
    pos = np.arange(num_tiles * tile, dtype=np.int32) % np.int32(tile)
    flat_in = pos + np.int32(num_in)
    flat_out = pos + np.int32(num_out)
    start = 0
    for k, c in enumerate(counts.tolist()):
        if c:
            flat_in[start:start + c] = groups_in[k]
            flat_out[start:start + c] = groups_out[k]
        start += int(tiles_per_k[k]) * tile
    tile_kernel = np.repeat(np.arange(len(groups_out), dtype=np.int32), tiles_per_k)
    return HostRulebook(in_rows=flat_in.reshape(num_tiles, tile),
                        out_rows=flat_out.reshape(num_tiles, tile),
                        kernel=tile_kernel.astype(np.int32), num_pairs=int(counts.sum()))


def subm_rulebooks(coords: np.ndarray, specs: Sequence[KernelSpec],
                   tile: int = DEFAULT_TILE) -> dict[KernelSpec, HostRulebook]:
    """``{s: subm_rulebook(neighbor_tables(coords, specs)[s], s, tile)}`` without building the
    ``[K, N]`` tables: the pairs of every kernel index come straight from the neighbour search
    of the covering window (one search per dilation) and are shared by the smaller windows."""
    coords = _check_coords(coords)
    n = coords.shape[0]
    specs = sorted(set(specs))
    by_dil: dict[tuple, list[KernelSpec]] = {}
    for s in specs:
        by_dil.setdefault(s.dilation, []).append(s)
    out: dict[KernelSpec, HostRulebook] = {}
    for group in by_dil.values():
        cover = covering_spec(group)
        offsets = cover.offsets()
        index = _KeyIndex(coords, np.abs(offsets).max(axis=0))
        order = index.order.astype(np.int32)
        ident = _identity(order)
        kvol = cover.volume
        g_in: list = [None] * kvol
        g_out: list = [None] * kvol
        for k, i, nb in _window_hits(index, cover):
            i = i.astype(np.int32)
            nb = nb.astype(np.int32)
            if ident:
                g_in[k], g_out[k] = nb, i                     # out = i ascending
                g_in[kvol - 1 - k], g_out[kvol - 1 - k] = i, nb  # out = nb ascending
            else:
                oi, onb = order[i], order[nb]
                s1 = np.argsort(oi, kind="stable")
                g_in[k], g_out[k] = onb[s1], oi[s1]
                s2 = np.argsort(onb, kind="stable")
                g_in[kvol - 1 - k], g_out[kvol - 1 - k] = oi[s2], onb[s2]
        empty = np.zeros(0, np.int32)
        pos_in_cover = {tuple(o): i for i, o in enumerate(offsets.tolist())}
        for s in group:
            idx = [pos_in_cover[tuple(o)] for o in s.offsets().tolist()]
            gi = [empty if (j == s.center or g_in[c] is None) else g_in[c] for j, c in enumerate(idx)]
            go = [empty if (j == s.center or g_out[c] is None) else g_out[c] for j, c in enumerate(idx)]
            out[s] = _tile_groups(gi, go, n, n, tile)
    return out


def downsample(coords: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stride-2 kernel-2 map: coarse coordinates, each fine voxel's coarse row and kernel
    index ``(c0 % 2) * 4 + (c1 % 2) * 2 + c2 % 2``. Coarse voxels are sorted by (frame, c0, c1, c2).
    """
    coords = _check_coords(coords)
    coarse = np.concatenate([coords[:, :1], np.floor_divide(coords[:, 1:], 2)], axis=1)
    # linear int64 keys (monotone in (frame, c0, c1, c2)) instead of np.unique(axis=0)
    lo = coarse.min(axis=0)
    ext = coarse.max(axis=0) - lo + 1
    if float(np.prod(ext.astype(np.float64))) >= 2.0**62:
        raise TableError(f"coordinate extent {ext.tolist()} overflows int64 keys")
    mult = np.array([ext[1] * ext[2] * ext[3], ext[2] * ext[3], ext[3], 1], np.int64)
    keys = (coarse - lo) @ mult
    _, first, parent = np.unique(keys, return_index=True, return_inverse=True)
    uniq = coarse[first]
    rem = np.mod(coords[:, 1:], 2)
    kidx = rem[:, 0] * 4 + rem[:, 1] * 2 + rem[:, 2]
    return uniq.astype(np.int32), parent.reshape(-1).astype(np.int32), kidx.astype(np.int32)


def down_rulebook(parent: np.ndarray, kidx: np.ndarray, num_fine: int, num_coarse: int,
                  tile: int = DEFAULT_TILE) -> HostRulebook:
    """Rulebook fine -> coarse of the stride-2 kernel-2 convolution (8 kernel indices).
    The inverse convolution uses the same rulebook with input and output swapped."""
    fine = np.arange(parent.shape[0], dtype=np.int64)
    return _tile_pairs(fine, parent.astype(np.int64), kidx.astype(np.int64), 8,
                       num_fine, num_coarse, tile)

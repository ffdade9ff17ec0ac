"""Neighbour tables and rulebooks built on the device: a jit/vmap-compatible twin of the host
builder (:mod:`sfpnet_jax.sparse.tables` + :func:`sfpnet_jax.sparse.batch.build_batch`).

Static shapes throughout: the caller fixes every capacity up front (:class:`TableCapacities`:
voxel rows per level, tiles per rulebook), and the builder reports what the frames actually
needed (:class:`TableReport`), so an overflow is a flag the host turns into the same
:class:`~sfpnet_jax.sparse.capacity.CapacityError` as the host builder's, never a silent
truncation. The output is the host builder's, array for array: the same voxels per level in
the same order, and the same (kernel index, input row, output row) pairs in the same tiles.

The method (the sorting-based map search of Minuet rather than a hash table):

* Coordinates ``(frame, c0, c1, c2)`` are packed into two int32 words, ``hi = frame * R0 + c0``
  and ``lo = c1 * R2 + c2`` (relative to the level's minimum, ``c2`` with a margin of the
  largest kernel radius), so lexicographic order on ``(hi, lo)`` is the host's (frame, c0, c1,
  c2) order and no 64-bit integers are needed (JAX runs in 32 bits by default). An extent that
  does not fit 31 bits is reported (``extent_ok``), as the host reports an int64 overflow.
* Each level's voxels are sorted once (``lax.sort`` on the two key words); rows *are* sorted
  positions, as on the host.
* Neighbour search per kernel column: the offsets of one ``(o0, o1)`` column differ only in
  ``c2``, so their keys are consecutive in the sorted array. One lexicographic binary search
  per (voxel, column) finds the first candidate, and the next ``span`` sorted keys are the only
  other candidates: ``k0 * k1`` searches per voxel instead of ``k0 * k1 * k2``. Smaller kernels
  of the same dilation reuse the rows of the covering kernel's table.
* A rulebook is a stable compaction of the table's rows: per kernel index, a running count of
  hits gives each pair its slot in the kernel's tiles (``cumsum``), then one scatter writes the
  pairs. The stride-2 map is a sort of the halved coordinates, a segmented ``unique``
  (adjacent differences + ``cumsum``), and the same compaction over the 8 kernel indices.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from sfpnet_jax.sparse.capacity import CapacityError, CapacityPolicy
from sfpnet_jax.sparse.ops import Rulebook
from sfpnet_jax.sparse.tables import DEFAULT_TILE, KernelSpec, TableError, covering_spec

__all__ = ["TableCapacities", "TableReport", "assemble_batch", "assemble_voxel_batch",
           "build_batch_on_device", "build_levels", "capacities_for", "check_report", "count_tables",
           "grown_capacities", "report_fits", "report_vector"]

_INT32_MAX = np.iinfo(np.int32).max


def capacities_for(kernels: Sequence[Sequence[KernelSpec]], voxels: Sequence[int],
                   tiles: Sequence[int], tile: int) -> "TableCapacities":
    """:class:`TableCapacities` from flat tile counts in the export layout's order (per level:
    its kernels sorted, then the stride-2 map but at the last level)."""
    specs = _level_specs(kernels)
    flat = list(tiles)
    subm, down = [], []
    for li, lv in enumerate(specs):
        subm.append(tuple((s, int(flat.pop(0))) for s in lv))
        if li + 1 < len(specs):
            down.append(int(flat.pop(0)))
    if flat:
        want = sum(map(len, specs)) + len(specs) - 1
        raise ValueError(f"capacities_for: {len(tiles)} tile counts for {want} rulebooks")
    return TableCapacities(voxels=tuple(int(v) for v in voxels), subm_tiles=tuple(subm),
                           down_tiles=tuple(down), tile=int(tile))


def report_vector(report: TableReport) -> jax.Array:
    """The report as one int32 vector: voxels per level, then tiles per rulebook in the export
    layout's order (:func:`capacities_for`), then ``extent_ok`` and ``duplicates`` (0/1)."""
    parts = [report.num_voxels]
    for li, tiles in enumerate(report.subm_tiles):
        parts.append(jnp.asarray(tiles, jnp.int32).reshape(-1))
        if li < report.down_tiles.shape[0]:
            parts.append(report.down_tiles[li:li + 1])
    parts.append(jnp.stack([report.extent_ok, report.duplicates]).astype(jnp.int32))
    return jnp.concatenate([jnp.asarray(p, jnp.int32).reshape(-1) for p in parts])


def _level_specs(kernels: Sequence[Sequence[KernelSpec]]) -> tuple[tuple[KernelSpec, ...], ...]:
    return tuple(tuple(sorted(set(k))) for k in kernels)


@dataclasses.dataclass(frozen=True)
class TableCapacities:
    """Static capacities of a device-built batch (hashable: a ``jit`` static argument).

    voxels: rows per level, finest first.
    subm_tiles: per level, ``(spec, tiles)`` for each submanifold kernel (sorted by spec).
    down_tiles: tiles of the stride-2 map of each level but the last.
    tile: pairs per tile.
    """

    voxels: tuple[int, ...]
    subm_tiles: tuple[tuple[tuple[KernelSpec, int], ...], ...]
    down_tiles: tuple[int, ...]
    tile: int = DEFAULT_TILE

    def __post_init__(self):
        if len(self.subm_tiles) != len(self.voxels) or len(self.down_tiles) != len(self.voxels) - 1:
            raise ValueError("TableCapacities: one voxel capacity and one list of kernel tiles per level, "
                             "one down-map tile count per level but the last")
        if min(self.voxels) < 1 or self.tile < 1:
            raise ValueError(f"TableCapacities: capacities must be positive, got {self.voxels}, tile {self.tile}")

    @property
    def kernels(self) -> tuple[tuple[KernelSpec, ...], ...]:
        return tuple(tuple(s for s, _ in lv) for lv in self.subm_tiles)

    @classmethod
    def uniform(cls, kernels: Sequence[Sequence[KernelSpec]], voxels: int, tiles: int,
                tile: int = DEFAULT_TILE) -> "TableCapacities":
        """The same row capacity at every level and the same tile count for every rulebook."""
        specs = _level_specs(kernels)
        return cls(voxels=(int(voxels),) * len(specs),
                   subm_tiles=tuple(tuple((s, int(tiles)) for s in lv) for lv in specs),
                   down_tiles=(int(tiles),) * (len(specs) - 1), tile=int(tile))

    @classmethod
    def of_batch(cls, batch) -> "TableCapacities":
        """The capacities of a :class:`~sfpnet_jax.sparse.batch.SparseBatch` (its shapes)."""
        levels = batch.levels
        tile = None
        subm = []
        for lv in levels:
            row = []
            for s in sorted(lv.rulebooks):
                rb = lv.rulebooks[s]
                row.append((s, int(np.shape(rb.kernel)[-1])))
                tile = int(np.shape(rb.in_rows)[-1])
            subm.append(tuple(row))
        down = tuple(int(np.shape(lv.down.kernel)[-1]) for lv in levels[:-1])
        if tile is None and levels[0].down is not None:
            tile = int(np.shape(levels[0].down.in_rows)[-1])
        return cls(voxels=tuple(int(np.shape(lv.valid)[-1]) for lv in levels), subm_tiles=tuple(subm),
                   down_tiles=down, tile=tile or DEFAULT_TILE)

    @classmethod
    def from_report(cls, report: "TableReport", kernels: Sequence[Sequence[KernelSpec]],
                    policy: CapacityPolicy = CapacityPolicy(), tile: int = DEFAULT_TILE) -> "TableCapacities":
        """The capacities the host builder would choose (``policy``) for the counts of ``report``
        (of one unbatched build)."""
        specs = _level_specs(kernels)
        nv = np.asarray(report.num_voxels).reshape(-1)
        st = [np.asarray(t).reshape(-1) for t in report.subm_tiles]
        dt = np.asarray(report.down_tiles).reshape(-1)
        return cls(voxels=tuple(policy.voxels(int(n)) for n in nv),
                   subm_tiles=tuple(tuple((s, policy.tiles(int(t))) for s, t in zip(lv, st[li]))
                                    for li, lv in enumerate(specs)),
                   down_tiles=tuple(policy.tiles(int(t)) for t in dt), tile=int(tile))


@struct.dataclass
class TableReport:
    """What the frames needed (int32 device scalars or, under ``vmap``, vectors).

    num_voxels: [L] rows per level; subm_tiles: per level, [K_l] tiles per kernel (sorted by
    spec); down_tiles: [L - 1] tiles per stride-2 map; extent_ok: coordinates fit the 31-bit keys;
    duplicates: the level-0 input holds the same voxel twice.
    """

    num_voxels: jax.Array
    subm_tiles: tuple
    down_tiles: jax.Array
    extent_ok: jax.Array
    duplicates: jax.Array


def check_report(report: TableReport, capacities: TableCapacities, where: str = "batch") -> None:
    """Raise the host builder's errors for a device build: :class:`TableError` for coordinates
    it cannot key or duplicate voxels, :class:`CapacityError` naming the level and the kernel
    when a count exceeds its capacity. Host-side (reads the report's values)."""
    report = jax.device_get(report)
    if not np.all(report.extent_ok):
        raise TableError(f"{where}: coordinate extent overflows the 31-bit keys of the device "
                         "table builder (use tables='host' or a coarser voxel size)")
    if np.any(report.duplicates):
        raise TableError(f"{where}: coords contain duplicate voxels")
    nv = np.asarray(report.num_voxels)
    for li, cap in enumerate(capacities.voxels):
        need = int(np.max(nv[..., li]))
        if need > cap:
            raise CapacityError(f"{where}: level {li} has {need} voxels, capacity {cap}")
    for li, row in enumerate(capacities.subm_tiles):
        tiles = np.asarray(report.subm_tiles[li])
        for ki, (spec, cap) in enumerate(row):
            need = int(np.max(tiles[..., ki]))
            if need > cap:
                raise CapacityError(f"{where}: level {li} kernel {spec.name} needs {need} rulebook tiles, "
                                    f"capacity {cap}")
    dt = np.asarray(report.down_tiles)
    for li, cap in enumerate(capacities.down_tiles):
        need = int(np.max(dt[..., li]))
        if need > cap:
            raise CapacityError(f"{where}: the stride-2 map of level {li} needs {need} tiles, capacity {cap}")


# --------------------------------------------------------------------------------------------
# Keys


@dataclasses.dataclass(frozen=True)
class _Encoding:
    """Packing of (frame, c0, c1, c2) into (hi, lo) int32 words for one level (traced values)."""

    lo0: jax.Array   # per-axis minima over valid rows, [3]
    ext: jax.Array   # per-axis extents, [3]
    margin: int      # margin on c2 (largest kernel radius along c2 at this level)
    ok: jax.Array    # bool: the packing fits int32

    @property
    def r2(self):
        return self.ext[2] + 2 * self.margin

    def keys(self, frame, c, valid):
        """Keys of rows (frame [N], c [N, 3]); invalid rows get the maximum key (sorted last)."""
        rel = c - self.lo0
        hi = frame * self.ext[0] + rel[:, 0]
        lo = rel[:, 1] * self.r2 + rel[:, 2] + self.margin
        return jnp.where(valid, hi, _INT32_MAX), jnp.where(valid, lo, _INT32_MAX)


def _encoding(coords: jax.Array, valid: jax.Array, margin: int, num_frames: int) -> _Encoding:
    c = coords[:, 1:]
    big = jnp.int32(_INT32_MAX)
    any_valid = valid.any()
    lo0 = jnp.where(any_valid, jnp.min(jnp.where(valid[:, None], c, big), axis=0), 0)
    hi0 = jnp.where(any_valid, jnp.max(jnp.where(valid[:, None], c, -big), axis=0), 0)
    # extents in int32 can overflow for absurd coordinates: check in float32 first (a relative
    # error of 1e-7 cannot hide an extent near 2**31), then exactly in integers
    ext_f = hi0.astype(jnp.float32) - lo0.astype(jnp.float32) + 1.0
    ext = jnp.where(ext_f < 2.0**30, hi0 - lo0 + 1, 1)
    r2 = ext[2] + 2 * margin
    frames = max(int(num_frames), 1)
    ok = (ext_f < 2.0**30).all()
    ok &= ~(valid & ((coords[:, 0] < 0) | (coords[:, 0] >= frames))).any()   # frame ids in range
    ok &= ext[0] <= (_INT32_MAX - 1) // frames
    ok &= ext[1] <= (_INT32_MAX - 1) // jnp.maximum(r2, 1)
    return _Encoding(lo0=lo0, ext=ext, margin=int(margin), ok=ok)


def _lower_bound(s_hi, s_lo, q_hi, q_lo, form: str = "auto"):
    """First sorted position whose key is >= the query's, lexicographic on (hi, lo).
    s_*: [N] sorted; q_*: any shape. ``ceil(log2(N + 1))`` halving steps: a loop on the CPU
    (XLA:CPU fuses unrolled steps into one kernel that recomputes each gather chain: measured 4x
    slower), unrolled elsewhere (XLA:GPU fuses them into a few kernels: 14 launches per search
    instead of 51 for a 16-step loop, deviceless H100)."""
    n = s_hi.shape[0]
    steps = max(1, math.ceil(math.log2(n + 1)))

    def step(_, bounds):
        lo, hi = bounds
        mid = (lo + hi) // 2
        midc = jnp.minimum(mid, n - 1)
        m_hi, m_lo = s_hi[midc], s_lo[midc]
        less = (m_hi < q_hi) | ((m_hi == q_hi) & (m_lo < q_lo))
        active = lo < hi
        return jnp.where(active & less, mid + 1, lo), jnp.where(active & ~less, mid, hi)

    bounds = (jnp.zeros(q_hi.shape, jnp.int32), jnp.full(q_hi.shape, n, jnp.int32))
    # inside shard_map (the train step's tables): the carry varies as the keys do
    from sfpnet_jax.sparse.lowering.common import vary_like  # noqa: PLC0415

    bounds = vary_like(bounds, s_hi, s_lo, q_hi, q_lo)

    def looped():
        return lax.fori_loop(0, steps, step, bounds)[0]

    def unrolled():
        b = bounds
        for i in range(steps):
            b = step(i, b)
        return b[0]

    if form == "loop":
        return looped()
    if form == "unrolled":
        return unrolled()
    return lax.platform_dependent(cpu=looped, default=unrolled)


_SEARCH_FORM: contextvars.ContextVar[str] = contextvars.ContextVar("search_form", default="auto")


@contextlib.contextmanager
def search_form(form: str):
    """Trace the binary searches as ``"loop"``, ``"unrolled"`` or ``"auto"`` (by platform, the
    default): converters that know no ``platform_index`` (jax2onnx) need one fixed form."""
    if form not in ("auto", "loop", "unrolled"):
        raise ValueError(f"search_form: expected auto, loop or unrolled, got {form!r}")
    token = _SEARCH_FORM.set(form)
    try:
        yield
    finally:
        _SEARCH_FORM.reset(token)


# --------------------------------------------------------------------------------------------
# Neighbour tables


def _neighbor_table(coords, valid, enc: _Encoding, cover: KernelSpec, form: str = "auto"):
    """[K, N] int32 neighbour table of ``cover`` (-1 where absent) of a sorted level."""
    n = coords.shape[0]
    frame, c = coords[:, 0], coords[:, 1:]
    s_hi, s_lo = enc.keys(frame, c, valid)
    k0, k1, k2 = cover.size
    d0, d1, d2 = cover.dilation
    r0, r1, r2 = k0 // 2, k1 // 2, k2 // 2
    span = d2 * (k2 - 1) + 1
    cols = np.array([(d0 * (a - r0), d1 * (b - r1)) for a in range(k0) for b in range(k1)], np.int32)
    o0 = jnp.asarray(cols[:, 0])[:, None]                       # [C, 1]
    o1 = jnp.asarray(cols[:, 1])[:, None]
    q0 = c[None, :, 0] + o0                                      # [C, N]
    q1 = c[None, :, 1] + o1
    q2 = c[None, :, 2] - r2 * d2
    rel0, rel1 = q0 - enc.lo0[0], q1 - enc.lo0[1]
    q_valid = valid[None, :] & (rel0 >= 0) & (rel0 < enc.ext[0]) & (rel1 >= 0) & (rel1 < enc.ext[1])
    q_hi = jnp.where(q_valid, frame[None, :] * enc.ext[0] + rel0, -1)
    q_lo = jnp.where(q_valid, rel1 * enc.r2 + (q2 - enc.lo0[2]) + enc.margin, -1)
    pos = _lower_bound(s_hi, s_lo, q_hi, q_lo, form)             # [C, N]
    rows = [jnp.full(q_hi.shape, -1, jnp.int32) for _ in range(k2)]
    for j in range(span):
        cand = pos + j
        candc = jnp.minimum(cand, n - 1)
        diff = s_lo[candc] - q_lo
        hit = q_valid & (cand < n) & (s_hi[candc] == q_hi) & (diff < span)
        for t in range(k2):
            if t * d2 >= j:       # the j-th candidate lies at least j keys past the first
                rows[t] = jnp.where(hit & (diff == t * d2), cand, rows[t])
    table = jnp.stack(rows, axis=1)                              # [C, k2, N]
    return table.reshape(k0 * k1 * k2, n)


# --------------------------------------------------------------------------------------------
# Compaction into tiles


def _ranks(mask):
    """Per kernel index (row of ``mask`` [K, N]): its pair count [K] and each pair's rank
    among them [K, N] (ascending ``j``)."""
    return mask.sum(axis=1, dtype=jnp.int32), jnp.cumsum(mask, axis=1, dtype=jnp.int32) - 1


def _compact(mask, in_rows, out_rows, num_tiles: int, tile: int, cap_in: int, cap_out: int, ranks=None):
    """Pairs ``(in_rows[k, j], out_rows[k, j])`` where ``mask[k, j]``, grouped by kernel index
    ``k`` in ascending ``j``, each group padded to whole tiles: the host's ``_tile_pairs`` /
    ``_tile_groups`` followed by ``fit_rulebook`` (sentinels ``cap + position``, padding tiles
    of kernel 0). ``ranks``: :func:`_ranks` of ``mask`` when already known. Returns the
    rulebook and the number of tiles the pairs need."""
    kvol, n = mask.shape
    counts, rank = _ranks(mask) if ranks is None else ranks
    tiles_k = (counts + (tile - 1)) // tile
    tile_end = jnp.cumsum(tiles_k)                               # [K]
    start = (tile_end - tiles_k) * tile
    slots = num_tiles * tile
    dest = jnp.where(mask, start[:, None] + rank, slots)          # out of range: dropped
    dest = jnp.where(dest < slots, dest, slots).reshape(-1)
    pos = jnp.arange(slots, dtype=jnp.int32) % tile
    flat_in = (cap_in + pos).at[dest].set(jnp.broadcast_to(in_rows, (kvol, n)).reshape(-1),
                                          mode="drop", unique_indices=True)
    flat_out = (cap_out + pos).at[dest].set(jnp.broadcast_to(out_rows, (kvol, n)).reshape(-1),
                                            mode="drop", unique_indices=True)
    needed = tile_end[-1]
    t = jnp.arange(num_tiles, dtype=jnp.int32)
    # the kernel index of tile t: how many kernels end at or before it (a compare-and-count,
    # [T, K], rather than searchsorted's loop: elementwise on accelerators and in ONNX)
    kernel = (tile_end[None, :] <= t[:, None]).sum(axis=1, dtype=jnp.int32)
    kernel = jnp.where(t < needed, kernel, 0)
    rb = Rulebook(in_rows=flat_in.reshape(num_tiles, tile), out_rows=flat_out.reshape(num_tiles, tile),
                  kernel=kernel)
    return rb, needed


def _subm_rulebooks(coords, valid, enc, specs_tiles, tile: int, count_only: bool, form: str = "auto"):
    """Rulebooks of one level's submanifold kernels: ``({spec: Rulebook}, [K] tiles needed)``."""
    n = coords.shape[0]
    specs = [s for s, _ in specs_tiles]
    by_dil: dict[tuple, list[KernelSpec]] = {}
    for s in specs:
        by_dil.setdefault(s.dilation, []).append(s)
    rbs, needed = {}, {}
    rows = jnp.arange(n, dtype=jnp.int32)
    for group in by_dil.values():
        cover = covering_spec(group)
        table = _neighbor_table(coords, valid, enc, cover, form)
        cover_mask = (table >= 0).at[cover.center].set(False)
        # a smaller window's rows are rows of the cover's table: the same pairs, so the same
        # counts and ranks (one cumsum per dilation, not one per kernel)
        counts, rank = _ranks(cover_mask)
        pos_in_cover = {tuple(o): i for i, o in enumerate(cover.offsets().tolist())}
        for s in group:
            idx = np.array([pos_in_cover[tuple(o)] for o in s.offsets().tolist()])
            if count_only:
                needed[s] = ((counts[idx] + (tile - 1)) // tile).sum()
                continue
            rbs[s], needed[s] = _compact(cover_mask[idx], table[idx], rows[None, :], dict(specs_tiles)[s], tile,
                                         n, n, ranks=(counts[idx], rank[idx]))
    return rbs, jnp.stack([needed[s] for s in specs]) if specs else jnp.zeros((0,), jnp.int32)


def _downsample(coords, valid, num_frames: int, cap_next: int, margin_next: int):
    """The stride-2 map of a sorted level: coarse coords [cap_next, 4] (sorted, padding frame
    -1), coarse validity, each fine row's coarse row and kernel index, the coarse count, and the
    coarse level's key encoding."""
    n = coords.shape[0]
    frame = coords[:, 0]
    coarse = jnp.floor_divide(coords[:, 1:], 2)
    kidx = (coords[:, 1] % 2) * 4 + (coords[:, 2] % 2) * 2 + coords[:, 3] % 2
    ccoords = jnp.concatenate([frame[:, None], coarse], axis=1)
    enc = _encoding(ccoords, valid, margin_next, num_frames)
    hi, lo = enc.keys(frame, coarse, valid)
    s_hi, s_lo, perm = lax.sort((hi, lo, jnp.arange(n, dtype=jnp.int32)), num_keys=2)
    s_valid = valid[perm]
    first = s_valid & jnp.concatenate([jnp.ones((1,), bool), (s_hi[1:] != s_hi[:-1]) | (s_lo[1:] != s_lo[:-1])])
    rank = jnp.cumsum(first, dtype=jnp.int32) - 1                 # coarse row of each sorted fine row
    m = first.sum(dtype=jnp.int32)
    parent = jnp.zeros((n,), jnp.int32).at[perm].set(rank, unique_indices=True)
    dest = jnp.where(first, rank, cap_next)
    init = jnp.zeros((cap_next, 4), jnp.int32).at[:, 0].set(-1)
    out = init.at[dest].set(ccoords[perm], mode="drop")
    out_valid = jnp.arange(cap_next) < m
    return out, out_valid, parent, kidx, m, enc


def _margin(specs: Sequence[KernelSpec]) -> int:
    return max([(s.size[2] // 2) * s.dilation[2] for s in specs], default=0)


def _sort_level0(coords, valid, num_frames: int, margin: int):
    """Sort the level-0 rows by (frame, c0, c1, c2): ``(sorted coords, sorted valid, order,
    duplicates, encoding)``; ``order[i]`` is the input row of sorted row ``i``."""
    n = coords.shape[0]
    enc = _encoding(coords, valid, margin, num_frames)
    hi, lo = enc.keys(coords[:, 0], coords[:, 1:], valid)
    s_hi, s_lo, order = lax.sort((hi, lo, jnp.arange(n, dtype=jnp.int32)), num_keys=2)
    s_valid = valid[order]
    dup = (s_valid[1:] & (s_hi[1:] == s_hi[:-1]) & (s_lo[1:] == s_lo[:-1])).any() if n > 1 else jnp.bool_(False)
    s_coords = jnp.where(s_valid[:, None], coords[order], jnp.array([-1, 0, 0, 0], jnp.int32))
    return s_coords, s_valid, order, dup, enc


def _build(coords, valid, capacities: TableCapacities, num_frames: int, count_only: bool,
           form: str | None = None):
    from sfpnet_jax.sparse.batch import Level   # batch.py imports this module lazily

    form = _SEARCH_FORM.get() if form is None else form

    coords = jnp.asarray(coords, jnp.int32)
    valid = jnp.asarray(valid, bool)
    tile = capacities.tile
    specs = capacities.kernels
    cap0 = capacities.voxels[0]
    if coords.shape != (cap0, 4) or valid.shape != (cap0,):
        raise ValueError(f"device tables: coords must be [{cap0}, 4] and valid [{cap0}] (the level-0 "
                         f"capacity), got {coords.shape} and {valid.shape}")
    coords, valid, order, dup, enc = _sort_level0(coords, valid, num_frames, _margin(specs[0]))
    ok = enc.ok
    levels, num_voxels, subm_tiles, down_tiles = [], [], [], []
    n_level = valid.sum(dtype=jnp.int32)
    for li, specs_tiles in enumerate(capacities.subm_tiles):
        cap = capacities.voxels[li]
        rbs, needed = _subm_rulebooks(coords, valid, enc, specs_tiles, tile, count_only, form)
        num_voxels.append(n_level)
        subm_tiles.append(needed)
        down = None
        if li + 1 < len(capacities.voxels):
            cap_next = capacities.voxels[li + 1] if not count_only else cap
            nxt, nxt_valid, parent, kidx, m, enc_next = _downsample(
                coords, valid, num_frames, cap_next, _margin(specs[li + 1]))
            mask = valid[None, :] & (kidx[None, :] == jnp.arange(8, dtype=jnp.int32)[:, None])
            fine = jnp.arange(cap, dtype=jnp.int32)[None, :]
            if count_only:
                counts = mask.sum(axis=1, dtype=jnp.int32)
                down_tiles.append(((counts + (tile - 1)) // tile).sum())
            else:
                down, need = _compact(mask, fine, parent[None, :], capacities.down_tiles[li], tile,
                                      cap, cap_next)
                down_tiles.append(need)
            ok &= enc_next.ok
        if not count_only:
            sample_id = jnp.where(valid, coords[:, 0], num_frames).astype(jnp.int32)
            levels.append(Level(coords=coords, valid=valid, sample_id=sample_id, rulebooks=rbs, down=down))
        if li + 1 < len(capacities.voxels):
            coords, valid, enc, n_level = nxt, nxt_valid, enc_next, m
    report = TableReport(num_voxels=jnp.stack(num_voxels), subm_tiles=tuple(subm_tiles),
                         down_tiles=jnp.stack(down_tiles) if down_tiles else jnp.zeros((0,), jnp.int32),
                         extent_ok=ok, duplicates=dup)
    return tuple(levels), order, report


def build_levels(coords: jax.Array, valid: jax.Array, capacities: TableCapacities,
                 num_frames: int = 1):
    """Every level of a batch from its level-0 voxels, on the device (jit/vmap-compatible).

    Args:
      coords: [N0, 4] int32 ``(frame, c0, c1, c2)`` rows in any order, ``N0 = capacities.voxels[0]``.
      valid: [N0] bool, which rows are voxels (the rest is padding, any coordinates).
      capacities: static capacities (:class:`TableCapacities`).
      num_frames: static number of frame slots (``sample_id`` of padding rows).

    Returns ``(levels, order, report)``: the :class:`~sfpnet_jax.sparse.batch.Level` tuple of
    :func:`~sfpnet_jax.sparse.batch.build_batch`; ``order`` [N0], the input row of each level-0
    row (level 0 is sorted by (frame, c0, c1, c2): gather the features with it); and the
    :class:`TableReport` that :func:`check_report` turns into errors. On overflow the arrays
    are well-formed but incomplete, so a caller must check the report before using them.
    """
    return _build(coords, valid, capacities, int(num_frames), count_only=False)


def count_tables(coords: jax.Array, valid: jax.Array, capacities: TableCapacities,
                 num_frames: int = 1) -> TableReport:
    """Only the :class:`TableReport` of :func:`build_levels` (no rulebook is written). Every
    coarser level is searched at the level-0 capacity, an upper bound of its voxels, so the
    counts are exact whatever ``capacities.voxels[1:]`` and the tile counts are."""
    return _build(coords, valid, capacities, int(num_frames), count_only=True)[2]




# --------------------------------------------------------------------------------------------
# The batch


def assemble_batch(coords, valid, feats, xyz, labels, point_rows, point_labels, point_sample, *,
                   capacities: TableCapacities, num_frames: int, ignore_label: int = 255):
    """A :class:`~sfpnet_jax.sparse.batch.SparseBatch` from padded, unsorted level-0 voxels,
    on the device (jitted; the binary searches in the form of :func:`search_form`).

    coords [N0, 4] int32 (frame, c0, c1, c2), valid [N0] bool, feats [N0, F], xyz [N0, 3],
    labels [N0] int32 or None; point_rows [P] int32 (each point's input row, ``N0`` for padding
    points), point_labels [P] or None, point_sample [P] or None (all three None: no points).
    Returns ``(batch, report, order)``; ``order`` [N0]: the input row of each level-0 row.
    Check the report (:func:`check_report`) before using the batch.
    """
    return _assemble_jit(coords, valid, feats, xyz, labels, point_rows, point_labels, point_sample,
                         capacities=capacities, num_frames=num_frames, ignore_label=ignore_label,
                         form=_SEARCH_FORM.get())


@functools.partial(jax.jit, static_argnames=("capacities", "num_frames", "ignore_label", "form"))
def _assemble_jit(coords, valid, feats, xyz, labels, point_rows, point_labels, point_sample, *,
                  capacities: TableCapacities, num_frames: int, ignore_label: int, form: str):
    from sfpnet_jax.sparse.batch import SparseBatch

    levels, order, report = _build(coords, valid, capacities, num_frames, count_only=False, form=form)
    cap0 = capacities.voxels[0]
    ok = levels[0].valid
    feats = jnp.where(ok[:, None], jnp.asarray(feats, jnp.float32)[order], 0.0)
    xyz = jnp.where(ok[:, None], jnp.asarray(xyz, jnp.float32)[order], 0.0)
    if labels is not None:
        labels = jnp.where(ok, jnp.asarray(labels, jnp.int32)[order], ignore_label)
    point_voxel = None
    if point_rows is not None:
        rank = jnp.zeros((cap0,), jnp.int32).at[order].set(jnp.arange(cap0, dtype=jnp.int32),
                                                           unique_indices=True)
        rows = jnp.asarray(point_rows, jnp.int32)
        point_voxel = jnp.where(rows < cap0, rank[jnp.minimum(rows, cap0 - 1)], cap0)
    batch = SparseBatch(feats=feats, labels=labels, levels=levels, xyz=xyz, point_voxel=point_voxel,
                        point_labels=point_labels, point_sample=point_sample, num_frames=num_frames)
    return batch, report, order


def build_batch_on_device(coords: np.ndarray, feats: np.ndarray, xyz: np.ndarray,
                          labels: np.ndarray | None, kernels: Sequence[Sequence[KernelSpec]], *,
                          num_frames: int, policy: CapacityPolicy = CapacityPolicy(),
                          tile: int = DEFAULT_TILE, ignore_label: int = 255,
                          point_rows=None, point_labels=None,
                          capacities: TableCapacities | None = None, where: str = "batch"):
    """The device path of :func:`~sfpnet_jax.sparse.batch.build_batch` (which validates the
    frames and calls this): ``coords`` [V, 4] (frame, c0, c1, c2) of all frames, unsorted."""
    from sfpnet_jax.sparse.batch import pad_points, pad_voxels

    n0 = coords.shape[0]
    if capacities is None:
        cap0 = policy.voxels(n0)
        probe = TableCapacities.uniform(kernels, cap0, 1, tile)
        args = _padded_voxels(coords, cap0)
        report = jax.jit(count_tables, static_argnums=(2, 3))(*args, probe, num_frames)
        check_report(report, dataclasses.replace(probe, subm_tiles=tuple(
            tuple((s, _INT32_MAX) for s, _ in lv) for lv in probe.subm_tiles),
            down_tiles=(_INT32_MAX,) * len(probe.down_tiles)), where)
        capacities = TableCapacities.from_report(report, kernels, policy, tile)
    elif capacities.kernels != _level_specs(kernels):
        raise ValueError(f"build_batch: capacities are for kernels {capacities.kernels}, the batch "
                         f"asks for {_level_specs(kernels)}")
    cap0 = capacities.voxels[0]
    if n0 > cap0:
        raise CapacityError(f"{where}: {n0} voxels, level-0 capacity {cap0}")
    pc, pvalid = _padded_voxels(coords, cap0)
    pf, px, pl = pad_voxels(feats, xyz, labels, cap0, ignore_label)
    prow = plab = psample = None
    if point_rows is not None:
        rows, frame = point_rows
        prow, plab, psample = pad_points(rows, frame, point_labels, policy.points(rows.shape[0]), cap0,
                                         num_frames, ignore_label)
    batch, report, _ = assemble_batch(pc, pvalid, pf, px, pl, prow, plab, psample, capacities=capacities,
                                   num_frames=int(num_frames), ignore_label=int(ignore_label))
    check_report(report, capacities, where)
    return batch


def report_fits(report: TableReport, capacities: TableCapacities) -> jax.Array:
    """Whether a build at ``capacities`` is complete (bool, traced): every count within its
    capacity, the keys' extent fits, no duplicate voxels. What a step checks before using the
    batch (:func:`check_report` is the host's version, with the errors)."""
    vec = report_vector(report)
    caps = jnp.asarray(capacity_vector(capacities), jnp.int32)
    n = caps.shape[0]
    return jnp.all(vec[:n] <= caps) & (vec[n] == 1) & (vec[n + 1] == 0)


def capacity_vector(capacities: TableCapacities) -> tuple[int, ...]:
    """The capacities in :func:`report_vector`'s order (voxels per level, tiles per rulebook)."""
    flat = list(capacities.voxels)
    for li, row in enumerate(capacities.subm_tiles):
        flat += [t for _, t in row]
        if li < len(capacities.down_tiles):
            flat.append(capacities.down_tiles[li])
    return tuple(int(x) for x in flat)


def grown_capacities(capacities: TableCapacities, needs: np.ndarray,
                     policy: CapacityPolicy = CapacityPolicy()) -> TableCapacities:
    """``capacities`` grown to hold ``needs`` (a :func:`report_vector`, e.g. the maximum over
    devices), each grown dimension to the policy's capacity for its count; never smaller. A
    :class:`TableError` for what no capacity fixes (key extent, duplicates)."""
    needs = np.asarray(needs).reshape(-1)
    nl = len(capacities.voxels)
    cur = capacity_vector(capacities)
    n = len(cur)
    if needs.shape[0] != n + 2:
        raise ValueError(f"grown_capacities: {needs.shape[0]} counts for {n} capacities + 2 flags")
    if not needs[n]:
        raise TableError("coordinate extent overflows the 31-bit keys of the device table builder "
                         "(use tables='host' or a coarser voxel size)")
    if needs[n + 1]:
        raise TableError("the batch holds duplicate voxels")
    new = [c if int(x) <= c else (policy.voxels(int(x)) if i < nl else policy.tiles(int(x)))
           for i, (x, c) in enumerate(zip(needs[:n], cur))]
    return capacities_for(capacities.kernels, new[:nl], new[nl:], capacities.tile)


def assemble_voxel_batch(batch, capacities: TableCapacities, ignore_label: int = 255):
    """``(SparseBatch, TableReport)`` of a :class:`~sfpnet_jax.sparse.batch.VoxelBatch` (one
    device's, no device axis), its tables built at ``capacities`` (inside jit: the step's
    batch). Check :func:`report_fits` before trusting the batch."""
    if batch.capacity != capacities.voxels[0]:
        raise ValueError(f"assemble_voxel_batch: {batch.capacity} level-0 rows, capacities hold "
                         f"{capacities.voxels[0]}")
    out, report, _ = assemble_batch(batch.coords, batch.valid, batch.feats, batch.xyz, batch.labels,
                                    batch.point_rows, batch.point_labels, batch.point_sample,
                                    capacities=capacities, num_frames=batch.num_frames,
                                    ignore_label=ignore_label)
    return out, report


def _padded_voxels(coords: np.ndarray, cap0: int):
    n0 = coords.shape[0]
    pc = np.zeros((cap0, 4), np.int32)
    pc[:n0] = coords
    valid = np.zeros(cap0, bool)
    valid[:n0] = True
    return pc, valid

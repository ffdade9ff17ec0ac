"""Host side of an exported SFPNet (NumPy only: no Flax, no model code, no config system).

A frame ``[P, 3 + F]`` is voxelized (mean features, as evaluation does), the neighbour tables
and rulebooks of every level are built with the library's own code
(:mod:`sfpnet_jax.sparse.voxelize`, :mod:`sfpnet_jax.sparse.tables`), and the result is padded
to the fixed shapes of one **capacity bucket** of the exported program.

The program's positional inputs (:func:`pack`), in this order:

* ``feats [V0, F]`` float32 voxel features, ``xyz [V0, 3]`` float32 clamped voxel positions;
* ``counts [L]`` int32: the real voxels of each level (rows past it are padding);
* for each level, for each submanifold kernel of :attr:`Layout.kernels` (sorted), the
  rulebook ``in_rows [T, tile]``, ``out_rows [T, tile]``, ``kernel [T]`` (int32); then, except
  at the last level, the stride-2 rulebook to the next level (same three arrays);
* ``point_voxel [P_cap]`` int32: the level-0 row of every point (padding points: ``V0``).

An export with **device tables** (``tables="device"``, :data:`TABLES`) builds the tables inside
its program (:mod:`sfpnet_jax.sparse.device_tables`), so the host only voxelizes and pads
(:func:`prepare_points`, :func:`pack_voxels`); its inputs are ``coords [V0, 3]`` int32 (the
voxelizer's order), ``num_voxels []`` int32, ``feats [V0, F]``, ``xyz [V0, 3]`` and
``point_voxel [P_cap]`` (each point's row in that order), and it returns a third output,
``needs`` int32 (:func:`needs_overflow`: what the frame needed of each capacity; a frame that
overflowed its bucket is run again in a larger one).

An export **from points** (``tables="points"``) voxelizes inside its program as well
(:mod:`sfpnet_jax.sparse.device_voxelize`): the host only checks and pads the raw points
(:func:`prepare_raw`, :func:`pack_points`). Its inputs are ``points [P_cap, 3 + F]`` float32
and ``num_points []`` int32; it returns ``voxel_logits`` (the voxelizer's sorted order),
``point_labels``, ``needs`` (its first count the frame's level-0 voxels) and ``point_voxel
[P_cap]`` (each point's voxel row: what per-point probabilities need).

Rulebook padding follows :mod:`sfpnet_jax.sparse.capacity` (sentinel rows ``capacity + p``
for padding pairs at tile position ``p``, padding tiles of sentinels only), so a bucket's
arrays are what :func:`~sfpnet_jax.sparse.batch.build_batch` would give with those capacities.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

import numpy as np

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.sparse import tables
from sfpnet_jax.sparse.tables import KernelSpec
from sfpnet_jax.sparse.voxelize import voxelize

__all__ = ["Layout", "Bucket", "Prepared", "PreparedVoxels", "PreparedPoints", "BucketError",
           "BucketRatios", "TABLES", "DEVICE_TABLES", "prepare", "prepare_voxels", "prepare_points", "prepare_raw",
           "pack", "pack_voxels", "pack_points", "choose_bucket",
           "input_names", "buckets_from_ratios", "needs_overflow"]

TABLES = ("host", "device", "points")
"""Where an export's neighbour tables are built, and so what its program takes: ``host``
(NumPy; the tables are inputs of the program), ``device`` (inside the program, from padded
voxels) or ``points`` (inside the program, from padded raw points it voxelizes itself)."""

DEVICE_TABLES = ("device", "points")
"""The forms whose program builds its tables (and reports ``needs``)."""


class BucketError(UserInputError):
    """A frame does not fit any capacity bucket of the export (no silent truncation)."""


def _spec_json(s: KernelSpec) -> dict:
    return {"size": list(s.size), "dilation": list(s.dilation)}


@dataclasses.dataclass(frozen=True)
class Layout:
    """The static structure of the program's inputs: submanifold kernels per level (sorted),
    rulebook tile size and input channels (xyz first)."""

    kernels: tuple[tuple[KernelSpec, ...], ...]
    tile: int
    input_c: int

    @property
    def num_levels(self) -> int:
        return len(self.kernels)

    def to_json(self) -> dict:
        return {"kernels": [[_spec_json(s) for s in lvl] for lvl in self.kernels],
                "tile": self.tile, "input_c": self.input_c}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "Layout":
        kernels = tuple(tuple(sorted(KernelSpec(tuple(s["size"]), tuple(s["dilation"])) for s in lvl))
                        for lvl in d["kernels"])
        return cls(kernels=kernels, tile=int(d["tile"]), input_c=int(d["input_c"]))

    def rulebook_names(self) -> list[str]:
        """One name per rulebook, in input order (``l0/k3``, ..., ``l0/down``, ...)."""
        names = []
        for li, specs in enumerate(self.kernels):
            names += [f"l{li}/{s.name}" for s in specs]
            if li + 1 < self.num_levels:
                names.append(f"l{li}/down")
        return names


def input_names(layout: Layout, tables: str = "host") -> list[str]:
    """The names of the program's positional inputs (for ONNX graphs and error messages)."""
    if tables == "device":
        return ["coords", "num_voxels", "feats", "xyz", "point_voxel"]
    if tables == "points":
        return ["points", "num_points"]
    names = ["feats", "xyz", "counts"]
    for rb in layout.rulebook_names():
        names += [f"{rb}/in_rows", f"{rb}/out_rows", f"{rb}/kernel"]
    return names + ["point_voxel"]


@dataclasses.dataclass(frozen=True)
class Bucket:
    """Fixed shapes of one exported program: voxel rows per level, tiles per rulebook (in
    :meth:`Layout.rulebook_names` order) and point slots."""

    name: str
    voxels: tuple[int, ...]
    tiles: tuple[int, ...]
    points: int

    def to_json(self) -> dict:
        return {"name": self.name, "voxels": list(self.voxels), "tiles": list(self.tiles),
                "points": self.points}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "Bucket":
        return cls(name=str(d["name"]), voxels=tuple(int(v) for v in d["voxels"]),
                   tiles=tuple(int(t) for t in d["tiles"]), points=int(d["points"]))

    def overflow(self, prep: "Prepared", layout: Layout) -> str | None:
        """Why ``prep`` does not fit (the first dimension over capacity), None if it fits."""
        return self.overflow_of(prep.voxels, prep.tiles, prep.num_points, layout)

    def overflow_of(self, voxels: Sequence[int], tiles: Sequence[int], num_points: int,
                    layout: Layout) -> str | None:
        """:meth:`overflow` of counts: voxels per level, tiles per rulebook, points."""
        for li, (n, cap) in enumerate(zip(voxels, self.voxels)):
            if n > cap:
                return f"{n} voxels at level {li} > {cap}"
        for name, t, cap in zip(layout.rulebook_names(), tiles, self.tiles):
            if t > cap:
                return f"{t} rulebook tiles of {name} > {cap}"
        if num_points > self.points:
            return f"{num_points} points > {self.points}"
        return None


@dataclasses.dataclass
class Prepared:
    """One frame's host tables before padding (voxels sorted by coordinate, as ``build_batch``)."""

    name: str
    feats: np.ndarray                      # [V0, F] float32
    xyz: np.ndarray                        # [V0, 3] float32
    voxels: tuple[int, ...]                # real voxels per level
    rulebooks: list[tables.HostRulebook]   # in Layout.rulebook_names() order
    point_voxel: np.ndarray                # [P] int32 sorted level-0 row of every point

    @property
    def num_points(self) -> int:
        return int(self.point_voxel.shape[0])

    @property
    def tiles(self) -> tuple[int, ...]:
        return tuple(rb.num_tiles for rb in self.rulebooks)


def _check_frame(points: np.ndarray, input_c: int, where: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2:
        raise UserInputError(f"{where}: points must be a [P, {input_c}] array, got shape {points.shape}")
    if points.shape[0] == 0:
        raise UserInputError(f"{where}: empty frame (0 points)")
    if points.shape[1] != input_c:
        raise UserInputError(f"{where}: points have {points.shape[1]} channels, the exported model "
                             f"takes {input_c} (xyz first)")
    if not np.issubdtype(points.dtype, np.number):
        raise UserInputError(f"{where}: points must be numeric, got dtype {points.dtype}")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise UserInputError(f"{where}: {int(bad.sum())} point(s) have NaN/inf values "
                             f"(first at row {int(np.flatnonzero(bad)[0])})")
    return points


def prepare(points: np.ndarray, layout: Layout, *, voxel_size: float,
            point_range: Sequence[float] | None = None, where: str = "frame") -> Prepared:
    """Voxelize ``points [P, input_c]`` as evaluation does (mean features, xyz clamped to
    ``point_range``) and build every level's tables."""
    points = _check_frame(points, layout.input_c, where)
    v = voxelize(points, voxel_size, mode="mean", point_range=point_range or None, where=where)
    return prepare_voxels(v.coords, v.feats, v.xyz, v.inverse, layout, where=where)


def prepare_voxels(coords: np.ndarray, feats: np.ndarray, xyz: np.ndarray | None,
                   inverse: np.ndarray | None, layout: Layout, *, where: str = "frame") -> Prepared:
    """The tables of already voxelized input (``coords [V, 3]``; ``inverse`` default: one point
    per voxel, in input order)."""
    coords = np.asarray(coords)
    n0 = coords.shape[0]
    if coords.ndim != 2 or coords.shape[1] != 3 or n0 == 0:
        raise UserInputError(f"{where}: voxel coords must be non-empty [V, 3], got {coords.shape}")
    feats = np.asarray(feats, np.float32)
    xyz = feats[:, :3] if xyz is None else np.asarray(xyz, np.float32)
    inverse = np.arange(n0) if inverse is None else np.asarray(inverse, np.int64)
    c4 = np.concatenate([np.zeros((n0, 1), np.int64), coords.astype(np.int64)], 1)
    order = np.lexsort((c4[:, 3], c4[:, 2], c4[:, 1]))
    rank = np.empty(n0, np.int64)
    rank[order] = np.arange(n0)
    level = c4[order]
    voxels, rbs = [], []
    for li, specs in enumerate(layout.kernels):
        n = level.shape[0]
        voxels.append(n)
        hrbs = tables.subm_rulebooks(level, list(specs), layout.tile) if specs else {}
        rbs += [hrbs[s] for s in specs]
        if li + 1 < layout.num_levels:
            coarse, parent, kidx = tables.downsample(level)
            rbs.append(tables.down_rulebook(parent, kidx, n, coarse.shape[0], layout.tile))
            level = coarse.astype(np.int64)
    if (inverse < 0).any():
        raise UserInputError(f"{where}: {int((inverse < 0).sum())} point(s) have no voxel")
    return Prepared(name=where, feats=feats[order], xyz=xyz[order], voxels=tuple(voxels),
                    rulebooks=rbs, point_voxel=rank[inverse].astype(np.int32))


def _pad_rulebook(rb: tables.HostRulebook, tiles: int, tile: int, n_in: int, n_out: int,
                  cap_in: int, cap_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``rb`` re-homed to the capacities and padded to ``tiles`` tiles (as capacity.fit_rulebook)."""
    pos = np.arange(tile, dtype=np.int32)
    in_rows = np.empty((tiles, tile), np.int32)
    out_rows = np.empty((tiles, tile), np.int32)
    kernel = np.zeros(tiles, np.int32)
    t = rb.num_tiles
    if t:
        in_rows[:t] = np.where(rb.in_rows >= n_in, cap_in + pos, rb.in_rows)
        out_rows[:t] = np.where(rb.out_rows >= n_out, cap_out + pos, rb.out_rows)
        kernel[:t] = rb.kernel
    in_rows[t:] = cap_in + pos
    out_rows[t:] = cap_out + pos
    return in_rows, out_rows, kernel


def pack(prep: Prepared, bucket: Bucket, layout: Layout) -> list[np.ndarray]:
    """The program's positional inputs for ``prep`` padded to ``bucket`` (see the module doc);
    :class:`BucketError` if it does not fit."""
    why = bucket.overflow(prep, layout)
    if why:
        raise BucketError(f"{prep.name}: does not fit bucket {bucket.name!r} ({why})")
    cap0 = bucket.voxels[0]
    feats = np.zeros((cap0, prep.feats.shape[1]), np.float32)
    feats[:prep.voxels[0]] = prep.feats
    xyz = np.zeros((cap0, 3), np.float32)
    xyz[:prep.voxels[0]] = prep.xyz
    out = [feats, xyz, np.asarray(prep.voxels, np.int32)]
    i = 0
    for li, specs in enumerate(layout.kernels):
        n, cap = prep.voxels[li], bucket.voxels[li]
        for _ in specs:
            out += _pad_rulebook(prep.rulebooks[i], bucket.tiles[i], layout.tile, n, n, cap, cap)
            i += 1
        if li + 1 < layout.num_levels:
            out += _pad_rulebook(prep.rulebooks[i], bucket.tiles[i], layout.tile, n,
                                 prep.voxels[li + 1], cap, bucket.voxels[li + 1])
            i += 1
    pv = np.full(bucket.points, cap0, np.int32)
    pv[:prep.num_points] = prep.point_voxel
    out.append(pv)
    return out


@dataclasses.dataclass
class PreparedVoxels:
    """One voxelized frame for an export with device tables (no tables: the program builds them)."""

    name: str
    coords: np.ndarray      # [V0, 3] int32, the voxelizer's order
    feats: np.ndarray       # [V0, F] float32
    xyz: np.ndarray         # [V0, 3] float32
    inverse: np.ndarray     # [P] int32 row of every point

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.inverse.shape[0])


def prepare_points(points: np.ndarray, layout: Layout, *, voxel_size: float,
                   point_range: Sequence[float] | None = None, where: str = "frame") -> PreparedVoxels:
    """:func:`prepare` without the tables: voxelize ``points`` (mean features, as evaluation)."""
    points = _check_frame(points, layout.input_c, where)
    v = voxelize(points, voxel_size, mode="mean", point_range=point_range or None, where=where)
    return PreparedVoxels(name=where, coords=np.asarray(v.coords, np.int32),
                          feats=np.asarray(v.feats, np.float32),
                          xyz=np.asarray(v.feats[:, :3] if v.xyz is None else v.xyz, np.float32),
                          inverse=np.asarray(v.inverse, np.int32))


def pack_voxels(prep: PreparedVoxels, bucket: Bucket) -> list[np.ndarray]:
    """The inputs of a device-tables program for ``prep`` padded to ``bucket`` (module doc);
    :class:`BucketError` if its voxels or points do not fit (the coarser levels and the tiles
    are counted by the program: :func:`needs_overflow`)."""
    n, cap0 = prep.num_voxels, bucket.voxels[0]
    if n > cap0 or prep.num_points > bucket.points:
        raise BucketError(f"{prep.name}: does not fit bucket {bucket.name!r} ({n} voxels, "
                          f"{prep.num_points} points; it holds {cap0} and {bucket.points})")
    coords = np.zeros((cap0, 3), np.int32)
    coords[:n] = prep.coords
    feats = np.zeros((cap0, prep.feats.shape[1]), np.float32)
    feats[:n] = prep.feats
    xyz = np.zeros((cap0, 3), np.float32)
    xyz[:n] = prep.xyz
    pv = np.full(bucket.points, cap0, np.int32)
    pv[:prep.num_points] = prep.inverse
    return [coords, np.asarray(n, np.int32), feats, xyz, pv]


@dataclasses.dataclass
class PreparedPoints:
    """One checked frame for an export from points (the program voxelizes it)."""

    name: str
    points: np.ndarray      # [P, 3 + F] float32

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])


def prepare_raw(points: np.ndarray, layout: Layout, *, where: str = "frame") -> PreparedPoints:
    """Check ``points [P, input_c]`` (shape, dtype, finite values: the errors of
    :func:`prepare`) and round them to float32, the program's input type."""
    points = _check_frame(points, layout.input_c, where)
    return PreparedPoints(name=where, points=np.asarray(points, np.float32))


def pack_points(prep: PreparedPoints, bucket: Bucket) -> list[np.ndarray]:
    """The inputs of an export from points for ``prep`` padded to ``bucket``: ``points
    [P_cap, C]`` (zero rows past the frame) and ``num_points``; :class:`BucketError` if the
    points do not fit (the voxels and tables are counted by the program)."""
    if prep.num_points > bucket.points:
        raise BucketError(f"{prep.name}: does not fit bucket {bucket.name!r} ({prep.num_points} "
                          f"points; it holds {bucket.points})")
    pts = np.zeros((bucket.points, prep.points.shape[1]), np.float32)
    pts[:prep.num_points] = prep.points
    return [pts, np.asarray(prep.num_points, np.int32)]


def needs_overflow(needs: np.ndarray, bucket: Bucket, layout: Layout, num_points: int,
                   where: str = "frame") -> str | None:
    """Why a frame overflowed ``bucket`` by the program's ``needs`` output (voxels per level,
    tiles per rulebook, then the flags ``extent_ok`` and ``duplicates``), or None. Coordinates
    the device keys cannot hold are a :class:`UserInputError` (no bucket would help)."""
    needs = np.asarray(needs).reshape(-1)
    nl, nr = layout.num_levels, len(layout.rulebook_names())
    if needs.shape[0] != nl + nr + 2:
        raise BucketError(f"{where}: the program reported {needs.shape[0]} counts, the layout has "
                          f"{nl + nr + 2}")
    if not needs[nl + nr]:
        raise UserInputError(f"{where}: voxel coordinates span more than the device tables' 31-bit "
                             "keys hold (a coarser voxel size or a point range)")
    return bucket.overflow_of(needs[:nl].tolist(), needs[nl:nl + nr].tolist(), num_points, layout)


def choose_bucket(prep: Prepared, buckets: Sequence[Bucket], layout: Layout) -> Bucket:
    """The smallest bucket (by level-0 capacity) that holds every dimension of ``prep``."""
    for b in sorted(buckets, key=lambda b: b.voxels[0]):
        if b.overflow(prep, layout) is None:
            return b
    largest = max(buckets, key=lambda b: b.voxels[0])
    raise BucketError(
        f"{prep.name}: frame of {prep.num_points} points / {prep.voxels[0]} voxels does not fit the "
        f"largest exported bucket {largest.name!r} ({largest.overflow(prep, layout)}; it holds "
        f"{largest.voxels[0]} voxels, {largest.points} points); re-export with larger "
        "--capacities (frames are never truncated)")


# --------------------------------------------------------------------------------------------
# The bucket rule (used at export time; NumPy only)


def _round_up(n: float, multiple: int) -> int:
    return int(math.ceil(n / multiple) * multiple)


def default_capacities(level0_voxels: Sequence[int], *, quantiles: Sequence[float] = (0.5, 1.0),
                       headroom: float = 1.15, multiple: int = 256) -> list[int]:
    """Level-0 capacities from a scan of frames: each quantile of the scanned voxel counts
    (the maximum with ``headroom`` for frames larger than any scanned), rounded up to
    ``multiple``; duplicates (and a lower bucket within 20% of the next) are merged."""
    n = np.asarray(level0_voxels, np.float64)
    if n.size == 0:
        raise UserInputError("no frames to choose capacity buckets from")
    caps = []
    for q in quantiles:
        v = float(np.quantile(n, q))
        if q >= 1.0:
            v *= headroom
        caps.append(_round_up(v, multiple))
    caps = sorted(set(caps))
    merged = []
    for c in reversed(caps):
        if not merged or c < 0.8 * merged[-1]:
            merged.append(c)
    return sorted(merged)


def make_buckets(scanned: Sequence[Prepared], capacities: Sequence[int], layout: Layout, *,
                 tile_headroom: float = 1.05) -> list[Bucket]:
    """Buckets for level-0 ``capacities``: every other dimension (voxels of the coarser levels,
    tiles of each rulebook, points) is the capacity times the largest per-voxel ratio seen in
    the scanned frames of at least half that capacity (all frames if none is that large), plus
    ``tile_headroom`` on tiles; at least what each scanned frame that fits needs."""
    if not scanned:
        raise UserInputError("no frames to size the capacity buckets from")
    out = []
    for bi, cap in enumerate(sorted(int(c) for c in capacities)):
        big = [p for p in scanned if p.voxels[0] >= 0.5 * cap] or list(scanned)
        fit = [p for p in scanned if p.voxels[0] <= cap]
        voxels = [cap]
        for li in range(1, layout.num_levels):
            r = max(p.voxels[li] / p.voxels[0] for p in big)
            v = max([_round_up(r * cap, 8)] + [p.voxels[li] for p in fit])
            voxels.append(min(v, voxels[-1]))
        tiles = []
        for ti in range(len(layout.rulebook_names())):
            r = max(p.tiles[ti] / p.voxels[0] for p in big)
            t = max([int(math.ceil(r * cap * tile_headroom))] + [p.tiles[ti] for p in fit])
            tiles.append(max(t, 1))
        r = max(p.num_points / p.voxels[0] for p in big)
        points = max([_round_up(r * cap, 256)] + [p.num_points for p in fit])
        out.append(Bucket(name=f"b{bi}_{cap}", voxels=tuple(voxels), tiles=tuple(tiles),
                          points=_round_up(points, 256)))
    return out


@dataclasses.dataclass(frozen=True)
class BucketRatios:
    """The dimensions of a bucket per level-0 voxel, for sizing buckets without reading any
    frame: the voxels of every level (level 0: 1), the tiles of every rulebook (in
    :meth:`Layout.rulebook_names` order, headroom included) and the point slots."""

    voxels: tuple[float, ...]
    tiles: tuple[float, ...]
    points: float

    def to_json(self) -> dict:
        return {"voxels": list(self.voxels), "tiles": list(self.tiles), "points": self.points}

    @classmethod
    def from_json(cls, d: Any, layout: Layout, where: str = "bucket ratios") -> "BucketRatios":
        """From ``{"voxels": [...], "tiles": [...], "points": r}``, or from an export's
        ``meta.json`` (the ratios of its largest bucket); :class:`UserInputError` naming
        ``where`` unless they match ``layout``."""
        try:
            if isinstance(d, Mapping) and "buckets" in d:
                other = Layout.from_json(d["layout"]) if "layout" in d else layout
                if (other.kernels, other.tile) != (layout.kernels, layout.tile):
                    raise UserInputError(f"{where}: an export of other kernels or tile (tile "
                                         f"{other.tile}, this model's is {layout.tile}): its "
                                         "ratios do not apply")
                b = max((Bucket.from_json(e) for e in d["buckets"]), key=lambda b: b.voxels[0])
                d = {"voxels": [v / b.voxels[0] for v in b.voxels],
                     "tiles": [t / b.voxels[0] for t in b.tiles], "points": b.points / b.voxels[0]}
            r = cls(voxels=tuple(float(v) for v in d["voxels"]), tiles=tuple(float(t) for t in d["tiles"]),
                    points=float(d["points"]))
        except UserInputError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise UserInputError(f"{where}: expected {{\"voxels\": [...], \"tiles\": [...], \"points\": "
                                 f"r}} or an export's meta.json ({type(e).__name__}: {e})") from None
        names = layout.rulebook_names()
        if len(r.voxels) != layout.num_levels or len(r.tiles) != len(names):
            raise UserInputError(f"{where}: {len(r.voxels)} levels and {len(r.tiles)} rulebooks, the "
                                 f"model has {layout.num_levels} levels and {len(names)} rulebooks "
                                 f"({', '.join(names)})")
        if not all(math.isfinite(x) and x > 0 for x in (*r.voxels, *r.tiles, r.points)):
            raise UserInputError(f"{where}: every ratio must be a positive number")
        return r


def buckets_from_ratios(capacities: Sequence[int], ratios: BucketRatios, layout: Layout) -> list[Bucket]:
    """Buckets for level-0 ``capacities`` whose other dimensions are ``ratios`` times the
    capacity (no frames read; a coarser level never holds more voxels than the finer one)."""
    def scaled(r: float, cap: int) -> float:
        return round(r * cap, 6)       # ratios read from an export give its integers back

    out = []
    for bi, cap in enumerate(sorted(int(c) for c in capacities)):
        voxels = [cap]
        for r in ratios.voxels[1:]:
            voxels.append(min(_round_up(scaled(r, cap), 8), voxels[-1]))
        tiles = [max(int(math.ceil(scaled(r, cap))), 1) for r in ratios.tiles]
        out.append(Bucket(name=f"b{bi}_{cap}", voxels=tuple(voxels), tiles=tuple(tiles),
                          points=_round_up(scaled(ratios.points, cap), 256)))
    return out

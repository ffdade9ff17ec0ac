"""Fixed-capacity sparse batches: several voxelized frames packed into padded arrays with
everything a forward pass needs at every level of a U-Net (coordinates, validity, frame id,
submanifold rulebooks per kernel, stride-2 maps between levels).

Capacities are drawn from a geometric ladder (:class:`CapacityPolicy`), so a whole dataset
compiles a handful of times rather than once per frame; :func:`shape_signature` and
:func:`count_shapes` report how many distinct shapes a dataset produces.

Built on the host with NumPy (in data-loader workers); a :class:`SparseBatch` is a pytree that
``jax.jit`` takes as an argument.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections import Counter
from typing import Iterable, Mapping, Sequence

import jax
import numpy as np
from flax import struct

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.sparse import tables
from sfpnet_jax.sparse.ops import Rulebook
from sfpnet_jax.sparse.tables import DEFAULT_TILE, KernelSpec


class CapacityError(UserInputError):
    """A batch does not fit the largest capacity of the policy."""


@struct.dataclass
class Level:
    """One resolution level of a batch (N = capacity of the level).

    coords:    [N, 4] int32 (frame, c0, c1, c2); padding rows have frame -1.
    valid:     [N] bool.
    sample_id: [N] int32 frame of each row in the batch; padding rows hold ``num_frames``.
    rulebooks: submanifold rulebooks keyed by ``KernelSpec.name``.
    down:      rulebook of the stride-2 conv to the next level (None at the last level); the
               inverse conv uses its transpose.
    """

    coords: jax.Array
    valid: jax.Array
    sample_id: jax.Array
    rulebooks: dict
    down: Rulebook | None = None

    @property
    def capacity(self) -> int:
        return self.valid.shape[0]


@struct.dataclass
class SparseBatch:
    """A padded batch of voxelized frames.

    feats:  [N0, F] float32 input features of the level-0 voxels.
    labels: [N0] int32 voxel labels (``ignore_label`` on padding), or None.
    xyz:    [N0, 3] float32 voxel positions for the positional embedding (clamped to the
            voxelizer's point range; ``feats[:, :3]`` when there is none), or None (then
            ``feats[:, :3]`` is used).
    levels: one :class:`Level` per U-Net level, finest first.
    point_voxel:  [P] int32 level-0 row of every point (padding/dropped points: N0), or None.
    point_labels: [P] int32 per-point labels, or None.
    point_sample: [P] int32 frame of every point (padding: num_frames), or None.
    num_frames: static number of frame slots in the batch.
    """

    feats: jax.Array
    labels: jax.Array | None
    levels: tuple
    xyz: jax.Array | None = None
    point_voxel: jax.Array | None = None
    point_labels: jax.Array | None = None
    point_sample: jax.Array | None = None
    num_frames: int = struct.field(pytree_node=False, default=1)

    @property
    def valid(self) -> jax.Array:
        return self.levels[0].valid

    @property
    def positions(self) -> jax.Array:
        """[N0, 3] what the positional embedding sees: ``xyz``, else ``feats[:, :3]``."""
        return self.feats[..., :3] if self.xyz is None else self.xyz

    @property
    def sample_id(self) -> jax.Array:
        return self.levels[0].sample_id


@dataclasses.dataclass(frozen=True)
class CapacityPolicy:
    """Geometric ladder of capacities: ``round_up(min_size * growth**i, multiple)``.

    Used for voxel rows per level and points (``growth``) and tiles per rulebook
    (``tile_growth``, coarser: tile counts vary more from frame to frame than voxel counts). ``max_voxels`` bounds the
    level-0 voxels of a batch: a larger batch raises :class:`CapacityError` (never truncates).
    """

    growth: float = 1.25
    tile_growth: float = 1.5
    min_voxels: int = 1024
    min_tiles: int = 4
    min_points: int = 4096
    multiple: int = 256
    max_voxels: int = 2_000_000

    def round_up(self, n: int, minimum: int, multiple: int, growth: float | None = None) -> int:
        n = max(int(n), 1)
        size = float(minimum)
        while True:
            cap = int(math.ceil(size / multiple) * multiple)
            if cap >= n:
                return cap
            size *= growth or self.growth

    def voxels(self, n: int) -> int:
        return self.round_up(n, self.min_voxels, self.multiple)

    def tiles(self, n: int) -> int:
        return self.round_up(n, self.min_tiles, 1, self.tile_growth)

    def points(self, n: int) -> int:
        return self.round_up(n, self.min_points, self.multiple)


@dataclasses.dataclass(frozen=True)
class FrameVoxels:
    """The host inputs of one frame: voxel coordinates ``[V, 3]`` int, features ``[V, F]``,
    optional voxel labels ``[V]``, and optionally the per-point inverse index ``[P]`` with
    per-point labels for per-point evaluation, and the clamped voxel positions ``xyz`` ``[V, 3]``
    (default ``feats[:, :3]``)."""

    coords: np.ndarray
    feats: np.ndarray
    labels: np.ndarray | None = None
    inverse: np.ndarray | None = None
    point_labels: np.ndarray | None = None
    name: str = "frame"
    xyz: np.ndarray | None = None


def _pad_rulebook(rb: tables.HostRulebook, num_tiles: int, num_in: int, num_out: int,
                  cap_in: int, cap_out: int) -> Rulebook:
    """Re-home the sentinels from the real row counts to the capacities and add padding tiles."""
    tile = rb.in_rows.shape[1] if rb.num_tiles else None
    if tile is None:
        raise AssertionError("empty rulebooks are padded by the caller")
    pos = np.arange(tile, dtype=np.int32)
    in_rows = np.where(rb.in_rows >= num_in, cap_in + pos, rb.in_rows)
    out_rows = np.where(rb.out_rows >= num_out, cap_out + pos, rb.out_rows)
    extra = num_tiles - rb.num_tiles
    in_rows = np.concatenate([in_rows, np.broadcast_to(cap_in + pos, (extra, tile))])
    out_rows = np.concatenate([out_rows, np.broadcast_to(cap_out + pos, (extra, tile))])
    kernel = np.concatenate([rb.kernel, np.zeros(extra, np.int32)])
    return Rulebook(in_rows=in_rows.astype(np.int32), out_rows=out_rows.astype(np.int32),
                    kernel=kernel.astype(np.int32))


def _empty_rulebook(num_tiles: int, tile: int, cap_in: int, cap_out: int) -> Rulebook:
    pos = np.arange(tile, dtype=np.int32)
    return Rulebook(in_rows=np.broadcast_to(cap_in + pos, (num_tiles, tile)).astype(np.int32),
                    out_rows=np.broadcast_to(cap_out + pos, (num_tiles, tile)).astype(np.int32),
                    kernel=np.zeros(num_tiles, np.int32))


def _fit_rulebook(rb: tables.HostRulebook, policy: CapacityPolicy, tile: int, n_in: int,
                  n_out: int, cap_in: int, cap_out: int) -> Rulebook:
    cap_tiles = policy.tiles(rb.num_tiles)
    if rb.num_tiles == 0:
        return _empty_rulebook(cap_tiles, tile, cap_in, cap_out)
    return _pad_rulebook(rb, cap_tiles, n_in, n_out, cap_in, cap_out)


def build_batch(
    frames: Sequence[FrameVoxels],
    kernels: Sequence[Sequence[KernelSpec]],
    *,
    num_frames: int | None = None,
    policy: CapacityPolicy = CapacityPolicy(),
    tile: int = DEFAULT_TILE,
    ignore_label: int = 255,
    with_points: bool = False,
) -> SparseBatch:
    """Pack frames into one fixed-capacity :class:`SparseBatch` (NumPy leaves).

    Args:
      frames: voxelized frames (coordinates are per frame; frames never become neighbours).
      kernels: per level, the submanifold kernels whose rulebooks the model needs; the number
        of levels is ``len(kernels)`` (e.g. 5 for SFPNet).
      num_frames: frame slots (static); default ``len(frames)``. Unused slots are empty.
      policy: capacity ladder.
      tile: rulebook tile size.
      with_points: also pack the per-point inverse index and labels (for per-point metrics).
    """
    if not frames:
        raise ValueError("build_batch: no frames")
    num_frames = len(frames) if num_frames is None else int(num_frames)
    if num_frames < len(frames):
        raise ValueError(f"build_batch: {len(frames)} frames but num_frames={num_frames}")
    num_levels = len(kernels)
    if num_levels < 1:
        raise ValueError("build_batch: need at least one level of kernels")

    coords_list, feats_list, xyz_list, label_list = [], [], [], []
    for b, f in enumerate(frames):
        c = np.asarray(f.coords)
        if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] == 0:
            raise ValueError(f"{f.name}: coords must be non-empty [V, 3], got {c.shape}")
        if np.asarray(f.feats).shape[0] != c.shape[0]:
            raise ValueError(f"{f.name}: {c.shape[0]} voxels but feats have {np.asarray(f.feats).shape}")
        if f.labels is not None and np.asarray(f.labels).shape != (c.shape[0],):
            raise ValueError(f"{f.name}: {c.shape[0]} voxels but labels have {np.asarray(f.labels).shape}")
        coords_list.append(np.concatenate([np.full((c.shape[0], 1), b, np.int64), c], 1))
        feats_list.append(np.asarray(f.feats, np.float32))
        xyz = feats_list[-1][:, :3] if f.xyz is None else np.asarray(f.xyz, np.float32)
        if xyz.shape != (c.shape[0], 3):
            raise ValueError(f"{f.name}: {c.shape[0]} voxels but xyz has shape {xyz.shape}")
        xyz_list.append(xyz)
        if f.labels is not None:
            label_list.append(np.asarray(f.labels, np.int32))
    coords = np.concatenate(coords_list)
    n0 = coords.shape[0]
    if n0 > policy.max_voxels:
        names = ", ".join(f.name for f in frames)
        raise CapacityError(f"batch of {n0} voxels exceeds CapacityPolicy.max_voxels="
                            f"{policy.max_voxels} (frames: {names}); lower the voxel cap "
                            "(max_voxels in voxelization) or raise the policy limit")
    # Frames are sorted by (frame, c0, c1, c2) for memory locality.
    order = np.lexsort((coords[:, 3], coords[:, 2], coords[:, 1], coords[:, 0]))
    rank = np.empty(n0, np.int64)
    rank[order] = np.arange(n0)
    coords = coords[order]
    feats = np.concatenate(feats_list)[order]
    xyz = np.concatenate(xyz_list)[order]
    labels = np.concatenate(label_list)[order] if len(label_list) == len(frames) else None

    levels = []
    level_coords = coords
    for li in range(num_levels):
        n = level_coords.shape[0]
        cap = policy.voxels(n)
        specs = list(kernels[li])
        rbs = {}
        if specs:
            for spec, hrb in tables.subm_rulebooks(level_coords, specs, tile).items():
                rbs[spec.name] = _fit_rulebook(hrb, policy, tile, n, n, cap, cap)
        down = None
        next_coords = None
        if li + 1 < num_levels:
            next_coords, parent, kidx = tables.downsample(level_coords)
            next_coords = next_coords.astype(np.int64)
            m = next_coords.shape[0]
            cap_next = policy.voxels(m)
            hrb = tables.down_rulebook(parent, kidx, n, m, tile)
            down = _fit_rulebook(hrb, policy, tile, n, m, cap, cap_next)
        padded_coords = np.zeros((cap, 4), np.int32)
        padded_coords[:n] = level_coords
        padded_coords[n:, 0] = -1
        valid = np.zeros(cap, bool)
        valid[:n] = True
        sample_id = np.full(cap, num_frames, np.int32)
        sample_id[:n] = level_coords[:, 0]
        levels.append(Level(coords=padded_coords, valid=valid, sample_id=sample_id,
                            rulebooks=rbs, down=down))
        level_coords = next_coords

    cap0 = levels[0].capacity
    feats_p = np.zeros((cap0, feats.shape[1]), np.float32)
    feats_p[:n0] = feats
    xyz_p = np.zeros((cap0, 3), np.float32)
    xyz_p[:n0] = xyz
    labels_p = None
    if labels is not None:
        labels_p = np.full(cap0, ignore_label, np.int32)
        labels_p[:n0] = labels

    point_voxel = point_labels = point_sample = None
    if with_points:
        offsets = np.cumsum([0] + [len(c) for c in coords_list])
        pv, pl, ps = [], [], []
        for b, f in enumerate(frames):
            if f.inverse is None:
                raise ValueError(f"{f.name}: with_points=True needs the voxelizer's inverse index")
            inv = np.asarray(f.inverse, np.int64)
            if (inv < 0).any():
                # A point without a voxel would be scored as the padding row (class 0).
                raise ValueError(f"{f.name}: {int((inv < 0).sum())} point(s) have no voxel; "
                                 "per-point evaluation needs every point voxelized (no max_voxels crop)")
            rows = rank[inv + offsets[b]]
            pv.append(rows)
            ps.append(np.full(inv.shape[0], b, np.int32))
            if f.point_labels is not None:
                lab = np.asarray(f.point_labels, np.int32)
                if lab.shape != inv.shape:
                    raise ValueError(f"{f.name}: {inv.shape[0]} points but {lab.shape} point labels")
                pl.append(lab)
        num_points = sum(len(p) for p in pv)
        pcap = policy.points(num_points)
        point_voxel = np.full(pcap, cap0, np.int32)
        point_voxel[:num_points] = np.concatenate(pv)
        point_sample = np.full(pcap, num_frames, np.int32)
        point_sample[:num_points] = np.concatenate(ps)
        if len(pl) == len(frames):
            point_labels = np.full(pcap, ignore_label, np.int32)
            point_labels[:num_points] = np.concatenate(pl)
    return SparseBatch(feats=feats_p, labels=labels_p, levels=tuple(levels), xyz=xyz_p,
                       point_voxel=point_voxel, point_labels=point_labels,
                       point_sample=point_sample, num_frames=num_frames)


def shape_signature(batch: SparseBatch) -> tuple:
    """The static shapes that determine one compiled program for this batch."""
    leaves, treedef = jax.tree_util.tree_flatten(batch)
    return (str(treedef),) + tuple(tuple(np.shape(x)) for x in leaves)


def count_shapes(batches: Iterable[SparseBatch]) -> Counter:
    """How many batches fall into each distinct shape signature (= number of compilations)."""
    return Counter(shape_signature(b) for b in batches)


def to_device(batch: SparseBatch) -> SparseBatch:
    return jax.tree_util.tree_map(jax.numpy.asarray, batch)


def kernel_table(levels: int, specs: Sequence[KernelSpec]) -> list[list[KernelSpec]]:
    """The same kernels at every level."""
    return [list(specs) for _ in range(levels)]


def rulebook_stats(batch: SparseBatch) -> Mapping[str, float]:
    """Valid voxels and real pairs per voxel of every rulebook (host-side diagnostics)."""
    out = {}
    for li, lvl in enumerate(batch.levels):
        n = int(np.asarray(lvl.valid).sum())
        out[f"level{li}/voxels"] = n
        for name, rb in lvl.rulebooks.items():
            real = int((np.asarray(rb.out_rows) < lvl.capacity).sum())
            out[f"level{li}/{name}/pairs_per_voxel"] = (real + n) / max(n, 1)
    return out


# --------------------------------------------------------------------------------------------
# Equal shapes across devices


def _repad_rulebook(rb: Rulebook, old_in: int, new_in: int, old_out: int, new_out: int,
                    num_tiles: int) -> Rulebook:
    in_rows = np.asarray(rb.in_rows)
    out_rows = np.asarray(rb.out_rows)
    in_rows = np.where(in_rows >= old_in, in_rows - old_in + new_in, in_rows)
    out_rows = np.where(out_rows >= old_out, out_rows - old_out + new_out, out_rows)
    extra = num_tiles - in_rows.shape[0]
    tile = in_rows.shape[1]
    pos = np.arange(tile, dtype=np.int32)
    return Rulebook(
        in_rows=np.concatenate([in_rows, np.broadcast_to(new_in + pos, (extra, tile))]).astype(np.int32),
        out_rows=np.concatenate([out_rows, np.broadcast_to(new_out + pos, (extra, tile))]).astype(np.int32),
        kernel=np.concatenate([np.asarray(rb.kernel), np.zeros(extra, np.int32)]).astype(np.int32))


def _pad_to(a: np.ndarray, n: int, fill) -> np.ndarray:
    a = np.asarray(a)
    if a.shape[0] == n:
        return a
    pad = np.full((n - a.shape[0],) + a.shape[1:], fill, a.dtype)
    return np.concatenate([a, pad])


def repad(batch: SparseBatch, like: SparseBatch, ignore_label: int = 255) -> SparseBatch:
    """Re-pad ``batch`` (NumPy leaves) to the capacities of ``like`` (each at least as large)."""
    levels = []
    caps = [lv.capacity for lv in batch.levels]
    new_caps = [lv.capacity for lv in like.levels]
    for li, (lv, lk) in enumerate(zip(batch.levels, like.levels)):
        old, new = caps[li], new_caps[li]
        if new < old:
            raise ValueError("repad: target capacity is smaller than the batch's")
        coords = _pad_to(lv.coords, new, 0)
        coords[old:, 0] = -1
        rbs = {k: _repad_rulebook(rb, old, new, old, new, lk.rulebooks[k].in_rows.shape[0])
               for k, rb in lv.rulebooks.items()}
        down = None
        if lv.down is not None:
            down = _repad_rulebook(lv.down, old, new, caps[li + 1], new_caps[li + 1],
                                   lk.down.in_rows.shape[0])
        levels.append(Level(coords=coords, valid=_pad_to(lv.valid, new, False),
                            sample_id=_pad_to(lv.sample_id, new, batch.num_frames),
                            rulebooks=rbs, down=down))
    cap0, new0 = caps[0], new_caps[0]
    pv = batch.point_voxel
    if pv is not None:
        pv = np.where(np.asarray(pv) >= cap0, new0, pv)
        pv = _pad_to(pv, like.point_voxel.shape[0], new0)
    ignore = ignore_label
    return SparseBatch(
        feats=_pad_to(batch.feats, new0, 0.0),
        labels=None if batch.labels is None else _pad_to(batch.labels, new0, ignore),
        levels=tuple(levels), point_voxel=pv,
        xyz=None if batch.xyz is None else _pad_to(batch.xyz, new0, 0.0),
        point_labels=None if batch.point_labels is None else _pad_to(batch.point_labels, like.point_labels.shape[0], ignore),
        point_sample=None if batch.point_sample is None else _pad_to(batch.point_sample, like.point_sample.shape[0], batch.num_frames),
        num_frames=batch.num_frames)


def stack_for_devices(batches: Sequence[SparseBatch], ignore_label: int = 255) -> SparseBatch:
    """Per-device batches -> one batch with a leading device axis (shapes equalised by
    re-padding every batch to the element-wise largest capacity)."""
    if len({b.num_frames for b in batches}) != 1:
        raise ValueError("stack_for_devices: every device batch needs the same num_frames")
    if len({jax.tree_util.tree_structure(b) for b in batches}) != 1:
        raise ValueError("stack_for_devices: batches differ in structure")
    template = _max_template(batches)
    padded = [repad(b, template, ignore_label) for b in batches]
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *padded)


def _max_template(batches: Sequence[SparseBatch]) -> SparseBatch:
    """A shape-only stand-in whose capacities are the maxima over ``batches``."""
    def zeros_of_max(*xs):
        shape = tuple(max(s) for s in zip(*(np.shape(x) for x in xs)))
        return np.zeros(shape, np.asarray(xs[0]).dtype)

    return jax.tree_util.tree_map(zeros_of_max, *batches)


class ShapeStabilizer:
    """Re-pads every batch to the element-wise largest capacities seen so far.

    Capacities then only grow, so a training run compiles a few times early on and then never
    again (each new shape costs a full XLA compilation). Deterministic for a fixed batch order.
    """

    def __init__(self, ignore_label: int = 255):
        self.template: SparseBatch | None = None
        self.ignore_label = ignore_label
        self.signatures: set = set()

    def observe(self, batch: SparseBatch) -> None:
        """Grow the template to cover ``batch``."""
        if self.template is None or jax.tree_util.tree_structure(batch) != jax.tree_util.tree_structure(self.template):
            self.template = _max_template([batch])
        else:
            self.template = _max_template([self.template, batch])

    def stabilized(self, batches, warmup: int = 0):
        """Yield ``batches`` re-padded; the first ``warmup`` are read ahead to size the
        template, so that the common case compiles once."""
        it = iter(batches)
        head = []
        for _ in range(warmup):
            try:
                head.append(next(it))
            except StopIteration:
                break
        for b in head:
            self.observe(b[0] if isinstance(b, tuple) else b)
        for item in itertools.chain(head, it):
            if isinstance(item, tuple):
                yield (self(item[0]),) + tuple(item[1:])
            else:
                yield self(item)

    def __call__(self, batch: SparseBatch) -> SparseBatch:
        self.observe(batch)
        stacked = batch.feats.ndim == 3      # batches with a leading device axis
        if stacked:
            per_dev = [jax.tree_util.tree_map(lambda x, i=i: np.asarray(x)[i], batch)
                       for i in range(batch.feats.shape[0])]
            like = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], self.template)
            out = jax.tree_util.tree_map(lambda *xs: np.stack(xs),
                                         *[repad(b, like, self.ignore_label) for b in per_dev])
        else:
            out = repad(batch, self.template, self.ignore_label)
        self.signatures.add(shape_signature(out))
        return out

    @property
    def num_shapes(self) -> int:
        """Distinct shapes handed out so far (= compilations of a jitted step)."""
        return len(self.signatures)

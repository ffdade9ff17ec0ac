"""Fixed-capacity sparse batches: several voxelized frames packed into padded arrays with
everything a forward pass needs at every level of a U-Net (coordinates, validity, frame id,
submanifold rulebooks keyed by :class:`KernelSpec`, stride-2 maps between levels).

:func:`build_batch` is the builder; how much it pads (and re-padding to equal shapes) is the
policy of :mod:`sfpnet_jax.sparse.capacity`, whose names are re-exported here.

Built on the host with NumPy (in data-loader workers); a :class:`SparseBatch` is a pytree that
``jax.jit`` takes as an argument.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Mapping, Sequence

import jax
import numpy as np
from flax import struct

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.sparse import tables
from sfpnet_jax.sparse.capacity import (CapacityError, CapacityPolicy, ShapeStabilizer,
                                        count_shapes, empty_rulebook, fit_rulebook, repad,
                                        shape_signature, stack_for_devices)
from sfpnet_jax.sparse.ops import Rulebook
from sfpnet_jax.sparse.tables import DEFAULT_TILE, KernelSpec

__all__ = [
    "CapacityError", "CapacityPolicy", "FrameVoxels", "Level", "MissingKernelError",
    "ShapeStabilizer", "SparseBatch", "build_batch", "check_kernels", "count_shapes",
    "placeholder_batch", "repad", "shape_signature", "stack_for_devices", "VoxelBatch",
    "build_voxel_batch",
]


class MissingKernelError(UserInputError):
    """A batch lacks the rulebook of a kernel that a model needs (it was built for another
    model config: the caller's input)."""


def _kernel_names(rulebooks: Mapping) -> str:
    return ", ".join(k.name for k in sorted(rulebooks)) or "no kernels"


@struct.dataclass
class Level:
    """One resolution level of a batch (N = capacity of the level).

    coords:    [N, 4] int32 (frame, c0, c1, c2); padding rows have frame -1.
    valid:     [N] bool.
    sample_id: [N] int32 frame of each row in the batch; padding rows hold ``num_frames``.
    rulebooks: submanifold rulebooks keyed by :class:`KernelSpec` (see :meth:`rulebook`).
    down:      rulebook of the stride-2 conv to the next level (None at the last level); the
               inverse conv uses its transpose.
    """

    coords: jax.Array
    valid: jax.Array
    sample_id: jax.Array
    rulebooks: dict[KernelSpec, Rulebook]
    down: Rulebook | None = None

    @property
    def capacity(self) -> int:
        return self.valid.shape[0]

    def rulebook(self, spec: KernelSpec) -> Rulebook:
        """The submanifold rulebook of ``spec`` (:class:`MissingKernelError` if absent)."""
        try:
            return self.rulebooks[spec]
        except KeyError:
            raise MissingKernelError(f"no rulebook for kernel {spec.name} {spec} in this level "
                                     f"(it has {_kernel_names(self.rulebooks)})") from None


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


@struct.dataclass
class VoxelBatch:
    """The level-0 voxels of a batch, padded, without tables: what the input pipeline sends
    when the device builds the tables (``tables="device"``,
    :func:`sfpnet_jax.sparse.device_tables.assemble_voxel_batch` turns it into a
    :class:`SparseBatch` inside the step). Rows are in the frames' order, unsorted.

    coords: [N0, 4] int32 (frame, c0, c1, c2); padding rows are zero and not ``valid``.
    valid:  [N0] bool.
    feats, xyz, labels: as :class:`SparseBatch` (labels ``ignore_label`` on padding, or None).
    point_rows: [P] int32 the input row of every point (padding: N0), or None;
    point_labels, point_sample: as :class:`SparseBatch`.
    """

    coords: jax.Array
    valid: jax.Array
    feats: jax.Array
    xyz: jax.Array
    labels: jax.Array | None = None
    point_rows: jax.Array | None = None
    point_labels: jax.Array | None = None
    point_sample: jax.Array | None = None
    num_frames: int = struct.field(pytree_node=False, default=1)

    @property
    def capacity(self) -> int:
        return self.valid.shape[-1]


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


def _frame_arrays(frames: Sequence[FrameVoxels]):
    """Each frame's ``(frame, c0, c1, c2)`` coordinates, features, positions and labels,
    checked (a ``ValueError`` naming the frame)."""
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
    return coords_list, feats_list, xyz_list, label_list


def build_voxel_batch(frames: Sequence[FrameVoxels], *, num_frames: int | None = None,
                      policy: CapacityPolicy = CapacityPolicy(), ignore_label: int = 255,
                      with_points: bool = False) -> VoxelBatch:
    """Pack frames into one :class:`VoxelBatch`: the level-0 voxels and points padded to the
    policy's capacities, no tables (the device builds them: ``tables="device"``). The same
    checks and capacity limit as :func:`build_batch`."""
    if not frames:
        raise ValueError("build_voxel_batch: no frames")
    num_frames = len(frames) if num_frames is None else int(num_frames)
    if num_frames < len(frames):
        raise ValueError(f"build_voxel_batch: {len(frames)} frames but num_frames={num_frames}")
    coords_list, feats_list, xyz_list, label_list = _frame_arrays(frames)
    coords = np.concatenate(coords_list)
    n0 = coords.shape[0]
    if n0 > policy.max_voxels:
        raise CapacityError(f"batch of {n0} voxels exceeds CapacityPolicy.max_voxels="
                            f"{policy.max_voxels} (frames: {', '.join(f.name for f in frames)})")
    cap0 = policy.voxels(n0)
    pc = np.zeros((cap0, 4), np.int32)
    pc[:n0] = coords
    valid = np.zeros(cap0, bool)
    valid[:n0] = True
    labels = np.concatenate(label_list) if len(label_list) == len(frames) else None
    pf, px, pl = pad_voxels(np.concatenate(feats_list), np.concatenate(xyz_list), labels, cap0,
                            ignore_label)
    rows = plab = sample = None
    if with_points:
        (prow, pframe), point_labels = _point_rows(frames, [len(c) for c in coords_list])
        rows, plab, sample = pad_points(prow, pframe, point_labels, policy.points(prow.shape[0]),
                                        cap0, num_frames, ignore_label)
    return VoxelBatch(coords=pc, valid=valid, feats=pf, xyz=px, labels=pl, point_rows=rows,
                      point_labels=plab, point_sample=sample, num_frames=num_frames)


def build_batch(
    frames: Sequence[FrameVoxels],
    kernels: Sequence[Sequence[KernelSpec]],
    *,
    num_frames: int | None = None,
    policy: CapacityPolicy = CapacityPolicy(),
    tile: int = DEFAULT_TILE,
    ignore_label: int = 255,
    with_points: bool = False,
    on_device: bool = False,
    capacities=None,
) -> SparseBatch:
    """Pack frames into one fixed-capacity :class:`SparseBatch` (NumPy leaves; device arrays
    with ``on_device=True``).

    Args:
      frames: voxelized frames (coordinates are per frame; frames never become neighbours).
      kernels: per level, the submanifold kernels whose rulebooks the model needs; the number
        of levels is ``len(kernels)`` (e.g. 5 for SFPNet).
      num_frames: frame slots (static); default ``len(frames)``. Unused slots are empty.
      policy: capacity ladder.
      tile: rulebook tile size.
      with_points: also pack the per-point inverse index and labels (for per-point metrics).
      on_device: build the levels and rulebooks with the jitted device builder
        (:mod:`sfpnet_jax.sparse.device_tables`) instead of NumPy: the same arrays, computed
        where the model runs.
      capacities: with ``on_device``, fixed :class:`~sfpnet_jax.sparse.device_tables.TableCapacities`
        (one compiled builder for every batch; a batch that does not fit raises
        :class:`CapacityError`). Default: the policy's capacities for these frames, found by a
        counting pass first, so the shapes equal the host builder's.
    """
    if not frames:
        raise ValueError("build_batch: no frames")
    num_frames = len(frames) if num_frames is None else int(num_frames)
    if num_frames < len(frames):
        raise ValueError(f"build_batch: {len(frames)} frames but num_frames={num_frames}")
    num_levels = len(kernels)
    if num_levels < 1:
        raise ValueError("build_batch: need at least one level of kernels")

    coords_list, feats_list, xyz_list, label_list = _frame_arrays(frames)
    coords = np.concatenate(coords_list)
    n0 = coords.shape[0]
    if n0 > policy.max_voxels:
        names = ", ".join(f.name for f in frames)
        raise CapacityError(f"batch of {n0} voxels exceeds CapacityPolicy.max_voxels="
                            f"{policy.max_voxels} (frames: {names}); lower the voxel cap "
                            "(max_voxels in voxelization) or raise the policy limit")
    if on_device:
        from sfpnet_jax.sparse import device_tables

        labels = np.concatenate(label_list) if len(label_list) == len(frames) else None
        point_rows = point_labels = None
        if with_points:
            point_rows, point_labels = _point_rows(frames, [len(c) for c in coords_list])
        return device_tables.build_batch_on_device(
            coords, np.concatenate(feats_list), np.concatenate(xyz_list), labels, kernels,
            num_frames=num_frames, policy=policy, tile=tile, ignore_label=ignore_label,
            point_rows=point_rows, point_labels=point_labels, capacities=capacities,
            where=", ".join(f.name for f in frames))
    if capacities is not None:
        raise ValueError("build_batch: capacities= is for on_device=True (the host builder "
                         "sizes a batch by its policy)")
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
                rbs[spec] = fit_rulebook(hrb, policy, tile, n, n, cap, cap)
        down = None
        next_coords = None
        if li + 1 < num_levels:
            next_coords, parent, kidx = tables.downsample(level_coords)
            next_coords = next_coords.astype(np.int64)
            m = next_coords.shape[0]
            cap_next = policy.voxels(m)
            hrb = tables.down_rulebook(parent, kidx, n, m, tile)
            down = fit_rulebook(hrb, policy, tile, n, m, cap, cap_next)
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
    feats_p, xyz_p, labels_p = pad_voxels(feats, xyz, labels, cap0, ignore_label)

    point_voxel = point_labels = point_sample = None
    if with_points:
        rows, lab = _point_rows(frames, [len(c) for c in coords_list])
        point_voxel, point_labels, point_sample = pad_points(
            rows[0], rows[1], lab, policy.points(rows[0].shape[0]), cap0, num_frames, ignore_label)
        point_voxel[point_voxel < cap0] = rank[point_voxel[point_voxel < cap0]]
    return SparseBatch(feats=feats_p, labels=labels_p, levels=tuple(levels), xyz=xyz_p,
                       point_voxel=point_voxel, point_labels=point_labels,
                       point_sample=point_sample, num_frames=num_frames)


def _point_rows(frames: Sequence[FrameVoxels], voxels_per_frame: Sequence[int]):
    """``((row, frame), labels)`` of every point: its voxel's row in the frames' concatenated
    (unsorted) voxels, its frame slot, and its label (None unless every frame has them)."""
    offsets = np.cumsum([0] + list(voxels_per_frame))
    pv, pl, ps = [], [], []
    for b, f in enumerate(frames):
        if f.inverse is None:
            raise ValueError(f"{f.name}: with_points=True needs the voxelizer's inverse index")
        inv = np.asarray(f.inverse, np.int64)
        if (inv < 0).any():
            # A point without a voxel would be scored as the padding row (class 0).
            raise ValueError(f"{f.name}: {int((inv < 0).sum())} point(s) have no voxel; "
                             "per-point evaluation needs every point voxelized (no max_voxels crop)")
        pv.append(inv + offsets[b])
        ps.append(np.full(inv.shape[0], b, np.int32))
        if f.point_labels is not None:
            lab = np.asarray(f.point_labels, np.int32)
            if lab.shape != inv.shape:
                raise ValueError(f"{f.name}: {inv.shape[0]} points but {lab.shape} point labels")
            pl.append(lab)
    labels = np.concatenate(pl) if len(pl) == len(frames) else None
    return (np.concatenate(pv), np.concatenate(ps)), labels


def pad_voxels(feats: np.ndarray, xyz: np.ndarray, labels: np.ndarray | None, capacity: int,
               ignore_label: int):
    """Level-0 arrays padded to ``capacity`` rows: ``(feats, xyz, labels)``; padding rows are
    zero (features, positions) and ``ignore_label`` (labels, None stays None)."""
    n = feats.shape[0]
    feats_p = np.zeros((capacity, feats.shape[1]), np.float32)
    feats_p[:n] = feats
    xyz_p = np.zeros((capacity, 3), np.float32)
    xyz_p[:n] = xyz
    labels_p = None
    if labels is not None:
        labels_p = np.full(capacity, ignore_label, np.int32)
        labels_p[:n] = labels
    return feats_p, xyz_p, labels_p


def pad_points(rows: np.ndarray, frame: np.ndarray, labels: np.ndarray | None, capacity: int,
               cap0: int, num_frames: int, ignore_label: int):
    """Per-point arrays padded to ``capacity`` points: ``(point_voxel, point_labels,
    point_sample)``; padding points map to row ``cap0`` and frame ``num_frames``."""
    n = rows.shape[0]
    point_voxel = np.full(capacity, cap0, np.int32)
    point_voxel[:n] = rows
    point_sample = np.full(capacity, num_frames, np.int32)
    point_sample[:n] = frame
    point_labels = None
    if labels is not None:
        point_labels = np.full(capacity, ignore_label, np.int32)
        point_labels[:n] = labels
    return point_voxel, point_labels, point_sample


def check_kernels(batch: SparseBatch, kernels: Sequence[Iterable[KernelSpec]]) -> None:
    """Raise :class:`MissingKernelError` naming the level and the kernel if ``batch`` lacks a
    rulebook that ``kernels`` (per level, e.g. ``cfg.kernels_per_level()``) asks for."""
    if len(batch.levels) < len(kernels):
        raise MissingKernelError(f"the batch has {len(batch.levels)} levels, the model needs "
                                 f"{len(kernels)}")
    for li, specs in enumerate(kernels):
        have = batch.levels[li].rulebooks
        missing = [s for s in specs if s not in have]
        if missing:
            raise MissingKernelError(
                f"level {li} of the batch has no rulebook for kernel "
                f"{', '.join(s.name for s in missing)} ({missing[0]}); it has {_kernel_names(have)}. "
                "Build the batch with the model's kernels (build_batch(frames, cfg.kernels_per_level())).")


def placeholder_batch(kernels: Sequence[Iterable[KernelSpec]], num_features: int,
                      capacity: int = 256, tile: int = 16) -> SparseBatch:
    """A shape-only batch (for ``init`` / ``eval_shape``): ``capacity`` rows at every level,
    one empty rulebook tile per kernel of ``kernels`` and per stride-2 map."""
    levels = []
    for li, specs in enumerate(kernels):
        rbs = {s: empty_rulebook(1, tile, capacity, capacity) for s in specs}
        down = empty_rulebook(1, tile, capacity, capacity) if li + 1 < len(kernels) else None
        levels.append(Level(coords=np.zeros((capacity, 4), np.int32), valid=np.ones(capacity, bool),
                            sample_id=np.zeros(capacity, np.int32), rulebooks=rbs, down=down))
    return SparseBatch(feats=np.zeros((capacity, num_features), np.float32), labels=None,
                       xyz=np.zeros((capacity, 3), np.float32),
                       levels=tuple(levels), num_frames=1)

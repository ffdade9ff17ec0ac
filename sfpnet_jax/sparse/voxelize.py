"""Host-side voxelization (NumPy, vectorized).

Points ``[P, 3 + F]`` become unique integer voxel coordinates, per-voxel features and a
point -> voxel inverse index, in the two modes the SFPNet authors use:

* ``mode="random"`` (training): each voxel keeps one random point of the voxel, its features
  and its label;
* ``mode="mean"`` (evaluation): each voxel's features are the mean of its points; its label is
  the majority label of its points.

Per-point predictions are recovered as ``voxel_logits[inverse]``.

With a ``point_range`` every point's xyz is **clamped** into the range for its voxel coordinate and
for the per-voxel ``xyz`` (what the positional embedding sees), while its features stay
unclipped, as the authors do: no point is ever dropped, so every point gets a prediction.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Sequence

import numpy as np

from sfpnet_jax.errors import UserInputError


class VoxelizationError(UserInputError):
    """Bad input to the voxelizer (names the frame when one is given)."""


@dataclasses.dataclass(frozen=True)
class Voxels:
    """One frame after voxelization.

    coords:   [V, 3] int32 integer voxel coordinates ``floor((clamped xyz - origin) / voxel_size)``.
    feats:    [V, F] float32 per-voxel features (all point columns, xyz included, unclamped).
    xyz:      [V, 3] float32 per-voxel position after clamping to ``point_range`` (equal to
              ``feats[:, :3]`` without a range): the input of the positional embedding.
    inverse:  [P] int32 voxel of every input point; -1 only for points dropped by
              ``max_voxels`` (a training-time crop).
    labels:   [V] int32 per-voxel labels, or None when no labels were given.
    origin:   [3] float32, the world position of voxel (0, 0, 0)'s corner.
    """

    coords: np.ndarray
    feats: np.ndarray
    xyz: np.ndarray
    inverse: np.ndarray
    labels: np.ndarray | None
    origin: np.ndarray

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])


def _check_points(points: np.ndarray, labels: np.ndarray | None, where: str) -> None:
    if points.ndim != 2 or points.shape[1] < 3:
        raise VoxelizationError(f"{where}: points must be [P, 3+F], got shape {points.shape}")
    if points.shape[0] == 0:
        raise VoxelizationError(f"{where}: empty frame (0 points)")
    bad = ~np.isfinite(points[:, :3]).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise VoxelizationError(
            f"{where}: {int(bad.sum())} point(s) have NaN/inf coordinates (first at row {first})")
    if labels is not None and labels.shape != (points.shape[0],):
        raise VoxelizationError(
            f"{where}: {points.shape[0]} points but labels have shape {labels.shape}")


def _majority(voxel_of_point: np.ndarray, labels: np.ndarray, num_voxels: int) -> np.ndarray:
    """Most frequent label per voxel (ties -> smallest label), vectorized."""
    lab = labels.astype(np.int64)
    lo = lab.min()
    span = int(lab.max() - lo + 1)
    key = voxel_of_point.astype(np.int64) * span + (lab - lo)
    uniq, counts = np.unique(key, return_counts=True)
    vox = uniq // span
    # Sort by (voxel, -count, label): the first row of each voxel is its majority label.
    order = np.lexsort((uniq % span, -counts, vox))
    vox_sorted = vox[order]
    first = np.ones(len(order), bool)
    first[1:] = vox_sorted[1:] != vox_sorted[:-1]
    out = np.empty(num_voxels, np.int64)
    out[vox_sorted[first]] = (uniq[order][first] % span) + lo
    return out.astype(np.int32)


def _unique_rows(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(grid, axis=0, return_inverse=True)`` of ``[P, 3]`` int64 rows (sorted rows,
    each row's index), through one int64 key per row: the key is monotone in the row's
    lexicographic order, so the result is identical; a 1-D sort instead of a sort of row views.
    Falls back to ``np.unique(axis=0)`` where the extent overflows int64 keys."""
    lo = grid.min(axis=0)
    ext = grid.max(axis=0) - lo + 1
    if float(np.prod(ext.astype(np.float64))) >= 2.0**62:
        coords, inverse = np.unique(grid, axis=0, return_inverse=True)
        return coords, inverse.reshape(-1)
    keys = (grid[:, 0] - lo[0]) * (ext[1] * ext[2]) + (grid[:, 1] - lo[1]) * ext[2] + (grid[:, 2] - lo[2])
    order = np.argsort(keys)
    sorted_keys = keys[order]
    first = np.empty(keys.shape[0], bool)
    first[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    inverse = np.empty(keys.shape[0], np.int64)
    inverse[order] = np.cumsum(first) - 1
    return grid[order[first]], inverse


def voxelize(
    points: np.ndarray,
    voxel_size: float | Sequence[float],
    *,
    labels: np.ndarray | None = None,
    mode: Literal["mean", "random"] = "mean",
    rng: np.random.Generator | None = None,
    point_range: Sequence[float] | None = None,
    max_voxels: int | None = None,
    origin: Sequence[float] | None = None,
    where: str = "frame",
) -> Voxels:
    """Voxelize one frame.

    Args:
      points: [P, 3+F] float array, xyz first.
      voxel_size: edge length (scalar or per axis), metres.
      labels: optional [P] int labels.
      mode: "random" keeps one random point per voxel (training); "mean" averages (evaluation).
      rng: random generator for "random" mode and the ``max_voxels`` seed point.
      point_range: optional (xmin, ymin, zmin, xmax, ymax, zmax); xyz is clamped into it (for
        the voxel grid and ``Voxels.xyz``; features keep the raw values), never dropped.
      max_voxels: optional cap (the authors' ``voxel_max``): keep the ``max_voxels`` voxels
        nearest a random seed voxel, drop the rest (their points get inverse -1).
      origin: world position of voxel (0,0,0); default ``point_range[:3]`` when given, else 0
        (coordinates may then be negative, which the engine supports).
      where: a name for the frame (file or id) used in error messages.
    """
    points = np.asarray(points)
    if labels is not None:
        labels = np.asarray(labels)
    _check_points(points, labels, where)
    if mode not in ("mean", "random"):
        raise VoxelizationError(f"{where}: mode must be 'mean' or 'random', got {mode!r}")
    vs = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,))
    if not (vs > 0).all():
        raise VoxelizationError(f"{where}: voxel_size must be positive, got {voxel_size}")
    if max_voxels is not None and max_voxels < 1:
        raise VoxelizationError(f"{where}: max_voxels must be >= 1, got {max_voxels}")
    rng = rng if rng is not None else np.random.default_rng(0)
    num_points = points.shape[0]
    xyz = points[:, :3].astype(np.float64)

    if point_range is not None:
        pr = np.asarray(point_range, np.float64)
        if pr.shape != (6,) or not (pr[3:] > pr[:3]).all():
            raise VoxelizationError(f"{where}: point_range must be 6 numbers (xmin, ymin, zmin, "
                                    f"xmax, ymax, zmax) with max > min, got {list(pr.reshape(-1))}")
        xyz = np.clip(xyz, pr[:3], pr[3:])
    if origin is not None:
        org = np.asarray(origin, np.float64)
    elif point_range is not None:
        org = np.asarray(point_range[:3], np.float64)
    else:
        org = np.zeros(3)

    grid = np.floor((xyz - org) / vs).astype(np.int64)
    coords, inverse = _unique_rows(grid)
    num_vox = coords.shape[0]

    if mode == "random":
        # A random permutation, then the first point of each voxel in that order.
        perm = rng.permutation(num_points)
        chosen = np.full(num_vox, -1, np.int64)
        # Reverse assignment: the last write wins, so write in reverse permutation order.
        chosen[inverse[perm[::-1]]] = perm[::-1]
        feats = points[chosen].astype(np.float32)
        vox_xyz = xyz[chosen].astype(np.float32)
        vox_labels = None if labels is None else labels[chosen].astype(np.int32)
    else:
        counts = np.bincount(inverse, minlength=num_vox).astype(np.float64)[:, None]
        # per-column bincount: the same float64 additions in the same (point) order as
        # np.add.at(sums, inverse, values), so bit for bit the same sums, several times faster
        values = np.concatenate([points.astype(np.float64), xyz], axis=1)
        sums = np.stack([np.bincount(inverse, weights=values[:, j], minlength=num_vox)
                         for j in range(values.shape[1])], axis=1)
        feats = (sums[:, :-3] / counts).astype(np.float32)
        vox_xyz = (sums[:, -3:] / counts).astype(np.float32)
        vox_labels = None if labels is None else _majority(inverse, labels, num_vox)

    if max_voxels is not None and num_vox > max_voxels:
        seed = int(rng.integers(num_vox))
        d2 = ((coords - coords[seed]) * vs) ** 2
        sel = np.sort(np.argsort(d2.sum(axis=1), kind="stable")[:max_voxels])
        remap = np.full(num_vox, -1, np.int64)
        remap[sel] = np.arange(sel.shape[0])
        coords, feats, vox_xyz = coords[sel], feats[sel], vox_xyz[sel]
        vox_labels = None if vox_labels is None else vox_labels[sel]
        inverse = np.where(inverse >= 0, remap[np.maximum(inverse, 0)], -1)

    if np.abs(coords).max(initial=0) >= 2**30:
        raise VoxelizationError(f"{where}: voxel coordinates overflow int32; check voxel_size/units")
    return Voxels(coords=coords.astype(np.int32), feats=feats, xyz=vox_xyz,
                  inverse=inverse.astype(np.int32),
                  labels=vox_labels, origin=org.astype(np.float32))

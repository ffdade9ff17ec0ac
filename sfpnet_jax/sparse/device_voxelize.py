"""Voxelization on the device: a jit/vmap-compatible twin of the host voxelizer's evaluation
mode (:func:`sfpnet_jax.sparse.voxelize.voxelize`, ``mode="mean"``).

Padded raw points ``[P_cap, 3 + F]`` (the first ``num_points`` rows real) become the host's
voxels, row for row: the unique voxel coordinates in lexicographic order, each voxel's mean
features and mean clamped xyz, and the point -> voxel inverse, at a fixed voxel capacity. The
true voxel count is always returned, so a frame with more voxels than the capacity is reported
(the caller runs it at a larger capacity), never truncated.

Exactness: the host computes the grid ``floor((clip(xyz) - origin) / voxel_size)`` and the
per-voxel sums in float64. A float32 grid would put points within ~1e-7 of a voxel face into
the neighbouring voxel (a point stored as 15.7, float32 15.69999981, is voxel 356 of 0.1 m above
-20 in float64 and 357 in float32; on random coordinates about one in 40,000), so these steps
run in float64 here too (``jax.enable_x64`` around them: IEEE
subtraction, division and floor are the same on XLA:CPU, XLA:GPU and in NumPy, provided that
no compiler turns the division into a multiplication: :func:`_divide`). The sums add the
points of a voxel in input order, as the host's ``bincount`` does: on XLA:CPU (sequential
scatter) the features are bit for bit the host's. Inputs are float32 (what LiDAR files hold);
float64 points are rounded to float32 first.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["DeviceVoxels", "voxelize_on_device", "grid_constants"]

_COORD_LIMIT = 2**30
"""As the host voxelizer: larger voxel coordinates are an error (units, voxel size)."""


class DeviceVoxels(NamedTuple):
    """One frame voxelized at a fixed capacity ``V`` (rows past ``num_voxels`` are zero).

    coords:     [V, 3] int32 voxel coordinates, lexicographically sorted (the host's order).
    feats:      [V, C] float32 per-voxel mean of every point column (unclamped).
    xyz:        [V, 3] float32 per-voxel mean of the clamped xyz.
    inverse:    [P] int32 voxel row of every point; ``V`` (the row past the end) for padding
                points, and a row ``>= V`` for points of voxels past the capacity.
    num_voxels: [] int32 voxels of the frame, which may exceed ``V`` (then it did not fit).
    in_range:   [] bool every voxel coordinate is below 2**30 in magnitude (the host's check).
    """

    coords: jax.Array
    feats: jax.Array
    xyz: jax.Array
    inverse: jax.Array
    num_voxels: jax.Array
    in_range: jax.Array


def grid_constants(voxel_size: float | Sequence[float], point_range: Sequence[float] | None = None,
                   origin: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``(voxel size [3], point range [6] or None, origin [3])`` in float64, as the host
    voxelizer derives them (origin: given, else the range's minimum, else 0)."""
    vs = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,)).copy()
    if not (vs > 0).all():
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    pr = None
    if point_range is not None:
        pr = np.asarray(point_range, np.float64).reshape(-1)
        if pr.shape != (6,) or not (pr[3:] > pr[:3]).all():
            raise ValueError(f"point_range must be 6 numbers (min xyz, max xyz) with max > min, "
                             f"got {list(pr)}")
    if origin is not None:
        org = np.asarray(origin, np.float64).reshape(3)
    elif pr is not None:
        org = pr[:3].copy()
    else:
        org = np.zeros(3)
    return vs, pr, org


def _divide(num: jax.Array, den: jax.Array) -> jax.Array:
    """``num / den`` with ``den`` broadcast, divided element by element as IEEE (and NumPy) do.
    XLA:CPU's simplifier rewrites a division by a broadcast (a constant, a scalar, a column)
    into a multiplication by its reciprocal (XLA:GPU's does for a constant), which rounds
    differently (measured: ``35.3 / 0.1`` gives 352.99999999999994 divided, 353.0 by the
    reciprocal: another voxel). The divisor is
    therefore made a value of the full shape (``den + 0 * num``; ``num`` is finite here), which
    no rule of the simplifier turns into a reciprocal."""
    return num / (den + 0.0 * num)


def voxelize_on_device(points: jax.Array, num_points: jax.Array, *, capacity: int,
                       voxel_size: float | Sequence[float],
                       point_range: Sequence[float] | None = None,
                       origin: Sequence[float] | None = None) -> DeviceVoxels:
    """Voxelize the first ``num_points`` rows of ``points [P, C]`` (xyz first) into at most
    ``capacity`` voxels, as ``voxelize(points[:num_points], voxel_size, mode="mean",
    point_range=point_range, origin=origin)`` does on the host (module doc). Pure; the voxel
    size, range and origin are trace-time constants."""
    num_p, num_c = points.shape
    if num_c < 3:
        raise ValueError(f"points must be [P, 3+F], got shape {points.shape}")
    vs, pr, org = grid_constants(voxel_size, point_range, origin)
    points = points.astype(jnp.float32)
    valid = jnp.arange(num_p, dtype=jnp.int32) < num_points
    with jax.enable_x64(True):
        pts = points.astype(jnp.float64)                                  # [P, C]
        xyz = pts[:, :3]
        if pr is not None:
            xyz = jnp.clip(xyz, jnp.asarray(pr[:3]), jnp.asarray(pr[3:]))
        grid = jnp.floor(_divide(xyz - jnp.asarray(org), jnp.asarray(vs)))  # [P, 3] float64
        fits = jnp.abs(grid) < _COORD_LIMIT
        in_range = jnp.all(fits | ~valid[:, None])
        grid = jnp.where(fits & valid[:, None], grid, 0.0).astype(jnp.int32)
        index = jnp.arange(num_p, dtype=jnp.int32)
        # padding last; within a voxel, points in input order (the host's summation order)
        pad, g0, g1, g2, order = lax.sort(((~valid).astype(jnp.int32), grid[:, 0], grid[:, 1],
                                           grid[:, 2], index), num_keys=5)
        real = pad == 0
        changed = jnp.concatenate([jnp.ones((1,), bool),
                                   (g0[1:] != g0[:-1]) | (g1[1:] != g1[:-1]) | (g2[1:] != g2[:-1])])
        first = real & changed
        row = jnp.cumsum(first, dtype=jnp.int32) - 1                     # [P] voxel of each sorted point
        num_voxels = jnp.sum(first, dtype=jnp.int32)
        # padding points: the row past the end in the inverse, past every row in the sums
        # (the segment ids stay sorted when the voxels overflow the capacity)
        inverse = jnp.zeros((num_p,), jnp.int32).at[order].set(jnp.where(real, row, capacity),
                                                               unique_indices=True)
        row = jnp.where(real, row, _COORD_LIMIT)
        firsts = jnp.where(first, row, _COORD_LIMIT)                     # one write per voxel
        coords = jnp.zeros((capacity, 3), jnp.int32).at[firsts].set(
            jnp.stack([g0, g1, g2], axis=1), mode="drop")
        values = jnp.concatenate([pts, xyz], axis=1)[order]               # [P, C + 3] sorted
        sums = jax.ops.segment_sum(values, row, num_segments=capacity, indices_are_sorted=True)
        counts = jax.ops.segment_sum(real.astype(jnp.float64), row, num_segments=capacity,
                                     indices_are_sorted=True)
        means = _divide(sums, jnp.maximum(counts, 1.0)[:, None])
        feats = means[:, :num_c].astype(jnp.float32)
        vox_xyz = means[:, num_c:].astype(jnp.float32)
    out = DeviceVoxels(coords=coords, feats=feats, xyz=vox_xyz, inverse=inverse,
                       num_voxels=num_voxels, in_range=in_range)
    # nothing 64-bit leaves the float64 region (under x64, integer reductions default to int64)
    assert all(x.dtype.itemsize <= 4 for x in out), [x.dtype for x in out]
    return out

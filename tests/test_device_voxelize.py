"""The device voxelizer (``sparse.device_voxelize``) against the host voxelizer: the same voxels,
order, inverse and features, bit for bit on XLA:CPU, for frames whose points sit on voxel
faces (where a float32 grid would put them elsewhere)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfpnet_jax.sparse.device_voxelize import voxelize_on_device
from sfpnet_jax.sparse.voxelize import voxelize

RANGE = (-20.0, -20.0, -3.0, 20.0, 20.0, 5.0)


def _frame(num_points: int, seed: int) -> np.ndarray:
    """Street-like points, some past the range, some exactly on voxel faces and range faces."""
    rng = np.random.default_rng(seed)
    xyz = np.c_[rng.uniform(-25, 25, (num_points, 2)), rng.uniform(-4, 6, num_points)]
    k = num_points // 10
    xyz[:k] = np.round(xyz[:k] / 0.1) * 0.1                # on faces of 0.1 m voxels
    xyz[k:2 * k] = np.round(xyz[k:2 * k] * 4) / 4          # on faces of 0.25 m voxels (exact)
    xyz[2 * k:2 * k + 20, 0] = 20.0                        # on the range's faces
    xyz[2 * k + 20:2 * k + 40, 2] = 5.0
    feats = np.c_[xyz, rng.uniform(0, 1, num_points)]
    return feats.astype(np.float32)


def _device(points, num_points, capacity, **grid):
    fn = jax.jit(lambda p, n: voxelize_on_device(p, n, capacity=capacity, **grid))
    return jax.tree_util.tree_map(np.asarray, fn(jnp.asarray(points), jnp.int32(num_points)))


def _assert_same(dev, host, num_points: int, capacity: int) -> None:
    n = host.num_voxels
    assert int(dev.num_voxels) == n and bool(dev.in_range)
    np.testing.assert_array_equal(dev.coords[:n], host.coords)
    np.testing.assert_array_equal(dev.feats[:n], host.feats)          # bit for bit (CPU)
    np.testing.assert_array_equal(dev.xyz[:n], host.xyz)
    np.testing.assert_array_equal(dev.inverse[:num_points], host.inverse)
    assert (dev.inverse[num_points:] == capacity).all()              # padding: the row past the end
    assert not dev.coords[n:].any() and not dev.feats[n:].any()


@pytest.mark.parametrize("grid", [
    dict(voxel_size=0.1, point_range=RANGE),
    dict(voxel_size=0.25, point_range=RANGE),
    dict(voxel_size=(0.3, 0.2, 0.1)),                          # no range: origin 0, negative coords
    # 15.25 - -20.05 = 35.3: 35.3 / 0.1 is voxel 352 divided, 353 by XLA:CPU's reciprocal
    dict(voxel_size=0.1, point_range=RANGE, origin=(-20.05, -20.0, -3.0)),
], ids=["range", "exact-faces", "anisotropic-unclamped", "origin"])
def test_device_voxelizer_equals_host_voxelizer(grid):
    points = _frame(3000, 0)
    padded = np.concatenate([points, np.full((500, 4), 7.0, np.float32)])   # padding rows ignored
    host = voxelize(points, grid["voxel_size"], mode="mean", point_range=grid.get("point_range"),
                    origin=grid.get("origin"))
    cap = host.num_voxels + 37
    _assert_same(_device(padded, len(points), cap, **grid), host, len(points), cap)


def test_points_on_faces_need_the_float64_grid():
    """The frames above can tell the two grids apart: in float32, points on voxel faces (a
    coordinate stored as 15.7 is 356.99999809 voxels above -20) land in other voxels than the
    host's float64 grid puts them."""
    points = _frame(3000, 0)
    host = voxelize(points, 0.1, mode="mean", point_range=RANGE)
    xyz = np.clip(points[:, :3], np.float32(RANGE[:3]), np.float32(RANGE[3:]))
    grid32 = np.floor((xyz - np.float32(RANGE[:3])) / np.float32(0.1)).astype(np.int64)
    differs = (grid32 != host.coords[host.inverse]).any(axis=1)
    assert differs.sum() >= 20, differs.sum()


def test_one_point_and_at_capacity_frames():
    points = _frame(400, 1)
    one = voxelize(points[:1], 0.1, mode="mean", point_range=RANGE)
    _assert_same(_device(points, 1, 8, voxel_size=0.1, point_range=RANGE), one, 1, 8)
    full = voxelize(points, 0.1, mode="mean", point_range=RANGE)
    cap = full.num_voxels                                     # exactly at capacity
    _assert_same(_device(points, len(points), cap, voxel_size=0.1, point_range=RANGE), full,
                 len(points), cap)


def test_overflow_reports_the_frames_own_count():
    """More voxels than the capacity: the true count (never truncated silently), and the
    voxels that fit are the host's first ones."""
    points = _frame(2000, 2)
    host = voxelize(points, 0.1, mode="mean", point_range=RANGE)
    cap = host.num_voxels - 100
    dev = _device(points, len(points), cap, voxel_size=0.1, point_range=RANGE)
    assert int(dev.num_voxels) == host.num_voxels > cap
    np.testing.assert_array_equal(dev.coords, host.coords[:cap])
    np.testing.assert_array_equal(dev.feats, host.feats[:cap])
    np.testing.assert_array_equal(dev.inverse, host.inverse)        # rows past the capacity too


def test_coordinates_past_the_range_of_int32_are_flagged():
    points = _frame(100, 3)
    points[7, 0] = 3e8
    dev = _device(points, len(points), 256, voxel_size=0.01)
    assert not bool(dev.in_range)
    # padding rows are not looked at
    ok = _device(points[:7], 7, 256, voxel_size=0.01)
    assert bool(ok.in_range)


def test_vmap_voxelizes_each_frame_as_alone():
    a, b = _frame(600, 4), _frame(600, 5)
    fn = jax.jit(jax.vmap(lambda p, n: voxelize_on_device(p, n, capacity=1024, voxel_size=0.25,
                                                          point_range=RANGE)))
    out = fn(jnp.stack([a, b]), jnp.array([600, 450], jnp.int32))
    for i, (pts, n) in enumerate(((a, 600), (b, 450))):
        host = voxelize(pts[:n], 0.25, mode="mean", point_range=RANGE)
        _assert_same(jax.tree_util.tree_map(lambda x: np.asarray(x[i]), out), host, n, 1024)

"""Voxelizer, neighbour tables and batches: properties (hypothesis) and bad input."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sfpnet_jax.sparse import tables
from sfpnet_jax.sparse.batch import (CapacityError, CapacityPolicy, FrameVoxels, build_batch,
                                     count_shapes, shape_signature)
from sfpnet_jax.sparse.tables import KernelSpec, TableError
from sfpnet_jax.sparse.voxelize import VoxelizationError, voxelize

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

coord_values = st.integers(-8, 8).map(lambda v: v * 0.25)  # includes exact voxel boundaries
point_clouds = hnp.arrays(np.float32, st.tuples(st.integers(1, 60), st.just(4)),
                          elements=st.floats(-2.0, 2.0, width=32)).map(
    lambda a: np.round(a * 4) / 4 if a[0, 0] > 0 else a)  # some clouds sit on the grid


@SETTINGS
@given(points=point_clouds, mode=st.sampled_from(["mean", "random"]))
def test_inverse_reconstructs_voxels(points, mode):
    labels = (np.arange(len(points)) % 3).astype(np.int32)
    v = voxelize(points, 0.5, labels=labels, mode=mode, rng=np.random.default_rng(1))
    assert (v.inverse >= 0).all()
    # every point lies in the voxel its inverse index names
    np.testing.assert_array_equal(np.floor(points[:, :3].astype(np.float64) / 0.5).astype(np.int32),
                                  v.coords[v.inverse])
    # voxels are unique
    assert len(np.unique(v.coords, axis=0)) == v.num_voxels
    if mode == "mean":
        for j in range(v.num_voxels):
            np.testing.assert_allclose(v.feats[j], points[v.inverse == j].mean(0), rtol=1e-5, atol=1e-5)
    else:
        # the kept point is one of the voxel's own points, with its own label
        for j in range(v.num_voxels):
            members = points[v.inverse == j]
            assert (np.abs(members - v.feats[j]).max(axis=1) == 0).any()


def test_duplicates_negative_coords_and_single_point():
    pts = np.array([[-0.05, -0.05, -0.05, 1.0], [-0.05, -0.05, -0.05, 3.0], [0.0, 0.0, 0.0, 5.0],
                    [0.1, 0.0, 0.0, 7.0]], np.float32)
    v = voxelize(pts, 0.1, mode="mean")
    assert v.num_voxels == 3
    np.testing.assert_array_equal(v.coords[v.inverse[0]], [-1, -1, -1])
    assert v.inverse[0] == v.inverse[1]
    np.testing.assert_allclose(v.feats[v.inverse[0], 3], 2.0)
    # exactly on a boundary: 0.1 / 0.1 = 1 -> voxel 1
    np.testing.assert_array_equal(v.coords[v.inverse[3]], [1, 0, 0])
    one = voxelize(pts[:1], 0.1, mode="random")
    assert one.num_voxels == 1 and one.inverse.tolist() == [0]


def test_majority_label_and_clipping_and_cap():
    pts = np.array([[0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [5.0, 0, 0], [9.0, 9.0, 9.0]], np.float32)
    labels = np.array([4, 2, 2, 7, 1])
    v = voxelize(pts, 1.0, labels=labels, mode="mean", point_range=(-1, -1, -1, 8, 8, 8))
    assert (v.inverse >= 0).all()                  # clamped, never dropped
    far = v.inverse[-1]
    np.testing.assert_array_equal(v.coords[far], [9, 9, 9])    # (8, 8, 8) - origin (-1, -1, -1)
    np.testing.assert_allclose(v.xyz[far], [8, 8, 8])          # clamped position (embedding)
    np.testing.assert_allclose(v.feats[far], [9, 9, 9])        # raw features
    np.testing.assert_allclose(v.xyz[v.inverse[:4]], v.feats[v.inverse[:4]])   # inside: equal
    assert v.labels[v.inverse[0]] == 2
    capped = voxelize(pts[:4], 1.0, mode="mean", max_voxels=1, rng=np.random.default_rng(0))
    assert capped.num_voxels == 1
    kept = capped.inverse >= 0
    assert kept.sum() in (1, 3)                   # either the 3 clustered points or the far one


@pytest.mark.parametrize("bad, match", [
    (np.zeros((0, 3), np.float32), "empty frame"),
    (np.array([[0, 0, np.nan]], np.float32), "NaN"),
    (np.array([[0, 0, np.inf]], np.float32), "NaN/inf"),
    (np.zeros((4, 2), np.float32), r"\[P, 3\+F\]"),
])
def test_voxelize_bad_input(bad, match):
    with pytest.raises(VoxelizationError, match=match):
        voxelize(bad, 0.1, where="seq00/000001.bin")


def test_voxelize_error_names_frame_and_label_mismatch():
    with pytest.raises(VoxelizationError, match="seq00/000001.bin.*labels"):
        voxelize(np.zeros((5, 3), np.float32), 0.1, labels=np.zeros(4), where="seq00/000001.bin")


@st.composite
def voxel_sets(draw):
    frames = draw(st.integers(1, 3))
    rows = []
    for b in range(frames):
        n = draw(st.integers(1, 40))
        cells = draw(st.lists(st.tuples(st.integers(-6, 6), st.integers(-6, 6), st.integers(-3, 3)),
                              min_size=n, max_size=n, unique=True))
        rows += [(b,) + c for c in cells]
    return np.asarray(rows, np.int32)


@SETTINGS
@given(coords=voxel_sets(), k=st.sampled_from([3, 5]), dil=st.sampled_from([1, 2]))
def test_table_is_symmetric_exact_and_frame_local(coords, k, dil):
    spec = KernelSpec.cubic(k, dil)
    table = tables.neighbor_table(coords, spec)
    off = spec.offsets()
    kvol = spec.volume
    lookup = {tuple(c): i for i, c in enumerate(coords.tolist())}
    for kk in range(kvol):
        for j in range(len(coords)):
            want = lookup.get((coords[j, 0],) + tuple(coords[j, 1:] + off[kk]), -1)
            assert table[kk, j] == want
            if want >= 0:   # symmetry: j is want's neighbour at -offset
                assert table[kvol - 1 - kk, want] == j
                assert coords[want, 0] == coords[j, 0]


def test_smaller_tables_derive_from_larger():
    rng = np.random.default_rng(0)
    c = np.unique(rng.integers(0, 8, (200, 3)), axis=0)
    coords = np.concatenate([np.zeros((len(c), 1), int), c], 1).astype(np.int32)
    tabs = tables.neighbor_tables(coords, [KernelSpec.cubic(k) for k in (3, 5, 7)])
    for k in (3, 5):
        np.testing.assert_array_equal(tabs[KernelSpec.cubic(k)], tables.neighbor_table(coords, KernelSpec.cubic(k)))


def test_rulebook_covers_every_pair_once():
    rng = np.random.default_rng(1)
    c = np.unique(rng.integers(0, 6, (100, 3)), axis=0)
    coords = np.concatenate([np.zeros((len(c), 1), int), c], 1).astype(np.int32)
    spec = KernelSpec.cubic(3)
    table = tables.neighbor_table(coords, spec)
    rb = tables.subm_rulebook(table, spec, tile=8)
    n = len(coords)
    real = rb.out_rows < n
    got = set(zip(rb.in_rows[real].tolist(), rb.out_rows[real].tolist(),
                  np.broadcast_to(rb.kernel[:, None], rb.in_rows.shape)[real].tolist()))
    ks, js = np.nonzero(table >= 0)
    want = {(int(table[k, j]), int(j), int(k)) for k, j in zip(ks, js) if k != spec.center}
    assert got == want and len(got) == rb.num_pairs
    # padding pairs point past the end, unique within each tile
    for t in range(rb.num_tiles):
        assert len(set(rb.out_rows[t].tolist())) == rb.in_rows.shape[1]


def test_table_errors():
    with pytest.raises(TableError, match="duplicate"):
        tables.neighbor_table(np.array([[0, 1, 1, 1], [0, 1, 1, 1]], np.int32), KernelSpec.cubic(3))
    with pytest.raises(TableError, match=r"\[N, 4\]"):
        tables.neighbor_table(np.zeros((3, 3), np.int32), KernelSpec.cubic(3))
    with pytest.raises(TableError, match="empty"):
        tables.neighbor_table(np.zeros((0, 4), np.int32), KernelSpec.cubic(3))


def _frame(rng, n, name="f"):
    c = np.unique(rng.integers(0, 30, (n, 3)), axis=0)
    return FrameVoxels(coords=c, feats=rng.standard_normal((len(c), 3)).astype(np.float32),
                       labels=rng.integers(0, 5, len(c)).astype(np.int32), name=name)


def test_batch_levels_and_frames_never_mix():
    rng = np.random.default_rng(0)
    frames = [_frame(rng, 300), _frame(rng, 200)]
    kernels = [[KernelSpec.cubic(3), KernelSpec.cubic(5)]] * 3
    b = build_batch(frames, kernels, tile=32)
    assert len(b.levels) == 3
    for li, lvl in enumerate(b.levels):
        n = int(lvl.valid.sum())
        assert lvl.capacity >= n and lvl.capacity % 256 == 0
        assert set(lvl.rulebooks) == set(kernels[li])
        for rb in lvl.rulebooks.values():
            real = rb.out_rows < lvl.capacity
            assert (rb.in_rows[real] < n).all() and (rb.out_rows[real] < n).all()
            assert (lvl.sample_id[rb.in_rows[real]] == lvl.sample_id[rb.out_rows[real]]).all()
        if lvl.down is not None:
            nxt = b.levels[li + 1]
            real = lvl.down.out_rows < nxt.capacity
            assert (lvl.sample_id[lvl.down.in_rows[real]] == nxt.sample_id[lvl.down.out_rows[real]]).all()
            assert real.sum() == n          # every fine voxel has exactly one parent
    assert (b.labels[int(b.valid.sum()):] == 255).all()


def test_bucketing_limits_distinct_shapes_and_caps_are_errors():
    rng = np.random.default_rng(0)
    kernels = [[KernelSpec.cubic(3)]] * 2
    batches = [build_batch([_frame(rng, int(n))], kernels, tile=32) for n in rng.integers(900, 1000, 30)]
    counts = count_shapes(batches)
    assert sum(counts.values()) == 30 and len(counts) <= 4
    assert shape_signature(batches[0]) in counts
    with pytest.raises(CapacityError, match="max_voxels"):
        build_batch([_frame(rng, 900, name="big.bin")], kernels, policy=CapacityPolicy(max_voxels=100))


def test_points_follow_voxels_through_packing():
    rng = np.random.default_rng(5)
    pts = [rng.uniform(0, 3, (500, 3)).astype(np.float32) for _ in range(2)]
    vox = [voxelize(p, 0.5) for p in pts]
    frames = [FrameVoxels(v.coords, v.feats, inverse=v.inverse, point_labels=np.zeros(len(p), np.int32))
              for v, p in zip(vox, pts)]
    b = build_batch(frames, [[KernelSpec.cubic(3)]], with_points=True)
    pv = np.asarray(b.point_voxel)
    for f in range(len(pts)):
        rows = pv[np.asarray(b.point_sample) == f]
        # each point's row holds the mean of its voxel
        np.testing.assert_allclose(b.feats[rows], vox[f].feats[vox[f].inverse], rtol=1e-6)
        assert (b.levels[0].coords[rows, 0] == f).all()


@pytest.mark.parametrize("mode", ["mean", "random"])
def test_point_range_clamps_every_point(mode):
    """Points outside the range share the voxel of their clamped position; features stay raw."""
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-60, 60, (400, 3)), rng.uniform(0, 1, (400, 1))], 1).astype(np.float32)
    pr = (-51.2, -51.2, -4.0, 51.2, 51.2, 2.4)
    v = voxelize(pts, 0.5, mode=mode, point_range=pr, rng=np.random.default_rng(0))
    assert (v.inverse >= 0).all()
    clamped = np.clip(pts[:, :3].astype(np.float64), pr[:3], pr[3:])
    np.testing.assert_array_equal(v.coords[v.inverse], np.floor((clamped - pr[:3]) / 0.5))
    assert (v.xyz >= np.float32(pr[:3]) - 1e-5).all() and (v.xyz <= np.float32(pr[3:]) + 1e-5).all()
    if mode == "mean":
        for j in rng.choice(v.num_voxels, 20, replace=False):
            np.testing.assert_allclose(v.xyz[j], clamped[v.inverse == j].mean(0), rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(v.feats[j], pts[v.inverse == j].mean(0), rtol=1e-5, atol=1e-5)
    else:
        # the kept point's raw features and its clamped position
        for j in range(v.num_voxels):
            members = np.flatnonzero(v.inverse == j)
            hit = members[(pts[members] == v.feats[j]).all(1)]
            assert len(hit) >= 1
            np.testing.assert_allclose(v.xyz[j], clamped[hit[0]], rtol=1e-6, atol=1e-6)

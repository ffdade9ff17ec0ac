"""The device table builder (sfpnet_jax.sparse.device_tables) against the host builder: the
same levels, rows and (kernel, input, output) pairs in the same tiles, array for array.

Most checks share one set of fixed capacities (one compiled builder), against the host batch
re-padded to those capacities (``capacity.repad``: what fixed capacities mean on the host).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfpnet_jax.sparse import batch as B
from sfpnet_jax.sparse import device_tables as D
from sfpnet_jax.sparse.capacity import CapacityError, CapacityPolicy, repad
from sfpnet_jax.sparse.tables import KernelSpec, TableError

# two dilation groups (the 5x3x3 kernel and the dilated 3^3), an anisotropic kernel, a level
# without kernels: every branch of the builder
KERNELS = [[KernelSpec.cubic(3), KernelSpec.cubic(5), KernelSpec((5, 3, 3)), KernelSpec.cubic(3, 2)],
           [KernelSpec.cubic(3), KernelSpec((3, 1, 5))],
           []]
TILE = 32
_count = jax.jit(D.count_tables, static_argnums=(2, 3))
CAPS = D.TableCapacities(
    voxels=(2048, 2048, 1024),
    subm_tiles=tuple(tuple((s, t) for s in sorted(set(lv))) for lv, t in zip(KERNELS, (3072, 1024, 0))),
    down_tiles=(128, 64), tile=TILE)


def _frame(rng, n, extent, name, offset=(0, 0, 0), feats=3):
    c = np.unique(rng.integers(-extent, extent, size=(n, 3)), axis=0) + np.asarray(offset)
    c = c[rng.permutation(len(c))]
    return B.FrameVoxels(coords=c, feats=rng.normal(size=(len(c), feats)).astype(np.float32),
                         labels=rng.integers(0, 7, len(c)).astype(np.int32),
                         inverse=rng.integers(0, len(c), 3 * len(c)),
                         point_labels=rng.integers(0, 7, 3 * len(c)).astype(np.int32), name=name)


def _assert_same(host, device):
    h, htree = jax.tree_util.tree_flatten(host)
    d, dtree = jax.tree_util.tree_flatten(device)
    assert htree == dtree
    for i, (a, b) in enumerate(zip(h, d)):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape, (i, a.dtype, b.dtype, a.shape, b.shape)
        np.testing.assert_array_equal(a, b, err_msg=f"leaf {i}")


def _host_at_caps(frames, num_frames, points_cap):
    host = B.build_batch(frames, KERNELS, num_frames=num_frames, tile=TILE, with_points=True,
                         policy=CapacityPolicy(min_points=points_cap, multiple=256))
    like = _caps_template(host, points_cap)
    return repad(host, like)


def _caps_template(host, points_cap):
    """``host`` with every capacity replaced by CAPS's (zeros: only shapes matter to repad)."""
    levels = []
    for li, lv in enumerate(host.levels):
        cap = CAPS.voxels[li]
        rbs = {s: dataclasses.replace(rb, in_rows=np.zeros((t, TILE), np.int32))
               for (s, t), rb in zip(CAPS.subm_tiles[li], (lv.rulebooks[s] for s, _ in CAPS.subm_tiles[li]))}
        down = None if lv.down is None else lv.down.replace(in_rows=np.zeros((CAPS.down_tiles[li], TILE), np.int32))
        levels.append(lv.replace(coords=np.zeros((cap, 4), np.int32), valid=np.zeros(cap, bool), rulebooks=rbs,
                                 down=down))
    return host.replace(levels=tuple(levels), point_voxel=np.zeros(points_cap, np.int32),
                        point_labels=np.zeros(points_cap, np.int32))


def _device(frames, num_frames, points_cap):
    return B.build_batch(frames, KERNELS, num_frames=num_frames, tile=TILE, with_points=True,
                         on_device=True, capacities=CAPS,
                         policy=CapacityPolicy(min_points=points_cap, multiple=256))


@pytest.mark.parametrize("case", ["two_frames", "empty_slot_negative", "one_voxel", "at_capacity"])
def test_device_builder_equals_host_builder(case):
    rng = np.random.default_rng(["two_frames", "empty_slot_negative", "one_voxel", "at_capacity"].index(case))
    points_cap, num_frames = 6144, 3   # one compiled builder for every case; empty frame slots
    if case == "two_frames":
        frames = [_frame(rng, 900, 9, "a"), _frame(rng, 600, 12, "b", feats=3)]
    elif case == "empty_slot_negative":      # negative coordinates, far apart, unused frame slots
        frames = [_frame(rng, 700, 8, "a", offset=(-500, 40, -3)),
                  _frame(rng, 500, 20, "b", offset=(1000, -2000, 7))]
    elif case == "one_voxel":
        frames = [_frame(rng, 1, 1, "single")]
    else:                                     # exactly the level-0 capacity
        f = _frame(rng, 2600, 12, "full")
        keep = np.arange(CAPS.voxels[0])
        frames = [dataclasses.replace(f, coords=f.coords[keep], feats=f.feats[keep], labels=f.labels[keep],
                                      inverse=np.arange(CAPS.voxels[0]),
                                      point_labels=f.labels[keep])]
    host = _host_at_caps(frames, num_frames, points_cap)
    device = _device(frames, num_frames, points_cap)
    _assert_same(host, device)
    # the real pairs: at least one rulebook of the first level is non-trivial
    assert case == "one_voxel" or (np.asarray(device.levels[0].rulebook(KernelSpec.cubic(3)).in_rows)
                                   < CAPS.voxels[0]).any()


def test_default_capacities_are_the_host_policys():
    """Without ``capacities``, a counting pass sizes the batch: the host builder's shapes exactly."""
    rng = np.random.default_rng(7)
    frames = [_frame(rng, 1500, 10, "a"), _frame(rng, 300, 6, "b")]
    kernels = [[KernelSpec.cubic(3), KernelSpec.cubic(5)], [KernelSpec.cubic(3)]]
    host = B.build_batch(frames, kernels, tile=TILE, with_points=True)
    device = B.build_batch(frames, kernels, tile=TILE, with_points=True, on_device=True)
    _assert_same(host, device)


SMALL = D.TableCapacities.uniform([[KernelSpec.cubic(3)], [KernelSpec.cubic(3)]], voxels=1024, tiles=256, tile=TILE)


def test_vmap_builds_each_batch_as_alone():
    """Two batches built under one ``vmap``: each equals its own host build (re-padded)."""
    rng = np.random.default_rng(3)
    coords, valid, hosts = [], [], []
    for b in range(2):
        f = _frame(rng, 200 + 150 * b, 6, f"f{b}")
        c = np.zeros((SMALL.voxels[0], 4), np.int32)
        c[:len(f.coords), 1:] = f.coords
        coords.append(c)
        valid.append(np.arange(SMALL.voxels[0]) < len(f.coords))
        hosts.append(B.build_batch([f], SMALL.kernels, tile=TILE))
    levels, order, report = jax.jit(jax.vmap(lambda c, v: D.build_levels(c, v, SMALL)))(
        np.stack(coords), np.stack(valid))
    D.check_report(report, SMALL)
    for b, host in enumerate(hosts):
        like = host.replace(levels=tuple(
            lv.replace(coords=np.zeros((cap, 4), np.int32), valid=np.zeros(cap, bool),
                       rulebooks={s: rb.replace(in_rows=np.zeros((t, TILE), np.int32))
                                  for (s, t), rb in zip(tiles, lv.rulebooks.values())},
                       down=None if lv.down is None else lv.down.replace(
                           in_rows=np.zeros((SMALL.down_tiles[li], TILE), np.int32)))
            for li, (lv, cap, tiles) in enumerate(zip(host.levels, SMALL.voxels, SMALL.subm_tiles))))
        _assert_same(repad(host, like).levels, jax.tree_util.tree_map(lambda x, b=b: x[b], levels))
        # level 0 comes back sorted: ``order`` gathers the input rows into it
        n = int(np.asarray(host.valid).sum())
        np.testing.assert_array_equal(coords[b][np.asarray(order[b])[:n]], np.asarray(host.levels[0].coords)[:n])


def test_overflow_is_a_capacity_error_naming_what_overflowed():
    rng = np.random.default_rng(5)
    dense = np.stack(np.meshgrid(*[np.arange(13)] * 3, indexing="ij"), -1).reshape(-1, 3)[:2000]
    frame = B.FrameVoxels(coords=dense, feats=np.zeros((len(dense), 3), np.float32), name="dense")
    # a solid block: the 5^3 kernel needs ~2000 * 100 / 32 tiles, past the 3072 of CAPS
    with pytest.raises(CapacityError, match=r"dense: level 0 kernel k5 needs \d+ rulebook tiles, capacity 3072"):
        B.build_batch([frame], KERNELS, tile=TILE, on_device=True, capacities=CAPS)
    too_many = [_frame(rng, 2500, 20, "big")]
    with pytest.raises(CapacityError, match=r"big: \d{4} voxels, level-0 capacity 2048"):
        B.build_batch(too_many, KERNELS, tile=TILE, on_device=True, capacities=CAPS)


def test_report_flags_reach_the_host_errors():
    """Duplicate voxels and coordinates past the 31-bit keys are reported, not mis-built."""
    coords = np.zeros((CAPS.voxels[0], 4), np.int32)
    valid = np.zeros(CAPS.voxels[0], bool)
    valid[:3] = True
    coords[:3, 1:] = [[0, 0, 0], [1, 2, 3], [0, 0, 0]]
    report = _count(coords, valid, CAPS, 2)
    with pytest.raises(TableError, match="duplicate voxels"):
        D.check_report(report, CAPS)
    coords[:3, 1:] = [[0, 0, 0], [1, 2, 3], [2_000_000_000, 0, 0]]
    with pytest.raises(TableError, match="31-bit keys"):
        D.check_report(_count(coords, valid, CAPS, 2), CAPS)
    coords[:3, 1:] = [[0, 0, 0], [1, 2, 3], [4, 5, 6]]
    coords[2, 0] = 2                     # a frame id past num_frames=2
    with pytest.raises(TableError, match="31-bit keys"):
        D.check_report(_count(coords, valid, CAPS, 2), CAPS)
    coords[2, 0] = 0
    rep = jax.device_get(_count(coords, valid, CAPS, 2))
    assert np.asarray(rep.num_voxels).tolist()[0] == 3 and bool(rep.extent_ok) and not bool(rep.duplicates)


def test_count_tables_counts_what_the_host_builds():
    rng = np.random.default_rng(11)
    frames = [_frame(rng, 1200, 9, "a"), _frame(rng, 400, 5, "b")]
    host = B.build_batch(frames, KERNELS, tile=TILE)
    coords = np.zeros((CAPS.voxels[0], 4), np.int32)
    rows = np.concatenate([np.c_[np.full(len(f.coords), b), f.coords] for b, f in enumerate(frames)])
    coords[:len(rows)] = rows
    valid = np.arange(CAPS.voxels[0]) < len(rows)
    rep = jax.device_get(_count(coords, valid, CAPS, 2))
    assert np.asarray(rep.num_voxels).tolist() == [int(np.asarray(lv.valid).sum()) for lv in host.levels]
    for li, lv in enumerate(host.levels):
        # the host's real tiles: tiles holding at least one real pair, per kernel
        for ki, (s, _) in enumerate(CAPS.subm_tiles[li]):
            rb = lv.rulebooks[s]
            real = int((np.asarray(rb.out_rows) < lv.capacity).any(axis=1).sum())
            assert int(np.asarray(rep.subm_tiles[li])[ki]) == real, (li, s)


def test_jit_compatible_without_host_values():
    """The builder traces with abstract inputs (no host round trip inside)."""
    shapes = (jax.ShapeDtypeStruct((CAPS.voxels[0], 4), jnp.int32), jax.ShapeDtypeStruct((CAPS.voxels[0],), bool))
    out = jax.eval_shape(lambda c, v: D.build_levels(c, v, CAPS, 2), *shapes)
    levels, order, report = out
    assert [lv.valid.shape[0] for lv in levels] == list(CAPS.voxels)
    assert levels[0].rulebook(KernelSpec.cubic(5)).in_rows.shape == (3072, TILE)


def test_capacities_grow_to_what_a_batch_needs():
    """The training loop's rule: a report fits the capacities it was built at or not
    (``report_fits``, traced), and ``grown_capacities`` grows only what overflowed, to the
    policy's capacity of the count (what the host builder would pad to)."""
    rng = np.random.default_rng(11)
    frames = [_frame(rng, 1200, 9, "a"), _frame(rng, 400, 5, "b")]
    coords = np.zeros((CAPS.voxels[0], 4), np.int32)
    rows = np.concatenate([np.c_[np.full(len(f.coords), b), f.coords] for b, f in enumerate(frames)])
    coords[:len(rows)] = rows
    valid = np.arange(CAPS.voxels[0]) < len(rows)
    rep = _count(coords, valid, CAPS, 2)
    needs = np.asarray(D.report_vector(rep))
    assert bool(D.report_fits(rep, CAPS))
    vec = D.capacity_vector(CAPS)
    assert len(vec) + 2 == needs.shape[0] and (needs[:len(vec)] <= np.asarray(vec)).all()
    nl = len(CAPS.voxels)
    # level 1 and the first kernel of level 0 one short of what the batch needs
    small = D.capacities_for(CAPS.kernels, [CAPS.voxels[0], int(needs[1]) - 1, CAPS.voxels[2]],
                             [int(needs[nl]) - 1] + list(vec[nl + 1:]), TILE)
    assert not bool(D.report_fits(rep, small))
    policy = CapacityPolicy()
    grown = D.grown_capacities(small, needs, policy)
    gv = D.capacity_vector(grown)
    assert gv[1] == policy.voxels(int(needs[1])) and gv[nl] == policy.tiles(int(needs[nl]))
    assert gv[:1] + gv[2:nl] + gv[nl + 1:] == vec[:1] + vec[2:nl] + vec[nl + 1:]   # the rest as it was
    assert bool(D.report_fits(rep, grown))
    with pytest.raises(TableError, match="duplicate"):
        D.grown_capacities(small, np.r_[needs[:-1], 1], policy)

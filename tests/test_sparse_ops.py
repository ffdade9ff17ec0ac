"""Sparse operators against dense oracles (lax.conv_general_dilated on a scattered grid):
forward and gradients with respect to input and weights."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfpnet_jax.sparse import nn as sparse_nn
from sfpnet_jax.sparse import ops, tables
from sfpnet_jax.sparse.lowering import scan as scan_lowering
from sfpnet_jax.sparse.tables import KernelSpec

GRID = 10


def random_voxels(rng, n=150, grid=GRID, frames=1):
    rows = []
    for b in range(frames):
        cells = rng.choice(grid**3, n, replace=False)
        c = np.stack(np.unravel_index(cells, (grid,) * 3), 1)
        rows.append(np.concatenate([np.full((n, 1), b), c], 1))
    return np.concatenate(rows).astype(np.int32)


def to_rulebook(h):
    return ops.Rulebook(jnp.asarray(h.in_rows), jnp.asarray(h.out_rows), jnp.asarray(h.kernel))


def dense_subm(x, w, coords, spec, frames=1):
    """Oracle: scatter into a dense grid, correlate (spconv convention), read active sites."""
    c = x.shape[1]
    dense = jnp.zeros((frames, GRID, GRID, GRID, c), x.dtype)
    dense = dense.at[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]].set(x)
    kern = w.reshape(*spec.size, c, w.shape[-1])
    out = jax.lax.conv_general_dilated(dense, kern, (1, 1, 1), "SAME", rhs_dilation=spec.dilation,
                                       dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    return out[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]]


SPECS = [KernelSpec.cubic(1), KernelSpec.cubic(3), KernelSpec.cubic(5), KernelSpec.cubic(7),
         KernelSpec.cubic(3, 2), KernelSpec((3, 5, 3), (1, 1, 2))]


@pytest.mark.parametrize("impl", ["scan", "flat", "chunked"])
@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
def test_subm_conv_matches_dense_forward_and_grads(spec, impl):
    rng = np.random.default_rng(spec.volume + sum(spec.dilation))
    coords = random_voxels(rng, frames=2)
    n, cin, cout = coords.shape[0], 5, 6
    table = tables.neighbor_table(coords, spec)
    rb = to_rulebook(tables.subm_rulebook(table, spec, tile=32))
    x = jnp.asarray(rng.standard_normal((n, cin)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((spec.volume, cin, cout)) * 0.3, jnp.float32)
    bias = jnp.asarray(rng.standard_normal(cout), jnp.float32)
    r = jnp.asarray(rng.standard_normal((n, cout)), jnp.float32)
    cj = jnp.asarray(coords)

    def sparse(x, w):
        return ops.subm_conv(x, w, rb, spec, bias, impl=impl)

    def dense(x, w):
        return dense_subm(x, w, cj, spec, frames=2) + bias

    np.testing.assert_allclose(sparse(x, w), dense(x, w), rtol=1e-5, atol=1e-5)
    gs = jax.grad(lambda x, w: (sparse(x, w) * r).sum(), argnums=(0, 1))(x, w)
    gd = jax.grad(lambda x, w: (dense(x, w) * r).sum(), argnums=(0, 1))(x, w)
    for a, b in zip(gs, gd):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("spec,cin,cout,tile", [
    (KernelSpec.cubic(3), 256, 256, 256),     # per-offset loops over 64-row sub-tiles
    (KernelSpec.cubic(5), 128, 136, 64),      # per-offset loops over whole tiles
], ids=["k3_c256_subtiles", "k5_c128_tiles"])
def test_wide_subm_conv_matches_dense(spec, cin, cout, tile):
    """The CPU lowering's per-kernel-offset loops (weights of >= 128 x 128) against the oracle."""
    rng = np.random.default_rng(cin + spec.volume)
    coords = random_voxels(rng, n=300, frames=2)
    n = coords.shape[0]
    rb = to_rulebook(tables.subm_rulebook(tables.neighbor_table(coords, spec), spec, tile=tile))
    x = jnp.asarray(rng.standard_normal((n, cin)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((spec.volume, cin, cout)) / np.sqrt(cin * 4), jnp.float32)
    r = jnp.asarray(rng.standard_normal((n, cout)), jnp.float32)
    cj = jnp.asarray(coords)
    sparse = lambda x, w: ops.subm_conv(x, w, rb, spec, impl="scan")
    dense = lambda x, w: dense_subm(x, w, cj, spec, frames=2)
    np.testing.assert_allclose(sparse(x, w), dense(x, w), rtol=1e-4, atol=1e-4)
    gs = jax.grad(lambda x, w: (sparse(x, w) * r).sum(), argnums=(0, 1))(x, w)
    gd = jax.grad(lambda x, w: (dense(x, w) * r).sum(), argnums=(0, 1))(x, w)
    for a, b in zip(gs, gd):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=2e-4)


@pytest.mark.parametrize("spec,cin,cout,tile,min_macs", [
    (KernelSpec.cubic(3), 256, 256, 64, None),          # chunks of 256 rows (4 sub-tiles of 64)
    (KernelSpec.cubic(5), 128, 128, 32, 1 << 20),       # chunks of 2 tiles of 32, plus tiles
    (KernelSpec.cubic(3), 128, 136, 64, 1 << 21),       # chunks of 2 tiles of 64, plus tiles
], ids=["k3_c256_chunks", "k5_c128_chunks", "k3_c128x136_chunks"])
def test_chunked_offsets_match_dense(spec, cin, cout, tile, min_macs, monkeypatch):
    """Dense voxels (every cell of the grid occupied), so each kernel offset has hundreds of
    pairs: the per-offset loops run their bulk in chunks and the rest in sub-tiles."""
    if min_macs is not None:         # the scan lowering's module reads it (ops re-exports it)
        monkeypatch.setattr(scan_lowering, "_CHUNK_MIN_MACS", min_macs)
    sub = ops._sub_tile(tile, cin, cout)
    assert ops._chunk_rows(sub, cin, cout) > sub
    rng = np.random.default_rng(cin + spec.volume)
    coords = random_voxels(rng, n=GRID ** 3)
    n = coords.shape[0]
    host = tables.subm_rulebook(tables.neighbor_table(coords, spec), spec, tile=tile)
    counts = np.bincount(host.kernel[host.in_rows[:, 0] < n], minlength=spec.volume) * tile
    assert counts.max() >= 2 * ops._chunk_rows(sub, cin, cout)      # chunks do run
    rb = to_rulebook(host)
    x = jnp.asarray(rng.standard_normal((n, cin)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((spec.volume, cin, cout)) / np.sqrt(cin * 4), jnp.float32)
    r = jnp.asarray(rng.standard_normal((n, cout)), jnp.float32)
    cj = jnp.asarray(coords)
    sparse = lambda x, w: ops.subm_conv(x, w, rb, spec, impl="scan")
    dense = lambda x, w: dense_subm(x, w, cj, spec)
    np.testing.assert_allclose(sparse(x, w), dense(x, w), rtol=1e-4, atol=1e-4)
    gs = jax.grad(lambda x, w: (sparse(x, w) * r).sum(), argnums=(0, 1))(x, w)
    gd = jax.grad(lambda x, w: (dense(x, w) * r).sum(), argnums=(0, 1))(x, w)
    for a, b in zip(gs, gd):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=3e-4)


def dense_down(x, w, coords):
    """Oracle for the stride-2 kernel-2 conv: dense strided conv on the even grid."""
    c = x.shape[1]
    dense = jnp.zeros((1, GRID, GRID, GRID, c), x.dtype).at[0, coords[:, 1], coords[:, 2], coords[:, 3]].set(x)
    kern = w.reshape(2, 2, 2, c, w.shape[-1])
    return jax.lax.conv_general_dilated(dense, kern, (2, 2, 2), "VALID",
                                        dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))[0]


def dense_up(xc, w, coarse_coords, fine_coords):
    """Oracle for the inverse conv: fine voxel c takes coarse[c // 2] @ w[c % 2]."""
    g = GRID // 2
    dense = jnp.zeros((g, g, g, xc.shape[1]), xc.dtype).at[
        coarse_coords[:, 1], coarse_coords[:, 2], coarse_coords[:, 3]].set(xc)
    y = jnp.einsum("abci,kio->abcko", dense, w)           # every kernel tap at every coarse site
    f = fine_coords[:, 1:]
    p, rem = f // 2, f % 2
    kidx = rem[:, 0] * 4 + rem[:, 1] * 2 + rem[:, 2]
    return y[p[:, 0], p[:, 1], p[:, 2], kidx]


@pytest.mark.parametrize("impl", ["scan", "flat"])
def test_down_and_up_match_dense(impl):
    rng = np.random.default_rng(7)
    coords = random_voxels(rng, n=200)
    coarse, parent, kidx = tables.downsample(coords)
    rb = to_rulebook(tables.down_rulebook(parent, kidx, len(coords), len(coarse), tile=32))
    cin, cout = 4, 7
    x = jnp.asarray(rng.standard_normal((len(coords), cin)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((8, cin, cout)), jnp.float32)
    cc = jnp.asarray(coarse)
    r = jnp.asarray(rng.standard_normal((len(coarse), cout)), jnp.float32)

    def sparse(x, w):
        return ops.down_conv(x, w, rb, len(coarse), impl=impl)

    def dense(x, w):
        return dense_down(x, w, jnp.asarray(coords))[cc[:, 1], cc[:, 2], cc[:, 3]]

    np.testing.assert_allclose(sparse(x, w), dense(x, w), rtol=1e-5, atol=1e-5)
    gs = jax.grad(lambda x, w: (sparse(x, w) * r).sum(), argnums=(0, 1))(x, w)
    gd = jax.grad(lambda x, w: (dense(x, w) * r).sum(), argnums=(0, 1))(x, w)
    for a, b in zip(gs, gd):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)

    # inverse conv back onto the fine voxels
    xc = jnp.asarray(rng.standard_normal((len(coarse), cout)), jnp.float32)
    wu = jnp.asarray(rng.standard_normal((8, cout, cin)), jnp.float32)
    rf = jnp.asarray(rng.standard_normal((len(coords), cin)), jnp.float32)

    def sparse_up(xc, wu):
        return ops.up_conv(xc, wu, rb, len(coords), impl=impl)

    def oracle_up(xc, wu):
        return dense_up(xc, wu, cc, jnp.asarray(coords))

    np.testing.assert_allclose(sparse_up(xc, wu), oracle_up(xc, wu), rtol=1e-5, atol=1e-5)
    gs = jax.grad(lambda a, b: (sparse_up(a, b) * rf).sum(), argnums=(0, 1))(xc, wu)
    gd = jax.grad(lambda a, b: (oracle_up(a, b) * rf).sum(), argnums=(0, 1))(xc, wu)
    for a, b in zip(gs, gd):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_padding_rows_never_influence_valid_rows():
    """Garbage in padding rows changes neither valid outputs nor gradients of valid inputs."""
    from sfpnet_jax.sparse.batch import CapacityPolicy, FrameVoxels, build_batch

    rng = np.random.default_rng(3)
    coords = random_voxels(rng, n=120)[:, 1:]
    spec = KernelSpec.cubic(3)
    b = build_batch([FrameVoxels(coords, np.zeros((120, 3), np.float32))], [[spec], []],
                    policy=CapacityPolicy(min_voxels=256), tile=16)
    lvl = b.levels[0]
    rb = jax.tree_util.tree_map(jnp.asarray, lvl.rulebooks[spec])
    valid = jnp.asarray(lvl.valid)
    cap = lvl.capacity
    w = jnp.asarray(rng.standard_normal((27, 3, 3)), jnp.float32)
    x = jnp.asarray(rng.standard_normal((cap, 3)), jnp.float32)
    garbage = jnp.where(valid[:, None], x, 1e6)

    def f(x):
        y = ops.subm_conv(x, w, rb, spec)
        return (jnp.where(valid[:, None], y, 0.0) ** 2).sum(), y

    (l1, y1), g1 = jax.value_and_grad(f, has_aux=True)(jnp.where(valid[:, None], x, 0.0))
    (l2, y2), g2 = jax.value_and_grad(f, has_aux=True)(garbage)
    np.testing.assert_allclose(y1[valid], y2[valid], rtol=1e-6)
    np.testing.assert_allclose(g1[valid], g2[valid], rtol=1e-6)
    # and the down map: coarse valid rows only see fine valid rows
    assert float(jnp.abs(g2[~valid]).max()) == 0.0


def test_vmap_over_weights_and_inputs():
    rng = np.random.default_rng(11)
    coords = random_voxels(rng)
    spec = KernelSpec.cubic(3)
    rb = to_rulebook(tables.subm_rulebook(tables.neighbor_table(coords, spec), spec, tile=32))
    xs = jnp.asarray(rng.standard_normal((3, len(coords), 4)), jnp.float32)
    ws = jnp.asarray(rng.standard_normal((3, 27, 4, 5)), jnp.float32)
    f = lambda x, w: ops.subm_conv(x, w, rb, spec)
    batched = jax.jit(jax.vmap(f))(xs, ws)
    for i in range(3):
        np.testing.assert_allclose(batched[i], f(xs[i], ws[i]), rtol=1e-5, atol=1e-5)
    g = jax.vmap(jax.grad(lambda x, w: f(x, w).sum(), argnums=1))(xs, ws)
    np.testing.assert_allclose(g[1], jax.grad(lambda w: f(xs[1], w).sum())(ws[1]), rtol=1e-5, atol=1e-5)


def test_batch_norm_and_pooling_ignore_padding():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((10, 3)), jnp.float32)
    valid = jnp.asarray([True] * 7 + [False] * 3)
    garbage = jnp.where(valid[:, None], x, 1e5)
    mean, var, count = sparse_nn.masked_moments(garbage, valid)
    np.testing.assert_allclose(mean, np.asarray(x[:7]).mean(0), rtol=1e-5)
    np.testing.assert_allclose(var, np.asarray(x[:7]).var(0), rtol=1e-5)
    assert float(count) == 7
    seg = jnp.asarray([0, 0, 1, 1, 1, 0, 1, 2, 2, 2])  # frame 2 = padding (num_segments=2)
    pooled = ops.segment_mean(garbage, seg, 2)
    np.testing.assert_allclose(pooled[0], np.asarray(x)[[0, 1, 5]].mean(0), rtol=1e-5)
    np.testing.assert_allclose(pooled[1], np.asarray(x)[[2, 3, 4, 6]].mean(0), rtol=1e-5)
    back = ops.broadcast_segments(pooled, seg)
    np.testing.assert_allclose(back[7:], 0.0)
    ln = ops.layer_norm(x, None, None, 1e-5)
    xn = np.asarray(x, np.float64)
    ref = (xn - xn.mean(1, keepdims=True)) / np.sqrt(xn.var(1, keepdims=True) + 1e-5)
    np.testing.assert_allclose(ln, ref, rtol=1e-5, atol=1e-6)


def test_even_kernel_is_an_error():
    with pytest.raises(tables.TableError, match="odd"):
        KernelSpec.cubic(2)
    with pytest.raises(tables.TableError, match="odd"):
        KernelSpec((3, 4, 3))

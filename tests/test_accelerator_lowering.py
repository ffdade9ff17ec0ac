"""The accelerator lowering (``chunked``, and ``grouped`` with ragged_dot) against the dense
oracles and the flat lowering's autodiff: forward and gradients of subm, down and up convs,
chunk counts that do not divide the tile count, empty rulebooks, its bounded temporaries, and
how the lowering is selected (argument, environment variable, errors)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.sparse import ops, tables
from sfpnet_jax.sparse.tables import KernelSpec
from tests.test_sparse_ops import dense_down, dense_subm, dense_up, random_voxels, to_rulebook

NEW = ["chunked", "grouped"]


def _subm_case(spec, seed, cin=5, cout=6, tile=32, n=150):
    rng = np.random.default_rng(seed)
    coords = random_voxels(rng, n=n, frames=2)
    rb = to_rulebook(tables.subm_rulebook(tables.neighbor_table(coords, spec), spec, tile=tile))
    x = jnp.asarray(rng.standard_normal((len(coords), cin)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((spec.volume, cin, cout)) * 0.3, jnp.float32)
    r = jnp.asarray(rng.standard_normal((len(coords), cout)), jnp.float32)
    return coords, rb, x, w, r


def _bytes_for_tiles(m, rb, cin, cout):
    """A chunk_bytes that gives exactly ``m`` tiles per chunk."""
    per_tile = 4 * (rb.tile * (2 * cin + cout) + 2 * cin * cout)
    return m * per_tile


@pytest.mark.parametrize("impl", NEW)
@pytest.mark.parametrize("spec,m", [(KernelSpec.cubic(3), 5), (KernelSpec.cubic(5), 7),
                                    (KernelSpec((3, 5, 3), (1, 1, 2)), None)],
                         ids=["k3_m5", "k5_m7", "k353_one_chunk"])
def test_subm_matches_dense_oracle(spec, m, impl):
    coords, rb, x, w, r = _subm_case(spec, spec.volume)
    t = rb.in_rows.shape[0]
    if m is not None:
        assert t % m != 0 and t > m, (t, m)           # the last chunk is partly padding
    cb = None if m is None else _bytes_for_tiles(m, rb, 5, 6)
    if m is not None:
        assert ops.chunk_tiles(t, rb.tile, 5, 6, 4, cb) == m
    cj = jnp.asarray(coords)
    bias = jnp.linspace(-1, 1, 6, dtype=jnp.float32)

    def sparse(x, w):
        return ops.subm_conv(x, w, rb, spec, bias, impl=impl, chunk_bytes=cb)

    def dense(x, w):
        return dense_subm(x, w, cj, spec, frames=2) + bias

    np.testing.assert_allclose(jax.jit(sparse)(x, w), jax.jit(dense)(x, w), rtol=1e-5, atol=1e-5)
    gs = jax.jit(jax.grad(lambda x, w: (sparse(x, w) * r).sum(), argnums=(0, 1)))(x, w)
    gd = jax.jit(jax.grad(lambda x, w: (dense(x, w) * r).sum(), argnums=(0, 1)))(x, w)
    for a, b in zip(gs, gd):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("impl", NEW)
def test_down_and_up_match_dense_oracle(impl):
    rng = np.random.default_rng(7)
    coords = random_voxels(rng, n=200)
    coarse, parent, kidx = tables.downsample(coords)
    rb = to_rulebook(tables.down_rulebook(parent, kidx, len(coords), len(coarse), tile=16))
    cin, cout = 4, 7
    cb = _bytes_for_tiles(3, rb, max(cin, cout), max(cin, cout))   # ~3 tiles per chunk
    assert rb.in_rows.shape[0] % 3 != 0
    x = jnp.asarray(rng.standard_normal((len(coords), cin)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((8, cin, cout)), jnp.float32)
    cc = jnp.asarray(coarse)
    r = jnp.asarray(rng.standard_normal((len(coarse), cout)), jnp.float32)

    def sparse(x, w):
        return ops.down_conv(x, w, rb, len(coarse), impl=impl, chunk_bytes=cb)

    def dense(x, w):
        return dense_down(x, w, jnp.asarray(coords))[cc[:, 1], cc[:, 2], cc[:, 3]]

    np.testing.assert_allclose(jax.jit(sparse)(x, w), jax.jit(dense)(x, w), rtol=1e-5, atol=1e-5)
    gs = jax.jit(jax.grad(lambda x, w: (sparse(x, w) * r).sum(), argnums=(0, 1)))(x, w)
    gd = jax.jit(jax.grad(lambda x, w: (dense(x, w) * r).sum(), argnums=(0, 1)))(x, w)
    for a, b in zip(gs, gd):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)

    xc = jnp.asarray(rng.standard_normal((len(coarse), cout)), jnp.float32)
    wu = jnp.asarray(rng.standard_normal((8, cout, cin)), jnp.float32)
    rf = jnp.asarray(rng.standard_normal((len(coords), cin)), jnp.float32)

    def sparse_up(xc, wu):
        return ops.up_conv(xc, wu, rb, len(coords), impl=impl, chunk_bytes=cb)

    def oracle_up(xc, wu):
        return dense_up(xc, wu, cc, jnp.asarray(coords))

    np.testing.assert_allclose(jax.jit(sparse_up)(xc, wu), jax.jit(oracle_up)(xc, wu), rtol=1e-5, atol=1e-5)
    gs = jax.jit(jax.grad(lambda a, b: (sparse_up(a, b) * rf).sum(), argnums=(0, 1)))(xc, wu)
    gd = jax.jit(jax.grad(lambda a, b: (oracle_up(a, b) * rf).sum(), argnums=(0, 1)))(xc, wu)
    for a, b in zip(gs, gd):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_chunked_matches_flat_autodiff_and_numerical_grads():
    """Same values and gradients as the flat lowering's autodiff (wider channels, padded
    capacity rows), and check_grads' numerical differences on a tiny case."""
    spec = KernelSpec.cubic(3)
    coords, rb, x, w, r = _subm_case(spec, 5, cin=24, cout=40, tile=16, n=120)
    cb = _bytes_for_tiles(5, rb, 24, 40)
    f = {impl: jax.jit(jax.value_and_grad(
        lambda x, w, impl=impl: (ops.subm_conv(x, w, rb, spec, impl=impl, chunk_bytes=cb) * r).sum(),
        argnums=(0, 1))) for impl in ("flat", "chunked")}
    (lf, gf), (lc, gc) = f["flat"](x, w), f["chunked"](x, w)
    np.testing.assert_allclose(lc, lf, rtol=1e-5)
    for a, b in zip(gc, gf):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)

    _, rb2, x2, w2, _ = _subm_case(spec, 9, cin=2, cout=3, tile=8, n=30)
    x2, w2 = x2.astype(jnp.float64) if jax.config.jax_enable_x64 else x2, w2
    cb2 = _bytes_for_tiles(2, rb2, 2, 3)
    check_grads(lambda x, w: ops.subm_conv(x, w, rb2, spec, impl="chunked", chunk_bytes=cb2),
                (x2, w2), order=1, modes=("rev",), atol=5e-2, rtol=5e-2, eps=1e-2)


@pytest.mark.parametrize("impl", NEW)
def test_empty_rulebooks(impl):
    """No pairs: the subm conv is its centre tap, a strided conv gives zeros; gradients too."""
    rng = np.random.default_rng(0)
    spec = KernelSpec.cubic(3)
    empty = ops.Rulebook(jnp.zeros((0, 16), jnp.int32), jnp.zeros((0, 16), jnp.int32),
                         jnp.zeros((0,), jnp.int32))
    x = jnp.asarray(rng.standard_normal((10, 3)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((27, 3, 4)), jnp.float32)
    y = ops.subm_conv(x, w, empty, spec, impl=impl)
    np.testing.assert_allclose(y, x @ w[spec.center], rtol=1e-6)
    gw = jax.grad(lambda w: ops.subm_conv(x, w, empty, spec, impl=impl).sum())(w)
    assert float(jnp.abs(gw.at[spec.center].set(0)).max()) == 0.0
    w8 = w[:8]
    z = ops.down_conv(x, w8, empty, 5, impl=impl)
    assert z.shape == (5, 4) and float(jnp.abs(z).max()) == 0.0
    g = jax.grad(lambda x: ops.down_conv(x, w8, empty, 5, impl=impl).sum())(x)
    assert float(jnp.abs(g).max()) == 0.0


def test_padding_tiles_and_rows_are_inert():
    """A rulebook padded with whole padding tiles (as the capacity ladder does) and garbage in
    the padding rows of x: valid outputs and the weight gradient are unchanged."""
    from sfpnet_jax.sparse.batch import CapacityPolicy, FrameVoxels, build_batch

    rng = np.random.default_rng(3)
    coords = random_voxels(rng, n=120)[:, 1:]
    spec = KernelSpec.cubic(3)
    b = build_batch([FrameVoxels(coords, np.zeros((120, 3), np.float32))], [[spec], []],
                    policy=CapacityPolicy(min_voxels=256, min_tiles=64), tile=16)
    lvl = b.levels[0]
    rb = jax.tree_util.tree_map(jnp.asarray, lvl.rulebooks[spec])
    valid = jnp.asarray(lvl.valid)
    w = jnp.asarray(rng.standard_normal((27, 3, 3)), jnp.float32)
    x = jnp.asarray(rng.standard_normal((lvl.capacity, 3)), jnp.float32)

    def f(x, w, impl):
        y = ops.subm_conv(x, w, rb, spec, impl=impl, chunk_bytes=_bytes_for_tiles(3, rb, 3, 3))
        return (jnp.where(valid[:, None], y, 0.0) ** 2).sum(), y

    clean = jnp.where(valid[:, None], x, 0.0)
    garbage = jnp.where(valid[:, None], x, 1e6)
    vg = jax.jit(jax.value_and_grad(f, argnums=(0, 1), has_aux=True), static_argnums=2)
    (l1, y1), g1 = vg(clean, w, "scan")
    (l2, y2), g2 = vg(garbage, w, "chunked")
    np.testing.assert_allclose(y2[valid], y1[valid], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(g2[0][valid], g1[0][valid], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(g2[1], g1[1], rtol=1e-5, atol=1e-4)


def _temp_bytes(impl, rb, spec, n, c, chunk_bytes=None):
    x = jax.ShapeDtypeStruct((n, c), jnp.float32)
    w = jax.ShapeDtypeStruct((spec.volume, c, c), jnp.float32)

    def loss(x, w):
        return (ops.subm_conv(x, w, rb, spec, impl=impl, chunk_bytes=chunk_bytes) ** 2).sum()

    return jax.jit(jax.grad(loss, argnums=(0, 1))).lower(x, w).compile().memory_analysis().temp_size_in_bytes


def test_chunked_temporaries_are_bounded_by_the_chunk():
    """Compiled (not run) gradient of one k5 conv: the flat lowering's temporaries grow with the
    pairs ([T, tile, C] gathers and [T, C, D] weight copies), the chunked one's with one chunk."""
    spec = KernelSpec.cubic(5)
    n, c, tile, t = 4096, 32, 64, 2048                     # 131k pair slots
    rng = np.random.default_rng(0)
    rb = ops.Rulebook(jnp.asarray(rng.integers(0, n, (t, tile)), jnp.int32),
                      jnp.asarray(rng.integers(0, n, (t, tile)), jnp.int32),
                      jnp.asarray(np.sort(rng.integers(0, spec.volume, t)), jnp.int32))
    chunk = 1 << 20
    flat = _temp_bytes("flat", rb, spec, n, c)
    chunked = _temp_bytes("chunked", rb, spec, n, c, chunk)
    pairs_block = t * tile * c * 4                         # one [pairs, C] float32 block: 16 MiB
    assert flat >= 2 * pairs_block, flat
    dense_part = 6 * n * c * 4 + 3 * spec.volume * c * c * 4   # x/g/dx-sized and dW-sized buffers
    assert chunked <= 4 * chunk + dense_part + (1 << 20), (chunked, chunk, dense_part)
    assert chunked * 8 < flat, (chunked, flat)


def test_selection_argument_environment_and_errors(monkeypatch):
    monkeypatch.delenv(ops.ENV_IMPL, raising=False)
    assert ops.resolve_impl("auto") == ("scan" if jax.default_backend() == "cpu" else "chunked")
    assert ops.resolve_impl("accelerator") == ops.ACCELERATOR_IMPL == "chunked"
    for name in ("scan", "flat", "chunked", "grouped"):
        assert ops.resolve_impl(name) == name
    monkeypatch.setenv(ops.ENV_IMPL, "accelerator")
    assert ops.resolve_impl("auto") == "chunked"
    assert ops.resolve_impl("flat") == "flat"           # an explicit choice wins over the variable
    monkeypatch.setenv(ops.ENV_IMPL, "fast")
    with pytest.raises(UserInputError, match="SFPNET_CONV_IMPL"):
        ops.resolve_impl("auto")
    monkeypatch.delenv(ops.ENV_IMPL)
    with pytest.raises(UserInputError, match="impl must be one of"):
        ops.resolve_impl("gpu")
    spec = KernelSpec.cubic(3)
    _, rb, x, w, _ = _subm_case(spec, 1, n=20)
    for bad in (-1, 1.5, True):
        with pytest.raises(UserInputError, match="chunk_bytes"):
            ops.subm_conv(x, w, rb, spec, impl="chunked", chunk_bytes=bad)
    # 0 (and None) mean "auto": the bound of the default backend's devices
    np.testing.assert_array_equal(ops.subm_conv(x, w, rb, spec, impl="chunked", chunk_bytes=0),
                                  ops.subm_conv(x, w, rb, spec, impl="chunked", chunk_bytes=None))


def test_environment_variable_reaches_the_conv(monkeypatch):
    """``SFPNET_CONV_IMPL=accelerator`` makes an ``auto`` conv trace the chunked lowering."""
    spec = KernelSpec.cubic(3)
    _, rb, x, w, _ = _subm_case(spec, 2, n=40)
    monkeypatch.setenv(ops.ENV_IMPL, "accelerator")
    text = str(jax.make_jaxpr(lambda x, w: ops.subm_conv(x, w, rb, spec))(x, w))
    assert "custom_vjp_call" in text and "_chunked_conv_fwd" in text
    # one chunk holds these tiles: no loop; a small bound makes one
    assert "scan" not in text
    text = str(jax.make_jaxpr(lambda x, w: ops.subm_conv(x, w, rb, spec, chunk_bytes=1))(x, w))
    assert "_chunked_conv_fwd" in text and "scan" in text
    monkeypatch.setenv(ops.ENV_IMPL, "flat")
    text = str(jax.make_jaxpr(lambda x, w: ops.subm_conv(x, w, rb, spec))(x, w))
    assert "custom_vjp_call" not in text


def test_bench_memory_points_and_batch_fit():
    """scripts/bench_memory.py: argument parsing and the extrapolated largest batch."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "bench_memory.py"
    spec = importlib.util.spec_from_file_location("bench_memory", path)
    bm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bm)
    assert bm.parse_points("30k:1, 115k:2,75k") == [("30k", 1), ("115k", 2), ("75k", 1)]
    for bad in ("40k:1", "30k:x", "30k:0", ""):
        with pytest.raises(bm.BenchArgumentError):
            bm.parse_points(bad)
    with pytest.raises(bm.BenchArgumentError, match="--impls"):
        bm.parse_choices("scan,cuda", bm.IMPLS, "--impls")
    assert bm.main(["--points", "99k:1"]) == 2
    gb = 1e9
    rows = [{"frames_per_step": b, "voxels": 1000 * b, "peak_bytes": 2 * gb + 9 * gb * b,
             "state_bytes": 1.3 * gb} for b in (1, 2)]
    fit = bm.fit_batches(rows)
    assert fit["max_batch"] == {"80GB": 8, "141GB": 15}          # (80 - 2) / 9, (141 - 2) / 9
    assert abs(fit["bytes_per_frame"] - 9 * gb) < 1 and abs(fit["intercept_bytes"] - 2 * gb) < 1
    one = bm.fit_batches(rows[:1])                                 # state fixed, the rest scales
    assert one["intercept_bytes"] == 1.3 * gb and one["max_batch"]["80GB"] == 8
    # frames of one nominal size that differ: the fit follows the voxels, not the frame count
    uneven = [dict(rows[0]), {"frames_per_step": 2, "voxels": 2500, "peak_bytes": 2 * gb + 9 * gb * 2.5,
                              "state_bytes": 1.3 * gb}]
    fit = bm.fit_batches(uneven)
    assert abs(fit["bytes_per_voxel"] - 9e6) < 1 and abs(fit["voxels_per_frame"] - 1125) < 1e-9

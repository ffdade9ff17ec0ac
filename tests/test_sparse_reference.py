"""The engine's operators reproduce spconv's outputs on the authors' test vectors
(``operators.npz``, one LiDAR frame, weights in spconv's layout)."""

import jax.numpy as jnp
import numpy as np
import pytest

from sfpnet_jax.sparse import ops, tables
from sfpnet_jax.sparse.spconv_layout import from_spconv, to_spconv
from sfpnet_jax.sparse.tables import KernelSpec


def coord_key(c):
    c = np.asarray(c, np.int64)
    return ((c[:, 0] * 4096 + c[:, 1]) * 4096 + c[:, 2]) * 4096 + c[:, 3]


def rows_of(ours, ref):
    """Row in ``ours`` of every coordinate in ``ref`` (both [N, 4])."""
    ko, kr = coord_key(ours), coord_key(ref)
    order = np.argsort(ko)
    pos = np.searchsorted(ko[order], kr)
    rows = order[np.minimum(pos, len(order) - 1)]
    assert (ko[rows] == kr).all(), "coordinate sets differ"
    return rows


def assert_close(name, got, want, rtol=1e-4):
    err = np.abs(np.asarray(got) - want).max()
    scale = np.abs(want).max()
    assert err <= rtol * scale + 1e-6, f"{name}: max abs error {err:.3e} (scale {scale:.3e})"


@pytest.fixture(scope="module")
def operators(official_small):
    with np.load(official_small / "operators.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("k", [1, 3, 5, 7])
def test_submanifold_matches_spconv(operators, k):
    coords, feats = operators["coords"], operators["feats"]
    spec = KernelSpec.cubic(k)
    w = jnp.asarray(from_spconv(operators[f"subm{k}.weight"]))
    b = jnp.asarray(operators[f"subm{k}.bias"])
    x = jnp.asarray(feats)
    if k == 1:
        out = ops.pointwise_conv(x, w[0], b)
    else:
        rb = tables.subm_rulebook(tables.neighbor_table(coords, spec), spec)
        rb = ops.Rulebook(*map(jnp.asarray, (rb.in_rows, rb.out_rows, rb.kernel)))
        out = ops.subm_conv(x, w, rb, spec, b)
    assert_close(f"subm{k}", out, operators[f"subm{k}.out"])


def test_strided_conv_and_inverse_match_spconv(operators):
    coords, feats = operators["coords"], operators["feats"]
    coarse, parent, kidx = tables.downsample(coords)
    rb = tables.down_rulebook(parent, kidx, len(coords), len(coarse))
    rb = ops.Rulebook(*map(jnp.asarray, (rb.in_rows, rb.out_rows, rb.kernel)))
    down = ops.down_conv(jnp.asarray(feats), jnp.asarray(from_spconv(operators["down.weight"])), rb, len(coarse))
    ref_idx = operators["down.out.indices"]
    assert len(ref_idx) == len(coarse)
    rows = rows_of(coarse, ref_idx)           # spconv's own output order: compare by coordinate
    assert_close("down", np.asarray(down)[rows], operators["down.out.features"])

    # inverse: input = spconv's down output (in its order), mapped onto our coarse rows
    xc = np.zeros_like(np.asarray(down))
    xc[rows] = operators["down.out.features"]
    up = ops.up_conv(jnp.asarray(xc), jnp.asarray(from_spconv(operators["up.weight"])), rb, len(coords))
    up_rows = rows_of(coords, operators["up.out.indices"])
    assert_close("up", np.asarray(up)[up_rows], operators["up.out.features"])


def test_spconv_layout_round_trip():
    rng = np.random.default_rng(0)
    for shape in [(12, 3, 3, 3, 8), (12, 1, 1, 1, 8), (8, 1, 1, 1, 8), (6, 3, 5, 1, 4)]:
        w = rng.standard_normal(shape).astype(np.float32)
        np.testing.assert_array_equal(to_spconv(from_spconv(w), shape[1:4]), w)
    # the 1x1 special case is a raw reshape, not a transpose
    w = np.arange(12 * 8, dtype=np.float32).reshape(12, 1, 1, 1, 8)
    np.testing.assert_array_equal(from_spconv(w)[0], w.reshape(8, 12))
    assert not np.array_equal(from_spconv(w)[0], w[:, 0, 0, 0, :].T)

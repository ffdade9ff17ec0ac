"""Mixed precision: bfloat16 products summed in float32 in every conv lowering and matmul.

The reference is the same convolution in float32 at ``highest`` precision on the
bfloat16-rounded inputs (their products are exact in float32), so the only error left is the
summation's and the final rounding's. Rounding that reference to bfloat16 once is the best a
bfloat16 output can do; float32 accumulators give about that (ratio ~1), bfloat16 accumulators
over a 3x3x3 kernel and 64 channels several times it.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfpnet_jax.sparse import ops, tables
from sfpnet_jax.sparse.tables import KernelSpec
from tests.test_sparse_ops import random_voxels, to_rulebook

IMPLS = ("scan", "flat", "chunked", "grouped")
BOUND = 1.5            # the target: <= 1.5x one rounding of the float32 result


def _bf16(a):
    return jnp.asarray(a, jnp.float32).astype(jnp.bfloat16)


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(0)
    spec = KernelSpec.cubic(3)
    coords = random_voxels(rng, n=3000, grid=18, frames=1)   # ~half the cells: ~13 neighbours each
    rb = to_rulebook(tables.subm_rulebook(tables.neighbor_table(coords, spec), spec, tile=64))
    c = d = 64
    x = _bf16(rng.standard_normal((len(coords), c)))
    w = _bf16(rng.standard_normal((spec.volume, c, d)) / np.sqrt(spec.volume * c))
    g = _bf16(rng.standard_normal((len(coords), d)))
    return spec, rb, x, w, g


def _rel(a, ref):
    a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(a - ref) / np.linalg.norm(ref))


def _conv_and_dw(x, w, g, rb, spec, impl, chunk_bytes=None):
    def f(w):
        return ops.subm_conv(x, w, rb, spec, impl=impl, chunk_bytes=chunk_bytes)

    y, vjp = jax.vjp(f, w)
    (dw,) = vjp(g.astype(y.dtype))
    return y, dw


@pytest.mark.parametrize("impl", IMPLS)
def test_bf16_conv_accumulates_in_float32(case, impl):
    spec, rb, x, w, g = case
    with jax.default_matmul_precision("highest"):
        y_ref, dw_ref = jax.jit(lambda x, w, g: _conv_and_dw(x, w, g, rb, spec, "flat"))(
            x.astype(jnp.float32), w.astype(jnp.float32), g.astype(jnp.float32))
    # bf16 activations, float32 master weight (what SubMConv3d passes), several chunks
    chunk = 1 << 18 if impl in ("chunked", "grouped") else None
    y, dw = jax.jit(lambda x, w, g: _conv_and_dw(x, w, g, rb, spec, impl, chunk))(
        x, w.astype(jnp.float32), g)
    assert y.dtype == jnp.bfloat16 and dw.dtype == jnp.float32
    once_y = _rel(y_ref.astype(jnp.bfloat16), y_ref)
    once_dw = _rel(dw_ref.astype(jnp.bfloat16), dw_ref)
    ratio_y, ratio_dw = _rel(y, y_ref) / once_y, _rel(dw, dw_ref) / once_dw
    assert ratio_y <= BOUND, (impl, ratio_y)
    assert ratio_dw <= BOUND, (impl, ratio_dw)


def test_bf16_accumulation_would_fail_the_bound(case):
    """The bound can fail: summing the same products in bfloat16 (the old behaviour) is
    several times one rounding."""
    spec, rb, x, w, _ = case
    with jax.default_matmul_precision("highest"):
        y_ref = ops.subm_conv(x.astype(jnp.float32), w.astype(jnp.float32), rb, spec, impl="flat")
    xg = jnp.concatenate([x, jnp.zeros((rb.tile, x.shape[1]), x.dtype)])[rb.in_rows]
    prods = jnp.einsum("tnc,tcd->tnd", xg, w[rb.kernel], preferred_element_type=jnp.bfloat16)
    acc = jnp.dot(x, w[spec.center], preferred_element_type=jnp.bfloat16)
    acc = jnp.concatenate([acc, jnp.zeros((rb.tile, acc.shape[1]), acc.dtype)])
    acc = acc.at[rb.out_rows.reshape(-1)].add(prods.reshape(-1, prods.shape[-1]))[: x.shape[0]]
    ratio = _rel(acc, y_ref) / _rel(y_ref.astype(jnp.bfloat16), y_ref)
    assert ratio > BOUND, ratio


def test_dense_matmul_accumulates_in_float32():
    rng = np.random.default_rng(1)
    x, w = _bf16(rng.standard_normal((512, 1024))), rng.standard_normal((1024, 64)).astype(np.float32) / 32
    with jax.default_matmul_precision("highest"):
        ref = jnp.dot(x.astype(jnp.float32), _bf16(w).astype(jnp.float32))
    y = ops.dense_matmul(x, jnp.asarray(w))
    assert y.dtype == jnp.bfloat16
    assert _rel(y, ref) <= BOUND * _rel(ref.astype(jnp.bfloat16), ref)

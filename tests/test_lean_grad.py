"""The hand-written backward passes of sfpnet_jax.sparse.lean_grad: forward values bit-identical
to the plain expressions, gradients equal to plain autodiff of those expressions (float32
rounding) and to float64 formulas, the BatchNorm statistics over valid rows only (padding rows
hold garbage) and over several shards (``axis_name``), and what the backward keeps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src.ad_checkpoint import saved_residuals

from sfpnet_jax.sparse import lean_grad, ops
from sfpnet_jax.sparse.nn import masked_moments

RTOL = 2e-6


def _close(a, b, rtol=RTOL):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = max(np.abs(b).max(), 1e-30)
    assert np.abs(a - b).max() <= rtol * scale, (np.abs(a - b).max(), scale)


def _plain_bn(x, valid, scale, bias, eps, axis_name=None):
    mean, var, count = masked_moments(x, valid, axis_name)
    return ops.batch_norm(x, mean, var, scale, bias, eps), mean, var, count


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((37, 12)).astype(np.float32) * 3 + 1
    valid = np.arange(37) < 29
    x[~valid] = 1e4                                   # padding rows: garbage
    w = rng.standard_normal((37, 12)).astype(np.float32)
    scale = rng.uniform(0.5, 2, 12).astype(np.float32)
    bias = rng.standard_normal(12).astype(np.float32)
    return jnp.asarray(x), jnp.asarray(valid), jnp.asarray(w), jnp.asarray(scale), jnp.asarray(bias)


def test_gelu_values_and_gradient(data):
    x = data[0][:29] / 3
    np.testing.assert_array_equal(lean_grad.gelu(x), jax.nn.gelu(x, approximate=False))
    g = jax.grad(lambda x: (lean_grad.gelu(x) * data[2][:29]).sum())(x)
    g_ref = jax.grad(lambda x: (jax.nn.gelu(x, approximate=False) * data[2][:29]).sum())(x)
    _close(g, g_ref)
    from math import erf, exp, pi, sqrt
    x64 = np.asarray(x, np.float64)
    d64 = np.vectorize(lambda v: 0.5 * (1 + erf(v / sqrt(2))) + v * exp(-v * v / 2) / sqrt(2 * pi))(x64)
    _close(g, d64 * np.asarray(data[2][:29], np.float64), rtol=1e-5)


def test_relu_gradient_is_zero_at_zero():
    x = jnp.asarray([-2.0, -0.0, 0.0, 1e-30, 3.0])
    np.testing.assert_array_equal(lean_grad.relu(x), jax.nn.relu(x))
    np.testing.assert_array_equal(jax.grad(lambda x: lean_grad.relu(x).sum())(x),
                                  jax.grad(lambda x: jax.nn.relu(x).sum())(x))


def test_layer_norm_values_and_gradients(data):
    x, _, w, scale, bias = data
    x = x[:29]
    w = w[:29]
    np.testing.assert_array_equal(lean_grad.layer_norm(x, scale, bias, 1e-5),
                                  ops.layer_norm(x, scale, bias, 1e-5))
    loss = lambda f: lambda x, s, b: (f(x, s, b, 1e-5) * w).sum()
    got = jax.grad(loss(lean_grad.layer_norm), argnums=(0, 1, 2))(x, scale, bias)
    ref = jax.grad(loss(ops.layer_norm), argnums=(0, 1, 2))(x, scale, bias)
    for a, b in zip(got, ref):
        _close(a, b, rtol=1e-5)


def test_batch_norm_values_statistics_and_gradients(data):
    x, valid, w, scale, bias = data
    got = lean_grad.masked_batch_norm(x, valid, scale, bias, 1e-4)
    ref = _plain_bn(x, valid, scale, bias, 1e-4)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)
    assert float(got[3]) == 29
    loss = lambda f: lambda x, s, b: (f(x, valid, s, b, 1e-4)[0] * w).sum()
    g = jax.grad(loss(lean_grad.masked_batch_norm), argnums=(0, 1, 2))(x, scale, bias)
    g_ref = jax.grad(loss(_plain_bn), argnums=(0, 1, 2))(x, scale, bias)
    for a, b in zip(g, g_ref):
        _close(a, b, rtol=1e-5)
    # float64 oracle of the input gradient on the valid rows (padding rows: the direct term)
    xv, wv = np.asarray(x, np.float64)[:29], np.asarray(w, np.float64)
    mu, var = xv.mean(0), xv.var(0)
    r = 1 / np.sqrt(var + 1e-4)
    xhat = (xv - mu) * r
    dxhat = wv * np.asarray(scale, np.float64)
    pad = (dxhat[29:] * (np.asarray(x, np.float64)[29:] - mu) * r).sum(0)
    dx = r * (dxhat[:29] - dxhat.sum(0) / 29 - xhat * ((dxhat[:29] * xhat).sum(0) + pad) / 29)
    _close(g[0][:29], dx, rtol=1e-4)
    _close(g[0][29:], r * dxhat[29:])


def test_batch_norm_over_shards_is_the_global_batch_norm(data):
    """Two shards reduced over ``axis_name`` (vmap's collectives) equal one batch of both."""
    x, valid, w, scale, bias = data
    xs = jnp.stack([x[:20], jnp.concatenate([x[20:], x[:3]])])          # [2, 20, C]
    vs = jnp.stack([valid[:20], jnp.concatenate([valid[20:], jnp.zeros(3, bool)])])
    ws = jnp.stack([w[:20], jnp.concatenate([w[20:], jnp.zeros_like(w[:3])])])  # extra rows: no loss

    def sharded(f):
        def loss(xs, s, b):
            ys = jax.vmap(lambda x, v: f(x, v, s, b, 1e-4, "d")[0], axis_name="d")(xs, vs)
            return (ys * ws).sum()
        return loss

    whole = lambda x, s, b: (_plain_bn(x, valid, s, b, 1e-4)[0] * w).sum()
    g = jax.grad(sharded(lean_grad.masked_batch_norm), argnums=(0, 1, 2))(xs, scale, bias)
    g_plain = jax.grad(sharded(_plain_bn), argnums=(0, 1, 2))(xs, scale, bias)
    g_whole = jax.grad(whole, argnums=(0, 1, 2))(x, scale, bias)
    _close(jnp.concatenate([g[0][0], g[0][1][:17]]), g_whole[0], rtol=1e-5)
    _close(g[1], g_whole[1], rtol=1e-5)
    _close(g[2], g_whole[2], rtol=1e-5)
    for a, b in zip(g, g_plain):
        _close(a, b, rtol=1e-5)


def test_backward_keeps_one_array_per_call(data):
    """What autodiff keeps: the plain GELU / LayerNorm / BatchNorm keep several [N, C] arrays,
    these keep one (plus per-row / per-channel statistics)."""
    x, valid, _, scale, bias = data
    big = lambda f, *a: sum(int(np.prod(r.shape)) for r, src in saved_residuals(f, *a)
                            if r.shape == x.shape and not src.startswith("from the argument"))
    n = int(np.prod(x.shape))
    assert big(lambda x: jax.nn.gelu(x, approximate=False).sum(), x) >= 3 * n
    assert big(lambda x: lean_grad.gelu(x).sum(), x) == 0            # keeps x: an argument
    assert big(lambda x: ops.layer_norm(x, scale, bias).sum(), x) >= 2 * n
    assert big(lambda x: lean_grad.layer_norm(x, scale, bias, 1e-5).sum(), x) == 0
    assert big(lambda x: _plain_bn(x, valid, scale, bias, 1e-4)[0].sum(), x) >= 2 * n
    assert big(lambda x: lean_grad.masked_batch_norm(x, valid, scale, bias, 1e-4)[0].sum(), x) == 0
    assert big(lambda x: lean_grad.relu(lean_grad.gelu(x)).sum(), x) == n   # relu keeps its output


def test_recompute_in_backward_matches_autodiff_and_keeps_only_its_inputs(data):
    """The remat unit: values equal to the plain function's, gradients equal to its autodiff
    (for the array arguments, a closed-over traced value included), integer tables and Python
    values passed through, and nothing of the function's inside kept for the backward."""
    x, valid, w, scale, bias = data
    rows = jnp.asarray(np.random.default_rng(1).permutation(37).astype(np.int32))

    def unit(args, rows, power):          # args: (x, scale); rows: int gather; power: Python int
        y, s = args
        h = lean_grad.gelu(y[rows] * s) ** power
        return jnp.tanh(h) * s + y

    def loss(x, scale, bias, recompute):
        def fun(args, rows, power):
            return unit(args, rows, power) + bias     # ``bias`` is closed over (a tracer here)
        if recompute:
            out = lean_grad.recompute_in_backward(fun, ((x, scale), rows, 2))
        else:
            out = fun((x, scale), rows, 2)
        return (out * w).sum(), out

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2), has_aux=True), static_argnums=3)
    (g0, out0), (g1, out1) = grad(x, scale, bias, False), grad(x, scale, bias, True)
    np.testing.assert_array_equal(np.asarray(out1), np.asarray(out0))
    for a, b in zip(g1, g0):
        _close(a, b, 1e-6)
    # the backward keeps the unit's inputs, not its [37, 12] intermediates (tanh, gelu, ...)
    kept = saved_residuals(lambda x, s, b: loss(x, s, b, True)[0], x, scale, bias)
    big = [why for aval, why in kept if aval.shape == (37, 12)]
    assert sorted(big) == ["from a constant", "from the argument x"], big   # w (the loss's) and x

"""Activations and normalisations whose backward pass keeps one array per call.

Under plain autodiff, JAX keeps every intermediate its derivative formulas touch: the exact
GELU keeps ``erfc``, ``exp`` and two products (four ``[N, C]`` arrays), a LayerNorm or a masked
BatchNorm two to three centred/scaled copies of its input, ReLU its mask and a broadcast zero.
Over the SFPNet training step those made up about three quarters of what the backward pass
holds (paper configuration at 32.5k voxels: 2.9 of 3.8 GB; ``scripts/bench_memory.py``). The
functions here are ``jax.custom_vjp``\\ s that keep what PyTorch's kernels keep (the input, plus
per-row or per-channel statistics; for ReLU its output, which the next convolution keeps
anyway) and recompute the rest in the backward pass.

Forward values are computed by the same expressions as before (bit-identical); gradients are
the same derivatives evaluated in a different order (float32 rounding, checked against autodiff
in ``tests/test_lean_grad.py``).

Under ``shard_map`` the parameters (scale, bias) are cast to the input's varying type before
entering the custom VJP (:func:`sfpnet_jax.sparse.ops.vary_like`), so their cotangents come
back per device and are summed with the other gradients; the BatchNorm statistics and their
backward reductions are summed over ``axis_name`` when given.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import lax

from sfpnet_jax.sparse.ops import vary_like, zero_after

__all__ = ["gelu", "relu", "layer_norm", "masked_batch_norm", "masked_moments", "recompute_in_backward"]

Array = jax.Array
_SQRT_HALF = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _recompute_from(x: Array, g: Array) -> Array:
    """``x`` (a residual) as a value that exists only once the gradient ``g`` does: ``x + 0``
    with the zero made from ``g`` (:func:`sfpnet_jax.sparse.ops.zero_after`). So XLA neither
    merges the backward's recomputation with the forward's identical expressions (which
    would keep the forward's intermediates alive after all, as ``jax.checkpoint``'s
    ``prevent_cse`` guards against) nor computes it early and holds it through the forward
    pass. Values are unchanged."""
    return x + zero_after(g, x.dtype)


# --- GELU (exact, erf form, as torch.nn.GELU()) ---------------------------------------------

@jax.custom_vjp
def gelu(x: Array) -> Array:
    """``x * Phi(x)`` (``jax.nn.gelu(approximate=False)``); the backward keeps only ``x``."""
    return jax.nn.gelu(x, approximate=False)


def _gelu_fwd(x):
    return jax.nn.gelu(x, approximate=False), x


def _gelu_bwd(x, g):
    x = _recompute_from(x, g)
    cdf = lax.erfc(-x * jnp.asarray(_SQRT_HALF, x.dtype)) / 2
    pdf = jnp.exp(-(x * x) / 2) * jnp.asarray(_INV_SQRT_2PI, x.dtype)
    return (g * (cdf + x * pdf),)


gelu.defvjp(_gelu_fwd, _gelu_bwd)


# --- ReLU --------------------------------------------------------------------------------------

@jax.custom_vjp
def relu(x: Array) -> Array:
    """``max(x, 0)``; the backward keeps the output (the next layer's input, kept anyway) and
    passes the gradient where it is positive (derivative 0 at 0, as ``jax.nn.relu``)."""
    return jax.nn.relu(x)


def _relu_fwd(x):
    y = jax.nn.relu(x)
    return y, y


def _relu_bwd(y, g):
    return (jnp.where(y > 0, g, jnp.zeros_like(g)),)


relu.defvjp(_relu_fwd, _relu_bwd)


# --- LayerNorm over the last axis ------------------------------------------------------------

def layer_norm(x: Array, scale: Array, bias: Array, eps: float) -> Array:
    """LayerNorm over the last axis with affine ``scale``/``bias`` [C]; keeps ``x`` and the
    per-row mean and inverse deviation for the backward pass."""
    scale, bias = vary_like((scale, bias), x)
    return _layer_norm(x, scale, bias, eps)


def _ln_forward(x, scale, bias, eps):
    mean = x.mean(axis=-1, keepdims=True)
    var = jnp.square(x - mean).mean(axis=-1, keepdims=True)
    rstd = lax.rsqrt(var + eps)
    return (x - mean) * rstd * scale + bias, mean, rstd


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _layer_norm(x, scale, bias, eps):
    return _ln_forward(x, scale, bias, eps)[0]


def _layer_norm_fwd(x, scale, bias, eps):
    y, mean, rstd = _ln_forward(x, scale, bias, eps)
    return y, (x, mean, rstd, scale)


def _layer_norm_bwd(eps, res, g):
    x, mean, rstd, scale = res
    x = _recompute_from(x, g)
    xhat = (x - mean) * rstd
    lead = tuple(range(g.ndim - 1))
    dscale = (g * xhat).sum(lead)
    dbias = g.sum(lead)
    dxhat = g * scale
    dx = rstd * (dxhat - dxhat.mean(axis=-1, keepdims=True)
                 - xhat * (dxhat * xhat).mean(axis=-1, keepdims=True))
    return dx, dscale, dbias


_layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


# --- BatchNorm over the valid rows (training mode) -------------------------------------------

def masked_batch_norm(x: Array, valid: Array, scale: Array, bias: Array, eps: float,
                      axis_name: str | None = None) -> tuple[Array, Array, Array, Array]:
    """Training-mode BatchNorm of ``x`` [N, C] (float32) with statistics of the rows where
    ``valid`` [N] is true (summed over ``axis_name`` when given): returns ``(y, mean, var,
    count)``, ``y = (x - mean) rsqrt(var + eps) scale + bias`` for every row (padding rows
    too), ``mean``/biased ``var`` [C] and the valid-row count for the running estimates.

    The statistics are returned outside the differentiated path (``stop_gradient``): they feed
    the running averages only. The backward keeps ``x``, the mask and the per-channel
    statistics, and sums its two per-channel reductions over ``axis_name``, so the gradient is
    that of BatchNorm over the whole (global) batch."""
    scale, bias = vary_like((scale, bias), x)
    y, mean, var, count = _masked_batch_norm(x, valid, scale, bias, eps, axis_name)
    return y, lax.stop_gradient(mean), lax.stop_gradient(var), lax.stop_gradient(count)


def masked_moments(x: Array, valid: Array,
                   axis_name: str | None = None) -> tuple[Array, Array, Array]:
    """Per-channel mean and biased variance of the valid rows of ``x`` (float32), and their
    count; summed over ``axis_name`` when given (under ``shard_map``/``pmap``). Two-pass
    (centred) variance; an empty selection counts as one row."""
    x32 = x.astype(jnp.float32)
    m = valid.astype(jnp.float32)[:, None]
    count = m.sum()
    total = (x32 * m).sum(0)
    if axis_name is not None:
        count = lax.psum(count, axis_name)
        total = lax.psum(total, axis_name)
    count = jnp.maximum(count, 1.0)
    mean = total / count
    sq = (jnp.square(x32 - mean) * m).sum(0)
    if axis_name is not None:
        sq = lax.psum(sq, axis_name)
    return mean, sq / count, count


def _bn_forward(x, valid, scale, bias, eps, axis_name):
    mean, var, count = masked_moments(x, valid, axis_name)
    rstd = lax.rsqrt(var + eps)
    return (x - mean) * rstd * scale + bias, mean, var, count, rstd


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _masked_batch_norm(x, valid, scale, bias, eps, axis_name):
    return _bn_forward(x, valid, scale, bias, eps, axis_name)[:4]


def _masked_batch_norm_fwd(x, valid, scale, bias, eps, axis_name):
    y, mean, var, count, rstd = _bn_forward(x, valid, scale, bias, eps, axis_name)
    return (y, mean, var, count), (x, valid, mean, rstd, count, scale)


def _masked_batch_norm_bwd(eps, axis_name, res, cts):
    x, valid, mean, rstd, count, scale = res
    g = cts[0]                       # the statistics' cotangents are zero (stop_gradient)
    x = _recompute_from(x, g)
    m = valid.astype(jnp.float32)[:, None]
    xhat = (x - mean) * rstd
    dscale = (g * xhat).sum(0)
    dbias = g.sum(0)
    dxhat = g * scale
    # y_i depends on every row's own x_i and, through mean and var, on the valid rows' x.
    s1 = dxhat.sum(0)
    s2 = (dxhat * xhat).sum(0)
    if axis_name is not None:
        s1 = lax.psum(s1, axis_name)
        s2 = lax.psum(s2, axis_name)
    dx = rstd * (dxhat - m * (s1 / count) - m * xhat * (s2 / count))
    return dx, None, dscale, dbias


_masked_batch_norm.defvjp(_masked_batch_norm_fwd, _masked_batch_norm_bwd)


# --- Rematerialisation that XLA:CPU cannot schedule early ------------------------------------

def _is_array(x) -> bool:
    return isinstance(x, (jax.Array, jax.core.Tracer)) or hasattr(x, "__jax_array__")


def recompute_in_backward(fun, args: tuple, offset_argnum: int = 0):
    """``fun(*args)``, keeping only ``args`` for the backward pass, which recomputes ``fun``.

    ``jax.checkpoint`` does the same, but on XLA:CPU its recomputation depends only on forward
    values, so the scheduler runs it as early as it can, next to the forward pass, and holds
    its intermediates until they are used: the memory is not saved (docs/memory.md). Here the
    backward recomputes from ``args[offset_argnum] + 0`` with the zero made from the incoming
    gradient (:func:`sfpnet_jax.sparse.ops.zero_after`), so the recomputation can only run when
    the gradient reaches this function, and XLA cannot merge it with the forward's identical
    expressions either (what ``prevent_cse`` guards against). Forward values are unchanged.

    ``args`` may hold pytrees with integer arrays (neighbour tables), PRNG keys and Python
    values; only array leaves are inputs of the custom VJP (non-array leaves are static). Values
    ``fun`` closes over are hoisted with ``jax.closure_convert``, the way the JAX docs make a
    closure safe for ``jax.custom_vjp``.
    """
    leaves, treedef = jax.tree_util.tree_flatten(args)
    is_dyn = [_is_array(a) for a in leaves]
    dyn = [a for a, d in zip(leaves, is_dyn) if d]
    static = [None if d else a for a, d in zip(leaves, is_dyn)]
    # Which dynamic leaves belong to ``args[offset_argnum]`` (they get the gradient-made zero).
    offset_leaves = set()
    counter = 0
    for i, a in enumerate(args):
        sub = jax.tree_util.tree_leaves(a)
        for leaf in sub:
            if _is_array(leaf):
                if i == offset_argnum and jnp.issubdtype(leaf.dtype, jnp.inexact):
                    offset_leaves.add(counter)
                counter += 1

    def flat_fun(*dyn_leaves):
        it = iter(dyn_leaves)
        full = [next(it) if d else s for d, s in zip(is_dyn, static)]
        return fun(*jax.tree_util.tree_unflatten(treedef, full))

    converted, consts = jax.closure_convert(flat_fun, *dyn)

    @jax.custom_vjp
    def call(*xs):
        return converted(*xs)

    def call_fwd(*xs):
        return converted(*xs), xs

    def call_bwd(xs, g):
        g_leaves = [c for c in jax.tree_util.tree_leaves(g)
                    if jnp.issubdtype(c.dtype, jnp.inexact) and c.size]
        # the largest cotangent is the output's (others may be instantiated zeros, which XLA
        # would fold)
        xs = list(xs)
        if g_leaves:
            anchor = max(g_leaves, key=lambda c: c.size)
            for i in offset_leaves:
                xs[i] = xs[i] + zero_after(anchor, xs[i].dtype)
        _, vjp = jax.vjp(converted, *xs)
        return vjp(g)

    call.defvjp(call_fwd, call_bwd)
    return call(*dyn, *consts)

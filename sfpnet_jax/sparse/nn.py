"""Flax linen layers on sparse voxel batches, for any network built on :mod:`sfpnet_jax.sparse`.

* :class:`SubMConv3d`: submanifold convolution of one :class:`KernelSpec` (output rows = input
  rows), kernel ``[K, C_in, C_out]`` in C-order kernel index (spconv's layout after
  :func:`~sfpnet_jax.sparse.spconv_layout.from_spconv`).
* :class:`DownConv3d` / :class:`UpConv3d`: the stride-2 kernel-2 convolution from one level to
  the next coarser one, and its inverse (spconv's ``SparseConv3d(k=2, s=2)`` and
  ``SparseInverseConv3d``).
* :class:`BatchNorm`: BatchNorm1d over the valid rows only (PyTorch semantics), optionally
  reduced across devices; :class:`LayerNorm` with float32 statistics.

Weights and biases start as PyTorch's / spconv's defaults (:func:`torch_default_init`,
:func:`torch_bias_init`). Layers take a :class:`~sfpnet_jax.sparse.batch.Level` (or the two
levels a stride-2 conv connects) next to the features ``[N, C]``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfpnet_jax.sparse import lean_grad, ops
from sfpnet_jax.sparse.lean_grad import masked_moments
from sfpnet_jax.sparse.batch import Level
from sfpnet_jax.sparse.tables import KernelSpec

Array = jax.Array

__all__ = ["BatchNorm", "DownConv3d", "LayerNorm", "SubMConv3d", "UpConv3d", "masked_moments",
           "torch_bias_init", "torch_default_init"]


def torch_default_init(key, shape, dtype=jnp.float32):
    """PyTorch/spconv default weight init U(-1/sqrt(fan_in), 1/sqrt(fan_in)); fan_in = all but
    the last dim (``[in, out]`` Dense kernels: in; ``[K, C_in, C_out]`` conv kernels: K C_in).

    ``kaiming_uniform_(a=sqrt(5))`` of ``nn.Linear`` and spconv's ``reset_parameters`` reduce to
    this bound: gain sqrt(2 / (1 + 5)) times sqrt(3 / fan_in) = 1 / sqrt(fan_in)."""
    fan_in = 1
    for s in shape[:-1]:
        fan_in *= s
    bound = 1.0 / jnp.sqrt(fan_in)
    return jax.random.uniform(key, shape, dtype, -bound, bound)


def torch_bias_init(fan_in: int):
    """PyTorch/spconv default bias init U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (``nn.Linear``: fan_in
    = in features; spconv: kernel volume times input channels)."""

    def init(key, shape, dtype=jnp.float32):
        bound = 1.0 / jnp.sqrt(float(fan_in))
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _init_output(rows: int, features: int, dtype) -> Array:
    """What a convolution returns while ``Module.init`` runs: zeros of its output's shape.

    Initialisation only needs the parameters' shapes and initial values, which do not depend
    on the convolutions' outputs (BatchNorm statistics are not updated during ``init``); the
    rulebook loops of every convolution made tracing ``init`` (``jax.eval_shape`` in
    :func:`sfpnet_jax.train.state.init_variables`) about 60 % of ``create_train_state``."""
    return jnp.zeros((rows, features), dtype)


class SubMConv3d(nn.Module):
    """Submanifold convolution of kernel ``spec`` on one level; kernel ``[K, C_in, C_out]``
    (C-order kernel index), optional bias. A 1x1x1 kernel is a plain matmul (no rulebook).
    While ``Module.init`` runs, this and the stride-2 convolutions return zeros of their
    output's shape (:func:`_init_output`): outputs come from ``apply``."""

    features: int
    spec: KernelSpec
    use_bias: bool = False
    impl: str = "auto"                 # the lowering (sfpnet_jax.sparse.ops.sparse_conv)
    chunk_bytes: int | None = None     # chunk bound of the chunked lowerings

    @nn.compact
    def __call__(self, x: Array, level: Level) -> Array:
        kernel = self.param("kernel", torch_default_init, (self.spec.volume, x.shape[-1], self.features))
        fan_in = self.spec.volume * x.shape[-1]
        bias = (self.param("bias", torch_bias_init(fan_in), (self.features,))
                if self.use_bias else None)
        # The float32 kernel goes to the op, which multiplies in x's dtype and accumulates (and
        # returns dW) in float32 (sfpnet_jax.sparse.ops.acc_dtype).
        bias = None if bias is None else bias.astype(x.dtype)
        if self.spec.volume == 1:
            return ops.pointwise_conv(x, kernel[0], bias)
        if self.is_initializing():
            return _init_output(x.shape[0], self.features, x.dtype)
        return ops.subm_conv(x, kernel, level.rulebook(self.spec), self.spec, bias, impl=self.impl,
                             chunk_bytes=self.chunk_bytes)


class DownConv3d(nn.Module):
    """Stride-2 kernel-2 convolution from ``fine`` onto the next level ``coarse`` (through
    ``fine.down``); kernel ``[8, C_in, C_out]``, no bias."""

    features: int
    impl: str = "auto"
    chunk_bytes: int | None = None

    @nn.compact
    def __call__(self, x: Array, fine: Level, coarse: Level) -> Array:
        kernel = self.param("kernel", torch_default_init, (8, x.shape[-1], self.features))
        if self.is_initializing():
            return _init_output(coarse.capacity, self.features, x.dtype)
        return ops.down_conv(x, kernel, fine.down, coarse.capacity, impl=self.impl,
                             chunk_bytes=self.chunk_bytes)


class UpConv3d(nn.Module):
    """Inverse of :class:`DownConv3d`: from ``coarse`` back onto the voxels of ``fine`` (the
    transpose of ``fine.down``); kernel ``[8, C_in, C_out]``, no bias."""

    features: int
    impl: str = "auto"
    chunk_bytes: int | None = None

    @nn.compact
    def __call__(self, x: Array, coarse: Level, fine: Level) -> Array:
        del coarse  # the pairs live in fine.down; the argument keeps the direction explicit
        kernel = self.param("kernel", torch_default_init, (8, x.shape[-1], self.features))
        if self.is_initializing():
            return _init_output(fine.capacity, self.features, x.dtype)
        return ops.up_conv(x, kernel, fine.down, fine.capacity, impl=self.impl,
                           chunk_bytes=self.chunk_bytes)


class BatchNorm(nn.Module):
    """BatchNorm1d over valid rows only (PyTorch semantics: biased variance to normalise,
    unbiased variance in the running estimate, ``running = (1 - momentum) running + momentum
    batch``). ``axis_name`` reduces statistics across devices under ``shard_map``/``pmap``."""

    eps: float = 1e-4
    momentum: float = 0.1
    axis_name: str | None = None

    @nn.compact
    def __call__(self, x: Array, valid: Array, train: bool) -> Array:
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        if not train:
            return ops.batch_norm(x.astype(jnp.float32), ra_mean.value, ra_var.value, scale, bias,
                                  self.eps).astype(x.dtype)
        y, mean, var, count = lean_grad.masked_batch_norm(x.astype(jnp.float32), valid, scale,
                                                          bias, self.eps, self.axis_name)
        if not self.is_initializing():
            unbiased = var * count / jnp.maximum(count - 1.0, 1.0)
            ra_mean.value = (1 - self.momentum) * ra_mean.value + self.momentum * mean
            ra_var.value = (1 - self.momentum) * ra_var.value + self.momentum * unbiased
        return y.astype(x.dtype)


class LayerNorm(nn.Module):
    """LayerNorm over channels; statistics in float32 whatever the compute dtype."""

    eps: float = 1e-5

    @nn.compact
    def __call__(self, x: Array) -> Array:
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        return lean_grad.layer_norm(x.astype(jnp.float32), scale, bias, self.eps).astype(x.dtype)

"""SFPNet in Flax (linen): sparse focal point modulation, SFP blocks and the sparse U-Net.

The module tree mirrors the authors' (``input_conv``, ``unet`` with nested ``u``, ``blocks``,
``focalblk``, ``conv``, ``deconv``, ``blocks_tail``, ``output_layer``, ``linear``) so that their
checkpoints map one to one and intermediate outputs can be compared module by module
(``capture_intermediates``).

Ablations are data: :class:`Switches` (active focal levels, global pooling, SFP blocks) is an
argument of ``apply``, so variants share one compiled program and can be ``vmap``-ped over
stacked parameters.

One deliberate difference from the authors' code: the global context of SFPM is pooled and
broadcast per frame by each voxel's own frame id. (Theirs adds frame b's context to rows in
frame order, while below level 1 spconv's rows are not sorted by frame; with several frames in
a batch a voxel can receive another frame's context.)
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import flax.linen.transforms as nn_transforms
import jax
import jax.numpy as jnp
from flax import struct
from flax.core import lift as flax_lift

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.sparse import lean_grad, ops
from sfpnet_jax.sparse.batch import Level, SparseBatch, check_kernels, placeholder_batch
from sfpnet_jax.sparse.nn import (BatchNorm, DownConv3d, LayerNorm, SubMConv3d, UpConv3d,
                                  torch_bias_init, torch_default_init)
from sfpnet_jax.sparse.tables import KernelSpec

Array = jax.Array


@struct.dataclass
class Switches:
    """Ablation switches (data, not architecture).

    focal_levels: number of active focal levels (1..L): levels beyond it contribute nothing and
      the global context is pooled from the last active level's output.
    global_pool: 1 adds the global context, 0 drops it.
    sfp_blocks: 1 runs the SFP blocks, 0 makes every SFP block the identity.
    """

    focal_levels: Array
    global_pool: Array
    sfp_blocks: Array

    @classmethod
    def full(cls, focal_levels: int = 3) -> "Switches":
        return cls(focal_levels=jnp.asarray(focal_levels, jnp.int32),
                   global_pool=jnp.asarray(1.0, jnp.float32),
                   sfp_blocks=jnp.asarray(1.0, jnp.float32))

    @classmethod
    def make(cls, focal_levels: int = 3, global_pool: bool = True,
             sfp_blocks: bool = True) -> "Switches":
        return cls(focal_levels=jnp.asarray(focal_levels, jnp.int32),
                   global_pool=jnp.asarray(float(global_pool), jnp.float32),
                   sfp_blocks=jnp.asarray(float(sfp_blocks), jnp.float32))


def positional_embedding(xyz: Array) -> Array:
    """``[sin(1e4 x), cos(1e4 x), sin(1e4 y), cos(1e4 y), sin(1e4 z), cos(1e4 z)]`` in float32,
    exactly as the authors compute it (float64 would differ by ~1e-2 at LiDAR ranges)."""
    a = xyz.astype(jnp.float32) * jnp.float32(1e4)
    return jnp.stack([jnp.sin(a), jnp.cos(a)], axis=-1).reshape(xyz.shape[0], 6)


class Dense(nn.Module):
    """Linear layer, kernel [in, out], initialised as ``torch.nn.Linear`` (weights and bias
    U(+-1/sqrt(in))): the authors' modules keep PyTorch's defaults."""

    features: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        return nn.Dense(self.features, kernel_init=torch_default_init,
                        bias_init=torch_bias_init(x.shape[-1]), dtype=x.dtype,
                        dot_general=_accumulating_dot_general, name="dense")(x)


def _accumulating_dot_general(lhs, rhs, dimension_numbers, precision=None, **kwargs):
    """``lax.dot_general`` summing in float32 for bfloat16 inputs (ops.acc_dtype), rounded once
    to the inputs' dtype: Flax's Dense would otherwise ask for a bfloat16 result."""
    kwargs.pop("preferred_element_type", None)
    out = jax.lax.dot_general(lhs, rhs, dimension_numbers, precision=precision,
                              preferred_element_type=ops.acc_dtype(lhs, rhs), **kwargs)
    return out.astype(jnp.result_type(lhs, rhs))


def drop_path(x: Array, rate: float, rng: Array | None, deterministic: bool) -> Array:
    """Stochastic depth per ROW (voxel), as the authors apply timm's DropPath to [N, C]."""
    if deterministic or rate == 0.0:
        return x
    keep = 1.0 - rate
    mask = jax.random.bernoulli(rng, keep, (x.shape[0], 1))
    # A product with the [N, 1] mask (not a select), so the backward keeps [N, 1], not [N, C].
    return ((x / keep) * mask.astype(x.dtype)).astype(x.dtype)


def _recompute_after_grad(fn, variables=True, rngs=True):
    """The lifted (scope-level) form of :func:`sfpnet_jax.sparse.lean_grad.recompute_in_backward`,
    packed the way ``flax.core.lift.checkpoint`` packs ``jax.checkpoint``: the module's
    variables and rngs enter as arguments, so the recomputation sees the same parameters, the
    same BatchNorm statistics in and the same dropout keys."""

    def inner(scope_fn, repack_fn, variable_groups, rng_groups, *args):
        def pure(variable_groups, rng_groups, *args):
            scope = scope_fn(variable_groups, rng_groups)
            y = fn(scope, *args)
            return y, repack_fn(scope)

        # argument 2 is the module's input x: the recomputation starts from x + 0(grad)
        return lean_grad.recompute_in_backward(pure, (variable_groups, rng_groups, *args),
                                               offset_argnum=2)

    return flax_lift.pack(inner, (variables,), (variables,), (rngs,), name="remat")


def remat_module(cls: type[nn.Module], enabled: bool):
    """``cls`` itself, or (``enabled``) its rematerialised version: in the backward pass the
    module's forward is recomputed from its inputs instead of keeping its activations (nothing
    inside is saved). Not ``nn.remat``: on XLA:CPU ``jax.checkpoint``'s recomputation is
    scheduled next to the forward pass and saves nothing, so the recomputation here starts only
    once the gradient arrives (:func:`sfpnet_jax.sparse.lean_grad.recompute_in_backward`).
    Parameter names are unchanged, so checkpoints and the authors' weights apply either way.
    Python (non-array) arguments (``train``, ``num_frames``) stay static."""
    if not enabled:
        return cls
    return nn_transforms.lift_transform(_recompute_after_grad, cls)


def _lean_unit(method):
    """``method`` (of a module whose submodules come from ``setup``) as a rematerialised unit
    (:func:`_recompute_after_grad`): the backward pass keeps only its array arguments and
    recomputes the rest once the gradient arrives. Used for a normalisation or activation and
    the linear layer it feeds (``remat="norm"``): the linear layer's own forward output is not
    needed by its backward, so XLA drops it from the recomputation, and what is recomputed is
    only the cheap elementwise part whose output the linear layer would otherwise keep."""
    return nn_transforms.lift_transform(_recompute_after_grad, method)


class ResidualBlock(nn.Module):
    """BN -> ReLU -> 3^3 subm conv -> BN -> ReLU -> 3^3 subm conv, plus identity or 1x1 conv."""

    features: int
    cfg: SFPNetConfig

    def setup(self):
        c = self.cfg
        k3 = KernelSpec.cubic(3)
        self.i_branch = SubMConv3d(self.features, KernelSpec.cubic(1))   # used when C_in != C_out
        self.bn1 = BatchNorm(c.bn_eps, c.bn_momentum, c.bn_axis_name)
        self.conv1 = SubMConv3d(self.features, k3, impl=c.conv_impl, chunk_bytes=c.conv_chunk_bytes)
        self.bn2 = BatchNorm(c.bn_eps, c.bn_momentum, c.bn_axis_name)
        self.conv2 = SubMConv3d(self.features, k3, impl=c.conv_impl, chunk_bytes=c.conv_chunk_bytes)

    def _unit1(self, x: Array, level: Level, train: bool) -> Array:
        return self.conv1(lean_grad.relu(self.bn1(x, level.valid, train)), level)

    def _unit2(self, x: Array, level: Level, train: bool) -> Array:
        return self.conv2(lean_grad.relu(self.bn2(x, level.valid, train)), level)

    _unit1_lean = _lean_unit(_unit1)
    _unit2_lean = _lean_unit(_unit2)

    def __call__(self, x: Array, level: Level, train: bool) -> Array:
        shortcut = x if x.shape[-1] == self.features else self.i_branch(x, level)
        lean = train and self.cfg.remat == "norm"
        y = (self._unit1_lean if lean else self._unit1)(x, level, train)
        y = (self._unit2_lean if lean else self._unit2)(y, level, train)
        return y + shortcut


class ResidualStack(nn.Module):
    features: int
    cfg: SFPNetConfig

    @nn.compact
    def __call__(self, x: Array, level: Level, train: bool) -> Array:
        block = remat_module(ResidualBlock, self.cfg.remat == "block")
        for i in range(self.cfg.block_reps):
            x = block(self.features, self.cfg, name=f"block{i}")(x, level, train)
        return x


class FocalLayer(nn.Module):
    """One focal level: ``LayerNorm(GELU(SubMConv_k(ctx)))``."""

    features: int
    spec: KernelSpec
    cfg: SFPNetConfig

    def setup(self):
        c = self.cfg
        self.ctx = SubMConv3d(self.features, self.spec, use_bias=True, impl=c.conv_impl,
                              chunk_bytes=c.conv_chunk_bytes)
        self.ln = LayerNorm(c.ln_eps)

    def _act_norm(self, h: Array) -> Array:
        return self.ln(lean_grad.gelu(h))

    _act_norm_lean = _lean_unit(_act_norm)

    def __call__(self, ctx: Array, level: Level, train: bool) -> Array:
        h = self.ctx(ctx, level)
        lean = train and self.cfg.remat == "norm"
        return (self._act_norm_lean if lean else self._act_norm)(h)


class SFPM(nn.Module):
    """Sparse focal point modulation: ``proj(q * h(sum_l gate_l ctx_l + gate_g GELU(mean ctx_L)))``.

    Gates: L focal gates, then one global gate (absent when ``cfg.global_pool`` is False).
    """

    specs: tuple[KernelSpec, ...]
    cfg: SFPNetConfig

    @nn.compact
    def __call__(self, x: Array, level: Level, num_frames: int, switches: Switches,
                 train: bool = False) -> Array:
        c = x.shape[-1]
        num_l = len(self.specs)
        n_gates = num_l + (1 if self.cfg.global_pool else 0)
        f = Dense(2 * c + n_gates, name="f")(x)
        q, ctx, gates = f[:, :c], f[:, c:2 * c], f[:, 2 * c:]
        ctx_all = jnp.zeros_like(ctx)
        ctx_last = jnp.zeros_like(ctx)
        for l, spec in enumerate(self.specs):
            ctx = FocalLayer(c, spec, self.cfg, name=f"focal_layers_{l}")(ctx, level, train)
            active = switches.focal_levels > l
            ctx_all = ctx_all + jnp.where(active, ctx * gates[:, l:l + 1], 0.0)
            ctx_last = jnp.where(switches.focal_levels == l + 1, ctx, ctx_last)
        if self.cfg.global_pool:
            pooled = ops.segment_mean(ctx_last.astype(jnp.float32), level.sample_id, num_frames)
            ctx_global = lean_grad.gelu(
                ops.broadcast_segments(pooled, level.sample_id)).astype(ctx.dtype)
            ctx_all = ctx_all + switches.global_pool * ctx_global * gates[:, num_l:num_l + 1]
        modulator = SubMConv3d(c, KernelSpec.cubic(1), use_bias=True, name="h")(ctx_all, level)
        self.sow("intermediates", "gates", gates)
        self.sow("intermediates", "modulator", modulator)
        return Dense(c, name="proj")(q * modulator)


class SFPBlock(nn.Module):
    """``x + DropPath(SFPM(LN(x)))`` then ``x + DropPath(MLP(LN(x)))``."""

    features: int
    specs: tuple[KernelSpec, ...]
    cfg: SFPNetConfig
    drop_path_rate: float

    def setup(self):
        c = self.cfg
        self.norm1 = LayerNorm(c.ln_eps)
        self.modulation = SFPM(self.specs, c)
        self.norm2 = LayerNorm(c.ln_eps)
        self.fc1 = Dense(int(self.features * c.mlp_ratio))
        self.fc2 = Dense(self.features)

    def _norm_fc1(self, x: Array) -> Array:
        return self.fc1(self.norm2(x))

    def _act_fc2(self, h: Array) -> Array:
        return self.fc2(lean_grad.gelu(h))

    _norm_fc1_lean = _lean_unit(_norm_fc1)
    _act_fc2_lean = _lean_unit(_act_fc2)

    def __call__(self, x: Array, level: Level, num_frames: int, switches: Switches,
                 train: bool) -> Array:
        det = not train or self.drop_path_rate == 0.0
        rng1 = rng2 = None
        if not det:
            rng1, rng2 = jax.random.split(self.make_rng("dropout"))
        lean = train and self.cfg.remat == "norm"
        y = self.modulation(self.norm1(x), level, num_frames, switches, train)
        out = x + drop_path(y, self.drop_path_rate, rng1, det)
        y = (self._norm_fc1_lean if lean else self._norm_fc1)(out)
        y = (self._act_fc2_lean if lean else self._act_fc2)(y)
        out = out + drop_path(y, self.drop_path_rate, rng2, det)
        # Switched off, the block is the identity.
        return jnp.where(switches.sfp_blocks > 0, out, x)


class DownPath(nn.Module):
    """BN -> ReLU -> stride-2 kernel-2 sparse conv to the next level.

    The conv shares this module's scope, so its kernel is ``<name>/kernel`` next to
    ``<name>/bn`` (the authors' layout)."""

    features: int
    cfg: SFPNetConfig

    def setup(self):
        self.bn = BatchNorm(self.cfg.bn_eps, self.cfg.bn_momentum, self.cfg.bn_axis_name)
        self.down = DownConv3d(self.features, impl=self.cfg.conv_impl,
                               chunk_bytes=self.cfg.conv_chunk_bytes)
        nn.share_scope(self, self.down)

    def _path(self, x: Array, level: Level, coarse: Level, train: bool) -> Array:
        return self.down(lean_grad.relu(self.bn(x, level.valid, train)), level, coarse)

    _path_lean = _lean_unit(_path)

    def __call__(self, x: Array, level: Level, coarse: Level, train: bool) -> Array:
        lean = train and self.cfg.remat == "norm"
        return (self._path_lean if lean else self._path)(x, level, coarse, train)


class UpPath(nn.Module):
    """BN -> ReLU -> inverse conv back onto the finer level's voxels (kernel in this scope,
    as in :class:`DownPath`)."""

    features: int
    cfg: SFPNetConfig

    def setup(self):
        self.bn = BatchNorm(self.cfg.bn_eps, self.cfg.bn_momentum, self.cfg.bn_axis_name)
        self.up = UpConv3d(self.features, impl=self.cfg.conv_impl,
                           chunk_bytes=self.cfg.conv_chunk_bytes)
        nn.share_scope(self, self.up)

    def _path(self, x: Array, coarse: Level, fine: Level, train: bool) -> Array:
        return self.up(lean_grad.relu(self.bn(x, coarse.valid, train)), coarse, fine)

    _path_lean = _lean_unit(_path)

    def __call__(self, x: Array, coarse: Level, fine: Level, train: bool) -> Array:
        lean = train and self.cfg.remat == "norm"
        return (self._path_lean if lean else self._path)(x, coarse, fine, train)


class UBlock(nn.Module):
    """One U-Net level (and, recursively as ``u``, all levels below it)."""

    cfg: SFPNetConfig
    level: int

    @nn.compact
    def __call__(self, x: Array, batch: SparseBatch, switches: Switches, train: bool) -> Array:
        c = self.cfg
        planes = c.layers[self.level]
        lvl = batch.levels[self.level]
        stack = remat_module(ResidualStack, c.remat == "level")
        x = stack(planes, c, name="blocks")(x, lvl, train)
        if c.has_sfp_block(self.level):
            sfp = remat_module(SFPBlock, c.remat in ("block", "level"))
            x = sfp(planes, c.focal_kernels(self.level), c, c.drop_path(self.level),
                    name="focalblk")(x, lvl, batch.num_frames, switches, train)
        if self.level + 1 < c.num_levels:
            coarse = batch.levels[self.level + 1]
            skip = x
            y = DownPath(c.layers[self.level + 1], c, name="conv")(x, lvl, coarse, train)
            y = UBlock(c, self.level + 1, name="u")(y, batch, switches, train)
            y = UpPath(planes, c, name="deconv")(y, coarse, lvl, train)
            x = jnp.concatenate([skip, y], axis=-1)
            x = stack(planes, c, name="blocks_tail")(x, lvl, train)
        return x


class OutputLayer(nn.Module):
    cfg: SFPNetConfig

    @nn.compact
    def __call__(self, x: Array, level: Level, train: bool) -> Array:
        bn = BatchNorm(self.cfg.bn_eps, self.cfg.bn_momentum, self.cfg.bn_axis_name, name="bn")
        return lean_grad.relu(bn(x, level.valid, train))


class SFPNet(nn.Module):
    """SFPNet: per-voxel logits ``[N0, classes]`` of a :class:`SparseBatch`.

    ``batch.feats`` holds the point features (``cfg.input_c`` channels, xyz first); the model
    appends the positional embedding of ``batch.positions`` (xyz clamped to the point range, as
    the authors embed their clipped coordinates). Dropout/drop-path use the ``'dropout'`` rng in training.
    """

    cfg: SFPNetConfig

    @nn.compact
    def __call__(self, batch: SparseBatch, switches: Switches | None = None,
                 train: bool = False) -> Array:
        c = self.cfg
        # matmul precision chosen in the config (the backward is scoped by the train step)
        with jax.default_matmul_precision(c.resolved_matmul_precision):
            if switches is None:
                switches = Switches.full(c.focal_level)
            check_kernels(batch, c.kernels_per_level())
            feats = batch.feats
            if feats.shape[-1] != c.input_c:
                raise ValueError(f"SFPNet: batch has {feats.shape[-1]} feature channels, config "
                                 f"input_c={c.input_c}")
            if c.input_scale:
                feats = feats * jnp.asarray(c.input_scale, feats.dtype)
            x = jnp.concatenate([feats, positional_embedding(batch.positions)], axis=-1)
            x = x.astype(jnp.dtype(c.compute_dtype))
            lvl0 = batch.levels[0]
            x = SubMConv3d(c.m, KernelSpec.cubic(3), impl=c.conv_impl, chunk_bytes=c.conv_chunk_bytes,
                           name="input_conv")(x, lvl0)
            x = UBlock(c, 0, name="unet")(x, batch, switches, train)
            x = OutputLayer(c, name="output_layer")(x, lvl0, train)
            return Dense(c.classes, name="linear")(x).astype(jnp.float32)


def count_params(cfg: SFPNetConfig) -> int:
    """Trainable parameters of a config, computed with ``jax.eval_shape`` (nothing allocated)."""
    return sum(_numel(s.shape) for s in jax.tree_util.tree_leaves(param_shapes(cfg)))


def _numel(shape) -> int:
    n = 1
    for s in shape:
        n *= int(s)
    return n


def dummy_batch(cfg: SFPNetConfig, capacity: int = 256, tile: int = 16) -> SparseBatch:
    """A shape-only batch (for ``init``/``eval_shape``): every level ``capacity`` rows."""
    return placeholder_batch(cfg.kernels_per_level(), cfg.input_c, capacity, tile)


def param_shapes(cfg: SFPNetConfig) -> Any:
    model = SFPNet(cfg)
    batch = dummy_batch(cfg)
    variables = jax.eval_shape(lambda k: model.init(k, batch), jax.random.PRNGKey(0))
    return variables["params"]

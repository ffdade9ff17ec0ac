"""SFPNet architecture configuration (the constructor arguments of the authors' network)."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from sfpnet_jax.sparse.lowering import IMPLS
from sfpnet_jax.sparse.tables import KernelSpec


def _per_level(v, n: int) -> tuple:
    v = tuple(tuple(x) for x in v)
    if len(v) == 1:
        v = v * n
    if len(v) != n:
        raise ValueError(f"need one focal spec per U-Net level ({n}), got {len(v)}")
    return v


REMAT_CHOICES = ("none", "norm", "block", "level")
# jax.default_matmul_precision values, and "auto": "highest" for float32 compute (float32 matmuls
# stay float32 on GPUs, which would otherwise use TF32, and on TPUs, which would use one bf16
# pass), "default" for bfloat16 compute (its inputs are bf16 anyway).
MATMUL_PRECISIONS = ("auto", "default", "high", "highest", "bfloat16", "tensorfloat32", "float32")
# The sparse convolution's lowering names: the one list (sfpnet_jax.sparse.lowering.IMPLS, which
# imports without JAX/Flax, as the deployment runtime needs; ops.IMPLS is the same tuple).
CONV_IMPLS = IMPLS


@dataclasses.dataclass(frozen=True)
class SFPNetConfig:
    """Hyper-parameters of SFPNet, named as in the authors' code.

    input_c: point feature channels fed to the network (S.MID: 3 = xyz); the model appends a
      6-channel sinusoidal embedding of xyz.
    m: base width; layers: channel width per U-Net level (paper: 32, 64, 128, 256, 256).
    block_reps: residual blocks per level and per decoder stage.
    focal_level: L, the number of focal levels of SFPM.
    focal_r / focal_th / focal_h: per U-Net level ``[base kernel, d_1, ..., d_L]`` along
      coordinate axes 0 / 1 / 2. Focal level l (0-based) has kernel ``base + 2 l``. The authors
      turn ``d_1..d_L`` into a padding only and never pass a dilation to ``SubMConv3d`` (whose
      padding is ignored), so their effective dilation is always 1, and so is ours by default.
    focal_dilation: **our deviation, off by default**: use ``d_{l+1}`` as focal level l's real
      dilation along that axis. A checkpoint of the authors' trained with entries other than 1
      only reproduces its outputs with this False.
    unet_layers: 1-based U-Net levels that carry an SFP block.
    drop_path_rate: level l's SFP block uses ``linspace(0, rate, 7)[l - 1]``; drop-path drops
      the branch per voxel (row of the ``[N, C]`` feature matrix), as the authors' code does.
    global_pool: whether SFPM adds the per-frame global context (architecture; see also the
      ablation switches, which turn it off as data).
    input_scale: **our addition, empty (off) as in the authors' network**: per-channel factors
      (``input_c`` of them) applied to the point features before the input convolution, so that
      channels of very different ranges (xyz in metres, intensity in [0, 1]) start on one scale
      (the positional embedding is computed from the unscaled positions). A constant of the
      model, exported with it.
    """

    input_c: int = 3
    m: int = 32
    classes: int = 14
    block_reps: int = 2
    layers: tuple[int, ...] = (32, 64, 128, 256, 256)
    focal_level: int = 3
    focal_r: tuple = ((3, 1, 1, 1),)
    focal_th: tuple = ((3, 1, 1, 1),)
    focal_h: tuple = ((3, 1, 1, 1),)
    focal_dilation: bool = False
    unet_layers: tuple[int, ...] = (1, 2, 3, 4, 5)
    drop_path_rate: float = 0.3
    global_pool: bool = True
    mlp_ratio: float = 4.0
    bn_eps: float = 1e-4
    bn_momentum: float = 0.1
    ln_eps: float = 1e-5
    input_scale: tuple[float, ...] = ()
    # Runtime, not architecture: mesh axis over which BatchNorm reduces its statistics in
    # data-parallel training under shard_map (None: single program).
    bn_axis_name: str | None = None
    # Runtime: activations and matmuls in this dtype ("bfloat16" for mixed precision); parameters,
    # normalisation statistics, pooling, logits, loss and softmax stay float32, and every conv
    # and matmul sums its bf16 products in float32 (dW in float32).
    compute_dtype: str = "float32"
    # Runtime: the precision of float32 matmuls and convolutions (MATMUL_PRECISIONS; "auto":
    # "highest" for float32 compute, "default" for bfloat16). "high"/"tensorfloat32" trade
    # exactness for speed on GPUs (TF32) and TPUs (3 bf16 passes).
    matmul_precision: str = "auto"
    # Runtime: the sparse-convolution lowering (sfpnet_jax.sparse.ops: "auto" = $SFPNET_CONV_IMPL
    # if set, else "scan" on CPU and "accelerator" on GPU/TPU; or "scan", "flat", "chunked",
    # "grouped", "accelerator") and the bound on one chunk's temporaries of the chunked lowerings
    # (0 = auto: chosen from the devices the step is lowered for, sfpnet_jax.sparse.devices:
    # 64 MiB on CPUs, 1/32 of the device memory on GPUs/TPUs; an explicit value overrides it).
    conv_impl: str = "auto"
    conv_chunk_bytes: int = 0
    # Runtime: rematerialisation in the backward pass ("none"; "norm": every BatchNorm/LayerNorm/
    # activation whose output feeds a convolution or linear layer is recomputed from its input,
    # which the backward keeps anyway: -31 % temporaries at no measured step-time cost, a slower
    # compile; "block": every residual block and SFP block recomputes its forward from its
    # input; "level": every residual stack and SFP block of a U-Net level does). Same results;
    # "block" and "level" save more memory and cost step time (docs/memory.md).
    remat: str = "none"

    def __post_init__(self):
        from sfpnet_jax.errors import UserInputError

        if self.conv_impl not in CONV_IMPLS:
            raise UserInputError(f"model config conv_impl must be one of {', '.join(CONV_IMPLS)}; "
                                 f"got {self.conv_impl!r}")
        if self.remat not in REMAT_CHOICES:
            raise UserInputError(f"model config remat must be one of {', '.join(REMAT_CHOICES)}; "
                                 f"got {self.remat!r}")
        if (isinstance(self.conv_chunk_bytes, bool) or not isinstance(self.conv_chunk_bytes, int)
                or self.conv_chunk_bytes < 0):
            raise UserInputError("model config conv_chunk_bytes must be a positive integer (0: auto), "
                                 f"got {self.conv_chunk_bytes!r}")
        if self.matmul_precision not in MATMUL_PRECISIONS:
            raise UserInputError(f"model config matmul_precision must be one of "
                                 f"{', '.join(MATMUL_PRECISIONS)}; got {self.matmul_precision!r}")
        scale = tuple(float(x) for x in self.input_scale)
        if scale and len(scale) != self.input_c:
            raise UserInputError(f"model config input_scale has {len(scale)} factors, the input has "
                                 f"input_c={self.input_c} channels")
        object.__setattr__(self, "input_scale", scale)
        n = len(self.layers)
        for name in ("focal_r", "focal_th", "focal_h"):
            spec = _per_level(getattr(self, name), n)
            for s in spec:
                if len(s) != 1 + self.focal_level:
                    raise ValueError(f"{name}: each entry must be [base, d_1..d_L] with "
                                     f"L={self.focal_level}, got {list(s)}")
            object.__setattr__(self, name, spec)
        object.__setattr__(self, "layers", tuple(int(x) for x in self.layers))
        object.__setattr__(self, "unet_layers", tuple(int(x) for x in self.unet_layers))
        if self.layers[0] != self.m:
            raise ValueError(f"layers[0] ({self.layers[0]}) must equal m ({self.m})")

    @property
    def num_levels(self) -> int:
        return len(self.layers)

    def focal_kernels(self, level: int) -> tuple[KernelSpec, ...]:
        """The L focal kernels of U-Net level ``level`` (0-based): size ``base + 2 l``,
        dilation 1 as in the authors' network (``d_{l+1}`` only with ``focal_dilation``)."""
        r, th, h = self.focal_r[level], self.focal_th[level], self.focal_h[level]
        return tuple(
            KernelSpec((r[0] + 2 * l, th[0] + 2 * l, h[0] + 2 * l),
                       (r[1 + l], th[1 + l], h[1 + l]) if self.focal_dilation else (1, 1, 1))
            for l in range(self.focal_level))

    def has_sfp_block(self, level: int) -> bool:
        return (level + 1) in self.unet_layers

    def kernels_per_level(self) -> list[list[KernelSpec]]:
        """Every submanifold kernel each level needs (for building batches)."""
        out = []
        for lvl in range(self.num_levels):
            specs = {KernelSpec.cubic(3)}
            if self.has_sfp_block(lvl):
                specs.update(self.focal_kernels(lvl))
            out.append(sorted(specs))
        return out

    def drop_path(self, level: int) -> float:
        n = 7
        return self.drop_path_rate * level / (n - 1)

    @classmethod
    def from_official(cls, cfg: Mapping[str, Any]) -> "SFPNetConfig":
        """From the official constructor arguments (e.g. ``meta.json['config']``)."""
        keys = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in cfg.items() if k in keys}
        for k in ("layers", "unet_layers"):
            if k in kw:
                kw[k] = tuple(kw[k])
        for k in ("focal_r", "focal_th", "focal_h"):
            if k in kw:
                kw[k] = tuple(tuple(x) for x in kw[k])
                if "focal_level" not in cfg:
                    kw["focal_level"] = len(kw[k][0]) - 1
        return cls(**kw)

    @property
    def resolved_matmul_precision(self) -> str:
        """``matmul_precision`` with ``auto`` resolved by the compute dtype."""
        if self.matmul_precision != "auto":
            return self.matmul_precision
        return "highest" if self.compute_dtype == "float32" else "default"

    def for_devices(self, devices) -> "SFPNetConfig":
        """This config with its ``auto`` runtime choices (conv lowering, chunk bound) made for
        ``devices``, the devices a program is lowered for (sfpnet_jax.sparse.devices), so that
        a step lowered for compile-only H100s is the H100's own program. ``$SFPNET_CONV_IMPL``,
        when set, keeps deciding an ``auto`` lowering."""
        import os

        from sfpnet_jax.sparse import devices as dev
        from sfpnet_jax.sparse.ops import ENV_IMPL

        devices = list(devices)
        kw = {}
        if self.conv_impl == "auto" and devices and not os.environ.get(ENV_IMPL, "").strip():
            kw["conv_impl"] = dev.conv_impl_for(devices)
        if self.conv_chunk_bytes == 0 and devices:
            kw["conv_chunk_bytes"] = dev.chunk_bytes_for(devices)
        return self.replace(**kw) if kw else self

    def replace(self, **kw) -> "SFPNetConfig":
        return dataclasses.replace(self, **kw)


PAPER_CONFIG = SFPNetConfig()

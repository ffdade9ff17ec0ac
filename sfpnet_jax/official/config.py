"""The authors' network's constructor arguments, from a checkpoint or a file.

* :func:`infer_config` recovers every constructor argument of the authors' ``Semantic`` network
  from a state_dict's key names and shapes, so a checkpoint loads without knowing its config.
* :func:`config_differences` says where two configs build different networks;
  :func:`resolve_config` picks the config to load a checkpoint with (explicit settings win).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import re
from typing import Any, Mapping

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.official.state_dict import CheckpointMismatch, shape_of, strip_prefix


def infer_config(state_dict: Mapping[str, Any]) -> SFPNetConfig:
    """Every constructor argument of the authors' ``Semantic`` network, from a state_dict's key
    names and shapes (``module.`` prefix allowed; values may be arrays or anything with a shape).

    ``input_c`` and ``m`` from ``input_conv``, one width per U-Net level from the nested
    ``unet.u...blocks``, ``block_reps`` from the block indices, ``classes`` from ``linear``,
    ``unet_layers`` from the levels with ``focalblk`` keys, ``focal_level`` and each level's
    base kernel sizes from the ``focal_layers.*.ctx`` shapes, ``mlp_ratio`` from ``mlp.fc1`` and
    ``global_pool`` from the gate count of ``modulation.f``. Not in a state_dict: the
    ``d_1..d_L`` entries of ``focal_r/th/h`` (the authors' network ignores them; set to 1) and
    ``drop_path_rate`` (training only; the paper's 0.3). Levels without an SFP block get the
    paper's ``[3, 1, 1, 1]`` focal entries (unused). Raises :class:`CheckpointMismatch` when the
    keys are not those of the authors' network."""
    sd = strip_prefix(state_dict)
    shapes = {k: shape_of(v) for k, v in sd.items()}

    def fail(why: str) -> CheckpointMismatch:
        return CheckpointMismatch(f"cannot infer the architecture from the checkpoint: {why}")

    def need(key: str) -> tuple[int, ...]:
        if key not in shapes:
            raise fail(f"no {key!r} (is it a state_dict of the authors' SFPNet?)")
        return shapes[key]

    w = need("input_conv.0.weight")
    if len(w) != 5 or w[1:4] != (3, 3, 3) or w[4] < 7:
        raise fail(f"input_conv.0.weight has shape {w}, expected [m, 3, 3, 3, input_c + 6]")
    m, input_c = w[0], w[4] - 6
    lin = need("linear.weight")
    if len(lin) != 2 or lin[1] != m:
        raise fail(f"linear.weight has shape {lin}, expected [classes, m={m}]")
    layers: list[int] = []
    reps: set[int] = set()
    sfp: list[int] = []
    focal: dict[int, tuple[int, tuple[int, ...]]] = {}
    mlp_ratios: set[float] = set()
    pools: set[int] = set()
    depth = 0
    while True:
        pre = "unet." + "u." * depth
        blocks = {int(mo.group(1)) for k in shapes
                  if (mo := re.match(re.escape(pre) + r"blocks\.block(\d+)\.", k))}
        if not blocks:
            break
        if blocks != set(range(len(blocks))):
            raise fail(f"{pre}blocks has blocks {sorted(blocks)}, expected 0..{len(blocks) - 1}")
        reps.add(len(blocks))
        c = need(f"{pre}blocks.block0.conv_branch.2.weight")[0]
        layers.append(c)
        if any(k.startswith(f"{pre}focalblk.") for k in shapes):
            sfp.append(depth + 1)
            ctx = re.escape(pre) + r"focalblk\.modulation\.focal_layers\.(\d+)\.ctx\.weight$"
            n_focal = len({mo.group(1) for k in shapes if (mo := re.match(ctx, k))})
            bases = set()
            for l in range(n_focal):
                cw = need(f"{pre}focalblk.modulation.focal_layers.{l}.ctx.weight")
                bases.add(tuple(k - 2 * l for k in cw[1:4]))
            if len(bases) != 1:
                raise fail(f"the focal kernels of level {depth + 1} do not grow by 2 per focal level")
            focal[depth] = (n_focal, bases.pop())
            mlp_ratios.add(need(f"{pre}focalblk.mlp.fc1.weight")[0] / c)
            pools.add(need(f"{pre}focalblk.modulation.f.weight")[0] - 2 * c - n_focal)
        depth += 1
    if not layers:
        raise fail("no 'unet.blocks.block0.*' keys (is it a state_dict of the authors' SFPNet?)")
    if layers[0] != m:
        raise fail(f"input_conv gives {m} channels but level 1 is {layers[0]} wide")
    if len(reps) != 1:
        raise fail(f"levels have different block counts {sorted(reps)}")
    n_levels = {n for n, _ in focal.values()}
    if len(n_levels) > 1:
        raise fail(f"SFP blocks have different numbers of focal levels {sorted(n_levels)}")
    if len(mlp_ratios) > 1 or not pools <= {0, 1}:
        raise fail("the SFP blocks' MLP widths or gate counts are inconsistent")
    focal_level = n_levels.pop() if n_levels else 3
    specs: dict[str, list[tuple[int, ...]]] = {"focal_r": [], "focal_th": [], "focal_h": []}
    for d in range(len(layers)):
        base = focal[d][1] if d in focal else (3, 3, 3)
        for a, name in enumerate(specs):
            specs[name].append((base[a],) + (1,) * focal_level)
    kw: dict[str, Any] = dict(input_c=input_c, m=m, classes=lin[0], block_reps=reps.pop(),
                              layers=tuple(layers), focal_level=focal_level, unet_layers=tuple(sfp),
                              **{k: tuple(v) for k, v in specs.items()})
    if mlp_ratios:
        kw["mlp_ratio"] = float(mlp_ratios.pop())
    if pools:
        kw["global_pool"] = bool(pools.pop())
    return SFPNetConfig(**kw)


ARCHITECTURE_FIELDS = ("input_c", "m", "classes", "block_reps", "layers", "focal_level",
                       "unet_layers", "global_pool", "mlp_ratio")
"""Config fields that shape the network (besides the focal kernels, compared as kernel specs)."""


def config_differences(checkpoint: SFPNetConfig, given: SFPNetConfig,
                       labels: tuple[str, str] = ("checkpoint", "given")) -> list[str]:
    """Where two configs build different networks: one ``field: checkpoint X, given Y`` line each
    (focal entries are compared through the kernels they build, so ``d_1..d_L`` only count with
    ``focal_dilation``)."""
    la, lb = labels
    out = []
    def value(cfg: SFPNetConfig, f: str) -> Any:
        v = getattr(cfg, f)      # SFP levels past the last U-Net level build nothing
        return tuple(sorted(l for l in v if 1 <= l <= cfg.num_levels)) if f == "unet_layers" else v

    for f in ARCHITECTURE_FIELDS:
        a, b = value(checkpoint, f), value(given, f)
        if a != b:
            out.append(f"{f}: {la} {_fmt(a)}, {lb} {_fmt(b)}")
    if checkpoint.focal_level == given.focal_level:
        for lvl in checkpoint.unet_layers:
            if lvl <= min(checkpoint.num_levels, given.num_levels) and lvl in given.unet_layers:
                a, b = checkpoint.focal_kernels(lvl - 1), given.focal_kernels(lvl - 1)
                if a != b:
                    out.append(f"focal kernels of level {lvl}: {la} {_fmt_specs(a)}, "
                               f"{lb} {_fmt_specs(b)}")
    return out


def _fmt(v: Any) -> str:
    return str(list(v)) if isinstance(v, tuple) else str(v)


def _fmt_specs(specs) -> str:
    return "[" + ", ".join("x".join(map(str, s.size)) + ("" if s.dilation == (1, 1, 1) else
                           " dil " + "x".join(map(str, s.dilation))) for s in specs) + "]"


def resolve_config(checkpoint: SFPNetConfig, given: SFPNetConfig | None = None,
                   overrides: Mapping[str, Any] | None = None) -> tuple[SFPNetConfig, list[str]]:
    """The config to load a checkpoint with: ``given`` (an explicit full config) if any, else the
    checkpoint's inferred one; then the explicit field ``overrides``. Returns it with its
    :func:`config_differences` from the checkpoint (empty when both build the same network)."""
    cfg = given if given is not None else checkpoint
    if overrides:
        try:
            cfg = SFPNetConfig.from_official({**dataclasses.asdict(cfg), **dict(overrides)})
        except (TypeError, ValueError) as e:
            raise UserInputError(f"invalid config overrides {dict(overrides)}: {e}") from None
    return cfg, config_differences(checkpoint, cfg)


def dataset_mismatch(checkpoint: SFPNetConfig, dataset: str, classes: int, input_c: int) -> str | None:
    """One line when a checkpoint's classes or input channels differ from a dataset's, else None."""
    if (checkpoint.classes, checkpoint.input_c) == (classes, input_c):
        return None
    return (f"checkpoint has {checkpoint.classes} classes and {checkpoint.input_c} input channels; "
            f"{dataset} has {classes} and {input_c}")


def config_from_json(path: str | pathlib.Path) -> SFPNetConfig:
    """A config from a JSON file of the authors' constructor arguments (a ``meta.json`` holding
    them under ``config`` too, or a converted checkpoint's ``config.json``)."""
    d = json.loads(pathlib.Path(path).read_text())
    return SFPNetConfig.from_official(d.get("config", d))

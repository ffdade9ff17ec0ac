"""Checks of an experiment config (the fields of ``experiments/configs/base.py``) before anything
runs: one :class:`ConfigError` (a :class:`~sfpnet_jax.errors.UserInputError`, so the commands print
it as one ``error:`` line with exit code 2) naming the field, its value and what is allowed.

    validate_config(config)                  # training: steps, optimizer, data root, ...
    validate_config(config, training=False)  # evaluation / prediction / figures

Only fields present in the config are checked, so partial configs (tests, scripts) pass through.
"""

from __future__ import annotations

import math
from typing import Any

from sfpnet_jax.errors import ConfigError

__all__ = ["ConfigError", "validate_config"]


def _layout(key: str) -> str:
    from sfpnet_jax.data.nuscenes import NUSCENES_LAYOUT
    from sfpnet_jax.data.pandaset import PANDASET_LAYOUT
    from sfpnet_jax.data.semantickitti import SEMANTICKITTI_LAYOUT
    from sfpnet_jax.data.smid import SMID_LAYOUT

    return {"nuscenes": NUSCENES_LAYOUT, "pandaset": PANDASET_LAYOUT,
            "semantickitti": SEMANTICKITTI_LAYOUT, "smid": SMID_LAYOUT}[key]


def _get(config, path: str, default: Any = None) -> Any:
    node = config
    for part in path.split("."):
        if node is None or part not in node:
            return default
        node = node[part]
    return node


def _number(config, path: str, *, minimum: float, strict: bool = False, integer: bool = False,
            errors: list[str]) -> None:
    v = _get(config, path)
    if v is None:
        return
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()):
        errors.append(f"config.{path}={v!r}: expected {'an integer' if integer else 'a number'}")
        return
    v = float(v)
    bad = not math.isfinite(v) or (v <= minimum if strict else v < minimum)
    if bad:
        errors.append(f"config.{path}={_get(config, path)!r}: must be {'>' if strict else '>='} {minimum:g}")


def validate_config(config, *, training: bool = True) -> None:
    """Raise :class:`ConfigError` (all problems, one ``error:`` line each) unless ``config`` can run."""
    from sfpnet_jax.data import canonical_name
    from sfpnet_jax.data.base import layout_error

    errors: list[str] = []
    dataset = _get(config, "dataset")
    key = None
    if dataset is not None:
        try:
            key = canonical_name(str(dataset))
        except ValueError as e:
            errors.append(f"config.dataset={dataset!r}: {e}")
    ints = dict(minimum=0, integer=True, errors=errors)
    pos_int = dict(minimum=1, integer=True, errors=errors)
    _number(config, "batch_size", **pos_int)
    _number(config, "num_epochs", **ints)
    _number(config, "num_train_steps", **ints)
    _number(config, "voxel_size", minimum=0, strict=True, errors=errors)
    _number(config, "voxel_max", **ints)
    _number(config, "tile", **pos_int)
    _number(config, "shape_warmup_batches", **ints)
    _number(config, "num_workers", **ints)
    _number(config, "prefetch", **pos_int)
    _number(config, "eval_max_frames", **ints)
    _number(config, "tta_votes", **pos_int)
    _number(config, "capacity_growth", minimum=1, strict=True, errors=errors)
    pr = _get(config, "point_range")
    if pr is not None and len(pr) not in (0, 6):
        errors.append(f"config.point_range={pr!r}: expected () or (xmin, ymin, zmin, xmax, ymax, zmax)")
    elif pr and not all(float(pr[i]) < float(pr[i + 3]) for i in range(3)):
        errors.append(f"config.point_range={pr!r}: each min must be below its max")
    obf = _get(config, "dataset_kwargs.on_bad_frame")
    if obf is not None and obf not in ("raise", "skip"):
        errors.append(f"config.dataset_kwargs.on_bad_frame={obf!r}: expected 'raise' or 'skip'")
    dtype = _get(config, "compute_dtype")
    if dtype is not None and str(dtype) not in ("float32", "bfloat16"):
        errors.append(f"config.compute_dtype={dtype!r}: expected 'float32' or 'bfloat16'")
    if training:
        _number(config, "optimizer.lr", minimum=0, strict=True, errors=errors)
        _number(config, "optimizer.weight_decay", minimum=0, errors=errors)
        _number(config, "optimizer.warmup_steps", **ints)
        _number(config, "optimizer.clip_grad_norm", minimum=0, errors=errors)
        _number(config, "loss.gamma", minimum=0, errors=errors)
        _number(config, "log_every_steps", **pos_int)
        _number(config, "checkpoint_every_steps", **pos_int)
        _number(config, "keep_checkpoints", **pos_int)
        _number(config, "eval_every_epochs", **pos_int)
        _number(config, "augment.scale_min", minimum=0, strict=True, errors=errors)
        _number(config, "augment.translate_std", minimum=0, errors=errors)
        lo, hi = _get(config, "augment.scale_min"), _get(config, "augment.scale_max")
        if lo is not None and hi is not None and not float(lo) <= float(hi):
            errors.append(f"config.augment.scale_min={lo!r} > config.augment.scale_max={hi!r}")
        epochs, steps = _get(config, "num_epochs"), _get(config, "num_train_steps")
        if not errors and epochs is not None and steps is not None and not epochs and not steps:
            errors.append("config.num_epochs=0 and config.num_train_steps=0: nothing to train")
    if errors:
        raise ConfigError("\nerror: ".join(errors))
    if key is not None and key != "synthetic" and not _get(config, "data_root"):
        raise layout_error(f"--dataset={dataset} needs --data_root (config.data_root is empty)", "",
                           _layout(key))

"""What the library reads from an experiment config (an ``ml_collections.ConfigDict`` with the
fields of ``experiments/configs/base.py``): the dataset, the model config, the number of
steps, the optimizer, and the config as JSON in a workdir.

The experiment configs themselves (files under ``experiments/configs``) and command-line
parsing stay with the commands; this module only interprets a config it is given.
"""

from __future__ import annotations

import json
import pathlib
import ml_collections

from sfpnet_jax.data import DatasetInfo, get_dataset, get_info
from sfpnet_jax.data.pipeline import steps_per_epoch
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.train.jsonsafe import jsonable  # re-exported: the experiments' JSON outputs use it

__all__ = ["CONFIG_FILE", "dataset_kwargs", "dataset_info", "make_dataset", "model_config", "total_steps",
           "optimizer_config", "make_optimizer_for", "jsonable", "config_to_json", "save_config",
           "TABLES", "tables_for"]

CONFIG_FILE = "config.json"


def dataset_kwargs(config) -> dict:
    """The reader's keyword arguments (``config.dataset_kwargs``; empty when absent)."""
    return dict(config.dataset_kwargs) if "dataset_kwargs" in config else {}


def dataset_info(config) -> DatasetInfo:
    """Classes, channels and labels of the config's dataset (no files read)."""
    kw = dataset_kwargs(config)
    info_kw = {k: kw[k] for k in ("lidar", "feature_columns") if k in kw}
    return get_info(config.dataset, **info_kw)


def make_dataset(config, split: str):
    """The reader of ``split`` of the config's dataset."""
    return get_dataset(config.dataset, config.data_root or None, split, **dataset_kwargs(config))


def model_config(config, info: DatasetInfo | None = None) -> SFPNetConfig:
    """The SFPNet config of an experiment (input channels and classes from the dataset)."""
    info = info or dataset_info(config)
    m = config.model.to_dict() if hasattr(config.model, "to_dict") else dict(config.model)
    m["input_c"] = info.num_input_channels
    m["classes"] = info.num_classes
    m["compute_dtype"] = str(config.get("compute_dtype", "float32"))
    return SFPNetConfig.from_official(m)


TABLES = ("auto", "host", "device")
"""Where a training run builds its neighbour tables (``config.tables``): ``host`` (NumPy, in
the data workers), ``device`` (inside the train step, from padded voxels), or ``auto``:
``device`` on GPUs, ``host`` elsewhere. On the CPU the host builder is 6-10x faster than the
device builder (``scripts/bench_tables.py``, docs/engine.md); TPUs gather poorly (XLA's cost
model charges the builder 1.04 TB of traffic for a 30k-voxel frame), so they keep host tables
until measured."""

_TABLES_ON_DEVICE = ("gpu", "cuda", "rocm")


def tables_for(config, devices) -> str:
    """``host`` or ``device``: ``config.tables`` resolved for the devices the step runs on."""
    from sfpnet_jax.errors import ConfigError  # noqa: PLC0415

    choice = str(config.get("tables", "auto"))
    if choice not in TABLES:
        raise ConfigError(f"tables={choice!r}: expected one of {', '.join(TABLES)}")
    if choice != "auto":
        return choice
    return "device" if devices and all(d.platform in _TABLES_ON_DEVICE for d in devices) else "host"


def total_steps(config, num_frames: int) -> int:
    """``num_train_steps``, or ``num_epochs`` epochs of ``num_frames`` frames when it is 0."""
    return int(config.num_train_steps) or int(config.num_epochs) * steps_per_epoch(num_frames, config.batch_size)


def optimizer_config(config, num_steps: int) -> ml_collections.ConfigDict:
    """``config.optimizer`` resolved for a run of ``num_steps`` steps (the schedule's length;
    ``clip_grad_norm`` 0 means no clipping). A ``warmup_steps`` of at least the run's length (a
    config made for a longer run, shortened with ``num_train_steps``) warms up over the first
    half of the run instead, so that the schedule still decays."""
    opt_cfg = config.optimizer.copy_and_resolve_references()
    with opt_cfg.unlocked():
        opt_cfg.total_steps = int(num_steps)
        opt_cfg.clip_grad_norm = opt_cfg.clip_grad_norm or None
        if int(opt_cfg.get("warmup_steps", 0) or 0) >= int(num_steps) > 0:
            opt_cfg.warmup_steps = int(num_steps) // 2
    return opt_cfg


def make_optimizer_for(config, num_steps: int):
    """``(optimizer, schedule)`` of :func:`optimizer_config`."""
    from sfpnet_jax.train.optim import make_optimizer

    return make_optimizer(optimizer_config(config, num_steps))


def config_to_json(config) -> str:
    """The config as indented JSON."""
    return json.dumps(jsonable(config.to_dict()), indent=1)


def save_config(workdir: str | pathlib.Path, config) -> None:
    """Write ``workdir/config.json`` (read back by ``experiments.common.load_workdir_config``)."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / CONFIG_FILE).write_text(config_to_json(config))

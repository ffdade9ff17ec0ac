"""Glue shared by the experiment commands: configs and overrides, datasets, model configs,
workdirs and variables (trained checkpoints, converted or official weights)."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import json
import pathlib
import sys
from typing import Any, Sequence

import ml_collections

from sfpnet_jax.data import DatasetInfo, get_dataset, get_info
from sfpnet_jax.model.config import SFPNetConfig

CONFIG_FILE = "config.json"


def load_config(dataset: str) -> ml_collections.ConfigDict:
    """The config of ``experiments/configs/<dataset>.py``."""
    name = dataset.lower().replace("-", "_").replace(".", "")
    try:
        module = importlib.import_module(f"experiments.configs.{name}")
    except ModuleNotFoundError:
        known = sorted(p.stem for p in pathlib.Path(__file__).parent.joinpath("configs").glob("*.py")
                       if p.stem not in ("__init__", "base"))
        raise SystemExit(f"error: no config for --dataset={dataset!r}; choose from {', '.join(known)}")
    return module.get_config()


def _parse_value(text: str, current: Any) -> Any:
    if isinstance(current, str):
        return text
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text
    if isinstance(current, bool) and isinstance(value, int):
        return bool(value)
    if isinstance(current, float) and isinstance(value, int):
        return float(value)
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    return value


def apply_overrides(config: ml_collections.ConfigDict, overrides: Sequence[str]) -> ml_collections.ConfigDict:
    """Apply ``--config.a.b=value`` arguments (values parsed as Python literals)."""
    for item in overrides:
        if not item.startswith("--config."):
            raise SystemExit(f"error: unknown argument {item!r}")
        key, sep, text = item[len("--config."):].partition("=")
        if not sep:
            raise SystemExit(f"error: {item!r}: expected --config.field=value")
        node = config
        parts = key.split(".")
        for p in parts[:-1]:
            if p not in node:
                raise SystemExit(f"error: --config.{key}: no field {p!r}")
            node = node[p]
        leaf = parts[-1]
        current = node.get(leaf) if leaf in node else None
        if leaf not in node and not isinstance(node, ml_collections.ConfigDict):
            raise SystemExit(f"error: --config.{key}: no such field")
        try:
            with node.unlocked() if hasattr(node, "unlocked") else _null():
                node[leaf] = _parse_value(text, current)
        except (TypeError, ValueError) as e:
            raise SystemExit(f"error: --config.{key}={text}: {e}")
    return config


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def split_config_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Separate ``--config.*`` overrides from the other arguments."""
    cfg = [a for a in argv if a.startswith("--config.")]
    rest = [a for a in argv if not a.startswith("--config.")]
    return rest, cfg


def dataset_kwargs(config) -> dict:
    return dict(config.dataset_kwargs) if "dataset_kwargs" in config else {}


def dataset_info(config) -> DatasetInfo:
    kw = dataset_kwargs(config)
    info_kw = {k: kw[k] for k in ("lidar", "feature_columns") if k in kw}
    return get_info(config.dataset, **info_kw)


def make_dataset(config, split: str):
    return get_dataset(config.dataset, config.data_root or None, split, **dataset_kwargs(config))


def model_config(config, info: DatasetInfo | None = None) -> SFPNetConfig:
    """The SFPNet config of an experiment (input channels and classes from the dataset)."""
    info = info or dataset_info(config)
    m = config.model.to_dict() if hasattr(config.model, "to_dict") else dict(config.model)
    m["input_c"] = info.num_input_channels
    m["classes"] = info.num_classes
    m["compute_dtype"] = str(config.get("compute_dtype", "float32"))
    return SFPNetConfig.from_official(m)


def config_to_json(config) -> str:
    return json.dumps(config.to_dict(), indent=1, default=list)


def save_config(workdir: pathlib.Path, config) -> None:
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / CONFIG_FILE).write_text(config_to_json(config))


def load_workdir_config(workdir: str | pathlib.Path) -> ml_collections.ConfigDict:
    path = pathlib.Path(workdir) / CONFIG_FILE
    if not path.exists():
        raise SystemExit(f"error: {workdir} is not a training workdir (no {CONFIG_FILE})")
    d = json.loads(path.read_text())
    base = load_config(d.get("dataset", "synthetic"))
    with base.unlocked():
        base.update(_tuplify(d))
    return base


def _tuplify(x):
    if isinstance(x, dict):
        return {k: _tuplify(v) for k, v in x.items()}
    if isinstance(x, list):
        return tuple(_tuplify(v) for v in x)
    return x


def official_model_config(state_dict, config, explicit_fields: Sequence[str] = ()) -> SFPNetConfig:
    """The SFPNet config to load an official state_dict with: its architecture inferred from its
    keys and shapes, checked against the dataset's classes and input channels (one-line
    :class:`CheckpointMismatch` when they differ); the experiment's runtime settings
    (``compute_dtype``, ``drop_path_rate``) and the explicitly overridden ``--config.model.*``
    fields on top (where those build another network, a warning says how)."""
    from sfpnet_jax.model.official import CheckpointMismatch, dataset_mismatch, infer_config, resolve_config

    inferred = infer_config(state_dict)
    info = dataset_info(config)
    msg = dataset_mismatch(inferred, config.dataset, info.num_classes, info.num_input_channels)
    if msg:
        raise CheckpointMismatch(f"{msg} (choose the --dataset it was trained on)")
    m = config.model.to_dict() if hasattr(config.model, "to_dict") else dict(config.model)
    overrides = {"compute_dtype": str(config.get("compute_dtype", "float32"))}
    if "drop_path_rate" in m:
        overrides["drop_path_rate"] = float(m["drop_path_rate"])
    overrides.update({f: m[f] for f in explicit_fields if f in m})
    cfg, diffs = resolve_config(inferred, overrides=overrides)
    if diffs:
        print("warning: --config.model overrides build another network than the checkpoint's "
              "(inferred from its keys and shapes): " + "; ".join(diffs), file=sys.stderr)
    return cfg


def load_variables(*, workdir: str | None = None, checkpoint: str | None = None,
                   official: str | None = None, config=None, step: int | None = None,
                   explicit_model_fields: Sequence[str] = ()):
    """``(config, model_cfg, variables)`` from a training workdir (latest or ``step``), a
    converted checkpoint folder, or an official ``.pth``/``.npz`` state_dict (whose architecture
    is inferred from it; ``explicit_model_fields``: ``config.model`` fields the user set, which
    win over the inferred ones)."""
    from sfpnet_jax.model.official import (CheckpointMismatch, convert_state_dict, load_converted,
                                           read_state_dict)

    if workdir and config is None:
        config = load_workdir_config(workdir)
    if config is None:
        config = load_config("synthetic")
    if official:
        sd = read_state_dict(official)
        try:
            model_cfg = official_model_config(sd, config, explicit_model_fields)
            return config, model_cfg, convert_state_dict(sd, model_cfg)
        except CheckpointMismatch as e:
            raise e.with_prefix(f"{official}: ") from None
    model_cfg = model_config(config)
    if checkpoint:
        cfg_path = pathlib.Path(checkpoint)
        if (cfg_path / "config.json").exists() and (cfg_path / "variables").exists():
            model_cfg, variables = load_converted(cfg_path)
            return config, model_cfg, variables
    if workdir or checkpoint:
        from sfpnet_jax.train.checkpoint import CheckpointManager

        root = pathlib.Path(checkpoint).parent.parent if checkpoint else pathlib.Path(workdir)
        if checkpoint:
            step = int(pathlib.Path(checkpoint).name)
        mgr = CheckpointManager(str(root), async_save=False)
        step = mgr.latest_step() if step is None else step
        if step is None:
            raise SystemExit(f"error: no checkpoint in {root}/checkpoints")
        state, _ = mgr.restore(step)
        mgr.close()
        return config, model_cfg, {"params": state["params"], "batch_stats": state["batch_stats"]}
    raise SystemExit("error: give --workdir, --checkpoint or --official")


def die(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def asdict(cfg: SFPNetConfig) -> dict:
    return dataclasses.asdict(cfg)


def add_model_source_args(ap) -> None:
    """The arguments shared by commands that load a model and read a dataset."""
    ap.add_argument("--workdir", help="a training workdir (latest checkpoint unless --checkpoint)")
    ap.add_argument("--checkpoint", help="a checkpoint step folder or a converted-checkpoint folder")
    ap.add_argument("--official", help="the authors' state_dict (.pth or .npz)")
    ap.add_argument("--dataset", default=None, help="default: the workdir's dataset")
    ap.add_argument("--data_root", default=None)
    ap.add_argument("--tta", type=int, default=1, help="test-time augmentation votes (paper: 4)")
    ap.add_argument("--max_frames", type=int, default=0)


def model_and_config_from_args(args, overrides: Sequence[str]):
    """``(config, model_cfg, variables)`` from :func:`add_model_source_args` arguments."""
    config = load_workdir_config(args.workdir) if args.workdir else load_config(args.dataset or "synthetic")
    if args.dataset and args.dataset != config.dataset:
        config = load_config(args.dataset)
    apply_overrides(config, overrides)
    if args.data_root:
        config.data_root = args.data_root
    explicit = [o[len("--config.model."):].partition("=")[0] for o in overrides
                if o.startswith("--config.model.")]
    return load_variables(workdir=None if args.official else args.workdir, checkpoint=args.checkpoint,
                          official=args.official, config=config, explicit_model_fields=explicit)

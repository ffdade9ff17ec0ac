"""Glue shared by the experiment commands: configs and overrides, workdirs and variables
(trained checkpoints, converted or official weights). Datasets and model configs from a config:
:mod:`sfpnet_jax.train.config`."""

from __future__ import annotations

import importlib
import json
import pathlib
import re
import sys
import weakref
from typing import Any, Callable, Sequence

import ml_collections
from absl import flags
from ml_collections import config_flags

from sfpnet_jax.cli import HELP_FLAGS, UsageError, parse_flags
from sfpnet_jax.model.config import SFPNetConfig
# The config -> dataset/model/JSON glue lives in the library; re-exported for the commands.
from sfpnet_jax.train.config import (CONFIG_FILE, config_to_json, dataset_info, dataset_kwargs,  # noqa: F401
                                     make_dataset, model_config, save_config)
from sfpnet_jax.train.validate import validate_config


CONFIG_DIR = pathlib.Path(__file__).resolve().parent / "configs"
_NOT_CONFIGS = ("__init__", "base")
_EXPERIMENT_CONFIGS = ("ablate", "generalize")   # not datasets


def config_names() -> list[str]:
    """The configs under ``experiments/configs`` (datasets and experiments)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.py") if p.stem not in _NOT_CONFIGS)


def config_file(name: str) -> str:
    """The path of ``experiments/configs/<name>.py`` (``--dataset=<name>`` without ``--config``)."""
    stem = str(name).lower().replace("-", "_").replace(".", "")
    path = CONFIG_DIR / f"{stem}.py"
    if stem in _NOT_CONFIGS or not path.is_file():
        choices = [n for n in config_names() if n not in _EXPERIMENT_CONFIGS]
        raise UsageError(f"no config for --dataset={name!r}; choose from {', '.join(choices)}")
    return str(path)


def load_config(name: str) -> ml_collections.ConfigDict:
    """The config of ``experiments/configs/<name>.py`` (what ``--config=`` that file gives without
    overrides; for programs and tests)."""
    config_file(name)
    stem = str(name).lower().replace("-", "_").replace(".", "")
    return importlib.import_module(f"experiments.configs.{stem}").get_config()


def define_config_flag(flag_values: flags.FlagValues, argv: Sequence[str], default: str | None) -> None:
    """``--config`` (an ``ml_collections`` config file, overridable with ``--config.a.b=value``)."""
    config_flags.DEFINE_config_file(
        "config", default, "an experiments/configs/*.py file (default: from --dataset); override "
        "fields with --config.<field>=<value>", flag_values=flag_values, lock_config=False,
        sys_argv=["prog", *argv])


# FlagValues whose --config was filled in from the command's default (not given by the user).
_DEFAULTED_CONFIG: "weakref.WeakSet[flags.FlagValues]" = weakref.WeakSet()


def parse_command_line(argv: Sequence[str] | None, define: Callable[[flags.FlagValues], None], *,
                       doc: str = "", default_config: Callable[[flags.FlagValues], str] | None = None,
                       positional: bool = False):
    """The flags of one command invocation, parsed into a fresh ``absl.flags.FlagValues``.

    ``define(fv)`` defines the command's flags. With ``default_config`` the command has a
    ``--config`` flag (:func:`define_config_flag`); when the command line gives none,
    ``default_config(flags)`` (the command's flags, pre-parsed) names the file, e.g. the config of
    ``--dataset``. Returns the flags, or ``(flags, positional arguments)`` with ``positional``;
    without it positional arguments are an error (:class:`~sfpnet_jax.cli.UsageError`).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    fv = flags.FlagValues()
    define(fv)
    if default_config is not None:
        if not any(re.match(r"^--?config(=|$)", a) for a in argv) and not any(a in HELP_FLAGS for a in argv):
            pre = flags.FlagValues()
            define(pre)
            parse_flags(pre, [a for a in argv if not re.match(r"^--?(no)?config\.", a)], doc=doc)  # noqa
            argv = [f"--config={default_config(pre)}"] + argv
            _DEFAULTED_CONFIG.add(fv)
        define_config_flag(fv, argv, None)
    rest = parse_flags(fv, argv, doc=doc)
    if positional:
        return fv, rest
    if rest:
        raise UsageError(f"unexpected arguments {rest} (flags are --name=value)")
    return fv


def config_overrides(fv: flags.FlagValues) -> dict[str, Any]:
    """The ``--config.a.b=value`` overrides given (flat ``{'a.b': value}``)."""
    return dict(fv["config"].override_values) if "config" in fv else {}


def dataset_config_name(fv: flags.FlagValues) -> str:
    """Default ``--config`` of a command: ``--dataset``, else the workdir's dataset, else synthetic."""
    if getattr(fv, "dataset", None):
        return config_file(fv.dataset)
    workdir = getattr(fv, "workdir", None)
    if workdir and (pathlib.Path(workdir) / CONFIG_FILE).exists():
        return config_file(json.loads((pathlib.Path(workdir) / CONFIG_FILE).read_text()).get("dataset", "synthetic"))
    return config_file("synthetic")


def load_workdir_config(workdir: str | pathlib.Path) -> ml_collections.ConfigDict:
    path = pathlib.Path(workdir) / CONFIG_FILE
    if not path.exists():
        raise UsageError(f"{workdir} is not a training workdir (no {CONFIG_FILE})")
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
    from sfpnet_jax.official.config import dataset_mismatch, infer_config, resolve_config
    from sfpnet_jax.official.state_dict import CheckpointMismatch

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
    from sfpnet_jax.official.convert import convert_state_dict
    from sfpnet_jax.official.state_dict import CheckpointMismatch, read_state_dict
    from sfpnet_jax.train.checkpoint import load_converted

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
            raise UsageError(f"no checkpoint in {root}/checkpoints")
        state, _ = mgr.restore(step)
        mgr.close()
        return config, model_cfg, {"params": state["params"], "batch_stats": state["batch_stats"]}
    raise UsageError("give --workdir, --checkpoint or --official")


def define_model_source_flags(fv: flags.FlagValues) -> None:
    """The flags shared by commands that load a model and read a dataset."""
    flags.DEFINE_string("workdir", None, "a training workdir (latest checkpoint unless --checkpoint)", flag_values=fv)
    flags.DEFINE_string("checkpoint", None, "a checkpoint step folder or a converted-checkpoint folder", flag_values=fv)
    flags.DEFINE_string("official", None, "the authors' state_dict (.pth or .npz)", flag_values=fv)
    flags.DEFINE_string("dataset", None, "default: the workdir's dataset", flag_values=fv)
    flags.DEFINE_string("data_root", None, "the dataset's root folder", flag_values=fv)
    flags.DEFINE_integer("tta", 1, "test-time augmentation votes (paper: 4)", flag_values=fv)
    flags.DEFINE_integer("max_frames", 0, "frames read (0: all)", flag_values=fv)


def experiment_config(fv: flags.FlagValues) -> ml_collections.ConfigDict:
    """The config of a model-loading command: ``--config`` (or ``--dataset``'s), except that a
    ``--workdir`` without ``--config`` gives the workdir's config; ``--config.*`` overrides and
    ``--data_root`` on top; validated for evaluation."""
    given = fv["config"].present and fv not in _DEFAULTED_CONFIG
    config = fv.config
    if fv.workdir and not given and (pathlib.Path(fv.workdir) / CONFIG_FILE).exists():
        wd = load_workdir_config(fv.workdir)
        if not fv.dataset or fv.dataset == wd.dataset:
            config = wd
            config.update_from_flattened_dict(config_overrides(fv))
    if fv.data_root:
        config.data_root = fv.data_root
    validate_config(config, training=False)
    return config


def model_and_config_from_flags(fv: flags.FlagValues):
    """``(config, model_cfg, variables)`` from :func:`define_model_source_flags` flags."""
    config = experiment_config(fv)
    explicit = [k[len("model."):] for k in config_overrides(fv) if k.startswith("model.")]
    return load_variables(workdir=None if fv.official else fv.workdir, checkpoint=fv.checkpoint,
                          official=fv.official, config=config, explicit_model_fields=explicit)

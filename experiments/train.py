"""Train SFPNet: jit-compiled focal-loss training under optax, with validation, orbax
checkpoints (resume by rerunning the same command), JSON-lines/TensorBoard logs and data
parallelism over all local devices.

    python -m experiments.train                                   # simulator, small model, CPU
    python -m experiments.train --dataset=pandaset --data_root=DIR [--workdir=W] [--config.field=value ...]
    python -m experiments.train --config=experiments/configs/pandaset.py --config.optimizer.lr=4e-4 --data_root=DIR

Flags are absl flags; ``--config`` is an ``ml_collections`` config file (default: the file of
``--dataset``) whose fields ``--config.<field>=<value>`` overrides. The config is validated
before anything runs.

The loop is :func:`sfpnet_jax.train.loop.train_and_evaluate`; this command reads the
arguments and the config and calls it.
"""

from __future__ import annotations

import pathlib
import sys

import jax
from absl import flags

from experiments import common
from sfpnet_jax.data import SkipLog
from sfpnet_jax.train import summary
from sfpnet_jax.train.loop import NonFiniteLoss, TrainResult, train_and_evaluate
from sfpnet_jax.train.validate import validate_config


def print_summary(result: TrainResult, workdir: str | pathlib.Path) -> None:
    """The final validation table and the run's summary."""
    if result.val:
        print("\n" + result.val["table"])
    val_miou = result.val["miou"] if result.val else float("nan")
    best = result.best
    summary({"steps": f"{result.steps}/{result.total_steps}", "wall time": f"{result.seconds:.0f} s",
             "frames/s": f"{result.frames_per_s:.2f}",
             "final val mIoU": f"{100 * val_miou:.1f}",
             "best val mIoU (this run)": f"{100 * best['miou']:.1f} (step {best.get('step', '-')})",
             "compiled shapes": result.compiled_shapes,
             "bad frames": SkipLog(result.skipped_frames).summary(),
             "workdir": str(workdir)}, title="Training summary")


def define_flags(fv: flags.FlagValues) -> None:
    flags.DEFINE_string("dataset", "synthetic", "selects experiments/configs/<dataset>.py when --config "
                        "is not given", flag_values=fv)
    flags.DEFINE_string("data_root", None, "the dataset's root folder (config.data_root)", flag_values=fv)
    flags.DEFINE_string("workdir", None, "default: runs/<dataset>", flag_values=fv)
    flags.DEFINE_integer("num_devices", None, "default: all devices (of every process with --distributed)",
                         flag_values=fv)
    flags.DEFINE_bool("distributed", False, "call jax.distributed.initialize() first (multi-host; see README)",
                      flag_values=fv)


def parse_args(argv: list[str] | None):
    """``(flags, config)``: ``--config`` (default: ``--dataset``'s file) with ``--config.*``
    overrides and ``--data_root``, validated."""
    fv = common.parse_command_line(argv, define_flags, doc=__doc__,
                                   default_config=lambda f: common.config_file(f.dataset))
    config = fv.config
    if fv.data_root:
        config.data_root = fv.data_root
    validate_config(config)
    return fv, config


def enable_compilation_cache(path: str | None = None) -> None:
    """Persist XLA executables across runs (a resumed or repeated run skips compilation), in
    ``$SFPNET_JAX_XLA_CACHE``, else ``xla/`` under the cache root the data caches use
    (``$SFPNET_JAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/sfpnet_jax``, else ``~/.cache/sfpnet_jax``)."""
    import os

    from sfpnet_jax.data.synthetic import cache_root

    path = path or os.environ.get("SFPNET_JAX_XLA_CACHE", os.path.join(cache_root(), "xla"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main(argv: list[str] | None = None) -> int:
    args, config = parse_args(argv)
    enable_compilation_cache()
    if args.distributed:
        jax.distributed.initialize()
    workdir = args.workdir or f"runs/{config.dataset}"
    try:
        result = train_and_evaluate(config, workdir, num_devices=args.num_devices)
        if jax.process_index() == 0:          # many hosts: the summary once
            print_summary(result, workdir)
    except NonFiniteLoss as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

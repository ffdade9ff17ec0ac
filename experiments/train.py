"""Train SFPNet: jit-compiled focal-loss training under optax, with validation, orbax
checkpoints (resume by rerunning the same command), JSON-lines/TensorBoard logs and data
parallelism over all local devices.

    python -m experiments.train                                   # simulator, small model, CPU
    python -m experiments.train --dataset=pandaset --data_root=DIR [--workdir=W] [--config.field=value ...]

Read top to bottom: config -> data -> model/optimizer -> ``train_step`` -> loop.
"""

from __future__ import annotations

import argparse
import io
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import common, input_pipeline
from sfpnet_jax.model.sfpnet import Switches
from sfpnet_jax.sparse.batch import ShapeStabilizer
from sfpnet_jax.train import CheckpointManager, MetricWriter, ProgressBar, make_optimizer, summary
from sfpnet_jax.train.losses import with_frequency_weights
from sfpnet_jax.train.parallel import fetch, make_mesh, replicate, shard_batch
from sfpnet_jax.train.state import create_train_state
from sfpnet_jax.train.step import create_model, make_train_step


class NonFiniteLoss(RuntimeError):
    """Training produced a NaN/inf loss or gradient."""


# ----------------------------------------------------------------------------------------------
# The loop


def total_steps(config, num_frames: int) -> int:
    spe = input_pipeline.steps_per_epoch(num_frames, config.batch_size)
    return int(config.num_train_steps) or int(config.num_epochs) * spe


def train_and_evaluate(config, workdir: str | pathlib.Path, *, num_devices: int | None = None,
                       stop_after: int | None = None, quiet: bool = False) -> dict:
    """Train (resuming from the latest checkpoint in ``workdir``) and validate.

    ``stop_after``: stop after this many steps of this call (for tests/benchmarks).
    Returns the final summary dict.
    """
    from experiments.evaluate import evaluate

    workdir = pathlib.Path(workdir)
    common.save_config(workdir, config)
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    train_ds = common.make_dataset(config, config.train_split)
    val_ds = common.make_dataset(config, config.val_split) if config.val_split else None
    if len(train_ds) < config.batch_size:
        raise SystemExit(f"error: the {config.train_split} split has {len(train_ds)} frames, fewer than "
                         f"batch_size={config.batch_size}")
    num_steps = total_steps(config, len(train_ds))
    spe = input_pipeline.steps_per_epoch(len(train_ds), config.batch_size)

    mesh = make_mesh(num_devices)
    ndev = mesh.devices.size
    opt_cfg = config.optimizer.copy_and_resolve_references()
    with opt_cfg.unlocked():
        opt_cfg.total_steps = num_steps
        opt_cfg.clip_grad_norm = opt_cfg.clip_grad_norm or None
    optimizer, schedule = make_optimizer(opt_cfg)
    model = create_model(model_cfg)
    state = create_train_state(model_cfg, optimizer, int(config.seed))

    ckpt = CheckpointManager(str(workdir), max_to_keep=int(config.keep_checkpoints), best_metric="miou")
    start = ckpt.latest_step()
    if start is not None:
        restored, meta = ckpt.restore(start, target_like=jax.tree_util.tree_map(np.asarray, state))
        state = jax.tree_util.tree_map(jnp.asarray, restored)
        if not quiet:
            print(f"resumed from {workdir}/checkpoints/{start} (epoch {meta.get('epoch', '?')})")
    start = int(state.step)
    writer = MetricWriter(str(workdir), resume_step=start)

    loss_cfg = with_frequency_weights(config.loss, train_ds)
    train_step = make_train_step(model, optimizer, schedule, loss_cfg, info.ignore_label, mesh)
    switches = Switches.full(model_cfg.focal_level)
    rng = jax.random.PRNGKey(int(config.seed) + 1)
    state = replicate(fetch(state), mesh)

    stabilize = ShapeStabilizer(info.ignore_label)
    eval_shapes = ShapeStabilizer(info.ignore_label)
    raw_batches = input_pipeline.train_batches(train_ds, config, model_cfg, ndev, start)
    batches = stabilize.stabilized(raw_batches, warmup=min(int(config.shape_warmup_batches), spe))
    bar = ProgressBar(num_steps, start_step=start, print_every=int(config.log_every_steps),
                      stream=io.StringIO() if quiet else None)
    t_start = time.perf_counter()
    best = {"miou": float("nan")}
    last_eval: dict = {}
    step = start
    wait_s = step_s = 0.0
    end = num_steps if stop_after is None else min(num_steps, start + stop_after)
    while step < end:
        t0 = time.perf_counter()
        host_batch = next(batches)
        t1 = time.perf_counter()
        state, metrics = train_step(state, shard_batch(host_batch, mesh), rng, switches)
        metrics = fetch(metrics)
        t2 = time.perf_counter()
        wait_s += t1 - t0
        step_s += t2 - t1
        if not metrics["finite"]:
            ckpt.close()
            raise NonFiniteLoss(f"non-finite loss/gradient at step {step} (loss={metrics['loss']}, "
                                f"grad_norm={metrics['grad_norm']}); the state was not updated and the "
                                f"last good checkpoint is {workdir}/checkpoints/{ckpt.latest_step()}")
        step += 1
        bar.update(step, loss=float(metrics["loss"]), lr=float(metrics["lr"]),
                   frames=config.batch_size)
        if step % int(config.log_every_steps) == 0 or step == end:
            writer.write_scalars(step, {f"train/{k}": float(v) for k, v in metrics.items()}
                                 | {"train/data_wait_s": wait_s, "train/step_s": step_s})
            wait_s = step_s = 0.0
        epoch_done = step % spe == 0
        eval_now = val_ds is not None and (
            (epoch_done and (step // spe) % int(config.eval_every_epochs) == 0) or step == num_steps)
        scores = None
        if eval_now:
            variables = {"params": state.params, "batch_stats": state.batch_stats}
            result = evaluate(config, model_cfg, variables, val_ds, votes=int(config.tta_votes),
                              max_frames=int(config.eval_max_frames), mesh=mesh, quiet=True,
                              stabilizer=eval_shapes)
            scores = {"miou": result["miou"], "macc": result["macc"], "oa": result["oa"]}
            writer.write_scalars(step, {f"val/{k}": v for k, v in scores.items()})
            last_eval = result
            if not (best["miou"] >= scores["miou"]):
                best = dict(scores, step=step)
            if not quiet:
                print(f"\nstep {step}: val mIoU {100 * scores['miou']:.1f}  mAcc {100 * scores['macc']:.1f}"
                      f"  OA {100 * scores['oa']:.1f}", flush=True)
        if step % int(config.checkpoint_every_steps) == 0 or eval_now or step == end:
            ckpt.save(step, fetch(state),
                      meta={"epoch": step // spe, "step": step}, metrics=scores, force=True)
    ckpt.wait_until_finished()
    ckpt.close()
    bar.close()
    writer.close()
    elapsed = time.perf_counter() - t_start
    batches.close()
    raw_batches.close()
    out = {"steps": step, "total_steps": num_steps, "seconds": elapsed, "compiled_shapes": stabilize.num_shapes,
           "val_miou": last_eval.get("miou", float("nan")), "best": best,
           "frames_per_s": (step - start) * config.batch_size / max(elapsed, 1e-9)}
    if not quiet:
        if last_eval:
            print("\n" + last_eval["table"])
        summary({"steps": f"{step}/{num_steps}", "wall time": f"{elapsed:.0f} s",
                 "frames/s": f"{out['frames_per_s']:.2f}",
                 "final val mIoU": f"{100 * out['val_miou']:.1f}",
                 "best val mIoU (this run)": f"{100 * best['miou']:.1f} (step {best.get('step', '-')})",
                 "compiled shapes": stabilize.num_shapes,
                 "workdir": str(workdir)}, title="Training summary")
    return out


def parse_args(argv: list[str]):
    rest, overrides = common.split_config_args(argv)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--data_root", default=None)
    ap.add_argument("--workdir", default=None, help="default: runs/<dataset>")
    ap.add_argument("--num_devices", type=int, default=None, help="default: all local devices")
    ap.add_argument("--distributed", action="store_true",
                    help="call jax.distributed.initialize() first (multi-host; see README)")
    args = ap.parse_args(rest)
    config = common.load_config(args.dataset)
    common.apply_overrides(config, overrides)
    if args.data_root:
        config.data_root = args.data_root
    return args, config


def enable_compilation_cache(path: str | None = None) -> None:
    """Persist XLA executables across runs (a resumed or repeated run skips compilation)."""
    import os

    path = path or os.environ.get("SFPNET_JAX_XLA_CACHE",
                                  os.path.join(os.path.expanduser("~"), ".cache", "sfpnet_jax", "xla"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main(argv: list[str] | None = None) -> int:
    args, config = parse_args(sys.argv[1:] if argv is None else argv)
    enable_compilation_cache()
    if args.distributed:
        jax.distributed.initialize()
    workdir = args.workdir or f"runs/{config.dataset}"
    try:
        train_and_evaluate(config, workdir, num_devices=args.num_devices)
    except NonFiniteLoss as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

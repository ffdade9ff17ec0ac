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
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from experiments import common, input_pipeline
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, Switches, dummy_batch
from sfpnet_jax.sparse.batch import ShapeStabilizer
from sfpnet_jax.train import CheckpointManager, MetricWriter, ProgressBar, make_optimizer, summary
from sfpnet_jax.train.losses import focal_loss_terms

AXIS = "data"


class NonFiniteLoss(RuntimeError):
    """Training produced a NaN/inf loss or gradient."""


@struct.dataclass
class TrainState:
    """Everything that changes during training (a pytree)."""

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any


# ----------------------------------------------------------------------------------------------
# Model, optimizer, state


def create_model(model_cfg: SFPNetConfig) -> SFPNet:
    """The training model: BatchNorm statistics are reduced over the device axis."""
    return SFPNet(model_cfg.replace(bn_axis_name=AXIS))


def init_variables(model_cfg: SFPNetConfig, seed: int) -> dict:
    """Initial parameters and BatchNorm statistics (shape-independent of the data)."""
    model = SFPNet(model_cfg)
    return jax.jit(model.init)(jax.random.PRNGKey(seed), dummy_batch(model_cfg))


def create_train_state(model_cfg: SFPNetConfig, optimizer: optax.GradientTransformation,
                       seed: int) -> TrainState:
    variables = init_variables(model_cfg, seed)
    params = variables["params"]
    return TrainState(step=jnp.asarray(0, jnp.int32), params=params,
                      batch_stats=variables["batch_stats"], opt_state=optimizer.init(params))


def make_mesh(num_devices: int | None = None) -> Mesh:
    devices = jax.devices()[: num_devices or jax.device_count()]
    return Mesh(np.asarray(devices), (AXIS,))


# ----------------------------------------------------------------------------------------------
# The training step


def make_train_step(model: SFPNet, optimizer: optax.GradientTransformation, schedule, loss_cfg,
                    ignore_label: int, mesh: Mesh, vmapped: bool = False):
    """``train_step(state, batch, rng, switches) -> (state, metrics)``, jit-compiled.

    ``batch`` carries a leading device axis (sharded over the mesh); the state is replicated.
    With ``vmapped=True`` the state, switches and metrics carry a leading variant axis and all
    variants train side by side on the same batches (one compiled program).
    Non-finite loss or gradients leave the state unchanged and report ``finite=0``.
    """
    class_weights = (jnp.asarray(loss_cfg.class_weights, jnp.float32)
                     if len(loss_cfg.class_weights) else None)
    gamma = float(loss_cfg.gamma)

    def device_step(state: TrainState, batch, rng, switches):
        rng = jax.random.fold_in(jax.random.fold_in(rng, state.step), jax.lax.axis_index(AXIS))

        def terms(params):
            logits, new_vars = model.apply({"params": params, "batch_stats": state.batch_stats}, batch,
                                           switches, train=True, rngs={"dropout": rng},
                                           mutable=["batch_stats"])
            num, den, n = focal_loss_terms(logits, batch.labels, gamma=gamma, ignore_label=ignore_label,
                                           class_weights=class_weights, valid=batch.valid)
            return num, (den, n, logits, new_vars["batch_stats"])

        # The exact global mean: this device's numerator over the psum of all denominators
        # (which do not depend on the parameters); gradients are then summed over devices.
        def global_loss(params):
            num, aux = terms(params)
            den_all = jnp.maximum(jax.lax.psum(aux[0], AXIS), jnp.finfo(jnp.float32).tiny)
            return num / den_all, aux

        (loss_local, (den, n, logits, new_stats)), grads = jax.value_and_grad(global_loss, has_aux=True)(state.params)
        grads = jax.lax.psum(grads, AXIS)
        loss = jax.lax.psum(loss_local, AXIS)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)
        new_state = TrainState(step=state.step + 1, params=keep(params, state.params),
                               batch_stats=keep(new_stats, state.batch_stats),
                               opt_state=keep(opt_state, state.opt_state))
        pred = jnp.argmax(logits, -1)
        hit = ((pred == batch.labels) & batch.valid & (batch.labels != ignore_label)).sum()
        counted = jax.lax.psum(n, AXIS)
        metrics = {"loss": loss, "grad_norm": grad_norm, "finite": finite.astype(jnp.float32),
                   "lr": schedule(state.step), "voxels": counted.astype(jnp.float32),
                   "train_acc": jax.lax.psum(hit, AXIS) / jnp.maximum(counted, 1)}
        return new_state, metrics

    def sharded(state, batch, rng, switches):
        batch = jax.tree_util.tree_map(lambda x: x[0], batch)   # this device's [1, ...] slice
        if vmapped:
            return jax.vmap(device_step, in_axes=(0, None, None, 0))(state, batch, rng, switches)
        return device_step(state, batch, rng, switches)

    step = jax.shard_map(sharded, mesh=mesh, in_specs=(P(), P(AXIS), P(), P()),
                         out_specs=(P(), P()), check_vma=False)
    return jax.jit(step, donate_argnums=(0,))


def make_eval_step(model: SFPNet, mesh: Mesh, vmapped: bool = False):
    """``eval_step(variables, batch, switches) -> point probabilities [D, (V,) P, K]``."""

    def device_eval(variables, batch, switches):
        logits = model.apply(variables, batch, switches, train=False)
        probs = jax.nn.softmax(logits.astype(jnp.float32), -1)
        return jnp.take(probs, batch.point_voxel, axis=0, mode="fill", fill_value=0.0)

    def sharded(variables, batch, switches):
        batch = jax.tree_util.tree_map(lambda x: x[0], batch)
        if vmapped:
            out = jax.vmap(device_eval, in_axes=(0, None, 0))(variables, batch, switches)
        else:
            out = device_eval(variables, batch, switches)
        return out[None]

    step = jax.shard_map(sharded, mesh=mesh, in_specs=(P(), P(AXIS), P()), out_specs=P(AXIS),
                         check_vma=False)
    return jax.jit(step)


def _global_array(x, sharding):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def shard_batch(batch, mesh: Mesh):
    """Host batch with a leading device axis -> a global array sharded over the mesh. Every
    process holds the same global batch (the pipeline is deterministic) and contributes the
    shards of its own devices, so this works on one host and across hosts."""
    sharding = NamedSharding(mesh, P(AXIS))
    return jax.tree_util.tree_map(lambda x: _global_array(x, sharding), batch)


def replicate(tree, mesh: Mesh):
    """Host pytree -> arrays replicated on every device of the mesh (single or multi-host)."""
    sharding = NamedSharding(mesh, P())
    return jax.tree_util.tree_map(lambda x: _global_array(x, sharding), tree)


def fetch(tree):
    """Replicated device arrays -> NumPy (reads this process's copy; works multi-host)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x.addressable_data(0)) if isinstance(x, jax.Array)
                                  else np.asarray(x), tree)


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

    train_step = make_train_step(model, optimizer, schedule, config.loss, info.ignore_label, mesh)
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

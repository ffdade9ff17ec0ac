"""Several SFPNet variants x seeds trained side by side in one jitted, vmapped program.

The paper's ablations (fewer focal levels, no global pooling, no SFP blocks) only change
:class:`~sfpnet_jax.model.sfpnet.Switches`, which are data. So every (variant, seed) entry is
one slice of a stacked :class:`~sfpnet_jax.train.state.TrainState` (params, BatchNorm statistics,
optimizer state) and of stacked switches; ``make_train_step(..., vmapped=True)`` runs them all
on the same input batches, and ``predict_frames(..., vmapped=True)`` evaluates them all at once.

Randomness: entry ``(variant, seed s)`` initialises from ``PRNGKey(config.seed + s)``, so all
variants of one seed start from the same parameters (the comparison is paired). Batches, their
augmentation and the dropout/drop-path key are shared by all entries (the train step takes one
key); the spread over seeds therefore measures the initialisation only.

Used by ``experiments.ablate``, ``experiments.generalize``, ``scripts/bench_ablate.py`` and
``tests/test_ablate.py``.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from experiments import common, input_pipeline
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, Switches, dummy_batch
from sfpnet_jax.sparse.batch import ShapeStabilizer
from sfpnet_jax.train import CheckpointManager, MetricWriter, ProgressBar, make_optimizer
from sfpnet_jax.train.metrics import confusion_matrix_np, segmentation_metrics
from sfpnet_jax.train.parallel import make_mesh, shard_batch
from sfpnet_jax.train.state import TrainState
from sfpnet_jax.train.step import create_model, make_train_step


@dataclasses.dataclass(frozen=True)
class Variant:
    """One row of the paper's ablation table.

    ``focal_drop``: focal levels removed from the configured number (``model.focal_level``).
    ``paper``: the paper's mIoU change of this design against the optimal one, per dataset.
    """

    name: str
    label: str
    focal_drop: int = 0
    global_pool: bool = True
    sfp_blocks: bool = True
    paper: tuple = ()

    def switches(self, focal_level: int) -> Switches:
        return Switches.make(focal_levels=max(1, focal_level - self.focal_drop),
                             global_pool=self.global_pool, sfp_blocks=self.sfp_blocks)

    def describe(self, focal_level: int) -> str:
        return self.label.format(L=focal_level - self.focal_drop)


# The paper's ablation table (mIoU deltas on nuScenes and S.MID against the optimal design).
OPTIMAL = Variant("optimal", "{L} focal levels + global pooling (optimal)", paper=(("nuScenes", 0.0), ("S.MID", 0.0)))
FEWER_LEVELS = Variant("focal_minus1", "{L} focal levels + global pooling", focal_drop=1,
                       paper=(("nuScenes", -1.9), ("S.MID", -2.0)))
NO_POOL = Variant("no_global_pool", "{L} focal levels, no global pooling", global_pool=False,
                  paper=(("nuScenes", -2.0), ("S.MID", -2.1)))
NO_SFP = Variant("no_sfp", "no SFP blocks", sfp_blocks=False, paper=(("nuScenes", -4.7), ("S.MID", -4.3)))
ABLATIONS = (OPTIMAL, FEWER_LEVELS, NO_POOL, NO_SFP)
BY_NAME = {v.name: v for v in ABLATIONS}


@dataclasses.dataclass(frozen=True)
class Entry:
    """One slice of the stacked state: a variant trained from one seed."""

    variant: Variant
    seed: int

    @property
    def name(self) -> str:
        return f"{self.variant.name}/seed{self.seed}"


def entries_for(variants: Sequence[Variant], seeds: Sequence[int]) -> list[Entry]:
    """Variant-major order: all seeds of variant 0, then variant 1, ..."""
    return [Entry(v, s) for v in variants for s in seeds]


# ----------------------------------------------------------------------------------------------
# Stacking


def stack(trees: Sequence[Any]) -> Any:
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def index(tree: Any, i: int) -> Any:
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def stacked_switches(entries: Sequence[Entry], focal_level: int) -> Switches:
    return stack([e.variant.switches(focal_level) for e in entries])


def init_stacked_variables(model_cfg: SFPNetConfig, seeds: Sequence[int]) -> dict:
    """``model.init`` for every seed in one compiled (vmapped) program; slice i equals
    ``sfpnet_jax.train.state.init_variables(model_cfg, seeds[i])``."""
    model = SFPNet(model_cfg)
    dummy = dummy_batch(model_cfg)
    keys = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
    return jax.jit(jax.vmap(lambda k: model.init(k, dummy)))(keys)


def create_stacked_state(model_cfg: SFPNetConfig, optimizer, seeds: Sequence[int]) -> TrainState:
    """A TrainState with a leading entry axis (slice i: ``create_train_state(.., seeds[i])``)."""
    variables = init_stacked_variables(model_cfg, seeds)
    params = variables["params"]
    return TrainState(step=jnp.zeros((len(seeds),), jnp.int32), params=params,
                      batch_stats=variables["batch_stats"], opt_state=jax.vmap(optimizer.init)(params))


# ----------------------------------------------------------------------------------------------
# Training


def optimizer_for(config, num_steps: int):
    opt_cfg = config.optimizer.copy_and_resolve_references()
    with opt_cfg.unlocked():
        opt_cfg.total_steps = int(num_steps)
        opt_cfg.clip_grad_norm = opt_cfg.clip_grad_norm or None
    return make_optimizer(opt_cfg)


class StepCache:
    """Compiled train steps reused across runs with the same model, optimizer length and
    vmapping (jit caches per function object; rebuilding the step would recompile)."""

    def __init__(self):
        self._steps: dict = {}

    def get(self, config, model_cfg, num_steps: int, mesh, ignore_label: int, vmapped: bool = True):
        key = (model_cfg, int(num_steps), vmapped, tuple(mesh.devices.flat),
               common.config_to_json(config.optimizer), common.config_to_json(config.loss))
        if key not in self._steps:
            optimizer, schedule = optimizer_for(config, num_steps)
            model = create_model(model_cfg)
            step = make_train_step(model, optimizer, schedule, config.loss, ignore_label, mesh,
                                   vmapped=vmapped)
            self._steps[key] = (optimizer, schedule, step)
        return self._steps[key]


@dataclasses.dataclass
class TrainResult:
    state: TrainState                 # stacked, host numpy
    steps: int
    total_steps: int
    seconds: float                    # wall time of this call's training loop (compiles included)
    first_step_s: float               # the first step of this call (compilation)
    skipped: np.ndarray               # per entry: steps whose loss/gradient was non-finite
    final_loss: np.ndarray            # per entry: last training loss
    compiled_shapes: int
    resumed_from: int | None


def train_stacked(config, workdir: str | pathlib.Path, entries: Sequence[Entry], *,
                  stop_after: int | None = None, quiet: bool = False, mesh=None,
                  steps: StepCache | None = None, stabilizer: ShapeStabilizer | None = None,
                  checkpoint: bool = True) -> TrainResult:
    """Train all ``entries`` on ``config``'s train split in one vmapped loop, resuming from
    ``workdir/checkpoints`` (the stacked state) when present.

    A non-finite loss/gradient leaves that entry's state unchanged (the step's own guard)
    and is counted in ``skipped``; the other entries go on.
    """
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    train_ds = common.make_dataset(config, config.train_split)
    if len(train_ds) < config.batch_size:
        raise SystemExit(f"error: the {config.train_split} split has {len(train_ds)} frames, fewer than "
                         f"batch_size={config.batch_size}")
    from experiments.train import total_steps

    num_steps = total_steps(config, len(train_ds))
    spe = input_pipeline.steps_per_epoch(len(train_ds), config.batch_size)
    mesh = mesh or make_mesh()
    ndev = mesh.devices.size
    steps = steps or StepCache()
    optimizer, _, train_step = steps.get(config, model_cfg, num_steps, mesh, info.ignore_label)
    names = [e.name for e in entries]
    seeds = [int(config.seed) + e.seed for e in entries]
    state = create_stacked_state(model_cfg, optimizer, seeds)
    skipped = np.zeros(len(entries), np.int64)

    ckpt = CheckpointManager(str(workdir), max_to_keep=int(config.keep_checkpoints), best_metric=None) \
        if checkpoint else None
    resumed = ckpt.latest_step() if ckpt else None
    if resumed is not None:
        meta = ckpt.restore_meta(resumed)
        if meta.get("entries", names) != names:
            ckpt.close()
            raise SystemExit(f"error: {workdir}/checkpoints holds entries {meta.get('entries')}, not {names}; "
                             f"use another --workdir")
        restored, meta = ckpt.restore(resumed, target_like=jax.tree_util.tree_map(np.asarray, state))
        state = jax.tree_util.tree_map(jnp.asarray, restored)
        skipped = np.asarray(meta.get("skipped", skipped), np.int64)
        if not quiet:
            print(f"resumed {len(entries)} entries from {workdir}/checkpoints/{resumed}")
    start = int(np.asarray(state.step).max())
    writer = MetricWriter(str(workdir), resume_step=start, tensorboard=False)
    switches = jax.device_put(stacked_switches(entries, model_cfg.focal_level), NamedSharding(mesh, P()))
    rng = jax.random.PRNGKey(int(config.seed) + 1)
    state = jax.device_put(state, NamedSharding(mesh, P()))

    stabilize = stabilizer or ShapeStabilizer(info.ignore_label)
    end = num_steps if stop_after is None else min(num_steps, start + stop_after)
    raw = input_pipeline.train_batches(train_ds, config, model_cfg, ndev, start)
    batches = stabilize.stabilized(raw, warmup=min(int(config.shape_warmup_batches), spe))
    bar = ProgressBar(num_steps, start_step=start, print_every=int(config.log_every_steps),
                      stream=open("/dev/null", "w") if quiet else None)
    t_start = time.perf_counter()
    first_step_s = float("nan")
    loss = np.full(len(entries), np.nan)
    step = start
    while step < end:
        host_batch = next(batches)
        t0 = time.perf_counter()
        state, metrics = train_step(state, shard_batch(host_batch, mesh), rng, switches)
        metrics = jax.device_get(metrics)
        if step == start:
            first_step_s = time.perf_counter() - t0
        skipped += (np.asarray(metrics["finite"]) == 0)
        loss = np.where(np.asarray(metrics["finite"]) > 0, np.asarray(metrics["loss"]), loss)
        step += 1
        bar.update(step, loss=float(np.nanmean(metrics["loss"])), lr=float(np.asarray(metrics["lr"])[0]),
                   frames=config.batch_size)
        if step % int(config.log_every_steps) == 0 or step == end:
            writer.write_scalars(step, {f"train/{k}/{n}": float(v[i]) for k, v in metrics.items()
                                        for i, n in enumerate(names)})
        if ckpt and (step % int(config.checkpoint_every_steps) == 0 or step == end):
            ckpt.save(step, jax.tree_util.tree_map(np.asarray, jax.device_get(state)),
                      meta={"epoch": step // spe, "step": step, "entries": names,
                            "skipped": skipped.tolist()}, force=True)
    seconds = time.perf_counter() - t_start
    if ckpt:
        ckpt.wait_until_finished()
        ckpt.close()
    bar.close()
    writer.close()
    batches.close()
    raw.close()
    return TrainResult(state=jax.tree_util.tree_map(np.asarray, jax.device_get(state)), steps=step,
                       total_steps=num_steps, seconds=seconds, first_step_s=first_step_s,
                       skipped=skipped, final_loss=loss, compiled_shapes=stabilize.num_shapes,
                       resumed_from=resumed)


# ----------------------------------------------------------------------------------------------
# Evaluation


def evaluate_stacked(config, model_cfg: SFPNetConfig, state: TrainState, entries: Sequence[Entry],
                     dataset, *, votes: int = 1, max_frames: int = 0, mesh=None,
                     stabilizer: ShapeStabilizer | None = None) -> list[dict]:
    """Per-point metrics (``segmentation_metrics`` + ``confusion``) of every entry on ``dataset``,
    all entries in one vmapped evaluation program."""
    from experiments.evaluate import predict_frames

    info = dataset.info
    k = info.num_classes
    conf = np.zeros((len(entries), k, k), np.int64)
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    switches = stacked_switches(entries, model_cfg.focal_level)
    for i, probs in predict_frames(config, model_cfg, variables, dataset, votes=votes, max_frames=max_frames,
                                   mesh=mesh, switches=switches, vmapped=True, stabilizer=stabilizer):
        labels = dataset[i].labels
        if labels is None:
            raise SystemExit(f"error: split {dataset.split!r} has no labels to evaluate")
        pred = np.asarray(probs).argmax(-1)
        for v in range(len(entries)):
            conf[v] += confusion_matrix_np(pred[v], labels, k, info.ignore_label)
    out = []
    for v in range(len(entries)):
        m = segmentation_metrics(conf[v])
        m["confusion"] = conf[v]
        out.append(m)
    return out


def jsonable(x):
    """``x`` with NaN/inf floats as None and NumPy scalars/arrays as Python values."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def summarize(entries: Sequence[Entry], results: Sequence[dict], variants: Sequence[Variant]) -> list[dict]:
    """Per variant: mIoU over seeds (mean, sample std, values) and the change of the mean
    against the first variant (all in mIoU points x100)."""
    rows = []
    for v in variants:
        vals = np.array([100 * r["miou"] for e, r in zip(entries, results) if e.variant == v], np.float64)
        rows.append({"variant": v.name, "miou": vals.tolist(), "mean": float(vals.mean()),
                     "std": float(vals.std(ddof=1)) if len(vals) > 1 else 0.0})
    base = rows[0]["mean"]
    for r in rows:
        r["delta"] = r["mean"] - base
    return rows

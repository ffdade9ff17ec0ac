"""The training loop: one model, or a stack of variants trained side by side in one vmapped
program; resume, validation, checkpoints and logs.

Read top to bottom: config -> data -> optimizer/step -> state (fresh or restored) -> loop.
Each step is dispatched without waiting for the device: the metrics stay on device and are
fetched every ``config.log_every_steps`` steps (and before validating or checkpointing), in
one transfer. A step with a non-finite loss or gradient leaves the state unchanged (the step's
own guard); a single-model run then stops at the next fetch with :class:`NonFiniteLoss`
naming that step, a stacked run counts it in that entry's ``skipped`` and goes on.

Across processes (``jax.distributed``): every process runs this function with the same
arguments. Each builds only its own devices' part of every training batch (the global order is
unchanged), the padded shapes are agreed across processes, every process takes part in the
checkpoint saves and restores, and process 0 alone writes the config, the metrics and
TensorBoard and shows progress.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import pathlib
import time
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import NamedSharding

from sfpnet_jax import interrupt
from sfpnet_jax.data import BadFrame, SkipLog
from sfpnet_jax.data.pipeline import steps_per_epoch, train_batches
from sfpnet_jax.errors import ConfigError
from sfpnet_jax.model.sfpnet import Switches
from sfpnet_jax.sparse.batch import ShapeStabilizer
from sfpnet_jax.train import config as config_lib
from sfpnet_jax.train.checkpoint import CheckpointManager, abstract_like
from sfpnet_jax.train.evaluator import Evaluator
from sfpnet_jax.train.heap import release_free_heap
from sfpnet_jax.train.jit_cache import SHARED, JitCache
from sfpnet_jax.train.log_utils import ProgressBar, create_default_writer
from sfpnet_jax.train.losses import frequency_class_weights, label_counts
from sfpnet_jax.train.optim import make_optimizer
from sfpnet_jax.train.parallel import (agree_shapes, entry_spec, fetch, make_mesh, place, process_shard,
                                       shard_batch)
from sfpnet_jax.train.state import TrainState, create_train_state
from sfpnet_jax.train.step import create_model, make_table_count, make_train_step
from sfpnet_jax.train.variants import Entry, create_stacked_state, stacked_switches

__all__ = ["NonFiniteLoss", "StepCache", "train_step_of", "TrainResult", "train_and_evaluate", "class_counts",
           "with_cached_frequency_weights"]

CLASS_COUNTS_FILE = "class_counts.json"


class NonFiniteLoss(RuntimeError):
    """Training produced a NaN/inf loss or gradient."""


def train_step_of(cache: JitCache, config, model_cfg, num_steps: int, mesh, ignore_label: int,
                  vmapped: bool = True, loss_cfg=None, capacities=None):
    """``(optimizer, schedule, train_step)`` from ``cache``, built on a miss. The key is
    everything the step's trace reads (with :func:`~sfpnet_jax.train.jit_cache.trace_environment`):
    the model, the optimizer config and its schedule's length, the loss (``loss_cfg``, default
    ``config.loss``), the ignored label, the mesh, the vmapping and the device tables'
    capacities (None: the batches carry their tables)."""
    loss_cfg = config.loss if loss_cfg is None else loss_cfg
    opt_cfg = config_lib.optimizer_config(config, num_steps)
    key = ("train_step", model_cfg, bool(vmapped), mesh, int(ignore_label),
           config_lib.config_to_json(opt_cfg), config_lib.config_to_json(loss_cfg), capacities)

    def build():
        optimizer, schedule = make_optimizer(opt_cfg)          # from exactly what the key holds
        step = make_train_step(create_model(model_cfg), optimizer, schedule, loss_cfg, int(ignore_label),
                               mesh, vmapped=vmapped, capacities=capacities)
        return optimizer, schedule, step

    return cache.get_or_build(key, build)


class DeviceTables:
    """The table capacities of a run whose step builds its neighbour tables (``config.tables``
    resolved to ``device``): counted on the device at the first batch and whenever the level-0
    capacity changes (one small program, the maximum over devices, so every process chooses the
    same), grown when a batch overflows them (the step reports it and leaves the state as it
    was; :func:`train_and_evaluate` runs the batch again), and saved with every checkpoint, so a
    resumed run builds at the same capacities as the uninterrupted one."""

    def __init__(self, kernels, tile: int, policy, mesh, saved: dict | None = None):
        from sfpnet_jax.sparse import device_tables  # noqa: PLC0415

        self._dt = device_tables
        self.kernels = tuple(tuple(k) for k in kernels)
        self.tile = int(tile)
        self.policy = policy
        self._count = make_table_count(self.kernels, self.tile, mesh)
        self.capacities = None
        self.regrown = 0                  # batches run again at grown capacities
        if saved:
            self.capacities = device_tables.capacities_for(self.kernels, saved["voxels"], saved["tiles"],
                                                           int(saved["tile"]))

    def _flat(self, caps) -> tuple[list[int], list[int]]:
        vec = list(self._dt.capacity_vector(caps))
        nl = len(caps.voxels)
        return vec[:nl], vec[nl:]

    def fit(self, batch):
        """The capacities for ``batch`` (a sharded :class:`~sfpnet_jax.sparse.batch.VoxelBatch`)."""
        cap0 = int(batch.valid.shape[-1])
        if self.capacities is not None and self.capacities.voxels[0] == cap0:
            return self.capacities
        needs = np.asarray(jax.device_get(self._count(batch)))
        if self.capacities is None:
            nl = len(self.kernels)
            voxels, tiles = [cap0] + [1] * (nl - 1), [1] * (needs.shape[0] - 2 - nl)
        else:
            voxels, tiles = self._flat(self.capacities)
            voxels[0] = cap0
        base = self._dt.capacities_for(self.kernels, voxels, tiles, self.tile)
        self.capacities = self._dt.grown_capacities(base, needs, self.policy)
        return self.capacities

    def grow(self, batch):
        """Grow to hold ``batch``, which overflowed the capacities. Its counts come from the
        counting program: the step's own are lower bounds past the first level that
        overflowed (that level's rows were cut), so growing by them could take a run per level."""
        needs = np.asarray(jax.device_get(self._count(batch)))
        grown = self._dt.grown_capacities(self.capacities, needs, self.policy)
        if grown == self.capacities:        # the step and the count disagree: never loop on it
            raise RuntimeError(f"device tables: the step reported an overflow that the counts "
                               f"{needs.tolist()} do not show at capacities {self.capacities}")
        self.capacities = grown
        self.regrown += 1
        return self.capacities

    def state_dict(self) -> dict | None:
        if self.capacities is None:
            return None
        voxels, tiles = self._flat(self.capacities)
        return {"voxels": voxels, "tiles": tiles, "tile": self.tile}


class StepCache(JitCache):
    """A cache of one's own for the steps of several runs (:func:`train_and_evaluate`'s
    ``steps``): it keeps every train and evaluation step it built. Without one, the runs of a
    process share :data:`~sfpnet_jax.train.jit_cache.SHARED`."""

    def __init__(self, maxsize: int | None = None):
        super().__init__(maxsize)

    def get(self, config, model_cfg, num_steps: int, mesh, ignore_label: int, vmapped: bool = True,
            loss_cfg=None):
        """``(optimizer, schedule, train_step)`` (:func:`train_step_of`)."""
        return train_step_of(self, config, model_cfg, num_steps, mesh, ignore_label, vmapped, loss_cfg)


@dataclasses.dataclass
class TrainResult:
    """What :func:`train_and_evaluate` returns (per-entry arrays for a stacked run)."""

    state: TrainState                 # final state, host NumPy (stacked: leading entry axis)
    steps: int                        # the global step reached
    total_steps: int
    seconds: float                    # wall time of this call's loop (compiles included)
    first_step_s: float               # the first step of this call (compilation)
    skipped: np.ndarray               # per entry: non-finite steps (the state kept)
    final_loss: np.ndarray            # per entry: last finite training loss
    compiled_shapes: int
    resumed_from: int | None
    val: Any = None                   # the last validation (a dict; a list per entry if stacked)
    best: dict = dataclasses.field(default_factory=lambda: {"miou": float("nan")})
    frames_per_s: float = float("nan")
    skipped_frames: list = dataclasses.field(default_factory=list)   # [(path, reason)] skipped as bad


def _scalars(metrics: dict, names: Sequence[str] | None, prefix: str) -> dict[str, float]:
    if names is None:
        return {f"{prefix}/{k}": float(v) for k, v in metrics.items()}
    return {f"{prefix}/{k}/{n}": float(np.asarray(v)[i]) for k, v in metrics.items() for i, n in enumerate(names)}


def class_counts(dataset, workdir: str | pathlib.Path | None = None, skips: SkipLog | None = None
                 ) -> np.ndarray:
    """``[K]`` points per class over ``dataset``'s labels, cached in ``workdir/class_counts.json``
    under the dataset's :meth:`~sfpnet_jax.data.base.LidarDataset.fingerprint` (a start or
    resume on unchanged data reads no frame; changed files, labels or label table recount).
    Frames are read under the dataset's ``on_bad_frame`` policy (bad ones go to ``skips``).
    Without a workdir, or for a dataset without a fingerprint, nothing is cached."""
    info = dataset.info
    fingerprint = dataset.fingerprint() if hasattr(dataset, "fingerprint") else None
    path = pathlib.Path(workdir) / CLASS_COUNTS_FILE if workdir is not None and fingerprint else None
    if path is not None and path.exists():
        try:
            cached = json.loads(path.read_text())
        except (OSError, ValueError):
            cached = {}
        if cached.get("fingerprint") == fingerprint and len(cached.get("counts", ())) == info.num_classes:
            return np.asarray(cached["counts"], np.int64)
    read = getattr(dataset, "read", dataset.__getitem__)

    def labels():
        for i in range(len(dataset)):
            f = read(i)
            if isinstance(f, BadFrame):
                if skips is not None:
                    skips.add_bad(f)
                continue
            yield f.labels

    counts = label_counts(labels(), info.num_classes, info.ignore_label)
    if path is not None and jax.process_index() == 0:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(json.dumps({"fingerprint": fingerprint, "split": dataset.split,
                                   "counts": counts.tolist()}))
        os.replace(tmp, path)              # atomic: a reader never sees half a file
    return counts


def with_cached_frequency_weights(loss_cfg, dataset, workdir: str | pathlib.Path | None = None,
                                  skips: SkipLog | None = None):
    """``loss_cfg`` with ``class_weights`` from the label frequencies of ``dataset`` (as
    :func:`sfpnet_jax.train.losses.with_frequency_weights`, the counts from :func:`class_counts`:
    cached in ``workdir``) when ``class_weight_power`` > 0 and no explicit weights are given."""
    power = float(loss_cfg.get("class_weight_power", 0.0))
    if power <= 0 or len(loss_cfg.class_weights):
        return loss_cfg
    counts = class_counts(dataset, workdir, skips)
    out = loss_cfg.copy_and_resolve_references()
    out.class_weights = tuple(float(w) for w in frequency_class_weights(counts, power))
    return out


def _device_tables_step(steps, config, model_cfg, num_steps, mesh, ignore_label, stacked, loss_cfg,
                        tables: DeviceTables, state, batch, rng, switches):
    """One step whose tables the device builds: at the capacities that fit the batch, grown
    and run again while the step reports an overflow (the state is unchanged by such a run).
    Reads one flag per step from the device (the step cannot be queued ahead of it)."""
    caps = tables.fit(batch)
    while True:
        _, _, train_step = train_step_of(steps, config, model_cfg, num_steps, mesh, ignore_label,
                                         vmapped=stacked, loss_cfg=loss_cfg, capacities=caps)
        state, metrics = train_step(state, batch, rng, switches)
        if np.all(np.asarray(jax.device_get(metrics["tables_ok"])) > 0):
            return state, {k: v for k, v in metrics.items() if not k.startswith("tables_")}
        caps = tables.grow(batch)


def train_and_evaluate(config, workdir: str | pathlib.Path, *, entries: Sequence[Entry] | None = None,
                       num_devices: int | None = None, mesh=None, stop_after: int | None = None,
                       quiet: bool = False, validate: bool = True, checkpoint: bool = True,
                       steps: JitCache | None = None, stabilizer: ShapeStabilizer | None = None
                       ) -> TrainResult:
    """Train (resuming from the latest checkpoint in ``workdir``), validate and checkpoint.

    ``entries``: train these variants x seeds as one stacked state (``None``: one model from
    ``config.seed``). ``validate``: run the val split every ``eval_every_epochs`` epochs and at
    the end. ``stop_after``: stop after this many steps of this call (tests, benchmarks).
    ``steps``/``stabilizer``: share compiled steps / padded shapes between runs (``steps``, a
    :class:`~sfpnet_jax.train.jit_cache.JitCache`, holds the train and evaluation steps; by
    default :data:`~sfpnet_jax.train.jit_cache.SHARED`: a later call whose steps trace the same
    reuses them).

    Bad frames (``config.dataset_kwargs.on_bad_frame='skip'``) are left out of their batch and
    of validation; the result's ``skipped_frames`` lists them (the worker processes report them
    to this one). Bad configs raise :class:`~sfpnet_jax.errors.ConfigError`.
    """
    workdir = pathlib.Path(workdir)
    main = jax.process_index() == 0
    quiet = quiet or not main
    if main:
        config_lib.save_config(workdir, config)
    stacked = entries is not None
    info = config_lib.dataset_info(config)
    model_cfg = config_lib.model_config(config, info)
    train_ds = config_lib.make_dataset(config, config.train_split)
    val_ds = config_lib.make_dataset(config, config.val_split) if validate and config.val_split else None
    skips = SkipLog.of(train_ds, val_ds)
    if len(train_ds) < config.batch_size:
        raise ConfigError(f"the {config.train_split} split has {len(train_ds)} frames, fewer than "
                          f"batch_size={config.batch_size}")
    num_steps = config_lib.total_steps(config, len(train_ds))
    spe = steps_per_epoch(len(train_ds), config.batch_size)
    mesh = mesh or make_mesh(num_devices)

    # The step and the initial state.
    loss_cfg = with_cached_frequency_weights(config.loss, train_ds, workdir, skips)
    steps = SHARED if steps is None else steps
    optimizer, _, train_step = train_step_of(steps, config, model_cfg, num_steps, mesh, info.ignore_label,
                                             vmapped=stacked, loss_cfg=loss_cfg)
    if stacked:
        names = [e.name for e in entries]
        state = create_stacked_state(model_cfg, optimizer, [int(config.seed) + e.seed for e in entries])
        switches = stacked_switches(entries, model_cfg.focal_level)
    else:
        names = None
        state = create_train_state(model_cfg, optimizer, int(config.seed))
        switches = Switches.full(model_cfg.focal_level)
    num_entries = len(names) if stacked else 1
    skipped = np.zeros(num_entries, np.int64)

    # Resume.
    ckpt = (CheckpointManager(str(workdir), max_to_keep=int(config.keep_checkpoints),
                              best_metric=None if stacked else "miou") if checkpoint else None)
    resumed = ckpt.latest_step() if ckpt else None
    resumed_meta: dict = {}
    if resumed is not None:
        if stacked:
            held = ckpt.restore_meta(resumed).get("entries", names)
            if held != names:
                ckpt.close()
                raise ConfigError(f"{workdir}/checkpoints holds entries {held}, not {names}; "
                                  f"use another --workdir")
        # newest step that reads back (a damaged one is named and set aside), straight into the
        # state's sharding on the mesh (replicated, or a stack's entries split over devices)
        target = NamedSharding(mesh, entry_spec(mesh, stacked))
        state, meta = ckpt.restore(target_like=abstract_like(state, target))
        resumed_meta = dict(meta)
        resumed = int(meta.get("step", np.max(np.asarray(fetch(state.step)))))
        skipped = np.asarray(meta.get("skipped", skipped), np.int64)
        if not quiet:
            what = f"{num_entries} entries" if stacked else "training"
            print(f"resumed {what} from {workdir}/checkpoints/{resumed} (epoch {meta.get('epoch', '?')})")
    start = int(np.max(np.asarray(state.step)))
    # a stacked state is split over the mesh's entries axis (if it has one), else replicated
    state = place(state, mesh, stacked)
    switches = place(switches, mesh, stacked)
    rng = jax.random.PRNGKey(int(config.seed) + 1)
    evaluator = Evaluator(config, model_cfg, mesh, vmapped=stacked, steps=steps) if val_ds is not None else None

    # Where the neighbour tables are built: in the data workers, or in the step (config.tables).
    tables = config_lib.tables_for(config, list(mesh.devices.flat))
    device_tables = None
    if tables == "device":
        from sfpnet_jax.data.pipeline import policy_from_config  # noqa: PLC0415

        device_tables = DeviceTables(model_cfg.kernels_per_level(), int(config.tile),
                                     policy_from_config(config), mesh,
                                     saved=resumed_meta.get("table_capacities"))

    # The loop.
    stabilize = stabilizer or ShapeStabilizer(info.ignore_label)
    if jax.process_count() > 1 and stabilize.agree is None:
        stabilize.agree = agree_shapes        # equal padded shapes on every process
    shard, num_shards, local_devices = process_shard(mesh)
    raw = train_batches(train_ds, config, model_cfg, local_devices, start, shard=shard, num_shards=num_shards,
                        skips=skips, tables=tables)
    end = num_steps if stop_after is None else min(num_steps, start + stop_after)
    # across processes the padded shapes are agreed once per read-ahead window, not per step
    # The padded shapes: sized on the first ``shape_warmup_batches`` batches of the run (which
    # may span epochs), then grown when a batch needs it; saved with every checkpoint, so that a
    # resumed run pads (and so computes) exactly as the uninterrupted one.
    if resumed_meta.get("padded_shapes"):
        stabilize.load_state_dict(resumed_meta["padded_shapes"])
    batches = stabilize.stabilized(raw, warmup=min(int(config.shape_warmup_batches), num_steps - start),
                                   limit=num_steps - start if stabilize.agree is not None else None,
                                   position=start)
    # process 0: metrics.jsonl, TensorBoard (one model) and logging; the others only log
    writer = create_default_writer(workdir, just_logging=not main, tensorboard=not stacked, resume_step=start)
    log_every = int(config.log_every_steps)
    bar = ProgressBar(num_steps, start_step=start, print_every=log_every,
                      stream=io.StringIO() if quiet else None)
    final_loss = np.full(num_entries, np.nan)
    best: dict = {"miou": float("nan")}
    last_eval = None
    pending: list = []                  # device metrics of the steps since the last fetch
    wait_s, t_log = 0.0, time.perf_counter()
    t_start = time.perf_counter()
    first_step_s = float("nan")
    shapes_compiled = -1
    step = start
    try:
        # Signals only set a flag in here (sfpnet_jax.interrupt.deferred): the stop is served at
        # the top of a step or when a batch is taken (the pipeline's check), never in the middle
        # of JAX's, orbax's or tensorboardX's own code.
        with interrupt.deferred():
            while step < end:
                interrupt.check()                 # a stop requested during the last step
                t0 = time.perf_counter()
                host_batch = next(batches)
                t1 = time.perf_counter()
                wait_s += t1 - t0
                batch = shard_batch(host_batch, mesh)
                if device_tables is None:
                    state, metrics = train_step(state, batch, rng, switches)
                else:
                    state, metrics = _device_tables_step(steps, config, model_cfg, num_steps, mesh, info.ignore_label,
                                                         stacked, loss_cfg, device_tables, state, batch, rng,
                                                         switches)
                if step == start:                 # the compile: wait for it once, to time it
                    jax.block_until_ready(metrics)
                    first_step_s = time.perf_counter() - t1
                if stabilize.num_shapes != shapes_compiled:   # this call compiled the step
                    shapes_compiled = stabilize.num_shapes
                    release_free_heap()           # the compiler's freed heap (sfpnet_jax.train.heap)
                pending.append(metrics)
                step += 1
                eval_now = evaluator is not None and (
                    (step % spe == 0 and (step // spe) % int(config.eval_every_epochs) == 0) or step == num_steps)
                save_now = ckpt is not None and (step % int(config.checkpoint_every_steps) == 0 or eval_now
                                                 or step == end)
                log_now = step % log_every == 0 or step == end
                if not (log_now or eval_now or save_now):
                    continue

                # One host transfer for the steps since the last fetch.
                host = jax.device_get(pending)
                pending = []
                for s, m in enumerate(host, start=step - len(host)):
                    finite = np.atleast_1d(np.asarray(m["finite"]) > 0)
                    if not stacked and not finite[0]:
                        raise NonFiniteLoss(
                            f"non-finite loss/gradient at step {s} (loss={m['loss']}, grad_norm={m['grad_norm']}); "
                            f"the state was not updated by it and training stopped at step {step}; the last "
                            f"good checkpoint is {workdir}/checkpoints/{ckpt.latest_step() if ckpt else None}")
                    skipped += ~finite
                    final_loss = np.where(finite, np.atleast_1d(m["loss"]), final_loss)
                    bar.update(s + 1, loss=float(np.nanmean(m["loss"])), lr=float(np.ravel(m["lr"])[0]),
                               frames=config.batch_size)
                if log_now:
                    now = time.perf_counter()
                    writer.write_scalars(step, _scalars(host[-1], names, "train")
                                         | {"train/data_wait_s": wait_s, "train/step_s": now - t_log - wait_s})
                    wait_s, t_log = 0.0, now

                scores = None
                if eval_now:
                    variables = {"params": state.params, "batch_stats": state.batch_stats}
                    last_eval = evaluator.evaluate(variables, val_ds, switches=switches, skips=skips,
                                                   votes=int(config.tta_votes), max_frames=int(config.eval_max_frames))
                    if stacked:
                        writer.write_scalars(step, {f"val/{k}/{n}": r[k] for n, r in zip(names, last_eval)
                                                    for k in ("miou", "macc", "oa")})
                        if not quiet:
                            print(f"\nstep {step}: val mIoU " + "  ".join(f"{n} {100 * r['miou']:.1f}"
                                                                       for n, r in zip(names, last_eval)), flush=True)
                    else:
                        scores = {k: last_eval[k] for k in ("miou", "macc", "oa")}
                        writer.write_scalars(step, {f"val/{k}": v for k, v in scores.items()})
                        if not (best["miou"] >= scores["miou"]):
                            best = dict(scores, step=step)
                        if not quiet:
                            print(f"\nstep {step}: val mIoU {100 * scores['miou']:.1f}  mAcc "
                                  f"{100 * scores['macc']:.1f}  OA {100 * scores['oa']:.1f}", flush=True)
                if save_now:
                    meta = {"epoch": step // spe, "step": step, "padded_shapes": stabilize.state_dict()}
                    if device_tables is not None:
                        meta["table_capacities"] = device_tables.state_dict()
                    if stacked:
                        meta.update(entries=names, skipped=skipped.tolist())
                    # every process, with the global (replicated) arrays: orbax writes one copy
                    ckpt.save(step, state, meta=meta, metrics=scores, force=True)
            if ckpt:
                ckpt.wait_until_finished()
    finally:
        # the closes run deferred too: a first signal waits for them, a second raises at once
        with interrupt.deferred():
            if ckpt:
                ckpt.close()
            bar.close()
            writer.close()
            batches.close()
            raw.close()
    seconds = time.perf_counter() - t_start
    return TrainResult(state=fetch(state), steps=step, total_steps=num_steps, seconds=seconds,
                       first_step_s=first_step_s, skipped=skipped, final_loss=final_loss,
                       compiled_shapes=stabilize.num_shapes, resumed_from=resumed, val=last_eval, best=best,
                       frames_per_s=(step - start) * config.batch_size / max(seconds, 1e-9),
                       skipped_frames=skips.entries)

"""The jit-compiled, data-parallel training and evaluation steps.

``train_step = make_train_step(...)`` is what the training loop runs. Its per-device loss and
gradient computation is :func:`make_loss_and_grads`'s function, which ``train_step`` calls and
:func:`make_grad_step` exposes on its own (so a check, e.g. the training-mode parity check of
:mod:`sfpnet_jax.official.parity`, runs exactly the code of the loop's step, minus the optimizer).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet
from sfpnet_jax.sparse.ops import vary_like
from sfpnet_jax.train.losses import focal_loss_terms
from sfpnet_jax.train.parallel import AXIS, ENTRY_AXIS, entry_spec
from sfpnet_jax.train.state import TrainState

__all__ = ["LossAndGrads", "create_model", "for_mesh", "make_loss_and_grads", "make_grad_step", "make_train_step",
           "make_table_count"]


# shard_map's varying-manual-axes check: every value is typed by the mesh axes it varies over,
# so an output declared replicated (``P()``) that still varies over the device axis (a
# forgotten ``psum``) fails to trace instead of silently returning one device's value. Every
# shard_map of the training and evaluation steps passes this switch (tests/test_vma.py checks
# that, and that a forgotten psum is caught). The check changes types, not values: the sparse
# convolution's loop carries are typed with ``ops.vary_like``, the parameters enter the loss as
# varying (below) and BatchNorm's backward is a hand-written VJP that sums its per-channel
# reductions over the devices itself (``sparse.lean_grad.masked_batch_norm``), so the
# backward's cross-device sums sit where they sit without the check, and the gradients on 2
# devices are bit-identical with the check on and off (tests/test_vma.py).
CHECK_VMA = True


def create_model(model_cfg: SFPNetConfig) -> SFPNet:
    """The training model: BatchNorm statistics are reduced over the device axis."""
    return SFPNet(model_cfg.replace(bn_axis_name=AXIS))


class LossAndGrads(NamedTuple):
    """What one training forward/backward computes (per device, inside ``shard_map``)."""

    loss: jax.Array        # the global mean loss (over all devices' included rows)
    grads: Any             # its gradient w.r.t. the parameters, summed over devices
    logits: jax.Array      # this device's training-mode voxel logits [N, K]
    batch_stats: Any       # BatchNorm running statistics after this forward
    counted: jax.Array     # included rows over all devices


def make_loss_and_grads(model: SFPNet, loss_cfg: Any, ignore_label: int
                        ) -> Callable[..., LossAndGrads]:
    """``loss_and_grads(state, batch, rng, switches, entry=0) -> LossAndGrads`` for one device's
    batch, to be called inside ``shard_map`` over :data:`AXIS` (the loss and gradients are
    reduced over it). ``loss_cfg`` has ``gamma`` (focal loss; 0 = cross-entropy) and
    ``class_weights`` (empty: none). The dropout/drop-path key is ``rng`` folded with the entry
    (a stacked run's variant x seed index; 0 for one model), the step and the device index: the
    entries of a stacked run draw their own drop masks, as independent runs would, and entry 0
    draws those of the same model trained alone.
    """
    class_weights = (jnp.asarray(loss_cfg.class_weights, jnp.float32)
                     if len(loss_cfg.class_weights) else None)
    gamma = float(loss_cfg.gamma)

    def loss_and_grads(state: TrainState, batch, rng: jax.Array, switches, entry=0) -> LossAndGrads:
        rng = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(rng, entry), state.step),
                                 jax.lax.axis_index(AXIS))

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

        # The parameters enter typed as varying over the device axis (a type cast, no data
        # moves), so the gradient is this device's term and the devices' terms are summed by
        # the one psum below. Differentiated as replicated values instead, JAX would insert a
        # psum per use of each parameter inside the backward pass.
        params = vary_like(state.params, batch)
        # The backward's matmuls are traced here, outside the model's own precision scope.
        with jax.default_matmul_precision(model.cfg.resolved_matmul_precision):
            (loss_local, (_, n, logits, new_stats)), grads = jax.value_and_grad(
                global_loss, has_aux=True)(params)
        grads = jax.lax.psum(grads, AXIS)
        loss = jax.lax.psum(loss_local, AXIS)
        return LossAndGrads(loss=loss, grads=grads, logits=logits, batch_stats=new_stats,
                            counted=jax.lax.psum(n, AXIS))

    return loss_and_grads


def for_mesh(model: SFPNet, mesh: Mesh) -> SFPNet:
    """``model`` with its config's ``auto`` runtime choices (conv lowering, chunk bound) made
    for the mesh's devices (:meth:`SFPNetConfig.for_devices`): the devices a step is lowered
    for decide, not the process's default backend."""
    cfg = model.cfg.for_devices(list(mesh.devices.flat))
    return model if cfg == model.cfg else model.clone(cfg=cfg)


def make_grad_step(model: SFPNet, loss_cfg: Any, ignore_label: int, mesh: Mesh):
    """``grad_step(state, batch, rng, switches) -> LossAndGrads``, jit-compiled: the loss and
    gradient part of :func:`make_train_step`'s step (same function), without the update.
    ``logits`` come back with a leading device axis ``[D, N, K]``; the rest is replicated."""
    loss_and_grads = make_loss_and_grads(for_mesh(model, mesh), loss_cfg, ignore_label)

    def sharded(state, batch, rng, switches):
        batch = jax.tree_util.tree_map(lambda x: x[0], batch)
        out = loss_and_grads(state, batch, rng, switches)
        return out._replace(logits=out.logits[None])

    specs = LossAndGrads(loss=P(), grads=P(), logits=P(AXIS), batch_stats=P(), counted=P())
    step = jax.shard_map(sharded, mesh=mesh, in_specs=(P(), P(AXIS), P(), P()), out_specs=specs,
                         check_vma=CHECK_VMA)
    return jax.jit(step)


def make_train_step(model: SFPNet, optimizer: optax.GradientTransformation, schedule, loss_cfg,
                    ignore_label: int, mesh: Mesh, vmapped: bool = False, capacities=None):
    """``train_step(state, batch, rng, switches) -> (state, metrics)``, jit-compiled.

    ``batch`` carries a leading device axis (sharded over the mesh); the state is replicated.
    With ``vmapped=True`` the state, switches and metrics carry a leading variant axis and all
    variants train side by side on the same batches (one compiled program); on a mesh with an
    ``entries`` axis the variants are split over it (each device trains its share). Each entry
    draws its own drop-path masks (the key folds in its index; see :func:`make_loss_and_grads`).
    Non-finite loss or gradients leave the state unchanged and report ``finite=0``. The
    config's ``auto`` runtime choices are made for the mesh's devices (:func:`for_mesh`).

    ``capacities`` (a :class:`~sfpnet_jax.sparse.device_tables.TableCapacities`): the batch is a
    :class:`~sfpnet_jax.sparse.batch.VoxelBatch` and each device builds its tables at these
    capacities inside the step. A batch that overflows them on any device leaves the state
    unchanged (its step counter too) and reports ``tables_ok=0`` with ``tables_needs`` (the
    counts, the maximum over devices: :func:`~sfpnet_jax.sparse.device_tables.report_vector`;
    past a level that overflowed they are lower bounds), so the caller grows the capacities and
    runs the batch again (the training loop does, sized by :func:`make_table_count`).
    """
    loss_and_grads = make_loss_and_grads(for_mesh(model, mesh), loss_cfg, ignore_label)

    def device_step(state: TrainState, batch, rng, switches, entry=0, tables=None):
        out = loss_and_grads(state, batch, rng, switches, entry)
        loss, grads, logits = out.loss, out.grads, out.logits
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        apply = finite if tables is None else finite & tables[0]

        def update(operands):
            state, grads, batch_stats = operands
            updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
            return optax.apply_updates(state.params, updates), batch_stats, opt_state

        def keep(operands):
            state, _, _ = operands
            return state.params, state.batch_stats, state.opt_state

        # A conditional, not a select of new and old values: only the taken branch runs, so a
        # finite step does not read and write every parameter and moment once more (a select
        # over the 107.5 M parameters and both moments took ~0.2 s of the paper step on CPU).
        # Under vmap (stacked variants) JAX turns it into that select, per variant.
        params, batch_stats, opt_state = jax.lax.cond(apply, update, keep,
                                                      (state, grads, out.batch_stats))
        # an overflowing batch is run again at grown capacities: as if it never ran
        step = state.step + 1 if tables is None else state.step + tables[0].astype(state.step.dtype)
        new_state = TrainState(step=step, params=params, batch_stats=batch_stats,
                               opt_state=opt_state)
        pred = jnp.argmax(logits, -1)
        hit = ((pred == batch.labels) & batch.valid & (batch.labels != ignore_label)).sum()
        counted = out.counted
        metrics = {"loss": loss, "grad_norm": grad_norm, "finite": finite.astype(jnp.float32),
                   "lr": schedule(state.step), "voxels": counted.astype(jnp.float32),
                   "train_acc": jax.lax.psum(hit, AXIS) / jnp.maximum(counted, 1)}
        if tables is not None:
            metrics.update(tables_ok=tables[0].astype(jnp.float32), tables_needs=tables[1])
        return new_state, metrics

    def sharded(state, batch, rng, switches):
        batch = jax.tree_util.tree_map(lambda x: x[0], batch)   # this device's [1, ...] slice
        tables = None
        if capacities is not None:
            from sfpnet_jax.sparse import device_tables  # noqa: PLC0415

            batch, report = device_tables.assemble_voxel_batch(batch, capacities, ignore_label)
            fits = device_tables.report_fits(report, capacities)
            tables = (jax.lax.psum((~fits).astype(jnp.int32), AXIS) == 0,
                      jax.lax.pmax(device_tables.report_vector(report), AXIS))
        if vmapped:
            # each entry's global index (its drop-path key): this device's share of the entries
            # is the block at its position on the entries axis
            local = state.step.shape[0]
            first = jax.lax.axis_index(ENTRY_AXIS) * local if ENTRY_AXIS in mesh.axis_names else 0
            entries = first + jnp.arange(local, dtype=jnp.int32)
            return jax.vmap(device_step, in_axes=(0, None, None, 0, 0, None))(state, batch, rng, switches,
                                                                               entries, tables)
        return device_step(state, batch, rng, switches, tables=tables)

    ent = entry_spec(mesh, vmapped)
    step = jax.shard_map(sharded, mesh=mesh, in_specs=(ent, P(AXIS), P(), ent),
                         out_specs=(ent, ent), check_vma=CHECK_VMA)
    return jax.jit(step, donate_argnums=(0,))



def make_table_count(kernels, tile: int, mesh: Mesh):
    """``count(voxel_batch) -> needs``, jit-compiled: the tables' counts of a
    :class:`~sfpnet_jax.sparse.batch.VoxelBatch` with a leading device axis, each device
    counting its own part (:func:`~sfpnet_jax.sparse.device_tables.count_tables`), the maximum
    over devices (replicated: every process reads the same, so all choose the same capacities).
    What the training loop sizes a device-tables step's capacities from."""
    from sfpnet_jax.sparse import device_tables  # noqa: PLC0415

    def sharded(batch):
        batch = jax.tree_util.tree_map(lambda x: x[0], batch)
        probe = device_tables.TableCapacities.uniform(kernels, batch.capacity, 1, tile)
        report = device_tables.count_tables(batch.coords, batch.valid, probe, batch.num_frames)
        return jax.lax.pmax(device_tables.report_vector(report), AXIS)

    return jax.jit(jax.shard_map(sharded, mesh=mesh, in_specs=(P(AXIS),), out_specs=P(),
                                 check_vma=CHECK_VMA))

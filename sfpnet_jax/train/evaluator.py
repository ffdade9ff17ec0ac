"""Per-point evaluation on device, for one model or a stack of variants, with test-time
augmentation.

The authors score every point (through the voxelizer's inverse index), not voxels. Here all of
it runs on the devices: voxel logits -> softmax -> per-point probabilities (the inverse index)
-> TTA votes summed -> argmax -> a ``[K, K]`` confusion matrix, summed over the mesh (``psum``
inside the ``shard_map``; the mesh spans every host's devices) and accumulated over the split
in a device buffer. The host receives one ``[K, K]`` per evaluation (``[E, K, K]`` for ``E``
stacked entries); metrics come from :mod:`sfpnet_jax.train.metrics`.

:class:`Evaluator` holds the two jit-compiled steps (:class:`EvalSteps`, shared by the evaluators
of one model config, label set and mesh in a process) and a
:class:`~sfpnet_jax.sparse.batch.ShapeStabilizer`, so repeated validations during training
reuse one compiled program. :meth:`Evaluator.predict` is the per-point path (probabilities per
frame, for writing label files).

TTA: vote ``v`` applies the training transform with the flip fixed to ``v % 4``; the votes of
a batch are stacked on an axis the step scans over, so one forward is compiled per shape.
"""

from __future__ import annotations

import time
from typing import Iterator

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import PartitionSpec as P

from sfpnet_jax import interrupt
from sfpnet_jax.data import SkipLog
from sfpnet_jax.data.pipeline import eval_batches
from sfpnet_jax.errors import UserInputError
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, Switches
from sfpnet_jax.sparse.batch import ShapeStabilizer, SparseBatch
from sfpnet_jax.sparse.ops import vary_like
from sfpnet_jax.train.heap import release_free_heap
from sfpnet_jax.train.jit_cache import SHARED, JitCache
from sfpnet_jax.train.metrics import confusion_matrix, format_table, segmentation_metrics
from sfpnet_jax.train.parallel import AXIS, data_shards, entry_spec, fetch, make_mesh, place, shard_batch
from sfpnet_jax.train.step import CHECK_VMA

__all__ = ["EvalSteps", "Evaluator", "evaluate", "predict_frames"]

# The device buffer is int32: flush it to the host (int64) before it could overflow.
_INT32_MAX = np.iinfo(np.int32).max


class EvalSteps:
    """The two jit-compiled evaluation steps of one model config, label set, mesh and vmapping
    (shared by every :class:`Evaluator` of these through a
    :class:`~sfpnet_jax.train.jit_cache.JitCache`). ``traces`` counts the traces of the
    confusion step (one per compiled shape)."""

    def __init__(self, model_cfg: SFPNetConfig, num_classes: int, ignore_label: int, mesh, vmapped: bool):
        self.num_classes, self.ignore_label = int(num_classes), int(ignore_label)
        self.mesh, self.vmapped = mesh, bool(vmapped)
        self.traces = 0
        self._model = SFPNet(model_cfg.for_devices(list(mesh.devices.flat)))
        # stacked entries are split over the mesh's ``entries`` axis (if any), like training
        self._entry_spec = entry_spec(mesh, vmapped)
        self.confusion = self._build_confusion_step()
        self.probs = self._build_probs_step()

    def _vote_sum(self, variables, votes: SparseBatch, switches) -> jax.Array:
        """Per-point class probabilities summed over the votes axis: ``[(E,) P, K]``."""
        model = self._model

        def point_probs(variables, batch, switches):
            logits = model.apply(variables, batch, switches, train=False)
            probs = jax.nn.softmax(logits.astype(jnp.float32), -1)
            # padding points index the row past the end: probability 0
            return jnp.take(probs, batch.point_voxel, axis=0, mode="fill", fill_value=0.0)

        if self.vmapped:
            point_probs = jax.vmap(point_probs, in_axes=(0, None, 0))
        num_points = votes.point_voxel.shape[-1]
        lead = (jax.tree_util.tree_leaves(switches)[0].shape[0],) if self.vmapped else ()
        init = vary_like(jnp.zeros(lead + (num_points, self.num_classes), jnp.float32), variables, votes, switches)

        def body(acc, batch):
            return acc + point_probs(variables, batch, switches), None

        acc, _ = jax.lax.scan(body, init, votes)
        return acc

    def _build_confusion_step(self):
        k, ignore = self.num_classes, self.ignore_label

        def device_step(conf, variables, votes, switches):
            self.traces += 1          # Python side effect: runs once per trace
            votes = jax.tree_util.tree_map(lambda x: x[0], votes)       # this device's [V, ...]
            pred = jnp.argmax(self._vote_sum(variables, votes, switches), -1)
            labels = votes.point_labels[0]                              # equal for every vote
            count = lambda p: confusion_matrix(p, labels, k, ignore)
            local = jax.vmap(count)(pred) if self.vmapped else count(pred)
            return conf + jax.lax.psum(local, AXIS)

        ent = self._entry_spec
        step = jax.shard_map(device_step, mesh=self.mesh, in_specs=(ent, ent, P(AXIS), ent),
                             out_specs=ent, check_vma=CHECK_VMA)
        return jax.jit(step, donate_argnums=(0,))

    def _build_probs_step(self):
        def device_step(variables, votes, switches):
            votes = jax.tree_util.tree_map(lambda x: x[0], votes)
            return self._vote_sum(variables, votes, switches)[None]

        ent = self._entry_spec
        out = P(AXIS, *ent) if self.vmapped else P(AXIS)
        step = jax.shard_map(device_step, mesh=self.mesh, in_specs=(ent, P(AXIS), ent),
                             out_specs=out, check_vma=CHECK_VMA)
        return jax.jit(step)


class Evaluator:
    """Compiled per-point evaluation of ``model_cfg`` under ``config``'s evaluation pipeline.

    ``vmapped``: variables and switches carry a leading entry axis (stacked variants), split
    over the mesh's ``entries`` axis if it has one; results are per entry. Reuse one instance
    across validations: its shape stabilizer keeps the padded shapes (hence the compiled
    programs) stable. The jitted steps come from ``steps`` (default
    :data:`~sfpnet_jax.train.jit_cache.SHARED`), so evaluators of the same model config, label
    set, mesh and vmapping share them (and their compiled programs).
    """

    def __init__(self, config, model_cfg: SFPNetConfig, mesh=None, *, vmapped: bool = False,
                 ignore_label: int | None = None, steps: JitCache | None = None):
        from sfpnet_jax.train.config import dataset_info

        self.config = config
        self.model_cfg = model_cfg
        self.mesh = mesh or make_mesh()
        self.vmapped = vmapped
        self.num_classes = int(model_cfg.classes)
        self.ignore_label = int(dataset_info(config).ignore_label if ignore_label is None else ignore_label)
        self.stabilizer = ShapeStabilizer(self.ignore_label)
        key = ("eval_steps", model_cfg, self.num_classes, self.ignore_label, self.mesh, bool(vmapped))
        self._steps = (SHARED if steps is None else steps).get_or_build(
            key, lambda: EvalSteps(model_cfg, self.num_classes, self.ignore_label, self.mesh, vmapped))
        self._confusion_step = self._steps.confusion
        self._probs_step = self._steps.probs

    @property
    def num_traces(self) -> int:
        """Traces of the confusion step (one per compiled shape; counted over every evaluator
        that shares it)."""
        return self._steps.traces

    # ------------------------------------------------------------------------------------------
    # Host side

    def _place(self, tree):
        """On device the way the steps take it (entries split when vmapped)."""
        return place(tree, self.mesh, self.vmapped)

    def _switches(self, switches):
        return switches if switches is not None else Switches.full(self.model_cfg.focal_level)

    def _groups(self, dataset, votes: int, max_frames: int, skips: SkipLog | None = None
                ) -> Iterator[tuple[SparseBatch, list[int], SparseBatch]]:
        """``(votes stacked on axis 1 [D, V, ...], dataset indices, vote 0's host batch)``;
        the votes of a group are re-padded to one shape. Frames skipped as bad are in no
        group (every vote reads the same files) and go to ``skips``."""
        config = self.config
        ndev = data_shards(self.mesh)
        streams = [eval_batches(dataset, config, self.model_cfg, ndev, vote=v, tta=votes > 1,
                                max_frames=max_frames, skips=skips) for v in range(votes)]
        head: list = []
        groups = zip(*streams)
        for _ in range(int(config.shape_warmup_batches)):
            try:
                head.append(next(groups))
            except StopIteration:
                break
        for group in head:
            for b, _ in group:
                self.stabilizer.observe(b)
        for group in (*head, *groups):
            for b, _ in group:
                self.stabilizer.observe(b)
            padded = [self.stabilizer(b) for b, _ in group]
            stacked = jax.tree_util.tree_map(lambda *xs: np.stack(xs, axis=1), *padded)
            yield stacked, group[0][1], padded[0]

    def confusion(self, variables, dataset, *, switches=None, votes: int = 1,
                  max_frames: int = 0, skips: SkipLog | None = None) -> tuple[np.ndarray, int]:
        """``([K, K] or [E, K, K] int64 per-point confusion matrix, frames)`` over ``dataset``
        (frames: those evaluated; a frame skipped as bad is recorded in ``skips``)."""
        k = self.num_classes
        lead = (jax.tree_util.tree_leaves(switches)[0].shape[0],) if self.vmapped else ()
        zeros = lambda: self._place(np.zeros(lead + (k, k), np.int32))
        switches = self._place(self._switches(switches))
        variables = self._place(variables)        # on device once, not per batch
        total = np.zeros(lead + (k, k), np.int64)
        conf, pending, frames = zeros(), 0, 0
        for batch, idx, host in self._groups(dataset, votes, max_frames, skips):
            if host.point_labels is None:
                raise UserInputError(f"split {getattr(dataset, 'split', '?')!r} has no labels to evaluate")
            labelled = int(np.count_nonzero(np.asarray(host.point_labels) != self.ignore_label))
            if pending + labelled > _INT32_MAX:
                total += fetch(conf)
                conf, pending = zeros(), 0
            traces = self.num_traces
            with interrupt.deferred():       # a stop waits for the step's call (sfpnet_jax.interrupt)
                conf = self._confusion_step(conf, variables, shard_batch(batch, self.mesh), switches)
            if self.num_traces != traces:
                release_free_heap()      # after a compile (sfpnet_jax.train.heap)
            pending += labelled
            frames += len(idx)
        total += fetch(conf)
        return total, frames

    def evaluate(self, variables, dataset, *, switches=None, votes: int = 1, max_frames: int = 0,
                 skips: SkipLog | None = None) -> dict | list[dict]:
        """Per-point metrics (``segmentation_metrics`` + ``table``, ``confusion``, ``frames``,
        ``seconds``, ``skipped_frames``: ``[(path, reason)]`` of this split's frames skipped as
        bad, also added to ``skips``); a list with one dict per entry when ``vmapped``."""
        t0 = time.perf_counter()
        local = SkipLog.of(dataset)
        conf, frames = self.confusion(variables, dataset, switches=switches, votes=votes,
                                      max_frames=max_frames, skips=local)
        if skips is not None:
            for path, reason in local.entries:
                skips.add(path, reason)
        seconds = time.perf_counter() - t0
        info = dataset.info
        title = f"{info.name} {dataset.split}: {frames} frames, {votes} vote(s)"

        def metrics(c: np.ndarray) -> dict:
            m = segmentation_metrics(c)
            m["table"] = format_table(m, info.class_names, title=title)
            m.update(confusion=c, frames=frames, seconds=seconds, skipped_frames=local.entries)
            return m

        return [metrics(c) for c in conf] if self.vmapped else metrics(conf)

    def predict(self, variables, dataset, *, switches=None, votes: int = 1, max_frames: int = 0,
                skips: SkipLog | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(dataset index, per-point class probabilities [(E,) P, K])`` per frame
        (averaged over the votes); a frame skipped as bad yields nothing and is recorded in
        ``skips``."""
        ndev = data_shards(self.mesh)
        fpd = int(self.config.batch_size) // ndev
        switches = self._place(self._switches(switches))
        variables = self._place(variables)
        for batch, idx, host in self._groups(dataset, votes, max_frames, skips):
            with interrupt.deferred():       # a stop waits for the step's call (sfpnet_jax.interrupt)
                out = self._probs_step(variables, shard_batch(batch, self.mesh), switches)
                probs = np.asarray(multihost_utils.process_allgather(out, tiled=True))   # [D, (E,) P, K]
            psample = np.asarray(host.point_sample)
            for d in range(ndev):
                for s in range(fpd):
                    j = d * fpd + s
                    if j < len(idx):
                        yield idx[j], probs[d][..., psample[d] == s, :] / votes


def predict_frames(config, model_cfg: SFPNetConfig, variables, dataset, *, votes: int = 1,
                   max_frames: int = 0, mesh=None, switches=None, vmapped: bool = False,
                   skips: SkipLog | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """One-shot :meth:`Evaluator.predict` (builds an evaluator; reuse one to avoid recompiles)."""
    yield from Evaluator(config, model_cfg, mesh, vmapped=vmapped).predict(
        variables, dataset, switches=switches, votes=votes, max_frames=max_frames, skips=skips)


def evaluate(config, model_cfg: SFPNetConfig, variables, dataset, *, votes: int = 1, max_frames: int = 0,
             mesh=None, switches=None, vmapped: bool = False, skips: SkipLog | None = None
             ) -> dict | list[dict]:
    """One-shot :meth:`Evaluator.evaluate`."""
    return Evaluator(config, model_cfg, mesh, vmapped=vmapped).evaluate(
        variables, dataset, switches=switches, votes=votes, max_frames=max_frames, skips=skips)

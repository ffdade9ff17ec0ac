"""The input pipeline: frames -> augmentation -> voxelization -> rulebooks -> padding, i.e.
fixed-capacity :class:`~sfpnet_jax.sparse.batch.SparseBatch` es, in grain worker processes
with prefetch. Training (:func:`train_batches`), evaluation (:func:`eval_batches`) and the
figures (:func:`single_frame_batch`, used by ``sfpnet_jax.viz.prepare_frame``) all build
their batches here.

Everything here is host-side NumPy. A training epoch is a deterministic function of
``(seed, epoch)``: the order is a seeded shuffle and each frame's augmentation is seeded by its
position, so resuming at step s reproduces exactly the batches an uninterrupted run would see.
The training pipeline (and its worker processes) is built once per run: its elements are the
global steps, each mapped to its epoch's order, so no epoch waits for new workers.

Bad frames: frames are read with the dataset's ``on_bad_frame`` policy
(:meth:`~sfpnet_jax.data.base.LidarDataset.read`). Under ``'skip'`` a frame that does not read
back travels through the workers as a :class:`~sfpnet_jax.data.base.BadFrame`; it is dropped
from its batch (its slot stays empty padding: no other frame takes its place or its index) and
the parent records it in the :class:`~sfpnet_jax.data.base.SkipLog` given as ``skips``. A frame
with a NaN/inf coordinate or feature is such a frame (``read`` checks it), and so, under
``'skip'``, is one the voxelizer rejects; under ``'raise'`` both stop the run with the error
naming the frame's file.
"""

from __future__ import annotations

import dataclasses
import gc
import multiprocessing
import os
import signal
import threading
import traceback
from typing import Any, Iterator, NamedTuple, Sequence

import grain
import jax
import numpy as np
from grain.multiprocessing import SharedMemoryArray

from sfpnet_jax import interrupt
from sfpnet_jax.data import BadFrame, Frame, SkipLog
from sfpnet_jax.errors import ConfigError
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.sparse.batch import (CapacityPolicy, FrameVoxels, SparseBatch, VoxelBatch, build_batch,
                                     build_voxel_batch,
                                     stack_for_devices)
from sfpnet_jax.sparse.tables import DEFAULT_TILE
from sfpnet_jax.sparse.voxelize import VoxelizationError, Voxels, voxelize

__all__ = ["Augment", "Voxelizer", "Packer", "FrameTransform", "PackedBatch", "policy_from_config",
           "packer", "steps_per_epoch", "train_batches", "eval_batches", "single_frame_batch"]


@dataclasses.dataclass(frozen=True)
class Augment:
    """The authors' training augmentation (and the TTA transform when ``flip_type`` is fixed).

    rotate_z: uniform rotation about z; flip: x, y or both (random unless ``flip_type`` given:
    0 none, 1 x, 2 y, 3 both); xy scaling in [scale_min, scale_max]; translation N(0, std).
    """

    rotate_z: bool = True
    flip: bool = True
    scale_min: float = 0.95
    scale_max: float = 1.05
    translate_std: float = 0.1

    def __call__(self, points: np.ndarray, rng: np.random.Generator,
                 flip_type: int | None = None) -> np.ndarray:
        p = points.astype(np.float32, copy=True)
        xyz = p[:, :3].astype(np.float64)
        if self.rotate_z:
            a = rng.uniform(-np.pi, np.pi)
            c, s = np.cos(a), np.sin(a)
            xyz[:, :2] = xyz[:, :2] @ np.array([[c, s], [-s, c]])
        if flip_type is None and self.flip:
            flip_type = int(rng.integers(4))
        if flip_type in (1, 3):
            xyz[:, 0] = -xyz[:, 0]
        if flip_type in (2, 3):
            xyz[:, 1] = -xyz[:, 1]
        if self.scale_max > self.scale_min or self.scale_min != 1.0:
            xyz[:, :2] *= rng.uniform(self.scale_min, self.scale_max)
        if self.translate_std > 0:
            xyz += rng.normal(0.0, self.translate_std, 3)
        p[:, :3] = xyz
        return p

    @classmethod
    def from_config(cls, aug) -> "Augment":
        return cls(rotate_z=bool(aug.rotate_z), flip=bool(aug.flip), scale_min=float(aug.scale_min),
                   scale_max=float(aug.scale_max), translate_std=float(aug.translate_std))


@dataclasses.dataclass(frozen=True)
class Voxelizer:
    """Frame -> FrameVoxels. Training keeps one random point per voxel; evaluation averages."""

    voxel_size: float
    train: bool
    voxel_max: int = 0
    point_range: tuple = ()

    def voxelize(self, frame: Frame, points: np.ndarray, rng: np.random.Generator | None) -> Voxels:
        """The voxels of ``points`` (``frame``'s, possibly augmented), with ``frame.labels``."""
        return voxelize(points, self.voxel_size, labels=frame.labels,
                        mode="random" if self.train else "mean", rng=rng,
                        point_range=self.point_range or None, max_voxels=self.voxel_max or None,
                        where=frame.path or frame.frame_id)

    def frame_voxels(self, frame: Frame, v: Voxels) -> FrameVoxels:
        """What the packer takes (evaluation keeps the inverse index and the point labels)."""
        return FrameVoxels(coords=v.coords, feats=v.feats, labels=v.labels, xyz=v.xyz,
                           inverse=None if self.train else v.inverse,
                           point_labels=None if self.train else frame.labels,
                           name=frame.path or frame.frame_id)

    def __call__(self, frame: Frame, points: np.ndarray, rng: np.random.Generator | None) -> FrameVoxels:
        return self.frame_voxels(frame, self.voxelize(frame, points, rng))


@dataclasses.dataclass(frozen=True)
class Packer:
    """Frames of one global batch -> a SparseBatch with a leading device axis."""

    kernels: tuple
    num_devices: int
    frames_per_device: int
    tile: int
    policy: CapacityPolicy
    ignore_label: int
    with_points: bool
    tables: str = "host"
    """``host``: each batch with its tables (:class:`SparseBatch`); ``device``: the padded
    level-0 voxels only (:class:`VoxelBatch`: the step builds the tables)."""

    def build(self, frames: Sequence[FrameVoxels]) -> SparseBatch | VoxelBatch:
        """One device's batch (no device axis) of up to ``frames_per_device`` frames."""
        if self.tables == "device":
            return build_voxel_batch(frames, num_frames=self.frames_per_device, policy=self.policy,
                                     ignore_label=self.ignore_label, with_points=self.with_points)
        return build_batch(frames, self.kernels, num_frames=self.frames_per_device, policy=self.policy,
                           tile=self.tile, ignore_label=self.ignore_label, with_points=self.with_points)

    def __call__(self, frames: Sequence[FrameVoxels]) -> SparseBatch:
        frames = list(frames)
        groups = [frames[d * self.frames_per_device:(d + 1) * self.frames_per_device]
                  for d in range(self.num_devices)]
        batches = []
        for g in groups:
            # A short last batch can leave a device without frames: it gets a stand-in frame
            # whose labels are ignored (evaluation skips it by frame index).
            b = self.build(g or frames[:1])
            batches.append(b if g else _without_labels(b, self.ignore_label))
        return stack_for_devices(batches, self.ignore_label)


def _without_labels(b: SparseBatch, ignore: int) -> SparseBatch:
    labels = None if b.labels is None else np.full_like(b.labels, ignore)
    pl = None if b.point_labels is None else np.full_like(b.point_labels, ignore)
    return dataclasses.replace(b, labels=labels, point_labels=pl)


class PolicySource:
    """The grain source of a dataset: index ``i`` -> ``(i, frame)``, the frame read under the
    dataset's ``on_bad_frame`` policy (a :class:`BadFrame` when skipped). The index travels
    with the frame, so a batch knows which dataset frames it holds."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> tuple[int, Frame | BadFrame]:
        i = int(i)
        read = getattr(self.dataset, "read", None)
        return i, (read(i) if read is not None else self.dataset[i])


class FrameTransform(grain.transforms.RandomMap):
    """(index, Frame) -> (index, FrameVoxels) with augmentation (grain random map: seeded per
    element); a :class:`BadFrame` passes through unchanged. With ``skip_bad`` (the dataset's
    ``on_bad_frame='skip'``) a frame the voxelizer rejects (:class:`VoxelizationError`: e.g.
    voxel coordinates past int32) becomes a :class:`BadFrame` too, instead of stopping the
    worker process; the config's voxel fields are validated before, so such an error is the
    frame's."""

    def __init__(self, augment: Augment | None, voxelizer: Voxelizer, flip_type: int | None = None,
                 skip_bad: bool = False):
        self.augment = augment
        self.voxelizer = voxelizer
        self.flip_type = flip_type
        self.skip_bad = bool(skip_bad)

    def random_map(self, element: tuple[int, Frame | BadFrame], rng: np.random.Generator
                   ) -> tuple[int, FrameVoxels | BadFrame]:
        index, frame = element
        if isinstance(frame, BadFrame):
            return index, frame
        points = frame.points
        if self.augment is not None:
            points = self.augment(points, rng, self.flip_type)
        try:
            return index, self.voxelizer(frame, points, rng)
        except VoxelizationError as e:
            if not self.skip_bad:
                raise
            return index, BadFrame(index, frame.path or frame.frame_id, str(e))


def _skips_bad(dataset) -> bool:
    """Whether ``dataset`` reads under ``on_bad_frame='skip'``."""
    return getattr(dataset, "on_bad_frame", "raise") == "skip"


class PackedBatch(NamedTuple):
    """A pipeline element: the batch, the dataset indices of its frames in packing order, and
    the frames left out as bad."""

    batch: SparseBatch
    indices: tuple[int, ...]
    bad: tuple[BadFrame, ...]


@dataclasses.dataclass(frozen=True)
class PackGood:
    """``[(index, FrameVoxels | BadFrame)]`` -> :class:`PackedBatch` of the good frames only.

    When every frame of a batch is bad, the batch holds one placeholder voxel (zero features,
    ignored label, no index): the step still runs with the same shapes on every process and
    nothing reaches the loss or the metrics."""

    packer: Packer
    channels: int

    def placeholder(self) -> FrameVoxels:
        ignore = np.full(1, self.packer.ignore_label, np.int32)
        return FrameVoxels(coords=np.zeros((1, 3), np.int32), feats=np.zeros((1, self.channels), np.float32),
                           labels=ignore, inverse=np.zeros(1, np.int64) if self.packer.with_points else None,
                           point_labels=ignore if self.packer.with_points else None, name="<no good frame>")

    def __call__(self, elements: Sequence[tuple[int, Any]]) -> PackedBatch:
        good = [(i, f) for i, f in elements if not isinstance(f, BadFrame)]
        bad = tuple(f for _, f in elements if isinstance(f, BadFrame))
        frames = [f for _, f in good] or [self.placeholder()]
        return PackedBatch(self.packer(frames), tuple(i for i, _ in good), bad)


def _record(packed: PackedBatch, skips: SkipLog | None) -> SparseBatch:
    if packed.bad and skips is not None:
        for b in packed.bad:
            skips.add_bad(b)
    return packed.batch


def _ignore_interrupts(*_worker_info) -> None:
    """grain worker set-up: SIGINT and SIGTERM are the parent's to handle. Ctrl-C (and a
    SIGTERM sent to the whole process group) would otherwise kill the workers with batches in
    shared memory that nobody unlinks ("leaked shared_memory objects"); the parent instead
    closes the pipeline, which stops the workers cleanly (:func:`_iterate`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _exit_with_parent()


def _exit_with_parent() -> None:
    """End this worker once its parent is gone: a parent killed with SIGKILL or by the OOM
    killer cannot stop its workers, which would otherwise run on as orphans. A daemon thread
    waits on the parent's sentinel (``multiprocessing.parent_process()``: a pipe the parent
    holds open, which the kernel closes when the parent ends) and exits the process then.

    The sentinel, not a comparison of ``os.getppid()`` with its value at set-up: a worker still
    starting when its parent was killed (a spawned worker imports JAX first: seconds on a busy
    machine) saw the new parent at set-up, took it for its own and ran on for ever.

    Not the kernel's ``PR_SET_PDEATHSIG``: it fires when the *thread* that started the worker
    ends, and grain starts its workers from a thread of its own that ends when the pipeline is
    closed, so every close SIGKILLed the workers in the middle of their work, and the shared
    memory of the batches they were handing over was never unlinked (the "leaked
    shared_memory objects" at every exit)."""
    parent = multiprocessing.parent_process()
    if parent is None:                   # not a multiprocessing child: nobody to follow
        return

    def watch() -> None:
        parent.join()                    # returns once the parent has ended, at once if it has
        os._exit(1)

    threading.Thread(target=watch, name="sfpnet-exit-with-parent", daemon=True).start()


def _prefetch(ds, workers: int, config, read_ahead: int | None = None):
    """``ds`` as an iterator, in ``workers`` grain processes. ``read_ahead`` bounds the elements
    each process computes ahead in its threads (needed for the endless training dataset: grain's
    default, 500, would compute hundreds of batches nobody has asked for yet)."""
    options = None if read_ahead is None else grain.ReadOptions(num_threads=read_ahead,
                                                               prefetch_buffer_size=read_ahead)
    it = ds.to_iter_dataset(options)
    if workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=workers,
                                                         per_worker_buffer_size=int(config.prefetch)),
                            worker_init_fn=_ignore_interrupts)
    return it


def _own_array(x: Any) -> Any:
    """A worker's array in shared memory -> a private copy, its segment unlinked at once.

    grain hands each element over in shared memory and unlinks a segment when its array is
    garbage collected, on a background thread; segments whose arrays are still alive (a batch
    held at exit) or whose unlink is still queued when the process ends are what Python's
    resource tracker reports as "leaked shared_memory objects". A batch is a few MB, so one
    copy costs far less than its preparation, and nothing is left to clean up at exit."""
    if not isinstance(x, SharedMemoryArray):
        return x
    own = np.array(x)
    shm = x.shm
    x._unlink_on_del = False         # grain's flag: this process unlinks the segment below
    del x
    shm.unlink()
    return own


def _iterate(ds) -> Iterator:
    """The elements of a grain dataset, in private memory (:func:`_own_array`); when the
    consumer stops early (``close()`` of the generator, an exception, Ctrl-C), the iterator is
    closed, which stops its worker processes and unlinks the shared memory of the batches
    still in flight."""
    it = iter(ds)
    try:
        while True:
            # a Ctrl-C or SIGTERM while a batch is taken out of shared memory waits for it to be
            # out (then raises), so that no segment is left half-handled (sfpnet_jax.interrupt)
            with interrupt.deferred():
                try:
                    element = next(it)
                except StopIteration:
                    return
                element = jax.tree_util.tree_map(_own_array, element)
            yield element
    except (Exception, KeyboardInterrupt) as e:
        # A worker's error (e.g. a bad frame under on_bad_frame='raise'): the batches other
        # workers had already handed over stay alive in shared memory as long as the frames of
        # the exception's traceback (grain's, finished) hold them, i.e. until the command exits,
        # when the resource tracker reported them as leaked (48 segments for a 3-frame predict).
        # A stop served here (Ctrl-C, SIGTERM) likewise: this frame's ``it`` kept the closed
        # iterator's queues and events alive, whose named semaphores the command's exit, which
        # runs no finalizers, never unlinked (50 "leaked semaphore objects", seen in CI).
        # Close, drop those frames' references and collect them now, unlinking on this thread
        # (grain would queue each unlink to a background thread that the exit may not wait for).
        _close(it)
        it = None
        traceback.clear_frames(e.__traceback__)
        _collect_now()
        raise
    finally:
        _close(it)


def _collect_now() -> None:
    """``gc.collect()`` with grain's asynchronous unlinking of shared memory off, so that the
    segments of the arrays it frees are unlinked before it returns."""
    pool = SharedMemoryArray._del_thread_pool
    SharedMemoryArray._del_thread_pool = None
    try:
        gc.collect()
    finally:
        SharedMemoryArray._del_thread_pool = pool


def _close(it) -> None:
    close = getattr(it, "close", None)
    if close is not None:
        close()


def policy_from_config(config) -> CapacityPolicy:
    """The capacity policy of an experiment config (``capacity_growth``)."""
    return CapacityPolicy(growth=float(config.capacity_growth))


def packer(config, model_cfg: SFPNetConfig, num_devices: int, with_points: bool, ignore_label: int,
           frames: int | None = None, tables: str = "host") -> Packer:
    """The packer of an experiment config: ``frames`` (default ``batch_size``) frames over
    ``num_devices`` devices; ``tables``: where the tables are built (:class:`Packer`)."""
    frames = int(config.batch_size if frames is None else frames)
    if frames % num_devices:
        raise ConfigError(f"batch_size={frames} is not divisible by {num_devices} devices")
    return Packer(kernels=tuple(tuple(k) for k in model_cfg.kernels_per_level()), num_devices=num_devices,
                  frames_per_device=frames // num_devices, tile=int(config.tile),
                  policy=policy_from_config(config), ignore_label=ignore_label, with_points=with_points,
                  tables=tables)


def steps_per_epoch(num_frames: int, batch_size: int) -> int:
    """Training steps per (drop-remainder) epoch, at least 1."""
    return max(1, num_frames // batch_size)


class TrainElement:
    """Global step -> this shard's :class:`PackedBatch` of that step (the elements of the
    one-per-run training pipeline; picklable, so each worker holds a copy).

    Step ``s`` is element ``s % spe`` of epoch ``s // spe``'s dataset: a seeded shuffle
    (``seed * 1000 + epoch``), the augmentation seeded by position (same seed), batches of
    ``local`` frames; this shard reads batch ``offset * num_shards + shard``. Building an
    epoch's view is lazy and cheap (no frame is read); each process keeps the last one."""

    def __init__(self, dataset, seed: int, spe: int, local: int, shard: int, num_shards: int,
                 transform: FrameTransform, pack: PackGood):
        self.dataset, self.seed, self.spe, self.local = dataset, int(seed), int(spe), int(local)
        self.shard, self.num_shards = int(shard), int(num_shards)
        self.transform, self.pack = transform, pack
        self._epoch: tuple[int, Any] | None = None

    def __getstate__(self) -> dict:
        return dict(self.__dict__, _epoch=None)

    def epoch_view(self, epoch: int):
        if self._epoch is None or self._epoch[0] != epoch:
            s = self.seed * 1000 + epoch
            view = (grain.MapDataset.source(PolicySource(self.dataset)).shuffle(seed=s)
                    .random_map(self.transform, seed=s)
                    .batch(self.local, drop_remainder=True, batch_fn=list))
            self._epoch = (epoch, view)
        return self._epoch[1]

    def __call__(self, step: int) -> PackedBatch:
        epoch, offset = divmod(int(step), self.spe)
        return self.pack(self.epoch_view(epoch)[offset * self.num_shards + self.shard])


_ENDLESS = 2 ** 62


def train_batches(dataset, config, model_cfg: SFPNetConfig, num_devices: int, start_step: int,
                  num_workers: int | None = None, *, shard: int = 0, num_shards: int = 1,
                  skips: SkipLog | None = None, tables: str = "host") -> Iterator[SparseBatch]:
    """Endless training batches from global step ``start_step`` on (drop-remainder epochs).

    ``num_shards > 1`` (one shard per process): the global batch of ``batch_size`` frames is
    split into ``num_shards`` equal consecutive parts and this iterator reads, augments,
    voxelizes and packs only part ``shard``, over its ``num_devices`` devices. The global order
    and each frame's augmentation are the same for every split (a function of
    ``(seed, epoch)`` and the frame's position), so a run over several processes sees exactly
    the frames of a one-process run, and resumes exactly. One grain pipeline (one set of worker
    processes) serves every epoch. Frames skipped as bad are left out of their batch and
    recorded in ``skips``. ``tables="device"``: the batches are :class:`VoxelBatch` es (no
    tables; the step builds them).
    """
    spe = steps_per_epoch(len(dataset), config.batch_size)
    if config.batch_size % num_shards or not 0 <= shard < num_shards:
        raise ConfigError(f"batch_size={config.batch_size} does not split into {num_shards} "
                          f"process shards (shard {shard})")
    local = config.batch_size // num_shards
    pack = PackGood(packer(config, model_cfg, num_devices, False, dataset.info.ignore_label, frames=local,
                           tables=tables), int(dataset.info.num_input_channels))
    aug = Augment.from_config(config.augment)
    vox = Voxelizer(float(config.voxel_size), True, int(config.voxel_max), tuple(config.point_range))
    element = TrainElement(dataset, int(config.seed), spe, local, shard, num_shards,
                           FrameTransform(aug, vox, skip_bad=_skips_bad(dataset)), pack)
    ds = grain.MapDataset.range(int(start_step), _ENDLESS).map(element)
    it = _prefetch(ds, config.num_workers if num_workers is None else num_workers, config,
                   read_ahead=max(2, int(config.prefetch)))
    for packed in _iterate(it):
        yield _record(packed, skips)


def eval_batches(dataset, config, model_cfg: SFPNetConfig, num_devices: int, vote: int = 0,
                 tta: bool = False, max_frames: int = 0, num_workers: int | None = None,
                 skips: SkipLog | None = None) -> Iterator[tuple[SparseBatch, list[int]]]:
    """Evaluation batches with per-point indices; yields (batch, dataset indices of its frames,
    in packing order).

    Vote 0 without TTA is the plain (un-augmented) frame. With TTA, vote v applies the full
    training transform (random rotation, xy scaling and translation) with the flip fixed to
    ``v % 4``, as the authors vote. A frame skipped as bad is in no batch and no index list; it
    is recorded in ``skips``.
    """
    n = len(dataset) if not max_frames else min(len(dataset), max_frames)
    pack = PackGood(packer(config, model_cfg, num_devices, True, dataset.info.ignore_label),
                    int(dataset.info.num_input_channels))
    vox = Voxelizer(float(config.voxel_size), False, 0, tuple(config.point_range))
    aug = None
    flip = None
    if tta:
        aug = dataclasses.replace(Augment.from_config(config.augment), flip=True)
        flip = vote % 4
    src = grain.MapDataset.source(PolicySource(dataset))[:n]
    ds = src.random_map(FrameTransform(aug, vox, flip, skip_bad=_skips_bad(dataset)),
                        seed=int(config.seed) + 7919 * vote)
    ds = ds.batch(config.batch_size, drop_remainder=False, batch_fn=list).map(pack)
    it = _prefetch(ds, config.num_workers if num_workers is None else num_workers, config)
    for packed in _iterate(it):
        yield _record(packed, skips), list(packed.indices)


def single_frame_batch(frame: Frame, model_cfg: SFPNetConfig, voxel_size: float, *,
                       point_range: Sequence[float] | None = None, policy: CapacityPolicy | None = None,
                       tile: int | None = None, ignore_label: int = 255) -> tuple[SparseBatch, Voxels]:
    """One un-augmented frame voxelized as evaluation does (mean features, majority labels)
    and packed into a single-frame batch (no device axis, with point indices) with the
    rulebooks ``model_cfg`` needs; also returns the voxels (their ``origin`` places the grid)."""
    vox = Voxelizer(float(voxel_size), False, 0, tuple(point_range or ()))
    v = vox.voxelize(frame, frame.points, None)
    pack = Packer(kernels=tuple(tuple(k) for k in model_cfg.kernels_per_level()), num_devices=1,
                  frames_per_device=1, tile=int(tile or DEFAULT_TILE), policy=policy or CapacityPolicy(),
                  ignore_label=ignore_label, with_points=True)
    return pack.build([vox.frame_voxels(frame, v)]), v

"""Capacity and padding policy of sparse batches: how many rows and tiles a batch is padded to,
and how batches are re-padded to equal shapes.

* :class:`CapacityPolicy`: a geometric ladder of capacities, so a whole dataset compiles a
  handful of times rather than once per frame (:func:`shape_signature` and
  :func:`count_shapes` report how many distinct shapes a dataset produces).
* :func:`fit_rulebook` / :func:`empty_rulebook`: a host rulebook padded to a capacity.
* :func:`repad`, :func:`stack_for_devices`, :class:`ShapeStabilizer`: equal shapes across
  devices and across the steps of a run.

Host-side NumPy; the batch builder is :mod:`sfpnet_jax.sparse.batch`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections import Counter
from typing import TYPE_CHECKING, Iterable, Iterator, Sequence

import jax
import numpy as np

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.sparse import tables
from sfpnet_jax.sparse.ops import Rulebook

if TYPE_CHECKING:  # the batch types; batch.py imports this module
    from sfpnet_jax.sparse.batch import SparseBatch


class CapacityError(UserInputError):
    """A batch does not fit the largest capacity of the policy."""


@dataclasses.dataclass(frozen=True)
class CapacityPolicy:
    """Geometric ladder of capacities: ``round_up(min_size * growth**i, multiple)``.

    Used for voxel rows per level and points (``growth``) and tiles per rulebook
    (``tile_growth``, coarser: tile counts vary more from frame to frame than voxel counts). ``max_voxels`` bounds the
    level-0 voxels of a batch: a larger batch raises :class:`CapacityError` (never truncates).
    """

    growth: float = 1.25
    tile_growth: float = 1.5
    min_voxels: int = 1024
    min_tiles: int = 4
    min_points: int = 4096
    multiple: int = 256
    max_voxels: int = 2_000_000

    def round_up(self, n: int, minimum: int, multiple: int, growth: float | None = None) -> int:
        n = max(int(n), 1)
        size = float(minimum)
        while True:
            cap = int(math.ceil(size / multiple) * multiple)
            if cap >= n:
                return cap
            size *= growth or self.growth

    def voxels(self, n: int) -> int:
        return self.round_up(n, self.min_voxels, self.multiple)

    def tiles(self, n: int) -> int:
        return self.round_up(n, self.min_tiles, 1, self.tile_growth)

    def points(self, n: int) -> int:
        return self.round_up(n, self.min_points, self.multiple)


# --------------------------------------------------------------------------------------------
# Rulebooks padded to capacities


def _pad_rulebook(rb: tables.HostRulebook, num_tiles: int, num_in: int, num_out: int,
                  cap_in: int, cap_out: int) -> Rulebook:
    """Re-home the sentinels from the real row counts to the capacities and add padding tiles."""
    tile = rb.in_rows.shape[1] if rb.num_tiles else None
    if tile is None:
        raise AssertionError("empty rulebooks are padded by the caller")
    pos = np.arange(tile, dtype=np.int32)
    in_rows = np.where(rb.in_rows >= num_in, cap_in + pos, rb.in_rows)
    out_rows = np.where(rb.out_rows >= num_out, cap_out + pos, rb.out_rows)
    extra = num_tiles - rb.num_tiles
    in_rows = np.concatenate([in_rows, np.broadcast_to(cap_in + pos, (extra, tile))])
    out_rows = np.concatenate([out_rows, np.broadcast_to(cap_out + pos, (extra, tile))])
    kernel = np.concatenate([rb.kernel, np.zeros(extra, np.int32)])
    return Rulebook(in_rows=in_rows.astype(np.int32), out_rows=out_rows.astype(np.int32),
                    kernel=kernel.astype(np.int32))


def empty_rulebook(num_tiles: int, tile: int, cap_in: int, cap_out: int) -> Rulebook:
    """A rulebook of ``num_tiles`` tiles holding padding pairs only (no real pair)."""
    pos = np.arange(tile, dtype=np.int32)
    return Rulebook(in_rows=np.broadcast_to(cap_in + pos, (num_tiles, tile)).astype(np.int32),
                    out_rows=np.broadcast_to(cap_out + pos, (num_tiles, tile)).astype(np.int32),
                    kernel=np.zeros(num_tiles, np.int32))


def fit_rulebook(rb: tables.HostRulebook, policy: CapacityPolicy, tile: int, n_in: int,
                 n_out: int, cap_in: int, cap_out: int) -> Rulebook:
    """``rb`` (``n_in`` -> ``n_out`` real rows) padded to the policy's tile count and to row
    capacities ``cap_in`` / ``cap_out``."""
    cap_tiles = policy.tiles(rb.num_tiles)
    if rb.num_tiles == 0:
        return empty_rulebook(cap_tiles, tile, cap_in, cap_out)
    return _pad_rulebook(rb, cap_tiles, n_in, n_out, cap_in, cap_out)


# --------------------------------------------------------------------------------------------
# Shapes


def shape_signature(batch: SparseBatch) -> tuple:
    """The static shapes that determine one compiled program for this batch."""
    leaves, treedef = jax.tree_util.tree_flatten(batch)
    return (str(treedef),) + tuple(tuple(np.shape(x)) for x in leaves)


def count_shapes(batches: Iterable[SparseBatch]) -> Counter:
    """How many batches fall into each distinct shape signature (= number of compilations)."""
    return Counter(shape_signature(b) for b in batches)


# --------------------------------------------------------------------------------------------
# Equal shapes across devices


def _repad_rulebook(rb: Rulebook, old_in: int, new_in: int, old_out: int, new_out: int,
                    num_tiles: int) -> Rulebook:
    in_rows = np.asarray(rb.in_rows)
    out_rows = np.asarray(rb.out_rows)
    in_rows = np.where(in_rows >= old_in, in_rows - old_in + new_in, in_rows)
    out_rows = np.where(out_rows >= old_out, out_rows - old_out + new_out, out_rows)
    extra = num_tiles - in_rows.shape[0]
    tile = in_rows.shape[1]
    pos = np.arange(tile, dtype=np.int32)
    return Rulebook(
        in_rows=np.concatenate([in_rows, np.broadcast_to(new_in + pos, (extra, tile))]).astype(np.int32),
        out_rows=np.concatenate([out_rows, np.broadcast_to(new_out + pos, (extra, tile))]).astype(np.int32),
        kernel=np.concatenate([np.asarray(rb.kernel), np.zeros(extra, np.int32)]).astype(np.int32))


def _pad_to(a: np.ndarray, n: int, fill) -> np.ndarray:
    a = np.asarray(a)
    if a.shape[0] == n:
        return a
    pad = np.full((n - a.shape[0],) + a.shape[1:], fill, a.dtype)
    return np.concatenate([a, pad])


def repad(batch: SparseBatch, like: SparseBatch, ignore_label: int = 255) -> SparseBatch:
    """Re-pad ``batch`` (NumPy leaves) to the capacities of ``like`` (each at least as large;
    a :class:`~sfpnet_jax.sparse.batch.VoxelBatch` too)."""
    if not hasattr(batch, "levels"):
        return _repad_voxels(batch, like, ignore_label)
    levels = []
    caps = [lv.capacity for lv in batch.levels]
    new_caps = [lv.capacity for lv in like.levels]
    for li, (lv, lk) in enumerate(zip(batch.levels, like.levels)):
        old, new = caps[li], new_caps[li]
        if new < old:
            raise ValueError("repad: target capacity is smaller than the batch's")
        coords = _pad_to(lv.coords, new, 0)
        coords[old:, 0] = -1
        rbs = {k: _repad_rulebook(rb, old, new, old, new, lk.rulebooks[k].in_rows.shape[0])
               for k, rb in lv.rulebooks.items()}
        down = None
        if lv.down is not None:
            down = _repad_rulebook(lv.down, old, new, caps[li + 1], new_caps[li + 1],
                                   lk.down.in_rows.shape[0])
        levels.append(lv.replace(coords=coords, valid=_pad_to(lv.valid, new, False),
                                 sample_id=_pad_to(lv.sample_id, new, batch.num_frames),
                                 rulebooks=rbs, down=down))
    cap0, new0 = caps[0], new_caps[0]
    pv = batch.point_voxel
    if pv is not None:
        pv = np.where(np.asarray(pv) >= cap0, new0, pv)
        pv = _pad_to(pv, like.point_voxel.shape[0], new0)
    ignore = ignore_label
    return batch.replace(
        feats=_pad_to(batch.feats, new0, 0.0),
        labels=None if batch.labels is None else _pad_to(batch.labels, new0, ignore),
        levels=tuple(levels), point_voxel=pv,
        xyz=None if batch.xyz is None else _pad_to(batch.xyz, new0, 0.0),
        point_labels=(None if batch.point_labels is None
                      else _pad_to(batch.point_labels, like.point_labels.shape[0], ignore)),
        point_sample=(None if batch.point_sample is None
                      else _pad_to(batch.point_sample, like.point_sample.shape[0], batch.num_frames)))


def _repad_voxels(batch, like, ignore_label: int):
    """:func:`repad` of a :class:`~sfpnet_jax.sparse.batch.VoxelBatch` (level 0 and points)."""
    old, new = batch.capacity, like.capacity
    if new < old:
        raise ValueError("repad: target capacity is smaller than the batch's")
    rows = batch.point_rows
    if rows is not None:
        rows = _pad_to(np.where(np.asarray(rows) >= old, new, rows), like.point_rows.shape[0], new)
    return batch.replace(
        coords=_pad_to(batch.coords, new, 0), valid=_pad_to(batch.valid, new, False),
        feats=_pad_to(batch.feats, new, 0.0), xyz=_pad_to(batch.xyz, new, 0.0),
        labels=None if batch.labels is None else _pad_to(batch.labels, new, ignore_label),
        point_rows=rows,
        point_labels=(None if batch.point_labels is None
                      else _pad_to(batch.point_labels, like.point_labels.shape[0], ignore_label)),
        point_sample=(None if batch.point_sample is None
                      else _pad_to(batch.point_sample, like.point_sample.shape[0], batch.num_frames)))


def stack_for_devices(batches: Sequence[SparseBatch], ignore_label: int = 255) -> SparseBatch:
    """Per-device batches -> one batch with a leading device axis (shapes equalised by
    re-padding every batch to the element-wise largest capacity)."""
    if len({b.num_frames for b in batches}) != 1:
        raise ValueError("stack_for_devices: every device batch needs the same num_frames")
    if len({jax.tree_util.tree_structure(b) for b in batches}) != 1:
        raise ValueError("stack_for_devices: batches differ in structure")
    template = _max_template(batches)
    padded = [repad(b, template, ignore_label) for b in batches]
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *padded)


def _max_template(batches: Sequence[SparseBatch]) -> SparseBatch:
    """A shape-only stand-in whose capacities are the maxima over ``batches``."""
    def zeros_of_max(*xs):
        shape = tuple(max(s) for s in zip(*(np.shape(x) for x in xs)))
        return np.zeros(shape, np.asarray(xs[0]).dtype)

    return jax.tree_util.tree_map(zeros_of_max, *batches)


class ShapeStabilizer:
    """Re-pads every batch to the element-wise largest capacities seen so far.

    Capacities then only grow, so a training run compiles a few times early on and then never
    again (each new shape costs a full XLA compilation). Deterministic for a fixed batch order.

    ``agree``: returns the template to use given this process's (e.g.
    ``sfpnet_jax.train.parallel.agree_shapes``: the maximum over processes, so every process
    pads its part of a batch to the same shapes). It is a collective that waits for every
    process, so :meth:`stabilized` calls it once per window of ``agree_every`` batches (default:
    the warm-up length), read ahead and observed first, not once per batch: each process's
    template then covers its whole window, and every process pads that window to the same
    shapes. Called directly, the stabilizer agrees on each batch.
    """

    def __init__(self, ignore_label: int = 255, agree=None, agree_every: int | None = None):
        self.template: SparseBatch | None = None
        self.ignore_label = ignore_label
        self.signatures: set = set()
        self.agree = agree
        self.agree_every = agree_every
        self.agreements = 0               # calls of ``agree`` so far
        self._restored: dict | None = None  # saved shapes, applied at the next observed batch

    def state_dict(self) -> dict | None:
        """The template's shapes as JSON-able data (saved with a checkpoint, so that a resumed
        run pads exactly as the interrupted one did: see :meth:`load_state_dict`)."""
        if self.template is None:
            return self._restored
        leaves, treedef = jax.tree_util.tree_flatten(self.template)
        return {"structure": str(treedef), "shapes": [list(np.shape(x)) for x in leaves]}

    def load_state_dict(self, saved: dict | None) -> None:
        """Continue from :meth:`state_dict`'s shapes. The template is rebuilt at the next
        observed batch (the shapes only fit batches of the same structure)."""
        self._restored = dict(saved) if saved else None

    @property
    def restored(self) -> bool:
        """Whether a saved template is (or is about to be) in use."""
        return self._restored is not None

    def observe(self, batch: SparseBatch) -> None:
        """Grow the template to cover ``batch``."""
        if self._restored is not None:
            self._apply_restored(batch)
        if self.template is None or jax.tree_util.tree_structure(batch) != jax.tree_util.tree_structure(self.template):
            self.template = _max_template([batch])
        else:
            self.template = _max_template([self.template, batch])

    def _apply_restored(self, batch: SparseBatch) -> None:
        saved, self._restored = self._restored, None
        leaves, treedef = jax.tree_util.tree_flatten(batch)
        shapes = [tuple(s) for s in saved.get("shapes", ())]
        if saved.get("structure") != str(treedef) or len(shapes) != len(leaves) or any(
                len(s) != np.ndim(x) for s, x in zip(shapes, leaves)):
            raise ValueError("ShapeStabilizer: the saved padded shapes are of another batch structure "
                             "(another model or config?)")
        self.template = jax.tree_util.tree_unflatten(
            treedef, [np.zeros(s, np.asarray(x).dtype) for s, x in zip(shapes, leaves)])

    def _agree(self) -> None:
        if self.agree is not None:
            self.template = self.agree(self.template)
            self.agreements += 1

    def stabilized(self, batches: Iterable, warmup: int = 0, limit: int | None = None,
                   position: int = 0) -> Iterator:
        """Yield ``batches`` re-padded; the first ``warmup`` are read ahead to size the
        template, so that the common case compiles once. With ``agree``, batches are read in
        windows (the first ``warmup`` long, then ``agree_every``, default ``max(warmup, 1)``)
        and the template is agreed once per window; ``limit``: the number of batches that will
        be used (a window never reads past it, so batches nobody takes cannot grow the shapes
        and cost a compilation).

        ``position``: the run's index of the first batch (its start step). Windows are aligned
        to positions counted from 0, and a resumed run that restored the template of the
        interrupted one (:meth:`load_state_dict`) reads nothing ahead outside that alignment:
        the saved template already covers the window it was sized on, so the resumed run pads
        every batch exactly as the uninterrupted run would have."""
        it = iter(batches)
        position = int(position)
        if self.agree is None:
            ahead = 0 if self.restored else int(warmup)   # restored: it covers the read-ahead
            head = list(itertools.islice(it, ahead))
            for b in head:
                self.observe(b[0] if isinstance(b, tuple) else b)
            for item in itertools.chain(head, it):
                yield self._stabilize_item(item, agree=False)
            return
        every = max(1, int(self.agree_every or warmup or 1))
        first = int(warmup) or every
        if position < first:
            size = first - position
        else:
            size = every - (position - first) % every
        if position and not self.restored:
            size = first                  # no saved template: a fresh window from here
        left = math.inf if limit is None else int(limit)
        while left > 0:
            window = list(itertools.islice(it, int(min(size, left))))
            if not window:
                return
            left -= len(window)
            for b in window:
                self.observe(b[0] if isinstance(b, tuple) else b)
            self._agree()
            for item in window:
                yield self._stabilize_item(item, agree=False)
            size = every

    def _stabilize_item(self, item, agree: bool):
        if isinstance(item, tuple):
            return (self._pad(item[0], agree),) + tuple(item[1:])
        return self._pad(item, agree)

    def __call__(self, batch: SparseBatch) -> SparseBatch:
        return self._pad(batch, agree=True)

    def _pad(self, batch: SparseBatch, agree: bool) -> SparseBatch:
        self.observe(batch)
        if agree:
            self._agree()
        stacked = batch.feats.ndim == 3      # batches with a leading device axis
        if stacked:
            per_dev = [jax.tree_util.tree_map(lambda x, i=i: np.asarray(x)[i], batch)
                       for i in range(batch.feats.shape[0])]
            like = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], self.template)
            out = jax.tree_util.tree_map(lambda *xs: np.stack(xs),
                                         *[repad(b, like, self.ignore_label) for b in per_dev])
        else:
            out = repad(batch, self.template, self.ignore_label)
        self.signatures.add(shape_signature(out))
        return out

    @property
    def num_shapes(self) -> int:
        """Distinct shapes handed out so far (= compilations of a jitted step)."""
        return len(self.signatures)

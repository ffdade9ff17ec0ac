"""Shared data-layer interface: dataset info, frames, label tables, errors.

Host-side NumPy only (no JAX). Every reader in this package returns
:class:`Frame` objects through a :class:`LidarDataset` subclass.

Conventions
-----------
* ``Frame.points`` is float32 ``[P, C]`` with ``C == info.num_input_channels``:
  columns 0..2 are x, y, z in metres in the sensor frame, the remaining
  ``C - 3`` columns are the per-point features chosen by the reader's
  ``feature_columns`` argument (``info.feature_names``). A dataset fed with
  xyz only (S.MID) has ``C == 3``.
* ``Frame.labels`` is int32 ``[P]`` with values in ``[0, num_classes)`` or
  ``IGNORE_LABEL`` (255); ``None`` for splits without labels (test).
* Bad input raises :class:`DatasetError` (a ``ValueError``) naming the file.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from typing import Iterator, Mapping, Sequence

import numpy as np

from sfpnet_jax.errors import UserInputError

from .palette import default_palette  # noqa: F401  (re-exported: data.base.default_palette)

IGNORE_LABEL = 255

LIDAR_KINDS = ("spinning", "solid_state", "hybrid_solid")


class DatasetError(UserInputError):
    """Bad or missing dataset input. The message names the file or frame."""


# --------------------------------------------------------------------------
# Dataset description
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
    """Static description of a dataset (what the model needs to know).

    Attributes:
      name: registry name, e.g. ``'semantickitti'``.
      class_names: names of the trained classes, index == label value.
      ignore_label: label value of ignored points (always 255 here).
      num_input_channels: number of columns of ``Frame.points`` that the model
        is fed, xyz included (4 for xyz+remission, 3 for xyz only).
      lidar_kind: ``'spinning' | 'solid_state' | 'hybrid_solid'``.
      voxel_size: default voxel edge in metres (configs may override).
      palette: one RGB (0..255) triple per class, for rendering.
      feature_names: names of the feature columns after xyz.
    """

    name: str
    class_names: tuple[str, ...]
    ignore_label: int
    num_input_channels: int
    lidar_kind: str
    voxel_size: float
    palette: tuple[tuple[int, int, int], ...] = ()
    feature_names: tuple[str, ...] = ()

    def __post_init__(self):
        if self.lidar_kind not in LIDAR_KINDS:
            raise ValueError(f"lidar_kind must be one of {LIDAR_KINDS}, got {self.lidar_kind!r}")
        if self.palette and len(self.palette) != len(self.class_names):
            raise ValueError("palette needs one colour per class")
        if self.num_input_channels != 3 + len(self.feature_names):
            raise ValueError(
                f"num_input_channels={self.num_input_channels} but feature_names="
                f"{self.feature_names} (+3 for xyz)"
            )

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def num_features(self) -> int:
        """Number of feature columns after xyz."""
        return self.num_input_channels - 3

    def with_features(self, feature_names: Sequence[str]) -> "DatasetInfo":
        feature_names = tuple(feature_names)
        return dataclasses.replace(
            self, feature_names=feature_names, num_input_channels=3 + len(feature_names)
        )


# --------------------------------------------------------------------------
# Label tables (raw id -> class index, and the inverse for submissions)
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LabelEntry:
    """One raw label id of a dataset.

    ``cls`` is the trained class name, or None for "ignore". ``canonical``
    marks the raw id written back for that class by ``LabelTable.to_raw``
    (exactly one per class).
    """

    raw_id: int
    raw_name: str
    cls: str | None
    canonical: bool = False


class LabelTable:
    """Raw dataset label ids <-> trained class indices, in one table.

    ``to_class`` maps raw ids to ``[0, num_classes)`` or ``ignore_label`` and
    raises :class:`DatasetError` on any raw id not in the table.
    ``to_raw`` is the inverse learning map (class index -> canonical raw id),
    used to write benchmark submissions.
    """

    def __init__(
        self,
        class_names: Sequence[str],
        entries: Sequence[LabelEntry],
        ignore_label: int = IGNORE_LABEL,
    ):
        self.class_names = tuple(class_names)
        self.entries = tuple(entries)
        self.ignore_label = int(ignore_label)
        index = {n: i for i, n in enumerate(self.class_names)}
        if len(index) != len(self.class_names):
            raise ValueError("duplicate class names")
        ids = [e.raw_id for e in self.entries]
        if len(set(ids)) != len(ids):
            raise ValueError("duplicate raw ids in label table")
        if min(ids) < 0:
            raise ValueError("raw ids must be >= 0")
        self._lut = np.full(max(ids) + 1, -1, dtype=np.int32)
        inv = np.full(len(self.class_names), -1, dtype=np.int64)
        for e in self.entries:
            if e.cls is None:
                self._lut[e.raw_id] = self.ignore_label
                continue
            if e.cls not in index:
                raise ValueError(f"label table entry {e} names unknown class {e.cls!r}")
            self._lut[e.raw_id] = index[e.cls]
            if e.canonical:
                if inv[index[e.cls]] >= 0:
                    raise ValueError(f"two canonical raw ids for class {e.cls!r}")
                inv[index[e.cls]] = e.raw_id
        # Classes without an explicit canonical entry: first raw id mapping to it.
        for e in self.entries:
            if e.cls is not None and inv[index[e.cls]] < 0:
                inv[index[e.cls]] = e.raw_id
        missing = [self.class_names[i] for i in np.flatnonzero(inv < 0)]
        if missing:
            raise ValueError(f"classes without any raw id: {missing}")
        self._inv = inv
        self.ignore_raw_id = next((e.raw_id for e in self.entries if e.cls is None), 0)

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def learning_map(self) -> dict[int, int]:
        """raw id -> class index (or ignore_label)."""
        return {e.raw_id: int(self._lut[e.raw_id]) for e in self.entries}

    @property
    def learning_map_inv(self) -> dict[int, int]:
        """class index -> canonical raw id."""
        return {i: int(r) for i, r in enumerate(self._inv)}

    def to_class(self, raw: np.ndarray, source: str = "<labels>") -> np.ndarray:
        raw = np.asarray(raw).astype(np.int64, copy=False)
        if raw.size == 0:
            return np.zeros(0, np.int32)
        in_range = (raw >= 0) & (raw < self._lut.size)
        if in_range.all():
            out = self._lut[raw]
            bad = out < 0
            if not bad.any():
                return out.astype(np.int32, copy=False)
        else:
            bad = ~in_range | (self._lut[np.where(in_range, raw, 0)] < 0)
        ids, counts = np.unique(raw[bad], return_counts=True)
        shown = ", ".join(f"{i} (x{c})" for i, c in zip(ids[:10], counts[:10]))
        raise DatasetError(
            f"{source}: unknown raw label id(s) {shown}"
            + (" ..." if ids.size > 10 else "")
            + f"; known ids: {sorted(e.raw_id for e in self.entries)}"
        )

    def to_raw(self, labels: np.ndarray) -> np.ndarray:
        """Class indices (ignore_label allowed) -> raw ids (uint32)."""
        labels = np.asarray(labels).astype(np.int64, copy=False)
        out = np.full(labels.shape, self.ignore_raw_id, dtype=np.int64)
        ok = labels != self.ignore_label
        if ok.any():
            li = labels[ok]
            if li.min() < 0 or li.max() >= self.num_classes:
                raise ValueError(f"labels out of range [0, {self.num_classes})")
            out[ok] = self._inv[li]
        return out.astype(np.uint32)

    def to_json(self) -> dict:
        return {
            "class_names": list(self.class_names),
            "ignore_label": self.ignore_label,
            "entries": [dataclasses.asdict(e) for e in self.entries],
        }

    @classmethod
    def from_json(cls, d: Mapping) -> "LabelTable":
        return cls(
            d["class_names"],
            [LabelEntry(**e) for e in d["entries"]],
            d.get("ignore_label", IGNORE_LABEL),
        )


# --------------------------------------------------------------------------
# Frames and datasets
# --------------------------------------------------------------------------


@dataclasses.dataclass
class Frame:
    """One LiDAR frame.

    points: float32 [P, 3+F] (x, y, z, then features); labels: int32 [P] or
    None (test split); frame_id: e.g. 'seq08/000123'; path: the source file.
    """

    points: np.ndarray
    labels: np.ndarray | None
    frame_id: str
    path: str

    def __post_init__(self):
        if self.labels is not None and self.labels.shape[0] != self.points.shape[0]:
            raise DatasetError(
                f"{self.path}: {self.points.shape[0]} points but {self.labels.shape[0]} labels"
            )

    @property
    def xyz(self) -> np.ndarray:
        return self.points[:, :3]

    @property
    def features(self) -> np.ndarray:
        return self.points[:, 3:]

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])


ON_BAD_FRAME = ("raise", "skip")


class LidarDataset(Sequence):
    """Random-access sequence of :class:`Frame` (one file read per call).

    Subclasses fill ``self._items`` (one opaque item per frame),
    ``self.frame_ids`` (same length) and implement ``_load(item) -> Frame``
    and, optionally, ``_precheck(item) -> reason | None`` (cheap checks
    from file sizes only).

    Bad frames (``on_bad_frame``):
      * ``'raise'`` (default): reading a bad frame raises :class:`DatasetError`.
      * ``'skip'``: at construction, frames failing the cheap size checks
        (truncated file, label/scan length mismatch, empty file) are dropped;
        a frame that fails on reading (e.g. unknown raw label id) is replaced
        by the next good frame (cyclically). Every skipped frame is appended
        once to ``self.skipped`` as ``(path, reason)``. If every frame is
        bad, ``DatasetError`` is raised.
    """

    info: DatasetInfo
    split: str

    def __init__(self, split: str, on_bad_frame: str = "raise"):
        if on_bad_frame not in ON_BAD_FRAME:
            raise ValueError(f"on_bad_frame must be one of {ON_BAD_FRAME}, got {on_bad_frame!r}")
        self.split = split
        self.on_bad_frame = on_bad_frame
        self.skipped: list[tuple[str, str]] = []
        self._bad: set[int] = set()
        self._items: list = []
        self.frame_ids: list[str] = []

    # -- to implement -----------------------------------------------------
    def _load(self, item) -> Frame:  # pragma: no cover - abstract
        raise NotImplementedError

    def _precheck(self, item) -> tuple[str, str] | None:
        """Cheap check (stat only). Returns (path, reason) if bad."""
        return None

    def _item_path(self, item) -> str:
        return str(item)

    # -- shared -----------------------------------------------------------
    def _finalize_index(self):
        """Apply the skip policy's cheap pre-checks; call after indexing."""
        if len(self._items) != len(self.frame_ids):
            raise AssertionError("items / frame_ids length mismatch")
        if self.on_bad_frame == "skip":
            keep_items, keep_ids = [], []
            for item, fid in zip(self._items, self.frame_ids):
                bad = self._precheck(item)
                if bad is None:
                    keep_items.append(item)
                    keep_ids.append(fid)
                else:
                    self.skipped.append(bad)
            self._items, self.frame_ids = keep_items, keep_ids
            if self.skipped:
                warnings.warn(
                    f"{type(self).__name__}({self.split}): skipped {len(self.skipped)} bad frame(s); "
                    f"first: {self.skipped[0][0]}: {self.skipped[0][1]}",
                    stacklevel=3,
                )
            if not self._items:
                raise DatasetError(
                    f"{type(self).__name__}({self.split}): every frame is bad; "
                    f"e.g. {self.skipped[0] if self.skipped else '?'}"
                )

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        n = len(self)
        i = int(i)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame index {i} out of range for {n} frames")
        if self.on_bad_frame == "raise":
            return self._load(self._items[i])
        for k in range(n):
            j = (i + k) % n
            if j in self._bad:
                continue
            try:
                return self._load(self._items[j])
            except DatasetError as e:
                self._bad.add(j)
                self.skipped.append((self._item_path(self._items[j]), str(e)))
        raise DatasetError(f"{type(self).__name__}({self.split}): every frame is bad")

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"{type(self).__name__}(split={self.split!r}, frames={len(self)})"


# --------------------------------------------------------------------------
# Helpers shared by the readers
# --------------------------------------------------------------------------


def layout_error(what: str, root: str, layout: str, hint: str = "") -> DatasetError:
    """DatasetError whose message shows the expected folder layout."""
    msg = f"{what}\n  given root: {os.path.abspath(root) if root else root!r}\nExpected layout:\n{layout.rstrip()}\n"
    if hint:
        msg += hint.rstrip() + "\n"
    return DatasetError(msg)


def read_records(path: str, dtype, width: int, what: str = "scan") -> np.ndarray:
    """Read a flat binary file of ``width`` values per record, checked."""
    itemsize = np.dtype(dtype).itemsize
    try:
        size = os.path.getsize(path)
    except OSError as e:
        raise DatasetError(f"{path}: cannot read {what}: {e}") from e
    rec = itemsize * width
    if size % rec:
        raise DatasetError(
            f"{path}: truncated or corrupt {what}: {size} bytes is not a multiple of the "
            f"{rec}-byte record ({width} x {np.dtype(dtype).name})"
        )
    if size == 0:
        raise DatasetError(f"{path}: empty {what} (0 points)")
    data = np.fromfile(path, dtype=dtype)
    return data.reshape(-1, width) if width > 1 else data


def records_in(path: str, itemsize: int) -> tuple[int | None, str | None]:
    """(number of records, problem) from the file size only."""
    try:
        size = os.path.getsize(path)
    except OSError as e:
        return None, f"cannot stat: {e}"
    if size == 0:
        return 0, "empty file"
    if size % itemsize:
        return None, f"{size} bytes is not a multiple of the {itemsize}-byte record"
    return size // itemsize, None


def count_voxels(xyz: np.ndarray, voxel_size: float) -> int:
    """Number of distinct ``floor(xyz / voxel_size)`` cells (vectorised)."""
    if xyz.shape[0] == 0:
        return 0
    c = np.floor(np.asarray(xyz, np.float64)[:, :3] / float(voxel_size)).astype(np.int64)
    c -= c.min(axis=0)
    d = c.max(axis=0) + 1
    if float(d[0]) * float(d[1]) * float(d[2]) < 2**62:
        key = (c[:, 0] * d[1] + c[:, 1]) * d[2] + c[:, 2]
        return int(np.unique(key).size)
    return int(np.unique(c, axis=0).shape[0])


def select_features(
    data: np.ndarray, available: Sequence[str], wanted: Sequence[str], path: str
) -> np.ndarray:
    """[P, K] raw records (x,y,z,...) -> float32 [P, 3+len(wanted)]."""
    cols = [0, 1, 2]
    for w in wanted:
        if w not in available:
            raise DatasetError(f"{path}: unknown feature column {w!r}; available: {tuple(available)}")
        cols.append(list(available).index(w))
    return np.ascontiguousarray(data[:, cols], dtype=np.float32)


def check_feature_columns(wanted: Sequence[str], available: Sequence[str], dataset: str) -> tuple[str, ...]:
    wanted = tuple(wanted)
    for w in wanted:
        if w not in available or w in ("x", "y", "z"):
            raise ValueError(
                f"{dataset}: feature column {w!r} not available; choose from "
                f"{tuple(a for a in available if a not in ('x', 'y', 'z'))}"
            )
    return wanted

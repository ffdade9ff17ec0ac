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
import hashlib
import json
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


def check_on_bad_frame(value: str, where: str = "on_bad_frame") -> str:
    """``value`` if it is one of :data:`ON_BAD_FRAME`, else a :class:`DatasetError` naming ``where``."""
    if value not in ON_BAD_FRAME:
        raise DatasetError(f"{where}={value!r}: expected one of {', '.join(map(repr, ON_BAD_FRAME))}")
    return value


@dataclasses.dataclass(frozen=True)
class BadFrame:
    """What :meth:`LidarDataset.read` returns for a frame that does not read back under
    ``on_bad_frame='skip'``: the frame's index, its file and why. Small and picklable, so a
    grain worker process can hand it to the parent, which counts it (:class:`SkipLog`)."""

    index: int
    path: str
    reason: str


class SkipLog:
    """The frames a command skipped, each counted once (by path), in the order first seen.

    Seeded with the frames a dataset dropped when it was indexed (``dataset.skipped``: the
    cheap size checks, run in the parent), then fed by the input pipeline with the
    :class:`BadFrame` s that the worker processes met on reading. ``summary()`` is the line
    every command prints at its end."""

    def __init__(self, initial: Sequence[tuple[str, str]] = ()):
        self._entries: dict[str, str] = {}
        for path, reason in initial:
            self.add(path, reason)

    @classmethod
    def of(cls, *datasets) -> "SkipLog":
        """A log seeded with the index-time skips of ``datasets`` (objects without a
        ``skipped`` list contribute nothing)."""
        log = cls()
        for ds in datasets:
            for path, reason in getattr(ds, "skipped", None) or ():
                log.add(path, reason)
        return log

    def add(self, path: str, reason: str) -> None:
        self._entries.setdefault(str(path), str(reason))

    def add_bad(self, bad: "BadFrame") -> None:
        self.add(bad.path, bad.reason)

    @property
    def entries(self) -> list[tuple[str, str]]:
        """``(path, reason)`` per skipped frame."""
        return list(self._entries.items())

    def __len__(self) -> int:
        return len(self._entries)

    def __bool__(self) -> bool:
        return bool(self._entries)

    def summary(self, show: int = 3) -> str:
        """``'skipped 0 bad frames'`` or ``'skipped N bad frame(s): PATH (reason); ...'``
        (the first ``show`` by path, reasons cut to one line, without the path they start with)."""
        if not self._entries:
            return "skipped 0 bad frames"
        items = [f"{p} ({_short_reason(p, r)})" for p, r in list(self._entries.items())[:show]]
        more = len(self._entries) - len(items)
        return (f"skipped {len(self._entries)} bad frame(s): " + "; ".join(items)
                + (f"; and {more} more" if more > 0 else ""))


def _short_reason(path: str, reason: str) -> str:
    """``reason``'s first line, at most 160 characters, less a leading ``'PATH: '`` (the
    readers' errors name the file, which the summary already shows)."""
    r = reason.strip()
    if r.startswith(path + ": "):
        r = r[len(path) + 2:]
    return r.splitlines()[0][:160] if r else "?"


class LidarDataset(Sequence):
    """Random-access sequence of :class:`Frame` (one file read per call).

    Subclasses fill ``self._items`` (one opaque item per frame),
    ``self.frame_ids`` (same length) and implement ``_load(item) -> Frame``
    and, optionally, ``_precheck(item) -> reason | None`` (cheap checks
    from file sizes only).

    ``dataset[i]`` is always frame ``i`` or a :class:`DatasetError` naming its file: it never
    returns another frame's data. Bad frames (``on_bad_frame``) apply to :meth:`read`, which
    the input pipeline uses:
      * ``'raise'`` (default): reading a bad frame raises :class:`DatasetError`.
      * ``'skip'``: at construction, frames failing the cheap size checks
        (truncated file, label/scan length mismatch, empty file) are dropped from the index
        and listed once in ``self.skipped`` as ``(path, reason)``; a frame that fails on
        reading (e.g. an unknown raw label id) makes :meth:`read` return a :class:`BadFrame`
        instead, which the pipeline drops from its batch and reports to the parent
        (:class:`SkipLog`). If every frame fails the cheap checks, :class:`DatasetError` is
        raised.

    A frame with a NaN/inf coordinate or feature is a bad frame of :meth:`read` under either
    policy (``dataset[i]`` returns it as it is).
    """

    info: DatasetInfo
    split: str

    def __init__(self, split: str, on_bad_frame: str = "raise"):
        self.split = split
        self.on_bad_frame = check_on_bad_frame(on_bad_frame, f"{type(self).__name__}: on_bad_frame")
        self.skipped: list[tuple[str, str]] = []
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

    def _item_files(self, item) -> list[str]:
        """The files frame ``item`` is read from (default: its path and every string of a tuple
        item that names a file); the :meth:`fingerprint` stats them."""
        files = [self._item_path(item)]
        if isinstance(item, tuple):
            files += [x for x in item if isinstance(x, str) and x not in files and os.path.isfile(x)]
        return files

    # -- shared -----------------------------------------------------------
    def fingerprint(self) -> str:
        """A hex digest that changes when the split's data may have changed: the reader, the
        split, the classes and label table, and every frame's files with their sizes and
        modification times (stat only, no file is read). Keys caches of what is computed from
        the whole split (e.g. the class-frequency weights)."""
        table = getattr(self, "label_table", None)
        files = []
        for item in self._items:
            for path in self._item_files(item):
                try:
                    st = os.stat(path)
                    files.append((path, st.st_size, st.st_mtime_ns))
                except OSError:
                    files.append((path, -1, -1))
        desc = {"reader": f"{type(self).__module__}.{type(self).__qualname__}", "split": self.split,
                "classes": list(self.info.class_names), "ignore": self.info.ignore_label,
                "table": table.to_json() if hasattr(table, "to_json") else None,
                "on_bad_frame": self.on_bad_frame, "files": files}
        return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()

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

    def _index(self, i) -> int:
        n = len(self)
        i = int(i)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame index {i} out of range for {n} frames")
        return i

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        return self._load(self._items[self._index(i)])

    def read(self, i: int, *, finite: bool = True) -> "Frame | BadFrame":
        """Frame ``i`` under the ``on_bad_frame`` policy: with ``'skip'`` a frame that does not
        read back is a :class:`BadFrame` (its own index, file and reason), never another
        frame; with ``'raise'`` its :class:`DatasetError`.

        With ``finite`` (the default; what training, evaluation, prediction and export read) a
        frame with a NaN/inf coordinate or feature is a bad frame too (:func:`nonfinite_problem`):
        it would stop the voxelizer in a worker process, or turn the loss or the logits into NaN.
        ``finite=False`` returns such a frame as it is (``inspect_data`` counts its points)."""
        i = self._index(i)
        item = self._items[i]
        try:
            frame = self._load(item)
            problem = nonfinite_problem(frame.points, self.info.feature_names) if finite else None
            if problem:
                raise DatasetError(f"{frame.path or self._item_path(item)}: frame {frame.frame_id}: {problem}")
        except DatasetError as e:
            if self.on_bad_frame == "raise":
                raise
            return BadFrame(i, self._item_path(item), str(e))
        return frame

    # -- predictions: each reader writes them in its benchmark's layout (docs/datasets.md) ----
    def prediction_path(self, out_root: str, frame_id: str) -> str:  # pragma: no cover - abstract
        """Where :meth:`write_prediction` writes frame ``frame_id``'s predictions."""
        raise NotImplementedError(f"{type(self).__name__} writes no predictions")

    def write_prediction(self, out_root: str, frame_id: str, labels: np.ndarray) -> str:  # pragma: no cover
        """Write frame ``frame_id``'s per-point class predictions (int, ``[0, num_classes)``)
        under ``out_root`` in the dataset's layout; returns the file written."""
        raise NotImplementedError(f"{type(self).__name__} writes no predictions")

    def finish_predictions(self, out_root: str) -> list[str]:
        """Write what a submission needs beside the per-frame files (e.g. nuScenes'
        ``submission.json``), once after the last frame; returns the files written."""
        return []

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"{type(self).__name__}(split={self.split!r}, frames={len(self)})"


# --------------------------------------------------------------------------
# Helpers shared by the readers
# --------------------------------------------------------------------------


def nonfinite_problem(points: np.ndarray, feature_names: Sequence[str] = ()) -> str | None:
    """Why ``points`` ([P, 3+F]) cannot be fed to the model, or None: the number of points with a
    NaN/inf coordinate and, per feature column (named by ``feature_names``), with a NaN/inf
    value, each with its first row. One vectorised pass; None for an all-finite frame."""
    finite = np.isfinite(points)
    if finite.all():
        return None
    parts = []
    bad_xyz = ~finite[:, :3].all(axis=1)
    if bad_xyz.any():
        parts.append(f"{int(bad_xyz.sum())} point(s) have NaN/inf coordinates "
                     f"(first at row {int(np.flatnonzero(bad_xyz)[0])})")
    for c in range(3, points.shape[1]):
        bad = ~finite[:, c]
        if bad.any():
            name = feature_names[c - 3] if c - 3 < len(feature_names) else f"column {c}"
            parts.append(f"{int(bad.sum())} point(s) have a NaN/inf feature {name!r} "
                         f"(first at row {int(np.flatnonzero(bad)[0])})")
    return "; ".join(parts)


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

"""SemanticKITTI reader (and the generic KITTI-layout reader it is built on).

Native layout, exactly as downloaded (``data_odometry_velodyne.zip`` +
``data_odometry_labels.zip`` unpacked into the same folder)::

    ROOT/
    └── sequences/
        ├── 00/
        │   ├── velodyne/000000.bin   float32 [P,4]: x, y, z, remission
        │   └── labels/000000.label   uint32 [P]: semantic id (low 16 bits) | instance << 16
        ├── ...
        └── 21/                       (test sequences 11-21 have no labels/)

Splits: train = 00-07, 09, 10; val = 08; test = 11-21 (no labels);
``'trainval'`` = train + val; ``'all'`` = every labelled frame under ROOT.

Labels go through the standard ``learning_map`` of ``semantic-kitti.yaml``
(moving classes 252-259 folded into their static counterparts; unlabeled,
outlier, other-structure, other-object -> ignore 255); class index =
learning index - 1. :data:`SEMANTICKITTI_TABLE` holds both the map and the
inverse map (class index -> raw id) used by :meth:`write_prediction` to write
benchmark submissions.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from .base import (
    IGNORE_LABEL,
    DatasetError,
    DatasetInfo,
    Frame,
    LabelEntry,
    LabelTable,
    LidarDataset,
    check_feature_columns,
    layout_error,
    read_records,
    records_in,
    select_features,
)
from .palette import default_palette

SEMANTICKITTI_CLASSES = (
    "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
    "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)

_E = LabelEntry
# raw id, raw name, trained class (None = ignore), canonical (= inverse map target)
SEMANTICKITTI_TABLE = LabelTable(
    SEMANTICKITTI_CLASSES,
    [
        _E(0, "unlabeled", None),
        _E(1, "outlier", None),
        _E(10, "car", "car", True),
        _E(11, "bicycle", "bicycle", True),
        _E(13, "bus", "other-vehicle"),
        _E(15, "motorcycle", "motorcycle", True),
        _E(16, "on-rails", "other-vehicle"),
        _E(18, "truck", "truck", True),
        _E(20, "other-vehicle", "other-vehicle", True),
        _E(30, "person", "person", True),
        _E(31, "bicyclist", "bicyclist", True),
        _E(32, "motorcyclist", "motorcyclist", True),
        _E(40, "road", "road", True),
        _E(44, "parking", "parking", True),
        _E(48, "sidewalk", "sidewalk", True),
        _E(49, "other-ground", "other-ground", True),
        _E(50, "building", "building", True),
        _E(51, "fence", "fence", True),
        _E(52, "other-structure", None),
        _E(60, "lane-marking", "road"),
        _E(70, "vegetation", "vegetation", True),
        _E(71, "trunk", "trunk", True),
        _E(72, "terrain", "terrain", True),
        _E(80, "pole", "pole", True),
        _E(81, "traffic-sign", "traffic-sign", True),
        _E(99, "other-object", None),
        _E(252, "moving-car", "car"),
        _E(253, "moving-bicyclist", "bicyclist"),
        _E(254, "moving-person", "person"),
        _E(255, "moving-motorcyclist", "motorcyclist"),
        _E(256, "moving-on-rails", "other-vehicle"),
        _E(257, "moving-bus", "other-vehicle"),
        _E(258, "moving-truck", "truck"),
        _E(259, "moving-other-vehicle", "other-vehicle"),
    ],
)

SEMANTICKITTI_SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"),
    "val": ("08",),
    "test": tuple(f"{i:02d}" for i in range(11, 22)),
}
SEMANTICKITTI_SPLITS["trainval"] = SEMANTICKITTI_SPLITS["train"] + SEMANTICKITTI_SPLITS["val"]

SEMANTICKITTI_INFO = DatasetInfo(
    name="semantickitti",
    class_names=SEMANTICKITTI_CLASSES,
    ignore_label=IGNORE_LABEL,
    num_input_channels=4,
    lidar_kind="spinning",
    voxel_size=0.05,
    palette=default_palette(SEMANTICKITTI_CLASSES),
    feature_names=("remission",),
)

SEMANTICKITTI_LAYOUT = """\
  ROOT/
  └── sequences/
      ├── 00/
      │   ├── velodyne/
      │   │   ├── 000000.bin     float32 x,y,z,remission per point
      │   │   └── ...
      │   └── labels/
      │       ├── 000000.label   uint32 per point: semantic (low 16 bits) | instance << 16
      │       └── ...
      ├── ...                    train: 00-07, 09, 10   val: 08
      └── 21/                    test: 11-21 (velodyne/ only, no labels/)
"""


class KittiLayoutDataset(LidarDataset):
    """Reader for any dataset stored in the SemanticKITTI folder layout.

    ``ROOT/sequences/<seq>/<scan_dir>/<stem>.bin`` (float32 records of
    ``record_fields``) and ``ROOT/sequences/<seq>/labels/<stem>.label``
    (uint32, low 16 bits = raw semantic id, mapped by ``label_table``).

    ``splits`` maps split name -> sequence names; the special split
    ``'all'`` takes every sequence under ROOT that has a ``labels/`` folder.
    Splits named in ``unlabelled_splits`` read labels only if present
    (``Frame.labels`` is None otherwise); other splits require them.
    """

    record_fields: tuple[str, ...] = ("x", "y", "z", "remission")
    scan_dir: str = "velodyne"
    dataset_name: str = "KITTI-layout"

    def __init__(
        self,
        root: str,
        split: str,
        *,
        info: DatasetInfo,
        label_table: LabelTable,
        splits: Mapping[str, Sequence[str]],
        layout: str,
        feature_columns: Sequence[str] | None = None,
        unlabelled_splits: Sequence[str] = ("test",),
        on_bad_frame: str = "raise",
    ):
        super().__init__(split, on_bad_frame)
        self.root = root
        self.label_table = label_table
        self.layout = layout
        if feature_columns is None:
            feature_columns = info.feature_names
        self.feature_columns = check_feature_columns(feature_columns, self.record_fields, self.dataset_name)
        self.info = info.with_features(self.feature_columns)
        if split != "all" and split not in splits:
            raise ValueError(
                f"{self.dataset_name}: unknown split {split!r}; choose from {sorted(splits) + ['all']}"
            )
        self.seq_root = self._find_sequences_dir(root)
        present = sorted(
            d for d in os.listdir(self.seq_root) if os.path.isdir(os.path.join(self.seq_root, d))
        )
        labelled = split not in unlabelled_splits
        if split == "all":
            seqs = [s for s in present if os.path.isdir(os.path.join(self.seq_root, s, "labels"))]
        else:
            seqs = [s for s in splits[split] if s in present]
        self.sequences = tuple(seqs)
        self.missing_sequences = tuple(s for s in splits.get(split, ()) if s not in present)
        for seq in seqs:
            sdir = os.path.join(self.seq_root, seq)
            scan_dir = os.path.join(sdir, self.scan_dir)
            label_dir = os.path.join(sdir, "labels")
            if not os.path.isdir(scan_dir):
                raise layout_error(
                    f"{self.dataset_name}: sequence folder {sdir} has no '{self.scan_dir}/' folder",
                    root, layout,
                )
            has_labels = os.path.isdir(label_dir)
            if labelled and not has_labels:
                raise layout_error(
                    f"{self.dataset_name}: split {split!r} needs labels but {label_dir} does not exist",
                    root, layout,
                )
            stems = sorted(f[:-4] for f in os.listdir(scan_dir) if f.endswith(".bin"))
            for stem in stems:
                lab = os.path.join(label_dir, stem + ".label") if has_labels else None
                self._items.append((seq, stem, os.path.join(scan_dir, stem + ".bin"), lab))
                self.frame_ids.append(f"seq{seq}/{stem}")
        if not self._items:
            want = "sequences with labels/" if split == "all" else f"sequences {list(splits[split])}"
            raise layout_error(
                f"{self.dataset_name}: no frames for split {split!r} under {self.seq_root} "
                f"(expected {want}; found sequence folders {present})",
                root, layout,
            )
        self._finalize_index()

    # -- layout -------------------------------------------------------------
    def _find_sequences_dir(self, root: str) -> str:
        if not root or not os.path.isdir(root):
            raise layout_error(
                f"{self.dataset_name}: data root {root!r} does not exist or is not a folder",
                root or "", self.layout,
            )
        seq_root = os.path.join(root, "sequences")
        if os.path.isdir(seq_root):
            return seq_root
        # The 'sequences' folder itself was passed.
        subs = [d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d, self.scan_dir))]
        if subs:
            return root
        hint = ""
        for cand in ("dataset", "SemanticKITTI", "semantickitti", "data"):
            if os.path.isdir(os.path.join(root, cand, "sequences")):
                hint = (f"Hint: found {os.path.join(root, cand, 'sequences')}; "
                        f"pass {os.path.join(root, cand)} as the root.")
        raise layout_error(
            f"{self.dataset_name}: no 'sequences/' folder under the data root", root, self.layout, hint
        )

    # -- reading -------------------------------------------------------------
    def _item_path(self, item) -> str:
        return item[2]

    def _precheck(self, item):
        _, _, scan, lab = item
        n, problem = records_in(scan, 4 * len(self.record_fields))
        if problem:
            return scan, problem
        if lab is None:
            return None
        if not os.path.exists(lab):
            return lab, "label file missing"
        m, problem = records_in(lab, 4)
        if problem:
            return lab, problem
        if m != n:
            return lab, f"{m} labels for {n} points in {scan}"
        return None

    def read_raw_labels(self, i: int) -> np.ndarray | None:
        """uint32 raw label words of frame ``i`` (semantic | instance << 16)."""
        seq, stem, scan, lab = self._items[i]
        if lab is None:
            return None
        return read_records(lab, np.uint32, 1, "label file")

    def _load(self, item) -> Frame:
        seq, stem, scan, lab = item
        data = read_records(scan, np.float32, len(self.record_fields), "scan")
        points = select_features(data, self.record_fields, self.feature_columns, scan)
        labels = None
        if lab is not None:
            if not os.path.exists(lab):
                raise DatasetError(f"{lab}: label file missing for scan {scan}")
            raw = read_records(lab, np.uint32, 1, "label file")
            if raw.shape[0] != points.shape[0]:
                raise DatasetError(
                    f"{lab}: {raw.shape[0]} labels but its scan {scan} has {points.shape[0]} points"
                )
            labels = self.label_table.to_class(raw & 0xFFFF, source=lab)
        return Frame(points=points, labels=labels, frame_id=f"seq{seq}/{stem}", path=scan)

    # -- submissions ---------------------------------------------------------
    def prediction_path(self, out_root: str, frame_id: str) -> str:
        """``out_root/sequences/NN/predictions/XXXXXX.label`` for a frame id."""
        seq, stem = frame_id.split("/")
        seq = seq[3:] if seq.startswith("seq") else seq
        return os.path.join(out_root, "sequences", seq, "predictions", stem + ".label")

    def write_prediction(self, out_root: str, frame_id: str, labels: np.ndarray) -> str:
        """Write class predictions as raw ids (inverse learning map), benchmark format."""
        path = self.prediction_path(out_root, frame_id)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        self.label_table.to_raw(labels).astype(np.uint32).tofile(path)
        return path


class SemanticKITTI(KittiLayoutDataset):
    """SemanticKITTI (HDL-64E, spinning). ``feature_columns`` default ('remission',).

    Points are [P, 4] (x, y, z, remission) by default; ``feature_columns=()``
    gives xyz only.
    """

    dataset_name = "SemanticKITTI"
    record_fields = ("x", "y", "z", "remission")
    scan_dir = "velodyne"

    def __init__(
        self,
        root: str,
        split: str = "train",
        feature_columns: Sequence[str] | None = None,
        on_bad_frame: str = "raise",
    ):
        super().__init__(
            root,
            split,
            info=SEMANTICKITTI_INFO,
            label_table=SEMANTICKITTI_TABLE,
            splits=SEMANTICKITTI_SPLITS,
            layout=SEMANTICKITTI_LAYOUT,
            feature_columns=feature_columns,
            unlabelled_splits=("test",),
            on_bad_frame=on_bad_frame,
        )

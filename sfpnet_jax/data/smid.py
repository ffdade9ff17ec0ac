"""S.MID reader (substation scenes, Livox Mid-360 hybrid-solid LiDAR).

Native layout (SemanticKITTI-like, scans under ``hybrid/``)::

    ROOT/
    └── sequences/
        ├── 01/                       train
        │   ├── hybrid/000000.bin     float32 [P,4]: x, y, z, intensity
        │   └── labels/000000.label   uint32 [P]: raw semantic id in the low 16 bits
        ├── 02/                       val
        └── 03/                       test (labels/ optional)

The raw-id map is the authors' ``util/Mid.yaml`` ``learning_map``: raw ->
0..14, 0 = unlabeled; here 0 becomes the ignore label 255 and 1..14 become
classes 0..13. As in the authors' loader the model is fed xyz only
(``Frame.points`` is [P, 3]); ``feature_columns=('intensity',)`` adds the
4th column.
"""

from __future__ import annotations

from typing import Sequence

from .base import IGNORE_LABEL, DatasetInfo, LabelEntry, LabelTable
from .palette import default_palette
from .semantickitti import KittiLayoutDataset

SMID_CLASSES = (
    "knife switch", "main transformer", "arrester", "voltage transformer", "busbar", "switch",
    "current transformer", "scaffold", "support column", "road", "other-ground", "fence",
    "fire shelter", "wall",
)

# (raw id, learning id of Mid.yaml: 0 = unlabeled, k>0 -> class k-1)
_SMID_LEARNING_MAP = {
    0: 0, 1: 0, 101: 1, 102: 2, 103: 3, 104: 3, 105: 1, 106: 4, 107: 5, 108: 0, 109: 6,
    110: 7, 111: 8, 112: 9, 116: 10, 117: 11, 118: 0, 119: 12, 120: 13, 121: 14, 122: 0,
    200: 0, 201: 0, 202: 0, 203: 0, 204: 3,
}
# Raw id written back for each class (inverse map): the lowest raw id of the class.
_SMID_CANONICAL = {1: 101, 2: 102, 3: 103, 4: 106, 5: 107, 6: 109, 7: 110, 8: 111, 9: 112,
                   10: 116, 11: 117, 12: 119, 13: 120, 14: 121}

SMID_TABLE = LabelTable(
    SMID_CLASSES,
    [
        LabelEntry(
            raw,
            f"raw{raw}",
            SMID_CLASSES[k - 1] if k else None,
            canonical=bool(k) and _SMID_CANONICAL[k] == raw,
        )
        for raw, k in _SMID_LEARNING_MAP.items()
    ],
)

SMID_SPLITS = {"train": ("01",), "val": ("02",), "test": ("03",), "trainval": ("01", "02")}

SMID_INFO = DatasetInfo(
    name="smid",
    class_names=SMID_CLASSES,
    ignore_label=IGNORE_LABEL,
    num_input_channels=3,
    lidar_kind="hybrid_solid",
    voxel_size=0.1,  # authors' config/demo/Mid_demo.yaml
    palette=default_palette(SMID_CLASSES),
    feature_names=(),
)

SMID_LAYOUT = """\
  ROOT/
  └── sequences/
      ├── 01/                     train
      │   ├── hybrid/
      │   │   ├── 000000.bin      float32 x,y,z,intensity per point
      │   │   └── ...
      │   └── labels/
      │       ├── 000000.label    uint32 per point (low 16 bits = raw class id)
      │       └── ...
      ├── 02/                     val
      └── 03/                     test (labels/ optional)
"""


class SMID(KittiLayoutDataset):
    """S.MID. Points [P, 3] (xyz) by default; labels 0..13 or 255."""

    dataset_name = "S.MID"
    record_fields = ("x", "y", "z", "intensity")
    scan_dir = "hybrid"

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
            info=SMID_INFO,
            label_table=SMID_TABLE,
            splits=SMID_SPLITS,
            layout=SMID_LAYOUT,
            feature_columns=feature_columns,
            unlabelled_splits=("test",),
            on_bad_frame=on_bad_frame,
        )

"""Data layer: native-layout readers for SemanticKITTI, nuScenes-lidarseg,
PandaSet (PandarGT), S.MID, and a procedural synthetic LiDAR simulator.

Host-side NumPy only. Every reader is a :class:`LidarDataset` returning
:class:`Frame` (points float32 [P, 3+F], labels int32 [P] with 255 = ignore,
or None on test splits). Use :func:`get_dataset` to build one by name.
"""

from __future__ import annotations

from .base import (
    IGNORE_LABEL,
    LIDAR_KINDS,
    ON_BAD_FRAME,
    BadFrame,
    DatasetError,
    DatasetInfo,
    Frame,
    LabelEntry,
    LabelTable,
    LidarDataset,
    SkipLog,
    count_voxels,
    nonfinite_problem,
)
from .nuscenes import NUSCENES_INFO, NuScenes
from .palette import default_palette
from .pandaset import PANDASET_INFO, PandaSet
from .semantickitti import SEMANTICKITTI_INFO, SEMANTICKITTI_TABLE, KittiLayoutDataset, SemanticKITTI
from .simulator import SYNTHETIC_TABLE, simulate_frame, simulate_scan, synthetic_info
from .smid import SMID, SMID_INFO, SMID_TABLE
from .synthetic import SyntheticDataset, ensure_synthetic, write_synthetic

_REGISTRY = {
    "semantickitti": SemanticKITTI,
    "nuscenes": NuScenes,
    "pandaset": PandaSet,
    "smid": SMID,
    "synthetic": SyntheticDataset,
}
_ALIASES = {
    "semantic_kitti": "semantickitti",
    "semantic-kitti": "semantickitti",
    "kitti": "semantickitti",
    "nuscenes-lidarseg": "nuscenes",
    "nuscenes_lidarseg": "nuscenes",
    "s.mid": "smid",
    "s_mid": "smid",
    "mid": "smid",
    "sim": "synthetic",
}

DATASET_NAMES = tuple(_REGISTRY)


def canonical_name(name: str) -> str:
    key = name.lower()
    key = _ALIASES.get(key, key)
    if key not in _REGISTRY:
        raise DatasetError(f"unknown dataset {name!r}; choose from {', '.join(DATASET_NAMES)}")
    return key


def get_dataset(name: str, data_root: str | None, split: str = "train", **kw) -> LidarDataset:
    """Build a dataset reader by name.

    ``name``: one of :data:`DATASET_NAMES` (or an alias such as
    'semantic_kitti', 's.mid'). ``data_root`` may be None only for
    'synthetic' (a cached set is generated on first use). Extra keyword
    arguments go to the reader (e.g. ``feature_columns``, ``on_bad_frame``,
    ``version`` for nuScenes, ``lidar``/``num_frames``/``seed`` for
    synthetic).
    """
    key = canonical_name(name)
    if key == "synthetic":
        return SyntheticDataset(root=data_root, split=split, **kw)
    if not data_root:
        raise DatasetError(f"dataset {key!r} needs a data_root")
    return _REGISTRY[key](data_root, split=split, **kw)


def get_info(name: str, **kw) -> DatasetInfo:
    """Static :class:`DatasetInfo` of a dataset without reading data
    (``lidar=`` selects the synthetic sensor; ``feature_columns=`` overrides
    the default features)."""
    key = canonical_name(name)
    if key == "synthetic":
        info = synthetic_info(kw.pop("lidar", "spinning"))
    else:
        info = {"semantickitti": SEMANTICKITTI_INFO, "nuscenes": NUSCENES_INFO, "pandaset": PANDASET_INFO,
                "smid": SMID_INFO}[key]
    if "feature_columns" in kw:
        info = info.with_features(kw.pop("feature_columns"))
    if kw:
        raise TypeError(f"unexpected arguments {sorted(kw)}")
    return info


__all__ = [
    "DATASET_NAMES",
    "IGNORE_LABEL",
    "LIDAR_KINDS",
    "ON_BAD_FRAME",
    "BadFrame",
    "DatasetError",
    "DatasetInfo",
    "Frame",
    "KittiLayoutDataset",
    "LabelEntry",
    "LabelTable",
    "LidarDataset",
    "NuScenes",
    "PandaSet",
    "SMID",
    "SMID_TABLE",
    "SEMANTICKITTI_TABLE",
    "SYNTHETIC_TABLE",
    "SemanticKITTI",
    "SkipLog",
    "SyntheticDataset",
    "canonical_name",
    "count_voxels",
    "default_palette",
    "ensure_synthetic",
    "get_dataset",
    "get_info",
    "nonfinite_problem",
    "simulate_frame",
    "simulate_scan",
    "synthetic_info",
    "write_synthetic",
]

"""nuScenes-lidarseg reader (reads the devkit JSON tables directly).

Native layout (``v1.0-*`` metadata + ``nuScenes-lidarseg-*`` unpacked into
the same ROOT, as the devkit expects)::

    ROOT/
    ├── samples/LIDAR_TOP/<name>.pcd.bin      float32 [P,5]: x, y, z, intensity, ring
    ├── lidarseg/<version>/<token>_lidarseg.bin   uint8 [P]: category 'index'
    └── <version>/                            v1.0-trainval | v1.0-mini | v1.0-test
        ├── scene.json, sample.json, sample_data.json
        ├── lidarseg.json                     (not in v1.0-test)
        └── category.json                     (lidarseg version, with 'index')

Frames are the LIDAR_TOP key frames. For labelled versions they are the
entries of ``lidarseg.json`` (``sample_data_token`` -> ``sample_data.filename``
for the scan, ``filename`` for the labels); for ``v1.0-test`` they are the
key-frame ``sample_data`` rows whose file is under ``samples/LIDAR_TOP/``.
sample_data -> sample -> scene gives the scene name used for splits.

Splits (scene names, as in nuscenes-devkit ``utils/splits.py``):
  * ``v1.0-trainval``: ``'val'`` = the 150 official validation scenes
    (:data:`NUSCENES_VAL_SCENES`, written out here); ``'train'`` = every scene
    of the version's ``scene.json`` that is not in val (for the official
    release that is exactly the 700 official train scenes, the full list of
    which is not reproduced here); ``'trainval'`` = all scenes.
  * ``v1.0-mini``: ``'mini_train'`` (8 scenes) / ``'mini_val'`` (2 scenes);
    ``'train'`` / ``'val'`` are accepted as aliases of these when only the
    mini version is present (or ``version='v1.0-mini'`` is given).
  * ``v1.0-test``: ``'test'`` = all scenes, no labels.
  * ``'all'``: every labelled frame of the version.

The version is detected from the ``v1.0-*`` folders under ROOT (see
:func:`resolve_version`) or given explicitly.

Labels: the 32 lidarseg categories are mapped BY NAME (``category.json``
``name`` -> its ``index``, the value stored in the ``.bin``) to the standard
16 lidarseg-challenge classes; see :data:`NUSCENES_CATEGORY_TO_CLASS`.

Predictions (:meth:`NuScenes.write_prediction`), the lidarseg challenge's layout:
``OUT/lidarseg/<split>/<sample_data token>_lidarseg.bin``, uint8, one value per point of the
scan in its order, the challenge class index 1..16 (:data:`NUSCENES_CLASSES` in order, 0 is
ignore and never written), and ``OUT/<split>/submission.json`` with the challenge's ``meta``
block (:meth:`NuScenes.finish_predictions`; lidar only).

The parsed frame index (small) is cached under the user cache directory
(``$SFPNET_JAX_CACHE_DIR`` or ``~/.cache/sfpnet_jax``) keyed by the tables'
paths, sizes and mtimes, because loading ``sample_data.json`` of trainval
takes tens of seconds; ``cache_index=False`` disables this.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from typing import Sequence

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

NUSCENES_CLASSES = (
    "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk",
    "terrain", "manmade", "vegetation",
)

# lidarseg category name -> trained class (None = ignore). The standard 16-class map.
NUSCENES_CATEGORY_TO_CLASS: dict[str, str | None] = {
    "noise": None,
    "animal": None,
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.personal_mobility": None,
    "human.pedestrian.police_officer": "pedestrian",
    "human.pedestrian.stroller": None,
    "human.pedestrian.wheelchair": None,
    "movable_object.barrier": "barrier",
    "movable_object.debris": None,
    "movable_object.pushable_pullable": None,
    "movable_object.trafficcone": "traffic_cone",
    "static_object.bicycle_rack": None,
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.emergency.ambulance": None,
    "vehicle.emergency.police": None,
    "vehicle.motorcycle": "motorcycle",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
    "flat.driveable_surface": "driveable_surface",
    "flat.other": "other_flat",
    "flat.sidewalk": "sidewalk",
    "flat.terrain": "terrain",
    "static.manmade": "manmade",
    "static.other": None,
    "static.vegetation": "vegetation",
    "vehicle.ego": None,
}
# Raw category written back for each class by LabelTable.to_raw.
_CANONICAL = {
    "pedestrian": "human.pedestrian.adult",
    "bus": "vehicle.bus.rigid",
}

NUSCENES_VAL_SCENES: tuple[str, ...] = tuple(
    f"scene-{n:04d}"
    for n in (
        3, 12, 13, 14, 15, 16, 17, 18, 35, 36, 38, 39, 92, 93, 94, 95, 96, 97, 98, 99, 100, 101,
        102, 103, 104, 105, 106, 107, 108, 109, 110, 221, 268, 269, 270, 271, 272, 273, 274, 275,
        276, 277, 278, 329, 330, 331, 332, 344, 345, 346, 519, 520, 521, 522, 523, 524, 552, 553,
        554, 555, 556, 557, 558, 559, 560, 561, 562, 563, 564, 565, 625, 626, 627, 629, 630, 632,
        633, 634, 635, 636, 637, 638, 770, 771, 775, 777, 778, 780, 781, 782, 783, 784, 794, 795,
        796, 797, 798, 799, 800, 802, 904, 905, 906, 907, 908, 909, 910, 911, 912, 913, 914, 915,
        916, 917, 919, 920, 921, 922, 923, 924, 925, 926, 927, 928, 929, 930, 931, 962, 963, 966,
        967, 968, 969, 971, 972, 1059, 1060, 1061, 1062, 1063, 1064, 1065, 1066, 1067, 1068, 1069,
        1070, 1071, 1072, 1073,
    )
)
assert len(NUSCENES_VAL_SCENES) == 150

NUSCENES_MINI_TRAIN = (
    "scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077",
    "scene-1094", "scene-1100",
)
NUSCENES_MINI_VAL = ("scene-0103", "scene-0916")

VERSIONS = ("v1.0-trainval", "v1.0-mini", "v1.0-test")

NUSCENES_INFO = DatasetInfo(
    name="nuscenes",
    class_names=NUSCENES_CLASSES,
    ignore_label=IGNORE_LABEL,
    num_input_channels=4,
    lidar_kind="spinning",
    voxel_size=0.1,
    palette=default_palette(NUSCENES_CLASSES),
    feature_names=("intensity",),
)

NUSCENES_LAYOUT = """\
  ROOT/
  ├── samples/
  │   └── LIDAR_TOP/
  │       └── <...>__LIDAR_TOP__<timestamp>.pcd.bin   float32 x,y,z,intensity,ring per point
  ├── lidarseg/
  │   └── <version>/
  │       └── <lidarseg token>_lidarseg.bin           uint8 per point (category.json 'index')
  └── <version>/                                      v1.0-trainval | v1.0-mini | v1.0-test
      ├── scene.json
      ├── sample.json
      ├── sample_data.json
      ├── lidarseg.json                               (from nuScenes-lidarseg; absent in v1.0-test)
      └── category.json                               (the nuScenes-lidarseg one, with 'index')
"""

RECORD_FIELDS = ("x", "y", "z", "intensity", "ring")


def nuscenes_label_table(categories: Sequence[dict], source: str = "category.json") -> LabelTable:
    """LabelTable from category.json rows (name + index), mapped by name."""
    entries = []
    seen_canonical = set()
    for c in categories:
        name = c.get("name")
        if "index" not in c:
            raise DatasetError(
                f"{source}: category {name!r} has no 'index' field; this is the plain nuScenes "
                "category.json, install nuScenes-lidarseg (it replaces category.json)"
            )
        if name not in NUSCENES_CATEGORY_TO_CLASS:
            raise DatasetError(
                f"{source}: unknown lidarseg category {name!r} (index {c['index']}); "
                f"known: {sorted(NUSCENES_CATEGORY_TO_CLASS)}"
            )
        cls = NUSCENES_CATEGORY_TO_CLASS[name]
        canonical = cls is not None and _CANONICAL.get(cls, name) == name and cls not in seen_canonical
        if canonical:
            seen_canonical.add(cls)
        entries.append(LabelEntry(int(c["index"]), name, cls, canonical))
    return LabelTable(NUSCENES_CLASSES, entries)


def resolve_version(root: str, split: str, version: str | None = None) -> str:
    """Pick the metadata version folder for a split (see module docstring)."""
    if version is not None:
        if version not in VERSIONS:
            raise ValueError(f"nuScenes version must be one of {VERSIONS}, got {version!r}")
        return version
    present = [v for v in VERSIONS if os.path.isdir(os.path.join(root, v))]
    if not present:
        raise layout_error(
            f"nuScenes: no version folder ({', '.join(VERSIONS)}) under the data root",
            root, NUSCENES_LAYOUT,
        )
    if split in ("mini_train", "mini_val"):
        want = ["v1.0-mini"]
    elif split == "test":
        want = ["v1.0-test"]
    else:
        want = ["v1.0-trainval", "v1.0-mini"]
    for v in want:
        if v in present:
            return v
    raise layout_error(
        f"nuScenes: split {split!r} needs {' or '.join(want)}, found only {present}",
        root, NUSCENES_LAYOUT,
    )


def _cache_root() -> str:
    return os.environ.get("SFPNET_JAX_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "sfpnet_jax"
    )


def _load_table(path: str, root: str):
    if not os.path.exists(path):
        raise layout_error(f"nuScenes: missing table {path}", root, NUSCENES_LAYOUT)
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: cannot parse JSON table: {e}") from e


def build_index(root: str, version: str) -> dict:
    """Parse the JSON tables into a compact frame index (JSON-serialisable)."""
    vdir = os.path.join(root, version)
    labelled = version != "v1.0-test"
    scenes = _load_table(os.path.join(vdir, "scene.json"), root)
    samples = _load_table(os.path.join(vdir, "sample.json"), root)
    sample_data = _load_table(os.path.join(vdir, "sample_data.json"), root)
    categories = _load_table(os.path.join(vdir, "category.json"), root) if labelled else []
    scene_name = {s["token"]: s["name"] for s in scenes}
    sample_scene = {}
    for s in samples:
        if s["scene_token"] not in scene_name:
            raise DatasetError(f"{vdir}/sample.json: sample {s['token']} names unknown scene {s['scene_token']}")
        sample_scene[s["token"]] = scene_name[s["scene_token"]]
    sd_by_token = {sd["token"]: sd for sd in sample_data}
    frames = []  # (scene, sd_token, scan filename, label filename or None, timestamp)

    def _scene_of(sd, where):
        if sd["sample_token"] not in sample_scene:
            raise DatasetError(f"{where}: sample_data {sd['token']} names unknown sample {sd['sample_token']}")
        return sample_scene[sd["sample_token"]]

    if labelled:
        lidarseg = _load_table(os.path.join(vdir, "lidarseg.json"), root)
        for ls in lidarseg:
            sd = sd_by_token.get(ls["sample_data_token"])
            if sd is None:
                raise DatasetError(
                    f"{vdir}/lidarseg.json: entry {ls['token']} names sample_data "
                    f"{ls['sample_data_token']} missing from sample_data.json"
                )
            frames.append((_scene_of(sd, f"{vdir}/sample_data.json"), sd["token"], sd["filename"],
                           ls["filename"], int(sd.get("timestamp", 0))))
    else:
        for sd in sample_data:
            if sd.get("is_key_frame") and sd["filename"].startswith("samples/LIDAR_TOP/"):
                frames.append((_scene_of(sd, f"{vdir}/sample_data.json"), sd["token"], sd["filename"],
                               None, int(sd.get("timestamp", 0))))
    frames.sort(key=lambda f: (f[0], f[4], f[1]))
    return {
        "version": version,
        "scenes": sorted(scene_name.values()),
        "frames": frames,
        "categories": [{"name": c["name"], "index": c.get("index")} if "index" in c else {"name": c["name"]}
                       for c in categories],
    }


def _index_cache_path(root: str, version: str) -> str:
    vdir = os.path.join(root, version)
    parts = [os.path.abspath(root), version]
    for t in ("scene.json", "sample.json", "sample_data.json", "lidarseg.json", "category.json"):
        p = os.path.join(vdir, t)
        if os.path.exists(p):
            st = os.stat(p)
            parts.append(f"{t}:{st.st_size}:{st.st_mtime_ns}")
    key = hashlib.sha1("|".join(parts).encode()).hexdigest()[:16]
    return os.path.join(_cache_root(), "nuscenes_index", f"{version}_{key}.json")


def load_index(root: str, version: str, cache: bool = True) -> dict:
    if not cache:
        return build_index(root, version)
    path = _index_cache_path(root, version)
    if os.path.exists(path):
        try:
            with open(path) as f:
                idx = json.load(f)
            idx["frames"] = [tuple(f) for f in idx["frames"]]
            return idx
        except (OSError, json.JSONDecodeError):
            pass
    idx = build_index(root, version)
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(idx, f)
        os.replace(tmp, path)
    except OSError:
        pass  # cache is best-effort
    return idx


def split_scenes(split: str, version: str, all_scenes: Sequence[str]) -> tuple[str, ...]:
    """Scene names of a split for a version (see module docstring)."""
    all_scenes = tuple(all_scenes)
    if split == "all":
        return all_scenes
    if version == "v1.0-trainval":
        val = set(NUSCENES_VAL_SCENES)
        table = {
            "train": tuple(s for s in all_scenes if s not in val),
            "val": tuple(s for s in all_scenes if s in val),
            "trainval": all_scenes,
        }
    elif version == "v1.0-mini":
        table = {"mini_train": NUSCENES_MINI_TRAIN, "mini_val": NUSCENES_MINI_VAL}
        table["train"], table["val"] = table["mini_train"], table["mini_val"]
    else:
        table = {"test": all_scenes}
    if split not in table:
        raise ValueError(f"nuScenes {version}: unknown split {split!r}; choose from {sorted(table) + ['all']}")
    return table[split]


class NuScenes(LidarDataset):
    """nuScenes-lidarseg LIDAR_TOP key frames.

    Points are [P, 3+F] with ``feature_columns`` chosen from
    ('intensity', 'ring'), default ('intensity',), intensity multiplied by
    ``intensity_scale`` (default 1.0: raw 0..255 values).
    ``frame_id`` is ``'<scene name>/<sample_data token>'``.
    """

    def __init__(
        self,
        root: str,
        split: str = "train",
        version: str | None = None,
        feature_columns: Sequence[str] | None = None,
        intensity_scale: float = 1.0,
        cache_index: bool = True,
        on_bad_frame: str = "raise",
    ):
        super().__init__(split, on_bad_frame)
        if not root or not os.path.isdir(root):
            raise layout_error(f"nuScenes: data root {root!r} does not exist or is not a folder",
                               root or "", NUSCENES_LAYOUT)
        self.root = root
        self.version = resolve_version(root, split, version)
        vdir = os.path.join(root, self.version)
        if not os.path.isdir(vdir):
            raise layout_error(f"nuScenes: missing version folder {vdir}", root, NUSCENES_LAYOUT)
        self.labelled = self.version != "v1.0-test"
        if split == "test" and self.labelled:
            raise ValueError(f"nuScenes: split 'test' needs version v1.0-test, not {self.version}")
        if feature_columns is None:
            feature_columns = NUSCENES_INFO.feature_names
        self.feature_columns = check_feature_columns(feature_columns, RECORD_FIELDS, "nuScenes")
        self.info = NUSCENES_INFO.with_features(self.feature_columns)
        self.intensity_scale = float(intensity_scale)
        index = load_index(root, self.version, cache_index)
        self.label_table = (
            nuscenes_label_table(index["categories"], os.path.join(vdir, "category.json"))
            if self.labelled else None
        )
        scenes = split_scenes(split, self.version, index["scenes"])
        self.scenes = scenes
        wanted = set(scenes)
        for scene, sd_token, scan, lab, _ in index["frames"]:
            if scene in wanted:
                self._items.append((scene, sd_token, os.path.join(root, scan),
                                    os.path.join(root, lab) if lab else None))
                self.frame_ids.append(f"{scene}/{sd_token}")
        if not self._items:
            raise layout_error(
                f"nuScenes {self.version}: no LIDAR_TOP frames for split {split!r} "
                f"({len(scenes)} scenes selected, {len(index['scenes'])} in scene.json)",
                root, NUSCENES_LAYOUT,
            )
        self.sample_data_tokens = [it[1] for it in self._items]
        self._finalize_index()

    def _item_path(self, item) -> str:
        return item[2]

    def _precheck(self, item):
        _, _, scan, lab = item
        n, problem = records_in(scan, 4 * len(RECORD_FIELDS))
        if problem:
            return scan, problem
        if lab is None:
            return None
        m, problem = records_in(lab, 1)
        if problem:
            return lab, problem
        if m != n:
            return lab, f"{m} labels for {n} points in {scan}"
        return None

    def _load(self, item) -> Frame:
        scene, sd_token, scan, lab = item
        data = read_records(scan, np.float32, len(RECORD_FIELDS), "scan")
        points = select_features(data, RECORD_FIELDS, self.feature_columns, scan)
        if self.intensity_scale != 1.0 and "intensity" in self.feature_columns:
            points[:, 3 + self.feature_columns.index("intensity")] *= self.intensity_scale
        labels = None
        if lab is not None:
            if not os.path.exists(lab):
                raise DatasetError(f"{lab}: lidarseg label file missing for scan {scan}")
            raw = read_records(lab, np.uint8, 1, "lidarseg label file")
            if raw.shape[0] != points.shape[0]:
                raise DatasetError(
                    f"{lab}: {raw.shape[0]} labels but its scan {scan} has {points.shape[0]} points"
                )
            labels = self.label_table.to_class(raw, source=lab)
        return Frame(points=points, labels=labels, frame_id=f"{scene}/{sd_token}", path=scan)

    # -- predictions (the lidarseg challenge's layout, module docstring) ------------------------
    def prediction_path(self, out_root: str, frame_id: str) -> str:
        """``out_root/lidarseg/<split>/<token>_lidarseg.bin`` for ``'<scene>/<token>'``."""
        return lidarseg_prediction_path(out_root, self.split, frame_id)

    def write_prediction(self, out_root: str, frame_id: str, labels: np.ndarray) -> str:
        """Write class predictions (0..15) as the challenge's uint8 class index 1..16."""
        return write_lidarseg_prediction(out_root, self.split, frame_id, labels)

    def finish_predictions(self, out_root: str) -> list[str]:
        """``out_root/<split>/submission.json`` (the challenge's meta block: lidar only)."""
        return [write_submission_meta(out_root, self.split)]


SUBMISSION_META = {"meta": {"use_camera": False, "use_lidar": True, "use_radar": False,
                            "use_map": False, "use_external": False}}


def lidarseg_prediction_path(out_root: str, split: str, frame_id: str) -> str:
    """``out_root/lidarseg/<split>/<token>_lidarseg.bin`` (frame id ``'<scene>/<token>'``)."""
    token = frame_id.split("/")[-1]
    return os.path.join(out_root, "lidarseg", split, f"{token}_lidarseg.bin")


def write_lidarseg_prediction(out_root: str, split: str, frame_id: str, labels: np.ndarray) -> str:
    """One frame's predictions, class indices ``[0, 16)``, written as the challenge's uint8
    ``index + 1`` (1..16). Returns the path."""
    labels = np.asarray(labels)
    if labels.size and (labels.min() < 0 or labels.max() >= len(NUSCENES_CLASSES)):
        raise DatasetError(f"{frame_id}: predictions outside [0, {len(NUSCENES_CLASSES)}) "
                           f"(min {labels.min()}, max {labels.max()})")
    path = lidarseg_prediction_path(out_root, split, frame_id)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    (labels.astype(np.uint8) + 1).tofile(path)
    return path


def write_submission_meta(out_root: str, split: str) -> str:
    """``out_root/<split>/submission.json``: the challenge's meta block (lidar only)."""
    path = os.path.join(out_root, split, "submission.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(SUBMISSION_META, f, indent=1)
    return path

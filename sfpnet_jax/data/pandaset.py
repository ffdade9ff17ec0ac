"""PandaSet reader, PandarGT (forward-facing solid-state LiDAR) points only.

Native layout (as downloaded, one folder per sequence)::

    ROOT/
    ├── 001/
    │   ├── lidar/
    │   │   ├── 00.pkl.gz          gzipped pickled pandas.DataFrame: x y z i t d (WORLD frame)
    │   │   │   (or 00.pkl)        the same, uncompressed (the copies on the public dataset hubs)
    │   │   ├── ...                d == 0: Pandar64 (spinning), d == 1: PandarGT
    │   │   └── poses.json         [{"position": {x,y,z}, "heading": {w,x,y,z}}, ...] one per frame
    │   └── annotations/
    │       └── semseg/
    │           ├── 00.pkl.gz      DataFrame, column 'class' (ids 1..42), one row per lidar row
    │           │   (or 00.pkl)
    │           └── classes.json   {"1": "Smoke", ..., "42": "Other Static Object"}
    └── ...

Only sequences with ``annotations/semseg`` are used (about 76 of 103).
``NN.npz``, ``NN.pkl.gz`` and ``NN.pkl`` are accepted per file (a folder may mix them);
where several exist the ``.npz`` is read, then the ``.pkl.gz``. Whether a pickle is gzipped is
read from its first bytes, not its name.

Pickles run code. ``NN.pkl.gz`` / ``NN.pkl`` are Python pickles: unpickling one (pandas'
``read_pickle``) can execute any code its author put in it, so a copy from a dataset hub is as
trusted as a program from there. ``python -m experiments.convert_pandaset --data_root=ROOT``
converts them once into ``NN.npz`` (one array per DataFrame column, read with
``np.load(allow_pickle=False)``, which executes nothing); from then on this reader reads the
``.npz`` and never unpickles the frame. ``allow_pickle=False`` makes a pickled frame an error.
The PandaSet reader warns once when it indexes pickled frames.

Predictions (:meth:`PandaSet.write_prediction`): ``OUT/<seq>/predictions/NN.npy``, uint8, one
value per row of ``lidar/NN`` in its row order, as the devkit's ``annotations/semseg/NN`` has
one ``class`` per lidar row: the PandaSet class id (``classes.json``; the canonical id of the
predicted class) on the rows of the predicted sensor (``d == sensor``), 0 (no class) on the
other sensor's rows. Written with ``np.save(allow_pickle=False)``.

Frame. Points are the rows with ``d == 1`` (PandarGT). ``lidar/poses.json``
holds the Pandar64's pose per frame (the devkit's ``lidar_points_to_ego``
inverts it): ``p_64 = R^T (p_world - t)``, R from the (w, x, y, z) heading
quaternion. With ``frame="pandar64"`` points stay there: the Pandar64's own
frame at that frame's pose (origin at the Pandar64; by the devkit's camera
calibration x points to the vehicle's left, y to its rear, z up along the
sensor's axis; it rolls and pitches with the vehicle, so it is not
gravity-aligned, and it is not the vehicle's rear-axle ego frame). The default
(``frame="pandargt"`` with ``sensor=1``) then applies the PandarGT's static
extrinsic that the dataset authors published with the devkit
(:data:`PANDARGT_FROM_PANDAR64`, cited there): ``p_gt = R_gt p_64 + t_gt``,
the PandarGT's own frame (x to the right, y forward, z up; origin at the
PandarGT, which that calibration puts 0.6 m ahead of and 0.3 m above the
Pandar64). Accuracy is that of poses.json and of this static calibration;
nothing here re-estimates either (NeuRAD's PandaSet parser reports the lidar
poses as inaccurate and rebuilds them from the front camera's pose; not done
here). Frame id ``'<seq>/<NN>'``.

Splits: sequences with semseg, sorted by name; every 5th (index 4, 9, 14,
... in that order) is ``'val'``, the rest ``'train'`` (4:1, deterministic);
``'all'`` = both. PandaSet has no test split.

Class map: the SFPNet authors did not publish how they merged PandaSet's 42
classes into their 13; :data:`PANDASET_NAME_TO_CLASS` is our choice, BY NAME
(the ``classes.json`` names), in one table:

========================  =========================================================
class                     PandaSet classes
========================  =========================================================
reflection                Smoke, Exhaust, Spray or rain, Reflection
vegetation                Vegetation
ground                    Ground
road                      Road, Driveway, Other Road Marking
lane line                 Lane Line Marking
stop line                 Stop Line Marking
sidewalk                  Sidewalk
car                       Car
truck                     Pickup Truck, Medium-sized Truck, Semi-truck
motorcycle                Motorcycle
pedestrian                Pedestrian, Pedestrian with Object
signs                     Signs, Construction Signs
building                  Building
ignore (255)              everything else: Towed Object, Other Vehicle - *, Emergency
                          Vehicle, Bus, Personal Mobility Device, Motorized Scooter,
                          Bicycle, Train, Trolley, Tram / Subway, Animals - *, Pylons,
                          Road Barriers, Cones, Temporary Construction Barriers,
                          Rolling Containers, Other Static Object
========================  =========================================================

pandas is an optional dependency (``pip install 'sfpnet-jax[pandas]'``), imported on the
first read of a pickle (the converted ``.npz`` layout needs no pandas).
"""

from __future__ import annotations

import gzip
import json
import os
import pickle
import tempfile
import warnings
import zipfile
import zlib
from typing import Callable, Mapping, Sequence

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
)
from .palette import default_palette
from ..errors import UserInputError

PANDASET_CLASSES = (
    "reflection", "vegetation", "ground", "road", "lane line", "stop line", "sidewalk", "car",
    "truck", "motorcycle", "pedestrian", "signs", "building",
)

# PandaSet semseg class name -> trained class (None = ignore). THE mapping table.
PANDASET_NAME_TO_CLASS: dict[str, str | None] = {
    "Smoke": "reflection",
    "Exhaust": "reflection",
    "Spray or rain": "reflection",
    "Reflection": "reflection",
    "Vegetation": "vegetation",
    "Ground": "ground",
    "Road": "road",
    "Lane Line Marking": "lane line",
    "Stop Line Marking": "stop line",
    "Other Road Marking": "road",
    "Sidewalk": "sidewalk",
    "Driveway": "road",
    "Car": "car",
    "Pickup Truck": "truck",
    "Medium-sized Truck": "truck",
    "Semi-truck": "truck",
    "Towed Object": None,
    "Motorcycle": "motorcycle",
    "Other Vehicle - Construction Vehicle": None,
    "Other Vehicle - Uncommon": None,
    "Other Vehicle - Pedicab": None,
    "Emergency Vehicle": None,
    "Bus": None,
    "Personal Mobility Device": None,
    "Motorized Scooter": None,
    "Bicycle": None,
    "Train": None,
    "Trolley": None,
    "Tram / Subway": None,
    "Pedestrian": "pedestrian",
    "Pedestrian with Object": "pedestrian",
    "Animals - Bird": None,
    "Animals - Other": None,
    "Pylons": None,
    "Road Barriers": None,
    "Signs": "signs",
    "Cones": None,
    "Construction Signs": "signs",
    "Temporary Construction Barriers": None,
    "Rolling Containers": None,
    "Building": "building",
    "Other Static Object": None,
}

# The 42 ids of PandaSet's classes.json (for tests / when classes.json is absent).
PANDASET_CLASS_IDS: dict[int, str] = {i + 1: n for i, n in enumerate(PANDASET_NAME_TO_CLASS)}

PANDASET_INFO = DatasetInfo(
    name="pandaset",
    class_names=PANDASET_CLASSES,
    ignore_label=IGNORE_LABEL,
    num_input_channels=4,
    lidar_kind="solid_state",
    voxel_size=0.05,
    palette=default_palette(PANDASET_CLASSES),
    feature_names=("i",),
)

PANDASET_LAYOUT = """\
  ROOT/
  ├── 001/
  │   ├── lidar/
  │   │   ├── 00.pkl.gz           gzipped pandas DataFrame, columns x,y,z,i,t,d (world frame)
  │   │   │   or 00.pkl           the same, uncompressed (either per file; .pkl.gz read where both exist)
  │   │   ├── ...                 (d==1: PandarGT, d==0: Pandar64)
  │   │   └── poses.json          one {"position":{x,y,z},"heading":{w,x,y,z}} per frame
  │   └── annotations/
  │       └── semseg/
  │           ├── 00.pkl.gz       gzipped pandas DataFrame, column 'class' (1..42), one row per lidar row
  │           │   or 00.pkl       the same, uncompressed
  │           ├── ...
  │           └── classes.json    {"1": "Smoke", ..., "42": "Other Static Object"}
  ├── 002/
  └── ...
  Each NN.pkl.gz / NN.pkl may instead be NN.npz (python -m experiments.convert_pandaset), read
  in preference and without unpickling. The .pkl files are Python pickles: reading one runs any
  code stored in it; read only copies you trust, or convert them once with
  python -m experiments.convert_pandaset --data_root=ROOT
"""

PICKLE_WARNING = ("PandaSet's .pkl.gz/.pkl frames are Python pickles: unpickling one runs any "
                  "code stored in it. Read only copies you trust, or convert them once into a "
                  "pickle-free layout that this reader then prefers: "
                  "python -m experiments.convert_pandaset --data_root={root}")

LIDAR_COLUMNS = ("x", "y", "z", "i", "t", "d")

# Frame files, in order of preference where several exist for one frame: the converted,
# pickle-free layout (experiments.convert_pandaset) first.
CONVERTED_SUFFIX = ".npz"
PICKLE_SUFFIXES = (".pkl.gz", ".pkl")
FRAME_SUFFIXES = (CONVERTED_SUFFIX, *PICKLE_SUFFIXES)

# The PandarGT's static extrinsic relative to the Pandar64, as published by the dataset
# authors in the PandaSet devkit: docs/static_extrinsic_calibration.yaml, entry ``front_gt``
# (https://github.com/scaleapi/pandaset-devkit/blob/master/docs/static_extrinsic_calibration.yaml,
# added in commit f7447e0, 2020-06-02; ``main_pandar64`` there is the identity). The file does
# not state its direction; the transform maps Pandar64 coordinates INTO the sensor's,
# p_sensor = R p_64 + t: read that way its six camera entries put the cameras on the roof
# around the Pandar64, each looking out a different way (front, back, left, right, front-left,
# front-right), while the opposite reading makes all six look the same way, and NeuRAD's
# PandaSet parser (georghess/neurad-studio, nerfstudio/data/dataparsers/pandaset_dataparser.py)
# composes the front_camera entry the same way (camera-to-world @ entry = lidar-to-world).
PANDARGT_FROM_PANDAR64: dict = {
    "heading": {"w": 0.021475754959146356, "x": -0.002060907279494794,
                "y": 0.01134678181520767, "z": 0.9997028534282365},
    "position": {"x": -0.000451117754, "y": -0.605646431446, "z": -0.301525235176},
}

PANDASET_FRAMES = ("pandargt", "pandar64")


def quaternion_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    q = np.array([w, x, y, z], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"degenerate quaternion {q}")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_to_rt(pose: dict) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a PandaSet pose dict (sensor -> world: p_w = R p_s + t)."""
    h, p = pose["heading"], pose["position"]
    return quaternion_to_matrix(h["w"], h["x"], h["y"], h["z"]), np.array(
        [p["x"], p["y"], p["z"]], dtype=np.float64
    )


def world_to_sensor(points: np.ndarray, pose: dict) -> np.ndarray:
    """p_sensor = R^T (p_world - t), float64 in, float64 out."""
    r, t = pose_to_rt(pose)
    return (np.asarray(points, np.float64) - t) @ r


def sensor_to_world(points: np.ndarray, pose: dict) -> np.ndarray:
    """p_world = R p_sensor + t, float64."""
    r, t = pose_to_rt(pose)
    return np.asarray(points, np.float64) @ r.T + t


def pandar64_to_pandargt(points: np.ndarray) -> np.ndarray:
    """Pandar64-frame points into the PandarGT's frame, ``p_gt = R p_64 + t``
    (:data:`PANDARGT_FROM_PANDAR64`), float64."""
    return sensor_to_world(points, PANDARGT_FROM_PANDAR64)


def find_frame_file(folder: str, stem: str, suffixes: Sequence[str] = FRAME_SUFFIXES) -> str | None:
    """``folder/stem.npz`` if it exists, else ``folder/stem.pkl.gz``, else ``folder/stem.pkl``,
    else None (``suffixes``: the forms looked for, in that order)."""
    for suffix in suffixes:
        path = os.path.join(folder, stem + suffix)
        if os.path.isfile(path):
            return path
    return None


def is_pickle(path: str) -> bool:
    """Whether ``path`` is one of the pickled forms (``.pkl.gz``, ``.pkl``)."""
    return path.endswith(PICKLE_SUFFIXES)


def frame_stems(folder: str) -> list[str]:
    """The frame stems (``'00'``, ``'01'``, ...) of the ``NN.npz`` / ``NN.pkl.gz`` / ``NN.pkl``
    files in ``folder`` (NN all digits: the index into poses.json), in numeric order."""
    stems = set()
    for name in os.listdir(folder):
        for suffix in FRAME_SUFFIXES:
            if name.endswith(suffix):
                stem = name[: -len(suffix)]
                if stem.isdigit():
                    stems.add(stem)
                break
    return sorted(stems, key=lambda s: (len(s), s))


def _require_pandas():
    try:
        import pandas  # noqa: F401
    except ImportError as e:
        raise ImportError(
            "Reading PandaSet's .pkl.gz/.pkl frames needs pandas (they are pickled DataFrames): "
            "pip install 'sfpnet-jax[pandas]'. They are Python pickles, which run any code stored "
            "in them: read only copies you trust, or convert them once (where pandas is installed) "
            "with python -m experiments.convert_pandaset --data_root=ROOT; the .npz files it "
            "writes need no pandas"
        ) from e
    return pandas


def read_pickled_frame(path: str):
    """Load a pickled DataFrame, gzipped (``.pkl.gz``) or not (``.pkl``), with errors naming
    the file. Whether it is gzipped is read from the file's first two bytes."""
    pd = _require_pandas()
    try:
        with open(path, "rb") as f:
            gzipped = f.read(2) == b"\x1f\x8b"
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: file missing") from e
    except OSError as e:
        raise DatasetError(f"{path}: cannot read: {e}") from e
    kind = "gzipped pickle" if gzipped else "pickle"
    try:
        df = pd.read_pickle(path, compression="gzip" if gzipped else None)
    except (EOFError, OSError, gzip.BadGzipFile, zlib.error, pickle.UnpicklingError, ValueError) as e:
        raise DatasetError(f"{path}: truncated or corrupt {kind}: {type(e).__name__}: {e}") from e
    except (AttributeError, ImportError, TypeError, KeyError, IndexError) as e:
        raise DatasetError(
            f"{path}: the installed pandas {pd.__version__} cannot unpickle this {kind} "
            f"(corrupt, or written by an incompatible pandas): {type(e).__name__}: {e}"
        ) from e
    if not isinstance(df, pd.DataFrame):
        raise DatasetError(f"{path}: expected a pickled pandas DataFrame, got {type(df).__name__}")
    return df


def read_npz_frame(path: str) -> dict[str, np.ndarray]:
    """The columns of a converted frame (``NN.npz``: one array per DataFrame column), read with
    ``allow_pickle=False`` (nothing in the file is executed), with errors naming the file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            cols = {name: z[name] for name in z.files}
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: file missing") from e
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise DatasetError(f"{path}: truncated or corrupt .npz frame: {type(e).__name__}: {e}") from e
    if not isinstance(cols, dict) or not cols:
        raise DatasetError(f"{path}: no columns in the .npz frame")
    lengths = {name: a.shape[0] if a.ndim == 1 else None for name, a in cols.items()}
    if None in lengths.values() or len(set(lengths.values())) != 1:
        raise DatasetError(f"{path}: the .npz frame's columns must be 1-D arrays of one length; got "
                           f"{ {n: cols[n].shape for n in cols} }")
    return cols


def read_columns(path: str) -> dict[str, np.ndarray]:
    """The columns of one frame file, by name: an ``.npz`` without unpickling, a pickled
    DataFrame through :func:`read_pickled_frame`."""
    if path.endswith(CONVERTED_SUFFIX):
        return read_npz_frame(path)
    df = read_pickled_frame(path)
    return {str(c): df[c].to_numpy() for c in df.columns}


def write_npz_frame(path: str, columns: Mapping[str, np.ndarray]) -> None:
    """Write a frame's columns as ``path`` (``NN.npz``, zlib-compressed) atomically: into a
    temporary file of the same folder, then renamed over ``path``, so an interrupted write
    never leaves a half-written frame that the reader would prefer to the pickle. Object
    columns (which would need pickling) are a :class:`DatasetError` naming the column."""
    arrays = {}
    for name, a in columns.items():
        a = np.ascontiguousarray(a)
        if a.dtype == object:
            raise DatasetError(f"{path}: column {name!r} holds Python objects; it has no pickle-free form")
        arrays[str(name)] = a
    folder = os.path.dirname(path) or "."
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def sequence_folders(root: str) -> list[str]:
    """The sequence folders of a PandaSet root (those with a ``lidar/`` folder), sorted."""
    return sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d, "lidar")))


def convert_to_npz(root: str, out: str | None = None, *, overwrite: bool = False,
                   progress: Callable[[str], None] | None = None) -> dict[str, int]:
    """Convert every pickled frame of a PandaSet root (``lidar/NN`` and
    ``annotations/semseg/NN``, ``.pkl.gz`` or ``.pkl``) into ``NN.npz`` (one array per
    DataFrame column, :func:`write_npz_frame`: atomic), under ``out`` (default: beside the
    pickles, in ``root``), so that :class:`PandaSet` reads them without unpickling. With an
    ``out`` of its own the sequences' JSON files (``poses.json``, ``classes.json``) are copied
    there too, so ``out`` is a root that holds no pickle. A frame whose ``.npz`` is newer than
    its pickle is left alone unless ``overwrite``. This unpickles every frame once: run it on
    copies you trust. Returns the counts ``converted``, ``up_to_date`` and ``copied``."""
    import shutil

    if not root or not os.path.isdir(root):
        raise layout_error(f"PandaSet: data root {root!r} does not exist or is not a folder",
                           root or "", PANDASET_LAYOUT)
    out = root if out is None else out
    if os.path.abspath(out) != os.path.abspath(root) and os.path.exists(out) and not os.path.isdir(out):
        raise DatasetError(f"--out={out}: exists and is not a folder")
    seqs = sequence_folders(root)
    if not seqs:
        raise layout_error("PandaSet: no sequence folder with lidar/ under the data root", root, PANDASET_LAYOUT)
    counts = {"converted": 0, "up_to_date": 0, "copied": 0}
    for seq in seqs:
        for sub in ("lidar", os.path.join("annotations", "semseg")):
            src_dir = os.path.join(root, seq, sub)
            if not os.path.isdir(src_dir):
                continue
            dst_dir = os.path.join(out, seq, sub)
            os.makedirs(dst_dir, exist_ok=True)
            for stem in frame_stems(src_dir):
                src = find_frame_file(src_dir, stem, PICKLE_SUFFIXES)
                if src is None:
                    continue                       # converted only (an .npz of its own)
                dst = os.path.join(dst_dir, stem + CONVERTED_SUFFIX)
                if not overwrite and os.path.exists(dst) and os.path.getmtime(dst) >= os.path.getmtime(src):
                    counts["up_to_date"] += 1
                    continue
                write_npz_frame(dst, read_columns(src))
                counts["converted"] += 1
            if os.path.abspath(dst_dir) != os.path.abspath(src_dir):
                for name in sorted(os.listdir(src_dir)):
                    if name.endswith(".json"):
                        shutil.copy2(os.path.join(src_dir, name), os.path.join(dst_dir, name))
                        counts["copied"] += 1
        if progress:
            progress(f"{seq}: {counts['converted']} converted, {counts['up_to_date']} up to date so far")
    return counts


def pandaset_label_table(classes: dict, source: str = "classes.json") -> LabelTable:
    entries = []
    seen = set()
    for k, name in sorted(classes.items(), key=lambda kv: int(kv[0])):
        if name not in PANDASET_NAME_TO_CLASS:
            raise DatasetError(
                f"{source}: unknown PandaSet class name {name!r} (id {k}); "
                "add it to PANDASET_NAME_TO_CLASS"
            )
        cls = PANDASET_NAME_TO_CLASS[name]
        entries.append(LabelEntry(int(k), name, cls, cls is not None and cls not in seen))
        if cls is not None:
            seen.add(cls)
    return LabelTable(PANDASET_CLASSES, entries)


def pandaset_split(sequences: Sequence[str], split: str) -> tuple[str, ...]:
    """Deterministic 4:1 split: sorted sequences, every 5th (index % 5 == 4) -> val."""
    seqs = sorted(sequences)
    if split == "all":
        return tuple(seqs)
    if split == "train":
        return tuple(s for i, s in enumerate(seqs) if i % 5 != 4)
    if split == "val":
        return tuple(s for i, s in enumerate(seqs) if i % 5 == 4)
    raise UserInputError(f"PandaSet: unknown split {split!r}; choose from ['train', 'val', 'all'] (no test split)")


class PandaSet(LidarDataset):
    """PandaSet semantic segmentation, PandarGT points in the PandarGT's frame.

    Points [P, 3+F], ``feature_columns`` from ('i', 't'), default ('i',)
    (intensity, raw 0..255 times ``intensity_scale``; 't' is given as
    seconds since the frame's first point). ``frame``: ``'pandargt'`` (default
    for ``sensor=1``) or ``'pandar64'`` (default for ``sensor=0``: the frame of
    ``lidar/poses.json``); see the module docstring for what each frame is.

    Frames are read from ``NN.npz`` where converted (``experiments.convert_pandaset``; no
    unpickling), else from the pickles, which run any code stored in them: read only copies you
    trust. ``allow_pickle=False`` refuses pickled frames (a :class:`DatasetError` naming the
    first and the conversion command); with pickled frames indexed the reader warns once.
    """

    def __init__(
        self,
        root: str,
        split: str = "train",
        feature_columns: Sequence[str] | None = None,
        intensity_scale: float = 1.0,
        sensor: int = 1,
        on_bad_frame: str = "raise",
        frame: str | None = None,
        allow_pickle: bool = True,
    ):
        super().__init__(split, on_bad_frame)
        self.allow_pickle = bool(allow_pickle)
        if not root or not os.path.isdir(root):
            raise layout_error(f"PandaSet: data root {root!r} does not exist or is not a folder",
                               root or "", PANDASET_LAYOUT)
        self.root = root
        if feature_columns is None:
            feature_columns = PANDASET_INFO.feature_names
        self.feature_columns = check_feature_columns(feature_columns, ("i", "t"), "PandaSet")
        self.info = PANDASET_INFO.with_features(self.feature_columns)
        self.intensity_scale = float(intensity_scale)
        self.sensor = int(sensor)
        if frame is None:
            frame = "pandargt" if self.sensor == 1 else "pandar64"
        if frame not in PANDASET_FRAMES:
            raise UserInputError(f"PandaSet: unknown frame {frame!r}; choose from {list(PANDASET_FRAMES)}")
        self.frame = frame
        seq_dirs = sequence_folders(root)
        with_semseg = [d for d in seq_dirs if os.path.isdir(os.path.join(root, d, "annotations", "semseg"))]
        self.sequences_without_semseg = tuple(d for d in seq_dirs if d not in with_semseg)
        if not with_semseg:
            raise layout_error(
                "PandaSet: no sequence folder with lidar/ and annotations/semseg/ under the data root "
                f"(sequence folders with lidar/: {seq_dirs[:10]}{' ...' if len(seq_dirs) > 10 else ''})",
                root, PANDASET_LAYOUT,
            )
        self.sequences = pandaset_split(with_semseg, split)
        self._tables: dict[str, LabelTable] = {}
        self._poses: dict[str, list] = {}
        self._lidar_files: dict[tuple[str, str], str] = {}
        for seq in self.sequences:
            ldir = os.path.join(root, seq, "lidar")
            for stem in frame_stems(ldir):
                self._lidar_files[(seq, stem)] = find_frame_file(ldir, stem)
                self._items.append((seq, stem))
                self.frame_ids.append(f"{seq}/{stem}")
        if not self._items:
            raise layout_error(f"PandaSet: no lidar/NN.pkl.gz or lidar/NN.pkl frames (nor converted lidar/NN.npz) "
                               f"for split {split!r} "
                               f"(sequences {list(self.sequences)})", root, PANDASET_LAYOUT)
        pickled = [f for item in self._items for f in self._item_files(item) if is_pickle(f)]
        self.pickled_files = len(pickled)
        if pickled and not self.allow_pickle:
            raise DatasetError(f"{pickled[0]}: a pickled frame (and {len(pickled) - 1} more) with "
                               f"allow_pickle=False; convert them once: python -m "
                               f"experiments.convert_pandaset --data_root={root}")
        if pickled:
            warnings.warn(f"PandaSet({split}): {len(pickled)} frame file(s) are pickles, e.g. "
                          f"{pickled[0]}. " + PICKLE_WARNING.format(root=root), stacklevel=2)
        self._finalize_index()

    # -- per-sequence metadata ------------------------------------------------
    def _table(self, seq: str) -> LabelTable:
        if seq not in self._tables:
            path = os.path.join(self.root, seq, "annotations", "semseg", "classes.json")
            if not os.path.exists(path):
                raise layout_error(f"PandaSet: missing {path}", self.root, PANDASET_LAYOUT)
            try:
                with open(path) as f:
                    classes = json.load(f)
            except (OSError, json.JSONDecodeError) as e:
                raise DatasetError(f"{path}: cannot parse: {e}") from e
            self._tables[seq] = pandaset_label_table(classes, path)
        return self._tables[seq]

    def label_table(self, seq: str | None = None) -> LabelTable:
        return self._table(seq or self.sequences[0])

    def _poses_of(self, seq: str) -> list:
        if seq not in self._poses:
            path = os.path.join(self.root, seq, "lidar", "poses.json")
            if not os.path.exists(path):
                raise layout_error(f"PandaSet: missing {path}", self.root, PANDASET_LAYOUT)
            try:
                with open(path) as f:
                    poses = json.load(f)
            except (OSError, json.JSONDecodeError) as e:
                raise DatasetError(f"{path}: cannot parse: {e}") from e
            if not isinstance(poses, list):
                raise DatasetError(f"{path}: expected a JSON list of poses")
            self._poses[seq] = poses
        return self._poses[seq]

    def pose(self, i: int) -> dict:
        seq, stem = self._items[i]
        return self._poses_of(seq)[int(stem)]

    # -- reading ----------------------------------------------------------------
    def _item_path(self, item) -> str:
        return self._lidar_files[item]

    def _item_files(self, item) -> list[str]:
        semseg = self._semseg_path(item)
        return [self._item_path(item)] + ([semseg] if semseg else [])

    def _semseg_path(self, item) -> str | None:
        seq, stem = item
        return find_frame_file(os.path.join(self.root, seq, "annotations", "semseg"), stem)

    def _semseg_missing(self, item) -> str:
        seq, stem = item
        base = os.path.join(self.root, seq, "annotations", "semseg", stem)
        return f"{base}.pkl.gz (or {stem}.pkl)"

    def _precheck(self, item):
        p = self._item_path(item)
        if os.path.getsize(p) == 0:
            return p, "empty file"
        if self._semseg_path(item) is None:
            return self._semseg_missing(item), "semseg file missing"
        return None

    def _load(self, item) -> Frame:
        seq, stem = item
        lpath = self._item_path(item)
        spath = self._semseg_path(item)
        df = read_columns(lpath)
        missing = [c for c in ("x", "y", "z", "d", *self.feature_columns) if c not in df]
        if missing:
            raise DatasetError(f"{lpath}: lidar frame lacks column(s) {missing}; has {list(df)}")
        poses = self._poses_of(seq)
        fi = int(stem)
        if fi >= len(poses):
            raise DatasetError(
                f"{os.path.join(self.root, seq, 'lidar', 'poses.json')}: {len(poses)} poses, no pose for frame {stem}"
            )
        if spath is None:
            raise DatasetError(f"{self._semseg_missing(item)}: semseg file missing for {lpath}")
        sem = read_columns(spath)
        if "class" not in sem:
            raise DatasetError(f"{spath}: semseg frame lacks column 'class'; has {list(sem)}")
        rows, sem_rows = len(df["x"]), len(sem["class"])
        if sem_rows != rows:
            raise DatasetError(f"{spath}: {sem_rows} semseg rows but its lidar frame {lpath} has {rows} rows")
        keep = df["d"] == self.sensor
        n = int(keep.sum())
        if n == 0:
            raise DatasetError(f"{lpath}: empty frame: no points with d == {self.sensor} (PandarGT)")
        xyz = world_to_sensor(np.stack([df["x"], df["y"], df["z"]], axis=1)[keep], poses[fi])
        if self.frame == "pandargt":
            xyz = pandar64_to_pandargt(xyz)
        cols = [xyz.astype(np.float32)]
        for c in self.feature_columns:
            v = df[c][keep].astype(np.float64)
            if c == "t":  # absolute UNIX seconds: keep the offset within the frame (float32-safe)
                v = v - v.min()
            elif c == "i" and self.intensity_scale != 1.0:
                v = v * self.intensity_scale
            v = v.astype(np.float32)
            cols.append(v[:, None])
        points = np.ascontiguousarray(np.concatenate(cols, axis=1), dtype=np.float32)
        raw = sem["class"][keep]
        labels = self._table(seq).to_class(raw, source=spath)
        return Frame(points=points, labels=labels, frame_id=f"{seq}/{stem}", path=lpath)

    # -- predictions ------------------------------------------------------------
    def prediction_path(self, out_root: str, frame_id: str) -> str:
        """``out_root/<seq>/predictions/NN.npy`` for a frame id ``'<seq>/NN'``."""
        seq, stem = frame_id.split("/")
        return os.path.join(out_root, seq, "predictions", stem + ".npy")

    def write_prediction(self, out_root: str, frame_id: str, labels: np.ndarray) -> str:
        """Write frame ``frame_id``'s class predictions (one per point of the predicted sensor)
        as PandaSet class ids aligned with the rows of its ``lidar/NN`` (the module docstring's
        layout): the lidar file's ``d`` column places them (read again, from the ``.npz`` where
        converted)."""
        seq, stem = frame_id.split("/")
        lpath = self._lidar_files.get((seq, stem))
        if lpath is None:
            raise DatasetError(f"PandaSet: no frame {frame_id!r} in split {self.split!r}")
        d = read_columns(lpath).get("d")
        if d is None:
            raise DatasetError(f"{lpath}: lidar frame lacks column 'd'")
        keep = d == self.sensor
        labels = np.asarray(labels)
        if labels.shape != (int(keep.sum()),):
            raise DatasetError(f"{frame_id}: {labels.shape[0] if labels.ndim else 0} predictions for the "
                               f"{int(keep.sum())} points with d == {self.sensor} of {lpath}")
        raw = self._table(seq).to_raw(labels)
        if raw.size and int(raw.max()) > 255:
            raise DatasetError(f"{frame_id}: PandaSet class id {int(raw.max())} does not fit uint8")
        out = np.zeros(d.shape[0], np.uint8)
        out[keep] = raw
        path = self.prediction_path(out_root, frame_id)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        np.save(path, out, allow_pickle=False)
        return path

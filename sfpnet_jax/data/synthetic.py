"""Synthetic LiDAR datasets written in the SemanticKITTI layout.

``write_synthetic`` renders frames with :mod:`sfpnet_jax.data.simulator`
and writes::

    ROOT/
    ├── synthetic.json              generator parameters + class table
    └── sequences/
        ├── 00/  train              velodyne/NNNNNN.bin   float32 x,y,z,intensity
        ├── 01/  val                labels/NNNNNN.label   uint32 raw id | instance << 16
        └── 02/  test (optional, labelled)

Raw ids are SemanticKITTI's (road 40, car 10, ...), so a synthetic root also
reads through :class:`~sfpnet_jax.data.semantickitti.SemanticKITTI`;
:class:`SyntheticDataset` reads it with the simulator's own 12-class table
(stored in ``synthetic.json``) through the same KITTI-layout reader code.

Without a root, ``SyntheticDataset`` generates a small set on first use in
``$SFPNET_JAX_CACHE_DIR/synthetic/<lidar>_<n>_<seed>[_<scene>]`` (default
cache root ``~/.cache/sfpnet_jax``) or ``cache_dir``. Generation writes to a
temporary sibling folder and renames it into place, so an interrupted run
never leaves a half-written cache; a cache written by another simulator
version or with other parameters is regenerated.

Frame ``i`` of sequence ``s`` uses scene seed ``SeedSequence([seed, s, i //
frames_per_scene])`` and ``frame_index = i % frames_per_scene`` (the sensor
drives 1 m per frame through the same scene).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import time
from typing import Callable, Sequence

import numpy as np

from .base import DatasetError, LabelTable, layout_error
from .palette import default_palette
from .semantickitti import KittiLayoutDataset
from .simulator import (
    LIDARS,
    MAX_FRAMES_PER_SCENE,
    SCENES,
    SIMULATOR_VERSION,
    SYNTHETIC_TABLE,
    simulate_scan,
    synthetic_info,
)

META_NAME = "synthetic.json"
FORMAT = "sfpnet_jax.synthetic"
SPLIT_SEQUENCES = {"train": "00", "val": "01", "test": "02"}

SYNTHETIC_LAYOUT = """\
  ROOT/
  ├── synthetic.json             written by experiments/make_synthetic.py (class table, parameters)
  └── sequences/
      ├── 00/                    train
      │   ├── velodyne/
      │   │   └── 000000.bin     float32 x,y,z,intensity per point
      │   └── labels/
      │       └── 000000.label   uint32 per point: raw id (low 16 bits) | instance << 16
      ├── 01/                    val
      └── 02/                    test (optional)
"""


def cache_root() -> str:
    return os.environ.get("SFPNET_JAX_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "sfpnet_jax"
    )


def default_cache_dir(lidar: str, num_frames: int, seed: int, scene: str = "street") -> str:
    name = f"{lidar}_{num_frames}_{seed}" + ("" if scene == "street" else f"_{scene}")
    return os.path.join(cache_root(), "synthetic", name)


def split_sizes(num_frames: int, val_fraction: float = 0.2, test_frames: int = 0) -> dict[str, int]:
    """num_frames labelled frames -> {'train', 'val'[, 'test']} sizes."""
    if num_frames < 1:
        raise ValueError("num_frames must be >= 1")
    n_val = 0 if num_frames < 2 else max(1, int(round(num_frames * val_fraction)))
    sizes = {"train": num_frames - n_val, "val": n_val}
    if test_frames:
        sizes["test"] = int(test_frames)
    return sizes


def _frame_seed(seed: int, seq: int, scene_idx: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(seq), int(scene_idx)]).generate_state(1)[0])


def _scene_kind(scene: str, seq: int, scene_idx: int) -> str:
    if scene == "mixed":
        return SCENES[(seq + scene_idx) % len(SCENES)]
    return scene


def _params(lidar, num_frames, seed, scene, val_fraction, test_frames, frames_per_scene) -> dict:
    return {
        "lidar": lidar,
        "num_frames": int(num_frames),
        "seed": int(seed),
        "scene": scene,
        "val_fraction": float(val_fraction),
        "test_frames": int(test_frames),
        "frames_per_scene": int(frames_per_scene),
    }


def write_synthetic(
    out_dir: str,
    lidar: str = "spinning",
    num_frames: int = 32,
    seed: int = 0,
    scene: str = "street",
    val_fraction: float = 0.2,
    test_frames: int = 0,
    frames_per_scene: int = 1,
    overwrite: bool = False,
    progress: Callable[[str], None] | None = None,
) -> str:
    """Render a synthetic dataset into ``out_dir`` (atomically). Returns out_dir.

    ``num_frames`` labelled frames are split train/val by ``val_fraction``;
    ``test_frames`` extra (labelled) frames go to sequence 02.
    """
    if lidar not in LIDARS:
        raise ValueError(f"unknown lidar {lidar!r}; choose from {tuple(LIDARS)}")
    if scene not in (*SCENES, "mixed"):
        raise ValueError(f"unknown scene {scene!r}; choose from {SCENES + ('mixed',)}")
    if not 1 <= frames_per_scene <= MAX_FRAMES_PER_SCENE:
        raise ValueError(f"frames_per_scene must be in [1, {MAX_FRAMES_PER_SCENE}]")
    out_dir = os.path.abspath(out_dir)
    if os.path.exists(out_dir) and not overwrite:
        raise FileExistsError(f"{out_dir} exists (pass overwrite=True / --overwrite to replace it)")
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=parent, prefix=f".{os.path.basename(out_dir)}.tmp-")
    try:
        sizes = split_sizes(num_frames, val_fraction, test_frames)
        t0 = time.perf_counter()
        counts = np.zeros(SYNTHETIC_TABLE.num_classes + 1, np.int64)
        n_points = []
        for split, n in sizes.items():
            seq = SPLIT_SEQUENCES[split]
            si = int(seq)
            vdir = os.path.join(tmp, "sequences", seq, "velodyne")
            ldir = os.path.join(tmp, "sequences", seq, "labels")
            os.makedirs(vdir)
            os.makedirs(ldir)
            for i in range(n):
                k = i // frames_per_scene
                scan = simulate_scan(lidar, _frame_seed(seed, si, k), _scene_kind(scene, si, k), i % frames_per_scene)
                scan.points.astype(np.float32).tofile(os.path.join(vdir, f"{i:06d}.bin"))
                scan.raw_labels.astype(np.uint32).tofile(os.path.join(ldir, f"{i:06d}.label"))
                lab = np.where(scan.labels == 255, SYNTHETIC_TABLE.num_classes, scan.labels)
                counts += np.bincount(lab, minlength=counts.size)
                n_points.append(len(scan.points))
                if progress:
                    progress(f"{split} {i + 1}/{n}: {len(scan.points)} points")
        meta = {
            "format": FORMAT,
            "simulator_version": SIMULATOR_VERSION,
            "params": _params(lidar, num_frames, seed, scene, val_fraction, test_frames, frames_per_scene),
            "lidar_kind": LIDARS[lidar].kind,
            "record_fields": ["x", "y", "z", "intensity"],
            "splits": {s: [SPLIT_SEQUENCES[s]] for s in sizes},
            "frames": sizes,
            "label_table": SYNTHETIC_TABLE.to_json(),
            "stats": {
                "seconds": round(time.perf_counter() - t0, 3),
                "points_per_frame_mean": float(np.mean(n_points)),
                "class_points": {
                    n: int(c) for n, c in zip(list(SYNTHETIC_TABLE.class_names) + ["ignore"], counts)
                },
            },
        }
        with open(os.path.join(tmp, META_NAME), "w") as f:
            json.dump(meta, f, indent=1)
        _swap_into_place(tmp, out_dir, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _swap_into_place(tmp: str, out_dir: str, overwrite: bool):
    if os.path.exists(out_dir):
        if not overwrite:
            raise FileExistsError(out_dir)
        stale = tempfile.mkdtemp(dir=os.path.dirname(out_dir), prefix=f".{os.path.basename(out_dir)}.old-")
        os.rmdir(stale)
        try:
            os.rename(out_dir, stale)
        except FileNotFoundError:
            stale = None
        os.rename(tmp, out_dir)
        if stale:
            shutil.rmtree(stale, ignore_errors=True)
    else:
        os.rename(tmp, out_dir)


def read_meta(root: str) -> dict | None:
    path = os.path.join(root, META_NAME)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            meta = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: cannot parse: {e}") from e
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{path}: not a {FORMAT} metadata file")
    return meta


def ensure_synthetic(
    out_dir: str | None = None,
    lidar: str = "spinning",
    num_frames: int = 64,
    seed: int = 0,
    scene: str = "street",
    val_fraction: float = 0.2,
    test_frames: int = 0,
    frames_per_scene: int = 1,
    progress: Callable[[str], None] | None = None,
) -> str:
    """Return a folder holding this synthetic set, generating it if needed."""
    out_dir = out_dir or default_cache_dir(lidar, num_frames, seed, scene)
    want = _params(lidar, num_frames, seed, scene, val_fraction, test_frames, frames_per_scene)
    try:
        meta = read_meta(out_dir) if os.path.isdir(out_dir) else None
    except DatasetError:
        meta = None
    if meta and meta.get("simulator_version") == SIMULATOR_VERSION and meta.get("params") == want:
        return out_dir
    try:
        return write_synthetic(out_dir, lidar, num_frames, seed, scene, val_fraction, test_frames,
                               frames_per_scene, overwrite=True, progress=progress)
    except OSError:
        # A concurrent writer may have won the rename; accept its result if valid.
        meta = read_meta(out_dir) if os.path.isdir(out_dir) else None
        if meta and meta.get("simulator_version") == SIMULATOR_VERSION and meta.get("params") == want:
            return out_dir
        raise


class SyntheticDataset(KittiLayoutDataset):
    """Synthetic frames read back from a KITTI-layout root.

    With ``root=None`` the set is generated (once) into the cache; see
    :func:`ensure_synthetic`. ``num_frames`` (train + val), ``seed``,
    ``scene`` ('street' | 'industrial' | 'mixed') and ``lidar`` select it.
    With a root, the parameters come from its ``synthetic.json``.
    Points [P, 4] (x, y, z, intensity) by default.
    """

    dataset_name = "synthetic"
    record_fields = ("x", "y", "z", "intensity")
    scan_dir = "velodyne"

    def __init__(
        self,
        root: str | None = None,
        lidar: str | None = None,
        split: str = "train",
        num_frames: int = 64,
        seed: int = 0,
        scene: str = "street",
        cache_dir: str | None = None,
        test_frames: int = 0,
        feature_columns: Sequence[str] | None = None,
        on_bad_frame: str = "raise",
    ):
        if root is None:
            root = ensure_synthetic(cache_dir, lidar or "spinning", num_frames, seed, scene, test_frames=test_frames)
        if not os.path.isdir(root):
            raise layout_error(f"synthetic: data root {root!r} does not exist", root, SYNTHETIC_LAYOUT,
                               "Write one with: python -m experiments.make_synthetic --out ROOT")
        meta = read_meta(root)
        if meta is None:
            raise layout_error(f"synthetic: no {META_NAME} under the data root", root, SYNTHETIC_LAYOUT,
                               "Write one with: python -m experiments.make_synthetic --out ROOT")
        self.meta = meta
        self.lidar = meta["params"]["lidar"]
        if lidar is not None and lidar != self.lidar:
            raise ValueError(f"{root} holds lidar={self.lidar!r} frames, not {lidar!r}")
        table = LabelTable.from_json(meta["label_table"])
        info = synthetic_info(self.lidar)
        if table.class_names != info.class_names:
            info = dataclasses.replace(info, class_names=table.class_names,
                                       palette=default_palette(table.class_names))
        super().__init__(
            root,
            split,
            info=info,
            label_table=table,
            splits={k: tuple(v) for k, v in meta["splits"].items()},
            layout=SYNTHETIC_LAYOUT,
            feature_columns=feature_columns,
            unlabelled_splits=(),
            on_bad_frame=on_bad_frame,
        )

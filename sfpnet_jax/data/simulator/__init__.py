"""Procedural LiDAR simulator: scene generator + vectorised NumPy ray caster.

``simulate_frame(lidar, seed, scene, frame_index)`` returns a labelled
:class:`~sfpnet_jax.data.base.Frame` in the sensor frame (x forward, z up,
points [P, 4] = x, y, z, intensity in [0, 1]); deterministic in its
arguments. The scene is built from ``seed`` only; ``frame_index`` moves the
sensor 1 m along the road per frame and advances the scan pattern (the
hybrid-solid pattern covers different directions every frame).

Sensor model: closest analytic hit per ray, Gaussian range noise
(``LidarSpec.range_noise``, 2 cm), random dropout rising with range, loss
of weak returns (low reflectivity x grazing incidence x range^-2), a
fraction of spurious returns at random ranges labelled ``unlabeled``
(ignore), intensity = reflectivity x (0.25 + 0.75 |cos incidence|) x
lognormal noise.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..base import IGNORE_LABEL, DatasetInfo, Frame, LabelEntry, LabelTable
from ..palette import default_palette
from .geometry import Scene, SceneBuilder, cast_rays
from .patterns import LIDARS, LidarSpec, ray_directions
from .scenes import RAW, SCENES, make_scene

SYNTHETIC_CLASSES = (
    "road", "sidewalk", "terrain", "building", "vegetation", "trunk", "car", "truck", "person",
    "pole", "traffic-sign", "fence",
)

SYNTHETIC_TABLE = LabelTable(
    SYNTHETIC_CLASSES,
    [
        LabelEntry(RAW["unlabeled"], "unlabeled", None),
        LabelEntry(RAW["car"], "car", "car", True),
        LabelEntry(RAW["truck"], "truck", "truck", True),
        LabelEntry(RAW["person"], "person", "person", True),
        LabelEntry(RAW["road"], "road", "road", True),
        LabelEntry(RAW["sidewalk"], "sidewalk", "sidewalk", True),
        LabelEntry(RAW["building"], "building", "building", True),
        LabelEntry(RAW["fence"], "fence", "fence", True),
        LabelEntry(RAW["lane-marking"], "lane-marking", "road"),
        LabelEntry(RAW["vegetation"], "vegetation", "vegetation", True),
        LabelEntry(RAW["trunk"], "trunk", "trunk", True),
        LabelEntry(RAW["terrain"], "terrain", "terrain", True),
        LabelEntry(RAW["pole"], "pole", "pole", True),
        LabelEntry(RAW["traffic-sign"], "traffic-sign", "traffic-sign", True),
    ],
)

SIMULATOR_VERSION = 1
FRAME_STEP_M = 1.0  # sensor advance per frame_index
MAX_FRAMES_PER_SCENE = 30  # the ego corridor is kept free for this many frames


def synthetic_info(lidar: str = "spinning") -> DatasetInfo:
    return DatasetInfo(
        name="synthetic",
        class_names=SYNTHETIC_CLASSES,
        ignore_label=IGNORE_LABEL,
        num_input_channels=4,
        lidar_kind=LIDARS[lidar].kind,
        voxel_size=0.1,
        palette=default_palette(SYNTHETIC_CLASSES),
        feature_names=("intensity",),
    )


@dataclasses.dataclass
class Scan:
    points: np.ndarray  # float32 [P, 4] x, y, z, intensity (sensor frame)
    raw_labels: np.ndarray  # uint32 [P]: raw semantic id | instance << 16
    labels: np.ndarray  # int32 [P] class index or 255
    num_rays: int
    sensor_pose: np.ndarray  # [4, 4] sensor -> world


def _spec(lidar: str | LidarSpec) -> LidarSpec:
    if isinstance(lidar, LidarSpec):
        return lidar
    if lidar not in LIDARS:
        raise ValueError(f"unknown lidar {lidar!r}; choose from {tuple(LIDARS)}")
    return LIDARS[lidar]


def simulate_scan(
    lidar: str | LidarSpec = "spinning",
    seed: int = 0,
    scene: str = "street",
    frame_index: int = 0,
) -> Scan:
    spec = _spec(lidar)
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; choose from {SCENES}")
    rng_scene = np.random.default_rng([int(seed), 0])
    geom, ego_y = make_scene(scene, rng_scene, ego_path=MAX_FRAMES_PER_SCENE * FRAME_STEP_M)
    yaw0 = rng_scene.normal(0.0, np.deg2rad(2.0))
    phase = rng_scene.uniform(0.0, 1000.0)
    rng = np.random.default_rng([int(seed), 1, int(frame_index)])
    yaw = yaw0 + rng.normal(0.0, np.deg2rad(0.3))
    origin = np.array([FRAME_STEP_M * frame_index, ego_y, spec.height], np.float32)

    d_local = ray_directions(spec, rng, phase=phase, frame_index=frame_index)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)
    d_world = d_local @ rot.T
    fwd = rot[:, 0] if spec.forward else None
    t, normal, raw, inst, refl = cast_rays(geom, origin, d_world, spec.max_range, forward=fwd)

    R = d_local.shape[0]
    hit = np.isfinite(t)
    cos_inc = np.abs((normal * d_world).sum(1))
    tt = np.where(hit, t, 1.0)
    p_drop = spec.dropout + 0.08 * (tt / spec.max_range) ** 2
    energy = refl * np.maximum(cos_inc, 0.02) * (30.0 / np.maximum(tt, 1.0)) ** 2
    keep = hit & (rng.random(R) >= p_drop) & (energy > 2e-3)
    rng_noise = rng.normal(0.0, spec.range_noise, R).astype(np.float32)
    rng_int = rng.lognormal(0.0, 0.1, R).astype(np.float32)
    # spurious returns (dust, multipath): any ray, random range, unlabeled
    spur = rng.random(R) < spec.spurious
    spur_t = rng.uniform(0.8, 1.0, R).astype(np.float32) * np.where(hit, np.minimum(t, 40.0), 40.0)
    sel = keep | spur
    spur = spur[sel]
    t_out = np.where(spur, spur_t[sel], t[sel]) + rng_noise[sel]
    intensity = np.clip(refl * (0.25 + 0.75 * cos_inc) * rng_int, 0.0, 1.0)[sel]
    intensity = np.where(spur, rng.uniform(0.0, 0.1, spur.size), intensity)
    raw_out = np.where(spur, RAW["unlabeled"], raw[sel]).astype(np.uint32)
    inst_out = np.where(spur, 0, inst[sel]).astype(np.uint32)

    xyz = d_local[sel] * t_out[:, None]
    points = np.concatenate([xyz, intensity[:, None]], axis=1).astype(np.float32)
    labels = SYNTHETIC_TABLE.to_class(raw_out, source=f"simulator seed={seed}")
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, origin
    return Scan(points, raw_out | (inst_out << np.uint32(16)), labels, R, pose)


def simulate_frame(
    lidar: str | LidarSpec = "spinning",
    seed: int = 0,
    scene: str = "street",
    frame_index: int = 0,
) -> Frame:
    """One labelled synthetic frame (see module docstring)."""
    scan = simulate_scan(lidar, seed, scene, frame_index)
    name = lidar if isinstance(lidar, str) else lidar.kind
    return Frame(
        points=scan.points,
        labels=scan.labels,
        frame_id=f"sim-{name}-{scene}-{seed}/{frame_index:06d}",
        path=f"<simulator lidar={name} scene={scene} seed={seed} frame={frame_index}>",
    )


__all__ = [
    "LIDARS",
    "LidarSpec",
    "RAW",
    "SCENES",
    "SIMULATOR_VERSION",
    "SYNTHETIC_CLASSES",
    "SYNTHETIC_TABLE",
    "Scan",
    "Scene",
    "SceneBuilder",
    "cast_rays",
    "make_scene",
    "ray_directions",
    "simulate_frame",
    "simulate_scan",
    "synthetic_info",
]

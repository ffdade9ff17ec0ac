"""Interpretability of SFPNet: what its focal kernels, gates and modulators do, and pictures.

Model-side analysis (this module; arrays in, arrays out, no datasets or CLI):

* :func:`prepare_frame`: points (+ labels) -> voxelized single-frame :class:`SparseBatch`.
* :func:`forward`: jitted ``apply`` (cached per model config) returning voxel logits and the
  sown ``intermediates`` (per SFPM: ``gates`` [N, L+1] and ``modulator`` [N, C]).
* :func:`sfpm_outputs` / :func:`focal_kernel_magnitudes`: one U-Net level's SFPM intermediates
  / the channel-averaged ``|W|`` of its focal convolution kernels.
* :func:`level_rows` / :func:`point_rows`: the ancestor voxel, at a coarser level, of every
  level-0 voxel / every point (through the stride-2 rulebooks).
* :func:`voxel_label_counts`, :func:`cosine_similarity`, :func:`pick_query`.

U-Net levels are 1-based here, as in the paper and ``SFPNetConfig.unet_layers`` (level 1 is
the finest, ``batch.levels[0]``).

Figures: :mod:`sfpnet_jax.viz.figures`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping, Sequence

import numpy as np

from sfpnet_jax.model import structure
from sfpnet_jax.model.config import SFPNetConfig

from . import figures
from .figures import (correlation_figure, gate_names, gates_bev_figure, gates_hist_figure,
                      kernel_grid_figure, label_distribution_figure, predictions_figure,
                      save_figure)

VEHICLE_NAMES = ("car", "vehicle", "other-vehicle", "truck", "bus", "trailer", "construction_vehicle",
                 "motorcycle", "bicycle")


# --------------------------------------------------------------------------------------------
# Inputs and forward pass


@dataclasses.dataclass
class FrameInputs:
    """One frame ready for the model.

    points: [P, C] float32 (after the optional crop); labels: [P] int32 or None;
    batch: the single-frame SparseBatch (with point indices); origin: [3] world position of
    level-1 voxel (0, 0, 0)'s corner; voxel_size: level-1 voxel edge (metres).
    """

    points: np.ndarray
    labels: np.ndarray | None
    batch: Any
    origin: np.ndarray
    voxel_size: float

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def point_voxel(self) -> np.ndarray:
        """[P] level-1 row of every point (-1: dropped by the voxelizer)."""
        pv = np.asarray(self.batch.point_voxel)[:self.num_points].astype(np.int64)
        return np.where(pv < self.batch.levels[0].capacity, pv, -1)

    def voxel_size_at(self, level: int) -> float:
        return self.voxel_size * 2 ** (level - 1)


def crop_points(points: np.ndarray, labels: np.ndarray | None, radius: float):
    """Keep the points within ``radius`` metres (horizontal) of the sensor."""
    keep = np.hypot(points[:, 0], points[:, 1]) < radius
    return points[keep], (None if labels is None else labels[keep])


def prepare_frame(points: np.ndarray, labels: np.ndarray | None, cfg: SFPNetConfig,
                  voxel_size: float, *, crop: float = 0.0, point_range: Sequence[float] | None = None,
                  policy=None, tile: int | None = None, ignore_label: int = 255,
                  name: str = "frame") -> FrameInputs:
    """Voxelize one frame as evaluation does (mean features, majority labels) and pack it into a
    single-frame batch with the rulebooks ``cfg`` needs (the input pipeline's
    :func:`~sfpnet_jax.data.pipeline.single_frame_batch`). ``crop`` > 0 first keeps the points
    within that horizontal radius (metres)."""
    from sfpnet_jax.data import Frame
    from sfpnet_jax.data.pipeline import single_frame_batch

    points = np.asarray(points, np.float32)
    labels = None if labels is None else np.asarray(labels, np.int32)
    if crop and crop > 0:
        points, labels = crop_points(points, labels, crop)
    if points.shape[1] != cfg.input_c:
        raise ValueError(f"{name}: points have {points.shape[1]} columns but the model takes "
                         f"input_c={cfg.input_c}")
    batch, v = single_frame_batch(Frame(points=points, labels=labels, frame_id=name, path=""), cfg,
                                  voxel_size, point_range=point_range, policy=policy, tile=tile,
                                  ignore_label=ignore_label)
    return FrameInputs(points=points, labels=labels, batch=batch,
                       origin=np.asarray(v.origin, np.float64), voxel_size=float(voxel_size))


@functools.lru_cache(maxsize=8)
def _apply_fn(cfg: SFPNetConfig):
    import jax

    from sfpnet_jax.model.sfpnet import SFPNet

    model = SFPNet(cfg)

    def run(variables, batch):
        logits, state = model.apply(variables, batch, train=False, mutable=["intermediates"])
        return logits, state["intermediates"]

    return jax.jit(run)


def forward(cfg: SFPNetConfig, variables: Mapping, batch) -> tuple[np.ndarray, dict]:
    """Inference ``(voxel logits [N0, K], intermediates)`` as NumPy. The jitted function is
    cached per config, so frames of equal shapes compile once per process."""
    import jax

    v = {k: variables[k] for k in ("params", "batch_stats") if k in variables}
    logits, inter = _apply_fn(cfg)(v, batch)
    return np.asarray(logits), jax.tree_util.tree_map(np.asarray, inter)


def sfp_levels(cfg: SFPNetConfig) -> list[int]:
    """1-based U-Net levels that carry an SFP block."""
    return [l + 1 for l in range(cfg.num_levels) if cfg.has_sfp_block(l)]


def check_level(cfg: SFPNetConfig, level: int) -> int:
    if level not in sfp_levels(cfg):
        raise ValueError(f"U-Net level {level} has no SFP block; levels with one: {sfp_levels(cfg)}")
    return level


def sfpm_outputs(intermediates: Mapping, level: int) -> dict[str, np.ndarray]:
    """``{'gates': [N, L(+1)], 'modulator': [N, C]}`` of the SFPM at 1-based ``level``."""
    inter = intermediates.get("intermediates", intermediates)
    try:
        node = structure.lookup(inter, structure.sfpm_path(level - 1))
    except KeyError:
        raise KeyError(f"no SFPM intermediates at U-Net level {level}") from None
    return {k: np.asarray(node[k][0]) for k in ("gates", "modulator")}


def focal_kernels(params: Mapping, cfg: SFPNetConfig, level: int) -> list[np.ndarray]:
    """The focal convolution kernels of 1-based ``level``, each ``[kx, ky, kz, C_in, C_out]``."""
    params = params.get("params", params)
    check_level(cfg, level)
    out = []
    for j, spec in enumerate(cfg.focal_kernels(level - 1)):
        ctx = structure.VariablePath(structure.FOCALBLK, "ctx", "kernel", level - 1,
                                     part=structure.SFPM, focal_level=j)
        w = np.asarray(structure.lookup(params, ctx.path), np.float32)
        if w.shape[0] != spec.volume:
            raise ValueError(f"level {level} focal {j + 1}: kernel has {w.shape[0]} taps, config "
                             f"says {spec.size}")
        out.append(w.reshape(tuple(spec.size) + w.shape[1:]))
    return out


def focal_kernel_magnitudes(params: Mapping, cfg: SFPNetConfig) -> dict[int, list[np.ndarray]]:
    """Per SFP level (1-based), per focal level: ``mean |W|`` over input and output channels,
    a ``(kx, ky, kz)`` cube."""
    return {lvl: [np.abs(w).mean(axis=(3, 4)) for w in focal_kernels(params, cfg, lvl)]
            for lvl in sfp_levels(cfg)}


# --------------------------------------------------------------------------------------------
# Voxel hierarchy


def parent_rows(batch, level: int) -> np.ndarray:
    """[capacity of ``level``] row at ``level + 1`` of every row of 1-based ``level`` (-1 for
    padding), from the stride-2 rulebook's (fine row, coarse row) pairs."""
    fine = batch.levels[level - 1]
    coarse = batch.levels[level]
    rb = fine.down
    cap_in, cap_out = fine.capacity, coarse.capacity
    i = np.asarray(rb.in_rows).ravel()
    o = np.asarray(rb.out_rows).ravel()
    real = (i < cap_in) & (o < cap_out)
    parent = np.full(cap_in, -1, np.int64)
    parent[i[real]] = o[real]
    valid = np.asarray(fine.valid)
    if (parent[valid] < 0).any():
        raise AssertionError(f"level {level}: a valid voxel has no parent at level {level + 1}")
    return parent


def level_rows(batch, level: int) -> np.ndarray:
    """[N0 capacity] the ancestor row at 1-based ``level`` of every level-1 row (-1: padding)."""
    valid = np.asarray(batch.levels[0].valid)
    rows = np.where(valid, np.arange(valid.shape[0]), -1).astype(np.int64)
    for l in range(1, level):
        p = parent_rows(batch, l)
        rows = np.where(rows >= 0, p[np.maximum(rows, 0)], -1)
    return rows


def point_rows(inputs: FrameInputs, level: int) -> np.ndarray:
    """[P] row at 1-based ``level`` of every point's ancestor voxel (-1: dropped point)."""
    pv = inputs.point_voxel
    lr = level_rows(inputs.batch, level)
    return np.where(pv >= 0, lr[np.maximum(pv, 0)], -1)


def num_voxels(batch, level: int) -> int:
    return int(np.asarray(batch.levels[level - 1].valid).sum())


def voxel_centers(inputs: FrameInputs, level: int) -> np.ndarray:
    """[N_level, 3] metric centres of the valid voxels of 1-based ``level``."""
    lv = inputs.batch.levels[level - 1]
    n = num_voxels(inputs.batch, level)
    c = np.asarray(lv.coords)[:n, 1:4].astype(np.float64)
    return inputs.origin + (c + 0.5) * inputs.voxel_size_at(level)


def voxel_label_counts(rows: np.ndarray, labels: np.ndarray, num_rows: int, num_classes: int,
                       ignore_label: int = 255) -> np.ndarray:
    """[num_rows, K] points of each class per voxel (``rows`` [P]: voxel of each point, < 0
    skipped; ignored labels skipped)."""
    rows = np.asarray(rows, np.int64)
    labels = np.asarray(labels, np.int64)
    ok = (rows >= 0) & (rows < num_rows) & (labels >= 0) & (labels < num_classes) & (labels != ignore_label)
    flat = np.bincount(rows[ok] * num_classes + labels[ok], minlength=num_rows * num_classes)
    return flat.reshape(num_rows, num_classes)


def majority_labels(counts: np.ndarray, ignore_label: int = 255) -> np.ndarray:
    """[N] most frequent class per voxel of :func:`voxel_label_counts` (ignore_label if none)."""
    lab = counts.argmax(1)
    return np.where(counts.sum(1) > 0, lab, ignore_label).astype(np.int32)


# --------------------------------------------------------------------------------------------
# Correlation


def cosine_similarity(features: np.ndarray, query: int, eps: float = 1e-8) -> np.ndarray:
    """[N] cosine similarity of every row of ``features`` [N, C] to row ``query``."""
    f = np.asarray(features, np.float64)
    norms = np.linalg.norm(f, axis=1)
    q = f[query]
    return (f @ q / np.maximum(norms * norms[query], eps)).astype(np.float32)


def default_query_class(class_names: Sequence[str]) -> int | None:
    """A car/vehicle-like class if the dataset has one (first match in :data:`VEHICLE_NAMES`)."""
    low = [c.lower() for c in class_names]
    for want in VEHICLE_NAMES:
        for i, c in enumerate(low):
            if c == want:
                return i
    for i, c in enumerate(low):
        if "car" in c.split() or "vehicle" in c:
            return i
    return None


def pick_query(counts: np.ndarray, cls: int | None) -> int:
    """The voxel with the most points of class ``cls`` (of any class when ``cls`` is None or
    absent from the frame)."""
    if counts.shape[0] == 0:
        raise ValueError("no voxels to pick a query from")
    if cls is not None and counts[:, cls].max() > 0:
        return int(counts[:, cls].argmax())
    return int(counts.sum(1).argmax())


__all__ = [
    "FrameInputs",
    "VEHICLE_NAMES",
    "check_level",
    "correlation_figure",
    "cosine_similarity",
    "crop_points",
    "default_query_class",
    "figures",
    "focal_kernel_magnitudes",
    "focal_kernels",
    "forward",
    "gate_names",
    "gates_bev_figure",
    "gates_hist_figure",
    "kernel_grid_figure",
    "label_distribution_figure",
    "level_rows",
    "majority_labels",
    "num_voxels",
    "parent_rows",
    "pick_query",
    "point_rows",
    "predictions_figure",
    "prepare_frame",
    "save_figure",
    "sfp_levels",
    "sfpm_outputs",
    "voxel_centers",
    "voxel_label_counts",
]

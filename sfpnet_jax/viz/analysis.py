"""Pure NumPy analysis behind the figures (no matplotlib): the spatial layout and spread of
focal kernels, gate names, view extents and the perspective projection of point views.

Drawing: :mod:`sfpnet_jax.viz.figures`; model-side analysis (forward pass, intermediates,
voxel ancestry): :mod:`sfpnet_jax.viz`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


# --------------------------------------------------------------------------------------------
# Kernels


def embed_dilated(cube: np.ndarray, dilation: Sequence[int] = (1, 1, 1)) -> tuple[np.ndarray, np.ndarray]:
    """Place the taps of a ``(k0, k1, k2)`` kernel at their spatial offsets (``d * i``).

    Returns ``(values, filled)`` on the grid of the kernel's footprint ``(k - 1) * d + 1``.
    """
    cube = np.asarray(cube, np.float32)
    d = tuple(int(x) for x in dilation)
    shape = tuple((k - 1) * di + 1 for k, di in zip(cube.shape, d))
    values = np.zeros(shape, np.float32)
    filled = np.zeros(shape, bool)
    sl = tuple(slice(0, None, di) for di in d)
    values[sl] = cube
    filled[sl] = True
    return values, filled


def kernel_spread(cube: np.ndarray, dilation: Sequence[int] = (1, 1, 1)) -> float:
    """Root-mean-square tap distance from the kernel centre, weighted by magnitude, in voxels of
    the level: small = local, large = long range (compare with :func:`uniform_spread`)."""
    cube = np.abs(np.asarray(cube, np.float64))
    grids = np.meshgrid(*[(np.arange(k) - k // 2) * int(d) for k, d in zip(cube.shape, dilation)],
                        indexing="ij")
    r2 = sum(g.astype(np.float64) ** 2 for g in grids)
    w = cube.sum()
    return float(np.sqrt((cube * r2).sum() / w)) if w > 0 else 0.0


def uniform_spread(shape: Sequence[int], dilation: Sequence[int] = (1, 1, 1)) -> float:
    """:func:`kernel_spread` of a kernel with equal weight on every tap."""
    return kernel_spread(np.ones(tuple(shape)), dilation)


def radial_profile(cube: np.ndarray, dilation: Sequence[int] = (1, 1, 1)) -> tuple[np.ndarray, np.ndarray]:
    """Mean magnitude per ring of taps at Chebyshev distance r (0 = centre) from the kernel
    centre: ``(r in voxels of the level (dilation applied), mean |W| of the ring / mean |W|)``."""
    cube = np.abs(np.asarray(cube, np.float64))
    idx = np.meshgrid(*[np.abs(np.arange(k) - k // 2) for k in cube.shape], indexing="ij")
    ring = np.maximum.reduce(idx)
    rings = np.arange(int(ring.max()) + 1)
    prof = np.array([cube[ring == r].mean() for r in rings])
    mean = cube.mean()
    return rings * max(int(d) for d in dilation), (prof / mean if mean > 0 else prof)


# --------------------------------------------------------------------------------------------
# Gates and views


def gate_names(num_focal: int, has_global: bool = True, kernel_sizes: Sequence[str] | None = None) -> list[str]:
    names = [f"focal {l + 1}" + (f" ({kernel_sizes[l]})" if kernel_sizes else "") for l in range(num_focal)]
    return names + (["global"] if has_global else [])


def auto_extent(xy: np.ndarray, percentile: float = 98.0, minimum: float = 5.0) -> float:
    """Half-width (metres) of a square view around the sensor holding most points."""
    if xy.size == 0:
        return 50.0
    r = np.hypot(xy[:, 0], xy[:, 1])
    return max(float(np.percentile(r, percentile)), minimum)


def perspective_project(xyz: np.ndarray, *, target=(0.0, 0.0, 0.0), distance: float = 40.0,
                        azimuth: float = -135.0, elevation: float = 30.0, fov: float = 60.0,
                        near: float = 0.5):
    """Pinhole projection from a camera ``distance`` metres from ``target`` at ``azimuth`` /
    ``elevation`` degrees, looking at it. Returns ``(uv [P, 2], depth [P], visible [P])`` with
    ``uv`` in units of the half field of view (visible points inside [-1, 1]^2)."""
    xyz = np.asarray(xyz, np.float64)
    t = np.asarray(target, np.float64)
    az, el = np.deg2rad(azimuth), np.deg2rad(elevation)
    eye = t + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    fwd = t - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= max(np.linalg.norm(right), 1e-9)
    up = np.cross(right, fwd)
    p = xyz - eye
    x, y, z = p @ right, p @ up, p @ fwd
    f = 1.0 / np.tan(np.deg2rad(fov) / 2.0)
    zz = np.maximum(z, near)
    uv = np.stack([f * x / zz, f * y / zz], 1)
    visible = (z > near) & (np.abs(uv) <= 1.05).all(1)
    return uv.astype(np.float32), z.astype(np.float32), visible

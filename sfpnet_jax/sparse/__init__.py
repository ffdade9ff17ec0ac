"""A pure-JAX sparse voxel engine (knows nothing of SFPNet).

Host side (NumPy, in data-loader workers)::

    vox = voxelize(points, voxel_size=0.05)                       # -> Voxels
    frame = FrameVoxels(vox.coords, vox.feats, inverse=vox.inverse)
    batch = build_batch([frame], [[KernelSpec.cubic(3)]] * 5)     # -> SparseBatch (pytree)

Device side (pure functions and Flax linen layers, for jit / grad / vmap)::

    spec = KernelSpec.cubic(3)
    y = ops.subm_conv(x, w, batch.levels[0].rulebooks[spec], spec)
    y = SubMConv3d(64, spec)(x, batch.levels[0])

Modules: :mod:`~.voxelize`, :mod:`~.tables` (neighbour search, rulebooks), :mod:`~.batch` (the
batch builder), :mod:`~.capacity` (capacity and padding policy), :mod:`~.ops` (device
operators), :mod:`~.nn` (Flax layers), :mod:`~.spconv_layout` (spconv weight layout).
"""

import importlib

# NumPy-only modules, imported eagerly (``voxelize`` is the function, as before).
from sfpnet_jax.sparse import tables
from sfpnet_jax.sparse.tables import DEFAULT_TILE, KernelSpec, TableError
from sfpnet_jax.sparse.voxelize import VoxelizationError, Voxels, voxelize

# Lazy (PEP 562): ``import sfpnet_jax.sparse.voxelize`` / ``.tables`` must not pull in Flax
# (the deployment runtime, sfpnet_jax.deploy, uses the host NumPy code without it). Each public
# name is imported from its module on first access.
_SOURCES = {
    "ops": None, "batch": None, "capacity": None, "nn": None, "spconv_layout": None,
    **dict.fromkeys(("FrameVoxels", "Level", "MissingKernelError", "SparseBatch", "build_batch",
                     "check_kernels", "placeholder_batch"), "batch"),
    **dict.fromkeys(("CapacityError", "CapacityPolicy", "ShapeStabilizer", "count_shapes", "repad",
                     "shape_signature", "stack_for_devices"), "capacity"),
    **dict.fromkeys(("BatchNorm", "DownConv3d", "LayerNorm", "SubMConv3d", "UpConv3d",
                     "masked_moments", "torch_bias_init", "torch_default_init"), "nn"),
    **dict.fromkeys(("Rulebook", "batch_norm", "broadcast_segments", "down_conv", "layer_norm",
                     "pointwise_conv", "segment_mean", "sparse_conv", "subm_conv", "up_conv",
                     "resolve_impl", "ConvImplError"), "ops"),
}


def __getattr__(name: str):
    if name not in _SOURCES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module = _SOURCES[name]
    if module is None:
        return importlib.import_module(f"{__name__}.{name}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__():
    return sorted(set(globals()) | set(_SOURCES))


__all__ = [
    # host: voxelization, rulebooks, batches, capacities
    "voxelize", "Voxels", "VoxelizationError", "KernelSpec", "TableError", "DEFAULT_TILE",
    "FrameVoxels", "Level", "SparseBatch", "build_batch", "check_kernels", "placeholder_batch",
    "MissingKernelError", "CapacityPolicy", "CapacityError", "ShapeStabilizer", "repad",
    "stack_for_devices", "shape_signature", "count_shapes",
    # device: operators
    "ops", "tables", "Rulebook", "sparse_conv", "subm_conv", "pointwise_conv", "down_conv",
    "up_conv", "batch_norm", "layer_norm", "segment_mean", "broadcast_segments",
    "resolve_impl", "ConvImplError",
    # device: Flax layers
    "SubMConv3d", "DownConv3d", "UpConv3d", "BatchNorm", "LayerNorm", "masked_moments",
    "torch_default_init", "torch_bias_init",
]

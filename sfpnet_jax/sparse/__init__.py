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

from sfpnet_jax.sparse import ops, tables
from sfpnet_jax.sparse.batch import (FrameVoxels, Level, MissingKernelError, SparseBatch,
                                     build_batch, check_kernels, placeholder_batch)
from sfpnet_jax.sparse.capacity import (CapacityError, CapacityPolicy, ShapeStabilizer,
                                        count_shapes, repad, shape_signature, stack_for_devices)
from sfpnet_jax.sparse.nn import (BatchNorm, DownConv3d, LayerNorm, SubMConv3d, UpConv3d,
                                  masked_moments, torch_bias_init, torch_default_init)
from sfpnet_jax.sparse.ops import (Rulebook, batch_norm, broadcast_segments, down_conv,
                                   layer_norm, pointwise_conv, segment_mean, sparse_conv,
                                   subm_conv, up_conv)
from sfpnet_jax.sparse.tables import DEFAULT_TILE, KernelSpec, TableError
from sfpnet_jax.sparse.voxelize import VoxelizationError, Voxels, voxelize

__all__ = [
    # host: voxelization, rulebooks, batches, capacities
    "voxelize", "Voxels", "VoxelizationError", "KernelSpec", "TableError", "DEFAULT_TILE",
    "FrameVoxels", "Level", "SparseBatch", "build_batch", "check_kernels", "placeholder_batch",
    "MissingKernelError", "CapacityPolicy", "CapacityError", "ShapeStabilizer", "repad",
    "stack_for_devices", "shape_signature", "count_shapes",
    # device: operators
    "ops", "tables", "Rulebook", "sparse_conv", "subm_conv", "pointwise_conv", "down_conv",
    "up_conv", "batch_norm", "layer_norm", "segment_mean", "broadcast_segments",
    # device: Flax layers
    "SubMConv3d", "DownConv3d", "UpConv3d", "BatchNorm", "LayerNorm", "masked_moments",
    "torch_default_init", "torch_bias_init",
]

"""Data parallelism: the device mesh, host<->device transfers of batches and replicated state.

One mesh axis, :data:`AXIS`. Batches carry a leading device axis and are sharded over it; the
train state is replicated. Every helper works on one host and across hosts (each process
contributes the shards of its own devices).

Across processes each process builds only its own devices' part of a batch
(:func:`process_shard` says which part), :func:`agree_shapes` makes those parts' padded
shapes equal on every process (one small all-gather of the capacities), and
:func:`shard_batch` assembles the global array from the per-process parts.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = ["AXIS", "make_mesh", "process_shard", "agree_shapes", "shard_batch", "replicate", "fetch"]

AXIS = "data"


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D mesh over the first ``num_devices`` devices (default: all), axis :data:`AXIS`."""
    devices = jax.devices()[: num_devices or jax.device_count()]
    return Mesh(np.asarray(devices), (AXIS,))


def _global_array(x: Any, sharding: NamedSharding) -> jax.Array:
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def process_shard(mesh: Mesh) -> tuple[int, int, int]:
    """``(shard, num_shards, local_devices)``: this process's devices are the ``shard``-th of
    ``num_shards`` equal consecutive blocks of the mesh axis, of ``local_devices`` each (the
    part of a batch this process builds). One process: ``(0, 1, mesh size)``."""
    devs = list(mesh.devices.flat)
    mine = [i for i, d in enumerate(devs) if d.process_index == jax.process_index()]
    n = len(mine)
    if not mine or mine != list(range(mine[0], mine[0] + n)) or mine[0] % n or len(devs) % n:
        raise ValueError(f"process {jax.process_index()}'s devices are not one equal consecutive block "
                         f"of the mesh (positions {mine} of {len(devs)})")
    return mine[0] // n, len(devs) // n, n


def agree_shapes(template: Any) -> Any:
    """A shape-only pytree (e.g. a :class:`~sfpnet_jax.sparse.capacity.ShapeStabilizer`'s
    template) -> the same tree with every leaf's shape the element-wise maximum over all
    processes (one all-gather of the shapes; the tree itself when there is one process)."""
    if jax.process_count() == 1:
        return template
    leaves, treedef = jax.tree_util.tree_flatten(template)
    dims = np.asarray([d for x in leaves for d in np.shape(x)], np.int64)
    top = np.max(np.asarray(multihost_utils.process_allgather(dims)), axis=0)
    out, i = [], 0
    for x in leaves:
        shape = tuple(int(d) for d in top[i:i + np.ndim(x)])
        i += np.ndim(x)
        out.append(x if shape == np.shape(x) else np.zeros(shape, np.asarray(x).dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Host batch with a leading device axis -> a global array sharded over the mesh.

    The leading axis is either the whole mesh (every process holds the same global batch and
    contributes its devices' shards) or this process's devices only (each process built its
    own part, :func:`process_shard`; the global batch is assembled from the processes' parts
    with ``jax.make_array_from_process_local_data``)."""
    sharding = NamedSharding(mesh, P(AXIS))
    ndev = mesh.devices.size
    local = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)

    def put(x):
        x = np.asarray(x)
        if x.shape[0] == ndev:
            return _global_array(x, sharding)
        if x.shape[0] != local:
            raise ValueError(f"batch leading axis {x.shape[0]}: neither the mesh's {ndev} devices "
                             f"nor this process's {local}")
        return jax.make_array_from_process_local_data(sharding, x, (ndev,) + x.shape[1:])

    return jax.tree_util.tree_map(put, batch)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Host pytree -> arrays replicated on every device of the mesh (single or multi-host)."""
    sharding = NamedSharding(mesh, P())
    return jax.tree_util.tree_map(lambda x: _global_array(x, sharding), tree)


def fetch(tree: Any) -> Any:
    """Replicated device arrays -> NumPy (reads this process's copy; works multi-host)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x.addressable_data(0)) if isinstance(x, jax.Array)
                                  else np.asarray(x), tree)

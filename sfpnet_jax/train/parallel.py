"""Data parallelism: the device mesh, host<->device transfers of batches and replicated state.

One mesh axis, :data:`AXIS`. Batches carry a leading device axis and are sharded over it; the
train state is replicated. Every helper works on one host and across hosts (each process
contributes the shards of its own devices).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = ["AXIS", "make_mesh", "shard_batch", "replicate", "fetch"]

AXIS = "data"


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D mesh over the first ``num_devices`` devices (default: all), axis :data:`AXIS`."""
    devices = jax.devices()[: num_devices or jax.device_count()]
    return Mesh(np.asarray(devices), (AXIS,))


def _global_array(x: Any, sharding: NamedSharding) -> jax.Array:
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Host batch with a leading device axis -> a global array sharded over the mesh. Every
    process holds the same global batch (the pipeline is deterministic) and contributes the
    shards of its own devices, so this works on one host and across hosts."""
    sharding = NamedSharding(mesh, P(AXIS))
    return jax.tree_util.tree_map(lambda x: _global_array(x, sharding), batch)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Host pytree -> arrays replicated on every device of the mesh (single or multi-host)."""
    sharding = NamedSharding(mesh, P())
    return jax.tree_util.tree_map(lambda x: _global_array(x, sharding), tree)


def fetch(tree: Any) -> Any:
    """Replicated device arrays -> NumPy (reads this process's copy; works multi-host)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x.addressable_data(0)) if isinstance(x, jax.Array)
                                  else np.asarray(x), tree)

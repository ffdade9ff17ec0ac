"""Data parallelism: the device mesh, host<->device transfers of batches and replicated state.

The mesh is ``[data, entries]`` (:data:`AXIS`, :data:`ENTRY_AXIS`). Batches carry a leading
device axis and are sharded over ``data``; the train state is replicated. A stacked run (many
variants trained in one vmapped program, :mod:`sfpnet_jax.train.variants`) may also split its
entries over ``entries`` (:func:`shard_entries`): those devices run different variants on the
same batch, with no communication between them (on a CPU host, several CPU devices run their
programs on different cores, which one program's loops do not). Every helper works on one host
and across hosts (each process contributes the shards of its own devices); the ``entries``
axis is for one process.

Across processes each process builds only its own devices' part of a batch
(:func:`process_shard` says which part), :func:`agree_shapes` makes those parts' padded
shapes equal on every process (one small all-gather of the capacities), and
:func:`shard_batch` assembles the global array from the per-process parts.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = ["AXIS", "ENTRY_AXIS", "make_mesh", "default_entry_shards", "make_stacked_mesh",
           "data_shards", "process_shard", "agree_shapes",
           "shard_batch", "replicate", "entry_spec", "shard_entries", "place", "fetch"]

AXIS = "data"
ENTRY_AXIS = "entries"


def make_mesh(num_devices: int | None = None, entry_shards: int = 1) -> Mesh:
    """A ``[data, entries]`` mesh over the first ``num_devices`` devices (default: all):
    ``entry_shards`` devices side by side share each data shard and split a stacked run's
    entries between them; the rest of the devices are data parallel."""
    devices = jax.devices()[: num_devices or jax.device_count()]
    entry_shards = int(entry_shards)
    if entry_shards < 1 or len(devices) % entry_shards:
        raise ValueError(f"entry_shards={entry_shards} does not divide the {len(devices)} devices")
    if entry_shards > 1 and jax.process_count() > 1:
        raise ValueError(f"entry_shards={entry_shards}: splitting entries over devices is for one "
                         f"process (this run has {jax.process_count()})")
    return Mesh(np.asarray(devices).reshape(-1, entry_shards), (AXIS, ENTRY_AXIS))


def _ask_cpu_devices(n: int) -> None:
    """Ask JAX for ``n`` CPU devices, unless the user set a count (``jax_num_cpu_devices`` or
    ``XLA_FLAGS``) or the backends already started (then the devices there are stay)."""
    asked = (jax.config.jax_num_cpu_devices >= 0
             or "host_platform_device_count" in os.environ.get("XLA_FLAGS", ""))
    if n > 1 and not asked:
        try:
            jax.config.update("jax_num_cpu_devices", n)
        except RuntimeError:
            pass


def default_entry_shards(num_entries: int) -> int:
    """Entry shards for a stacked run of ``num_entries`` on this host, asking JAX for that many
    CPU devices when its CPU backend is the one in use and not yet started.

    On a CPU host one program's loops run on one core, while separate CPU devices run on
    separate cores; so a stacked run splits its entries over as many CPU devices as there are
    usable cores (the largest divisor of ``num_entries`` that fits). On accelerators: 1 (the
    devices stay data parallel)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    want = _largest_divisor(num_entries, cores)
    _ask_cpu_devices(want)
    if jax.default_backend() != "cpu":
        return 1
    n = jax.device_count()
    return _largest_divisor(num_entries, min(want, n), also=n)


def _largest_divisor(n: int, cap: int, also: int = 0) -> int:
    """The largest ``d <= cap`` that divides ``n`` (and ``also``, when given); at least 1."""
    return max(d for d in range(1, max(1, cap) + 1) if n % d == 0 and also % d == 0)


def make_stacked_mesh(num_entries: int, num_devices: int | None = None,
                      entry_shards: int | None = None) -> Mesh:
    """The mesh of a stacked run of ``num_entries``: ``entry_shards`` (default
    :func:`default_entry_shards`) devices split the entries; on a CPU host ``num_devices``
    defaults to that many CPU devices, elsewhere to all devices (the rest data parallel)."""
    if entry_shards is None:
        entry_shards = default_entry_shards(num_entries)
    else:
        _ask_cpu_devices(entry_shards)
    if entry_shards < 1 or num_entries % entry_shards:
        raise ValueError(f"entry_shards={entry_shards} must divide the {num_entries} entries")
    if num_devices is None and entry_shards > 1 and jax.default_backend() == "cpu":
        num_devices = entry_shards
    return make_mesh(num_devices, entry_shards=entry_shards)


def data_shards(mesh: Mesh) -> int:
    """The size of the mesh's data axis: the number of per-device parts of a batch."""
    return int(mesh.shape[AXIS])


def entry_spec(mesh: Mesh, stacked: bool = True) -> P:
    """The partition spec of a state, switches or metrics: for a stack (leading entry axis)
    split over ``entries``; replicated for one model or a mesh without that axis."""
    return P(ENTRY_AXIS) if stacked and ENTRY_AXIS in mesh.axis_names else P()


def _data_devices(mesh: Mesh) -> list:
    """One device per data shard (the first of its row), in data-axis order."""
    return list(np.asarray(mesh.devices).reshape(data_shards(mesh), -1)[:, 0])


def _global_array(x: Any, sharding: NamedSharding) -> jax.Array:
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def process_shard(mesh: Mesh) -> tuple[int, int, int]:
    """``(shard, num_shards, local_devices)``: this process's devices are the ``shard``-th of
    ``num_shards`` equal consecutive blocks of the mesh axis, of ``local_devices`` each (the
    part of a batch this process builds). One process: ``(0, 1, mesh size)``."""
    devs = _data_devices(mesh)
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
    ndev = data_shards(mesh)
    local = sum(d.process_index == jax.process_index() for d in _data_devices(mesh))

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


def shard_entries(tree: Any, mesh: Mesh) -> Any:
    """Host pytree with a leading entry axis -> arrays split over the mesh's ``entries`` axis
    (replicated over ``data``). The entry count must be a multiple of that axis."""
    n = int(mesh.shape.get(ENTRY_AXIS, 1))
    sharding = NamedSharding(mesh, entry_spec(mesh))

    def put(x):
        x = np.asarray(x)
        if x.ndim == 0 or x.shape[0] % n:
            raise ValueError(f"{x.shape[0] if x.ndim else 'no'} entries cannot be split over "
                             f"{n} devices (entry_shards); use a multiple of {n} entries")
        return _global_array(x, sharding)

    return jax.tree_util.tree_map(put, tree)


def place(tree: Any, mesh: Mesh, stacked: bool) -> Any:
    """A state-like pytree on the mesh as the steps take it (:func:`shard_entries` for a stack,
    :func:`replicate` otherwise); device arrays already laid out that way keep their buffers."""
    target = NamedSharding(mesh, entry_spec(mesh, stacked))
    leaves = jax.tree_util.tree_leaves(tree)
    if leaves and all(isinstance(x, jax.Array) and x.sharding.is_equivalent_to(target, x.ndim)
                      for x in leaves):
        # Relabelled as the mesh's sharding (the same buffers, no copy): an equivalent
        # SingleDeviceSharding array has another type than the step's outputs, so the step
        # would compile a second time at its second call.
        return jax.tree_util.tree_map(
            lambda x: x if x.sharding == target else jax.device_put(x, target), tree)
    tree = fetch(tree)
    return shard_entries(tree, mesh) if stacked else replicate(tree, mesh)


def fetch(tree: Any) -> Any:
    """Device arrays -> NumPy: the whole array when this process holds all of it (replicated or
    split over ``entries``), else this process's copy of a replicated one (multi-host)."""

    def get(x):
        if not isinstance(x, jax.Array):
            return np.asarray(x)
        return np.asarray(x) if x.is_fully_addressable else np.asarray(x.addressable_data(0))

    return jax.tree_util.tree_map(get, tree)

"""Lowering choices made from the devices a program is lowered for.

The sparse convolutions' lowering and chunk size depend on the machine: on a CPU the ``scan``
lowering; on GPUs and TPUs the ``chunked`` one, whose chunk bound trades loop trips (kernel
launches, a predicate copy per iteration on XLA:GPU) for memory. The choice is read from the
devices themselves (platform, kind, memory), not from the process's default backend, so a
program lowered for compile-only H100s on a CPU-only machine (``sfpnet_jax.aot``) is the same
program the H100 itself would build.
"""

from __future__ import annotations

from typing import Sequence

# Device memory by ``device_kind`` for devices that report no ``memory_stats()`` (compile-only
# devices): the nominal memory of the targets in sfpnet_jax.aot.targets.
KNOWN_DEVICE_MEMORY: dict[str, int] = {
    "NVIDIA A100-SXM4-80GB": 85_100_068_864,
    "NVIDIA A100 80GB PCIe": 85_100_068_864,
    "NVIDIA H100 80GB HBM3": 84_942_979_072,
    "NVIDIA H100 PCIe": 84_942_979_072,
    "NVIDIA H200 141GB HBM3e": 151_397_597_184,
    "NVIDIA H200": 151_397_597_184,
    "TPU v5 lite": 16 << 30,
    "TPU v5": 95 << 30,
    "TPU v6 lite": 32 << 30,
    "TPU v4": 32 << 30,
}

# The CPU chunk bound (the chunked lowering is not the CPU default; kept as it was measured).
CPU_CHUNK_BYTES = 64 << 20
# On an accelerator one conv chunk may use this fraction of the device's memory. Its
# temporaries live only while that conv runs; measured with sfpnet_jax.aot (docs/accelerators.md).
ACCELERATOR_CHUNK_FRACTION = 1 / 32


def canonical_platform(device) -> str:
    """JAX's canonical platform name of ``device``: ``cpu``, ``cuda``, ``rocm`` or ``tpu``
    (``device.platform`` reads ``gpu`` for both GPU vendors)."""
    platform = str(device.platform).lower()
    if platform != "gpu":
        return platform
    version = str(getattr(getattr(device, "client", None), "platform_version", "")).lower()
    return "rocm" if "rocm" in version or "hip" in version else "cuda"


def device_memory_bytes(device) -> int | None:
    """The memory of ``device``: the nominal memory of its kind (:data:`KNOWN_DEVICE_MEMORY`,
    so that a real chip and its compile-only twin get the same programs), else
    ``memory_stats()['bytes_limit']`` where the device reports it, else None."""
    known = KNOWN_DEVICE_MEMORY.get(str(getattr(device, "device_kind", "")))
    if known:
        return known
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - compile-only and some CPU devices raise
        stats = None
    return int(stats["bytes_limit"]) if stats and stats.get("bytes_limit") else None


def conv_impl_for(devices: Sequence) -> str:
    """The lowering ``auto`` means on ``devices``: ``scan`` on CPUs, ``chunked`` elsewhere."""
    return "scan" if canonical_platform(devices[0]) == "cpu" else "chunked"


def chunk_bytes_for(devices: Sequence) -> int:
    """The chunk bound ``auto`` means on ``devices``: :data:`ACCELERATOR_CHUNK_FRACTION` of the
    smallest device memory on accelerators (at least the CPU bound), the CPU bound on CPUs and
    on accelerators of unknown memory."""
    if not devices or canonical_platform(devices[0]) == "cpu":
        return CPU_CHUNK_BYTES
    memories = [device_memory_bytes(d) for d in devices]
    if any(m is None for m in memories):
        return CPU_CHUNK_BYTES
    return max(CPU_CHUNK_BYTES, int(min(memories) * ACCELERATOR_CHUNK_FRACTION))

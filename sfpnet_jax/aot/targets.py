"""Named accelerator targets and their compile-only devices (no accelerator needed).

XLA's GPU and TPU compilers run on a CPU-only machine: ``jax.experimental.topologies`` gives
*compile-only* devices of a target, for which a program can be lowered and compiled (never run),
and the compiled program's ``memory_analysis()`` is that compiler's own buffer assignment.

* NVIDIA targets need the ``jax[cuda12]`` plugin at the installed jax version and a GPU target
  config (``gpu_targets/*.txtpb``, from the specs XLA publishes); the plugin must not look for a
  driver: ``JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1`` (set here before the plugin loads), and
  ``JAX_PLATFORMS=cpu`` so that the process's default backend stays the CPU.
* TPU targets need ``libtpu`` (``pip install 'jax[tpu]'``).

Peak rates and bandwidths are the vendors' published dense figures; they only feed the roofline
lower bound of :mod:`sfpnet_jax.aot.compile`.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib

from sfpnet_jax.errors import UserInputError

GPU_TARGET_DIR = pathlib.Path(__file__).with_name("gpu_targets")


class TargetError(UserInputError):
    """An unknown target, or a compiler plugin this process lacks (names the install)."""


@dataclasses.dataclass(frozen=True)
class Target:
    """One accelerator chip: how to make its compile-only device and what it can hold."""

    name: str
    platform: str                  # "cuda" or "tpu"
    device_kind: str               # what jax reports as device_kind on the real chip
    memory_bytes: int              # device memory
    bandwidth_bytes_s: float       # HBM bandwidth
    peak_flops_bf16: float         # dense bf16 matmul peak
    peak_flops_f32: float          # dense float32 peak (GPU: without TF32; TPU: bf16 / 6 passes)
    topology: str = ""             # TPU: a topology whose first chip is used ("v5e:2x2": libtpu
    #                                 refuses 1x1 here); GPU: the spec file's stem
    install: str = ""

    @property
    def spec_file(self) -> pathlib.Path | None:
        return GPU_TARGET_DIR / f"{self.topology}.txtpb" if self.platform == "cuda" else None


_CUDA = "pip install 'jax[cuda12]==<installed jax version>' (~6 GB; docs/accelerators.md)"
_TPU = "pip install 'jax[tpu]==<installed jax version>' (libtpu; docs/accelerators.md)"
GiB = 1 << 30

TARGETS: dict[str, Target] = {t.name: t for t in (
    Target("a100-80gb", "cuda", "NVIDIA A100-SXM4-80GB", 85_100_068_864, 2.039e12, 312e12, 19.5e12,
           "a100_sxm_80", _CUDA),
    Target("h100-80gb", "cuda", "NVIDIA H100 80GB HBM3", 84_942_979_072, 3.352e12, 989e12, 67e12,
           "h100_sxm", _CUDA),
    Target("h200", "cuda", "NVIDIA H200 141GB HBM3e", 151_397_597_184, 4.8e12, 989e12, 67e12,
           "h200", _CUDA),
    Target("tpu-v5e", "tpu", "TPU v5 lite", 16 * GiB, 819e9, 197e12, 197e12 / 6, "v5e:2x2", _TPU),
    Target("tpu-v5p", "tpu", "TPU v5", 95 * GiB, 2765e9, 459e12, 459e12 / 6, "v5p:2x2x1", _TPU),
    Target("tpu-v6e", "tpu", "TPU v6 lite", 32 * GiB, 1640e9, 918e12, 918e12 / 6, "v6e:2x2", _TPU),
)}

# device_kind -> memory, for choosing chunk sizes from the devices a program is lowered for
# (compile-only devices report no memory_stats()).
MEMORY_BY_KIND: dict[str, int] = {t.device_kind: t.memory_bytes for t in TARGETS.values()}


def get_target(name: str) -> Target:
    try:
        return TARGETS[name]
    except KeyError:
        raise TargetError(f"unknown target {name!r}; known: {', '.join(TARGETS)}") from None


def _prepare_cuda_env() -> None:
    # The CUDA plugin calls cuInit at load unless told not to; there is no driver here.
    os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")


@functools.lru_cache(maxsize=None)
def compile_only_devices(name: str) -> tuple:
    """The compile-only devices of target ``name`` (one chip). Raises :class:`TargetError`
    naming what to install when the compiler plugin is missing."""
    target = get_target(name)
    from jax.experimental import topologies

    try:
        if target.platform == "cuda":
            _prepare_cuda_env()
            text = target.spec_file.read_text()
            topo = topologies.get_topology_desc("", "cuda", target_config=text, topology="1x1x1")
        else:
            topo = topologies.get_topology_desc(target.topology, "tpu")
    except Exception as e:  # noqa: BLE001 - the plugin's own error says little; name the fix
        raise TargetError(f"target {name}: no {target.platform} compiler in this process "
                          f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                          f"install it with {target.install}") from e
    devices = tuple(topo.devices)
    if not devices:
        raise TargetError(f"target {name}: the {target.platform} topology has no devices")
    return devices[:1]


def available(name: str) -> bool:
    """Whether this process can compile for target ``name``."""
    try:
        compile_only_devices(name)
        return True
    except TargetError:
        return False

"""Returning the C heap's free memory to the operating system after a compilation.

XLA compiles on the C heap: compiling the paper configuration's training step allocates and
frees over a gigabyte, and glibc's malloc keeps the freed pages in its arenas rather than
returning them. The training step's own buffers are then allocated beside them, so the
process's resident memory in training is the compiler's leftovers plus the step's. Measured
on the paper step at 32.5k voxels (``scripts/bench_memory.py --run-cpu``): 3.35 -> 2.30 GB
resident after compiling, and a steady-state peak of 4.55 GB instead of 6.48 GB, when the
free heap is returned once after the compile.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_free_heap"]


@functools.cache
def _malloc_trim():
    """glibc's ``malloc_trim``, or None where the C library has none (musl, macOS)."""
    name = ctypes.util.find_library("c")
    try:
        fn = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError, TypeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


def release_free_heap() -> bool:
    """Return the free pages of every malloc arena to the OS (``malloc_trim(0)``); True when
    any memory was released. A no-op (False) without glibc. Cheap enough to call after each
    compilation, not meant for every step."""
    fn = _malloc_trim()
    return bool(fn(0)) if fn is not None else False

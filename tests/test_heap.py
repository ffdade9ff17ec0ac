"""sfpnet_jax.train.heap: free C-heap pages go back to the OS (glibc malloc_trim)."""

import pathlib

import numpy as np
import pytest

from sfpnet_jax.train import heap


def _rss() -> int:
    for line in pathlib.Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


@pytest.mark.skipif(heap._malloc_trim() is None or not pathlib.Path("/proc/self/status").exists(),
                    reason="needs glibc and /proc")
def test_free_holes_in_the_heap_are_returned():
    # 64 KiB blocks (below malloc's mmap threshold: they live in the heap), every other one
    # freed: holes that free() itself cannot give back, since live blocks sit above them.
    blocks = [np.ones(16 * 1024, np.float32) for _ in range(4000)]
    del blocks[::2]
    before = _rss()
    # glibc's malloc_trim returns 1 when it gave memory back: there are 125 MiB of holes
    assert heap.release_free_heap() is True
    released = before - _rss()
    assert released > 64 << 20, f"only {released / 2**20:.0f} MiB returned of 125 MiB of holes"
    assert sum(float(b[0]) for b in blocks) == 2000.0     # the live blocks are intact


def test_without_glibc_it_is_a_no_op(monkeypatch):
    monkeypatch.setattr(heap, "_malloc_trim", lambda: None)
    assert heap.release_free_heap() is False

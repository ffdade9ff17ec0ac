"""Jitted steps shared by the calls of one process.

``jax.jit`` keeps its traces and executables per function object (and per argument shapes and
JAX flags). A step rebuilt by every :func:`~sfpnet_jax.train.loop.train_and_evaluate` or
:class:`~sfpnet_jax.train.evaluator.Evaluator` is traced and lowered again each time, even when
the persistent compilation cache spares the compile: for a small model that is most of a short
run. A :class:`JitCache` keeps the built
functions under a key of everything their trace reads besides the arguments' shapes and JAX's
flags (which ``jax.jit`` keys itself): the caller's key (model config, loss and optimizer
configs, mesh, switches of the step) and :func:`trace_environment` (the backend, the sparse
convolution's lowering switches). Equal keys trace identically, so a reused function gives
bit-identical results (tests/test_jit_cache.py).

The library's callers share :data:`SHARED` unless given their own cache. It holds the
:data:`DEFAULT_MAXSIZE` most recently used steps (with their executables); older ones are
dropped. Code that patches functions a step runs (a test's monkeypatch) is not in any key: pass
a fresh ``JitCache()`` there.
"""

from __future__ import annotations

import collections
import os
import threading
from typing import Any, Callable, Hashable

import jax

__all__ = ["DEFAULT_MAXSIZE", "JitCache", "SHARED", "trace_environment"]

DEFAULT_MAXSIZE = 8


def trace_environment() -> tuple:
    """What a step's trace reads from the process rather than from its arguments: the backend,
    ``$SFPNET_CONV_IMPL`` and the sparse convolution's lowering constants (which ``auto``
    lowering and how it chunks), and the shard_map check switch."""
    from sfpnet_jax.sparse import ops
    from sfpnet_jax.train import step

    return (jax.default_backend(), os.environ.get(ops.ENV_IMPL, "").strip(), ops.ACCELERATOR_IMPL,
            ops.DEFAULT_CHUNK_BYTES, ops._PER_OFFSET_MIN_WEIGHT, ops._CHUNK_MIN_MACS, bool(step.CHECK_VMA))


class JitCache:
    """Built (jitted) functions by key, the ``maxsize`` most recently used (``None``: all)."""

    def __init__(self, maxsize: int | None = DEFAULT_MAXSIZE):
        self.maxsize = maxsize
        self.hits = 0
        self.misses = 0
        self._entries: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()

    def get_or_build(self, key: Hashable, build: Callable[[], Any]) -> Any:
        """The value kept under ``(key, trace_environment())``, else ``build()`` kept there."""
        full = (key, trace_environment())
        with self._lock:
            if full in self._entries:
                self._entries.move_to_end(full)
                self.hits += 1
                return self._entries[full]
        value = build()
        with self._lock:
            self.misses += 1
            self._entries[full] = value
            self._entries.move_to_end(full)
            while self.maxsize is not None and len(self._entries) > self.maxsize:
                self._entries.popitem(last=False)
        return value

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)


SHARED = JitCache()

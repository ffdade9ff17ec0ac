"""Ctrl-C and SIGTERM that are never lost.

Python raises ``KeyboardInterrupt`` in whatever code runs when the signal arrives; raised inside a
garbage-collection callback (JAX registers one) or a ``__del__``, it is printed as "Exception
ignored" and dropped, and the run goes on. The commands therefore install :func:`handler` for
both signals (``sfpnet_jax.cli.app_run``): it records the request and raises, and the loops
call :func:`check` at every batch, which raises again if the first one was swallowed.

Inside :func:`deferred` (taking a batch out of the input pipeline's shared memory, where an
exception half-way would leave segments nobody unlinks) the first signal only records the
request, and :func:`check` raises right after; a second signal raises at once.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

_requested: int | None = None
_deferring = 0


def handler(signum, frame) -> None:
    """Signal handler: remember the request and stop with ``KeyboardInterrupt`` (inside
    :func:`deferred`, the first signal only records it)."""
    global _requested
    again = _requested is not None
    _requested = int(signum)
    if _deferring and not again:
        return
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A section that the first Ctrl-C/SIGTERM does not interrupt; it raises at the end."""
    global _deferring
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
    check()


def check() -> None:
    """Raise ``KeyboardInterrupt`` if a signal was received (and possibly swallowed)."""
    if _requested is not None:
        raise KeyboardInterrupt(f"signal {_requested}")


def reset() -> None:
    """Forget a received signal (in-process callers that go on after an interrupt)."""
    global _requested
    _requested = None

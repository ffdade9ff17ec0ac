"""Ctrl-C and SIGTERM that are never lost.

Python raises ``KeyboardInterrupt`` in whatever code runs when the signal arrives; raised inside a
garbage-collection callback (JAX registers one) or a ``__del__``, it is printed as "Exception
ignored" and dropped, and the run goes on. The commands therefore call :func:`install`
(``sfpnet_jax.cli.app_run``): :func:`handler` serves both signals, records the request and raises,
and the loops call :func:`check` at every batch, which raises again if the first one was
swallowed. The swallowed one is not printed either: :func:`install` also sets a
``sys.unraisablehook`` that drops exactly these (any other unraisable exception is passed on to
the hook that was there before), so a clean stop shows no traceback.

Inside :func:`deferred` (taking a batch out of the input pipeline's shared memory, where an
exception half-way would leave segments nobody unlinks) the first signal only records the
request, and :func:`check` raises right after; a second signal raises at once.
"""

from __future__ import annotations

import contextlib
import signal
import sys
from typing import Any, Iterator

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
    raise SignalInterrupt(f"signal {signum}")


class SignalInterrupt(KeyboardInterrupt):
    """The ``KeyboardInterrupt`` that :func:`handler` and :func:`check` raise for a signal."""


def install() -> None:
    """Serve SIGINT and SIGTERM with :func:`handler` and silence the copies of its interrupt that
    Python drops in GC callbacks and ``__del__`` (main thread only, like ``signal.signal``)."""
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    if getattr(sys.unraisablehook, "_sfpnet_interrupt", False):
        return
    previous = sys.unraisablehook

    def unraisable(info: Any) -> None:
        # a dropped SignalInterrupt is not lost: check() raises it again at the next batch
        if isinstance(info.exc_value, SignalInterrupt) and _requested is not None:
            return
        previous(info)

    unraisable._sfpnet_interrupt = True  # type: ignore[attr-defined]
    sys.unraisablehook = unraisable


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
        raise SignalInterrupt(f"signal {_requested}")


def reset() -> None:
    """Forget a received signal (in-process callers that go on after an interrupt)."""
    global _requested
    _requested = None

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
request, and :func:`check` raises right after; a second signal raises at once. The training
loop and the evaluator's steps run deferred: an interrupt raised in the middle of JAX's,
orbax's or tensorboardX's own code (a pytree comparison inside JAX's C++, an asyncio loop of a
checkpoint save, a queue's locks) can leave that library half-way, and JAX turns one raised
inside a callback into a ``ValueError``; they stop at the next batch instead. Elsewhere, an
error raised because of the interrupt counts as the interrupt (:func:`caused_by_signal`).

A stop never hangs for ever: the first signal also arms :func:`faulthandler.dump_traceback_later`.
If the process is still there ``stop_timeout_s`` seconds later (:func:`install`; the commands
read ``SFPNET_STOP_TIMEOUT_S``, default :data:`STOP_TIMEOUT_S`), it prints the stack of every
thread to stderr, which shows where the shutdown waits, and exits with code 1. The grain
workers then end with it (``sfpnet_jax.data.pipeline``). The limit is generous because a stop
requested during an XLA compilation can only be served once the compilation returns.
"""

from __future__ import annotations

import contextlib
import faulthandler
import os
import signal
import sys
from typing import Any, Iterator

_requested: int | None = None
_deferring = 0
_stop_timeout = 0.0                     # set by install(); 0 = no watchdog (not installed)

STOP_TIMEOUT_S = 600.0
"""Seconds a requested stop may take before the stacks are printed and the process exits (1)."""


def stop_timeout_from_env(environ=os.environ) -> float:
    """``SFPNET_STOP_TIMEOUT_S`` (seconds; ``0`` turns the limit off), else :data:`STOP_TIMEOUT_S`.
    Raises ``ValueError`` naming the variable for anything else."""
    raw = environ.get("SFPNET_STOP_TIMEOUT_S", "")
    try:
        value = float(raw) if raw.strip() else STOP_TIMEOUT_S
    except ValueError:
        raise ValueError(f"SFPNET_STOP_TIMEOUT_S={raw!r} is not a number of seconds") from None
    if not 0 <= value < float("inf"):
        raise ValueError(f"SFPNET_STOP_TIMEOUT_S={raw!r} must be a finite number of seconds >= 0")
    return value


def handler(signum, frame) -> None:
    """Signal handler: remember the request and stop with ``KeyboardInterrupt`` (inside
    :func:`deferred`, the first signal only records it)."""
    global _requested
    again = _requested is not None
    _requested = int(signum)
    if not again and _stop_timeout > 0:
        # a watchdog thread in C: it runs even if every Python thread is blocked
        faulthandler.dump_traceback_later(_stop_timeout, exit=True, file=sys.stderr)
    if _deferring and not again:
        return
    raise SignalInterrupt(f"signal {signum}")


class SignalInterrupt(KeyboardInterrupt):
    """The ``KeyboardInterrupt`` that :func:`handler` and :func:`check` raise for a signal."""


def install(stop_timeout_s: float = STOP_TIMEOUT_S) -> None:
    """Serve SIGINT and SIGTERM with :func:`handler` and silence the copies of its interrupt that
    Python drops in GC callbacks and ``__del__`` (main thread only, like ``signal.signal``).
    ``stop_timeout_s``: how long a requested stop may take before the watchdog prints every
    thread's stack and exits (0: no limit)."""
    global _stop_timeout
    _stop_timeout = float(stop_timeout_s)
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


def caused_by_signal(exc: BaseException) -> bool:
    """Whether ``exc`` is, or was raised because of, a :class:`SignalInterrupt` (its
    ``__cause__``/``__context__`` chain holds one) after a stop request. A library may turn
    the interrupt raised inside a callback into its own error: JAX, when it lands in a
    ``__lt__`` that sorts a pytree's dict keys, raises ``ValueError: Comparator raised exception
    while sorting pytree dictionary keys`` from it (seen in the interrupt test)."""
    if _requested is None:
        return False
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, SignalInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def reset() -> None:
    """Forget a received signal (in-process callers that go on after an interrupt) and disarm
    the stop watchdog."""
    global _requested
    _requested = None
    faulthandler.cancel_dump_traceback_later()

"""Entry-point wrapper shared by the commands (``experiments/*.py``, ``scripts/*.py``).

    if __name__ == "__main__":
        from sfpnet_jax.cli import run
        sys.exit(run(main))

Errors the library raises on purpose for bad input (:class:`~sfpnet_jax.errors.UserInputError`
and its subclasses: ``DatasetError``, whose message already carries the expected layout
where a layout is at fault, ``VoxelizationError``, ``CheckpointMismatch``, ``CapacityError``)
and argument errors raised as ``SystemExit("error: ...")`` are printed to stderr as
``error: <message>`` and the command exits with :data:`USAGE_EXIT_CODE` (2), without a
traceback. Every other exception propagates unchanged, traceback included: it is a bug.
"""

from __future__ import annotations

import sys
from typing import Callable, TextIO

from sfpnet_jax.errors import UserInputError

USAGE_EXIT_CODE = 2


def format_error(message: str) -> str:
    """``'error: <message>'`` (no doubled prefix), ending in one newline."""
    message = message.rstrip()
    if not message.startswith("error:"):
        message = f"error: {message}"
    return message + "\n"


def run(main: Callable[[], int | None], stderr: TextIO | None = None) -> int:
    """Call ``main()`` and return its exit code; user-input errors become code 2.

    ``main`` returning ``None`` counts as 0. ``SystemExit`` with an integer (or ``None``)
    code passes through untouched, as do ``KeyboardInterrupt`` and every exception that is
    not a :class:`UserInputError`.
    """
    err = sys.stderr if stderr is None else stderr
    try:
        code = main()
    except UserInputError as e:
        err.write(format_error(str(e) or type(e).__name__))
        err.flush()
        return USAGE_EXIT_CODE
    except SystemExit as e:
        if isinstance(e.code, str):  # Python would print it and exit with 1
            err.write(format_error(e.code))
            err.flush()
            return USAGE_EXIT_CODE
        raise
    return 0 if code is None else int(code)

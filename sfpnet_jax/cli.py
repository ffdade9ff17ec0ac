"""Entry-point wrapper shared by the commands (``experiments/*.py``, ``scripts/*.py``).

    if __name__ == "__main__":          # an absl command (experiments/*.py)
        from sfpnet_jax.cli import app_run
        app_run(main)

    if __name__ == "__main__":          # a plain argparse script
        from sfpnet_jax.cli import run
        sys.exit(run(main))

:func:`app_run` starts the program with ``absl.app.run`` (absl logging, ``app.call_after_init``
hooks) and calls ``main(argv)`` with the arguments after the program name; ``main`` parses them
into its own ``absl.flags.FlagValues`` (:func:`parse_flags`), so commands can also be called
in-process as ``main(["--flag=value", ...])``. Bad flags (unknown, malformed, a bad
``--config.*`` override) raise :class:`UsageError`.

One error model: the library and the commands raise :class:`~sfpnet_jax.errors.UserInputError`
subclasses for bad input (``DatasetError``, whose message already carries the expected layout
where a layout is at fault, ``ConfigError``, ``VoxelizationError``, ``CheckpointMismatch``,
``CapacityError``, ``TableError``, ``MissingKernelError``, and :class:`UsageError` for bad
arguments), never ``SystemExit``, so in-process callers (ablate, generalize, tests) can catch
them. Only :func:`run` / :func:`app_run` turn them into ``error: <message>`` on stderr and exit
code :data:`USAGE_EXIT_CODE` (2), without a traceback (a string ``SystemExit`` from third-party
code is printed the same way). Every other exception propagates unchanged, traceback included:
it is a bug.

Programs (:func:`app_run`, and the benchmarks, which call :func:`use_huge_pages` first) restart
themselves once with glibc's malloc asking for transparent huge pages for its large blocks: see
:func:`use_huge_pages`.
"""

from __future__ import annotations

import gc
import os
import platform
import sys
from typing import Any, Callable, Mapping, Sequence, TextIO

from sfpnet_jax import interrupt
from sfpnet_jax.errors import UserInputError

USAGE_EXIT_CODE = 2

HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"
HUGE_PAGES_OPT_OUT = "SFPNET_HUGE_PAGES"


def huge_pages_environment(environ: Mapping[str, str], libc: tuple[str, str] | None = None,
                           thp_mode: str | None = None) -> dict[str, str] | None:
    """The environment to restart with for huge pages, or ``None`` when there is nothing to do.

    XLA:CPU allocates a step's temporaries afresh on every call, and glibc serves blocks above
    32 MB with a new ``mmap``: every step then faults in (and the kernel zeroes) gigabytes of 4 KB
    pages, ~570k faults and 0.55-0.75 s of the paper-configuration step on a 2-core CPU. With
    ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` (glibc >= 2.35) malloc advises transparent huge
    pages for those blocks, so a step faults ~1.6k 2 MB pages instead; results are unchanged.
    Nothing to do off Linux/glibc, below glibc 2.35, when transparent huge pages are off, when
    the tunable is set already, or when ``SFPNET_HUGE_PAGES=0``."""
    if environ.get(HUGE_PAGES_OPT_OUT, "1") == "0" or not sys.platform.startswith("linux"):
        return None
    name, version = platform.libc_ver() if libc is None else libc
    try:
        too_old = tuple(int(v) for v in version.split(".")[:2]) < (2, 35)
    except ValueError:
        too_old = True
    if name != "glibc" or too_old:
        return None
    if thp_mode is None:
        try:
            with open("/sys/kernel/mm/transparent_hugepage/enabled") as f:
                thp_mode = f.read()
        except OSError:
            return None
    if "[never]" in thp_mode:
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb" in tunables:
        return None
    env = dict(environ)
    env["GLIBC_TUNABLES"] = f"{tunables}:{HUGE_PAGES_TUNABLE}" if tunables else HUGE_PAGES_TUNABLE
    return env


def use_huge_pages(environ: Mapping[str, str] | None = None) -> None:
    """Restart this program with :func:`huge_pages_environment`'s environment when it gives one
    (``os.execve`` of the same interpreter and arguments, before any work is done; the tunable
    is read only at process start). Call it first thing in a program's ``__main__``; child
    processes inherit the environment. If the restart fails the program goes on as it is."""
    environ = os.environ if environ is None else environ
    env = huge_pages_environment(environ)
    if env is None:
        return
    argv = [sys.executable, *sys.orig_argv[1:]]            # interpreter options and -m kept
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, argv, env)
    except OSError:
        return


class UsageError(UserInputError):
    """Bad command-line flags (unknown flag, malformed value, bad ``--config.*`` override)."""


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


HELP_FLAGS = ("-h", "--help", "--helpshort", "--helpfull", "-?")


def _no_such_field(e: BaseException, argv: Sequence[str]) -> str:
    """One line for ml_collections' unknown-field error (an ``AttributeError`` for a leaf, a
    ``KeyError`` for a parent; both say ``'name'`` then ``Did you mean "x" instead of "y"?``):
    ``--config.a.b=...: no such field 'a' (did you mean 'x'?)``."""
    import re

    text = str(e.args[0] if e.args else e).replace("\\n", "\n").replace("\\'", "'")
    lines = text.strip().splitlines() or ["?"]
    name = lines[0].strip().strip("'\"")
    m = re.search(r'Did you mean "([^"]+)"', " ".join(lines[1:]))
    flag = next((a.split("=", 1)[0] for a in argv
                 if re.match(r"^--?config\.", a) and name in a.split("=", 1)[0].split(".")), "--config")
    return f"{flag}: no such field '{name}'" + (f" (did you mean '{m.group(1)}'?)" if m else "")


def parse_flags(flag_values, argv: Sequence[str], *, doc: str = "", prog: str = "") -> list[str]:
    """Parse ``argv`` (without the program name) into ``flag_values``; returns the positional
    arguments. ``--help`` prints ``doc`` and the flags and exits 0; a flag error, including
    errors of ``ml_collections`` config overrides, raises :class:`UsageError`."""
    from absl import flags

    argv = list(argv)
    if any(a in HELP_FLAGS for a in argv):
        print((doc.strip() + "\n\n" if doc else "") + "flags:\n" + flag_values.get_help())
        raise SystemExit(0)
    try:
        rest = flag_values([prog or sys.argv[0]] + argv)
    except flags.Error as e:
        raise UsageError(str(e)) from None
    except (AttributeError, KeyError) as e:  # config_flags: an override of a field the config lacks
        raise UsageError(_no_such_field(e, argv)) from None
    except OSError as e:  # config_flags: a --config file that does not load
        raise UsageError(str(e)) from None
    return rest[1:]


def parse_command(define: Callable, argv: Sequence[str] | None, *, doc: str = ""):
    """Fresh ``FlagValues`` with ``define(flag_values)``'s flags, parsed from ``argv`` (default
    ``sys.argv[1:]``); positional arguments are a :class:`UsageError`."""
    from absl import flags

    fv = flags.FlagValues()
    define(fv)
    rest = parse_flags(fv, sys.argv[1:] if argv is None else argv, doc=doc)
    if rest:
        raise UsageError(f"unexpected arguments {rest}")
    return fv


def app_run(main: Callable[[list[str]], int | None]) -> None:
    """``absl.app.run`` for a command whose ``main(argv)`` parses its own flags (see module doc):
    user-input and flag errors print ``error: ...`` and exit with code 2, without a traceback."""
    use_huge_pages()
    from absl import app, flags, logging

    def flags_parser(argv: list[str]) -> list[str]:
        flags.FLAGS(argv[:1])  # absl's own flags keep their defaults; main parses the rest
        # absl's default verbosity is INFO, which floods a run with orbax's and XLA's
        # housekeeping lines; warnings and errors still show.
        logging.set_verbosity(logging.WARNING)
        return argv

    def interruptible(argv: list[str]) -> int:
        # SIGTERM (a scheduler, ``kill``, ``timeout``) takes the same way out as Ctrl-C: the
        # ``finally`` blocks close the data pipeline (its workers ignore both signals and are
        # stopped by it, so no shared memory leaks) and the checkpoint manager (the last
        # complete checkpoint stays; a save in flight never replaces it half-written)
        # a KeyboardInterrupt raised inside a GC callback is dropped by Python: the handler
        # remembers the signal and the loops re-raise it at the next batch (sfpnet_jax.interrupt)
        def installed_then_main() -> int | None:
            try:
                timeout = interrupt.stop_timeout_from_env()
            except ValueError as e:
                raise UsageError(str(e)) from None
            interrupt.install(timeout)
            return main(argv[1:])

        try:
            try:
                return run(installed_then_main)
            except Exception as e:
                if not interrupt.caused_by_signal(e):
                    raise
                raise KeyboardInterrupt(str(e)) from e   # a library's error wrapping the interrupt
        except KeyboardInterrupt:
            pass
        # Out of the handler, the interrupt and its traceback are gone, and with them the frames
        # of the stopped work and what their locals held.
        sys.stderr.write("\ninterrupted: stopped cleanly; rerun the same command to resume from the "
                         "last checkpoint\n")
        # Every ``finally`` has run (pipeline and checkpoints closed). Leave without the
        # interpreter's teardown, which can crash (SIGSEGV, seen once in the interrupt test)
        # while threads that the interrupted work started are still winding down. That exit
        # runs no finalizer either, so collect first: a multiprocessing queue or event of a
        # closed pipeline that is still alive then would never unlink its named semaphores
        # ("leaked semaphore objects" from the resource tracker, seen in CI). A further signal
        # meanwhile only cuts the collection short.
        try:
            gc.collect()
        except KeyboardInterrupt:
            pass
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(INTERRUPTED_EXIT_CODE)

    app.run(interruptible, flags_parser=flags_parser)


INTERRUPTED_EXIT_CODE = 130


def parse_overrides(items: Sequence[str], flag: str = "--set") -> dict[str, Any]:
    """Model-config overrides of an argparse command: ``["classes=16", "layers=[32,64]"]``
    (values as JSON, else the plain string) -> ``{field: value}``. :class:`UsageError` for an
    item that is not ``FIELD=VALUE`` with FIELD an :class:`~sfpnet_jax.model.config.SFPNetConfig`
    field."""
    import dataclasses
    import json

    from sfpnet_jax.model.config import SFPNetConfig

    fields = {f.name for f in dataclasses.fields(SFPNetConfig)}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in fields:
            raise UsageError(f"{flag} {item!r}: expected FIELD=VALUE with FIELD one of "
                             f"{', '.join(sorted(fields))}")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text
    return out

"""Peak and current RSS of this process from ``/proc/self`` (Linux), for the memory benchmarks
(``bench_memory`` and the authors' side in :mod:`harness.official`)."""

from __future__ import annotations

import pathlib


def vm_bytes(field: str) -> int | None:
    """A ``/proc/self/status`` field (VmHWM, VmRSS) in bytes; None where there is none."""
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def reset_hwm() -> bool:
    """Reset the process's peak RSS (VmHWM) to its current RSS (Linux ``clear_refs`` 5)."""
    try:
        pathlib.Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False

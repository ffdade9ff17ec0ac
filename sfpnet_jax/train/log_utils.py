"""Training logs: JSON-lines + TensorBoard writer, a plain-text progress bar.

No tqdm: :class:`ProgressBar` prints one line every ``print_every`` steps when
the stream is not a TTY (log files, batch jobs) and rewrites a single line
with ``\\r`` when it is.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Any, Callable, Mapping, TextIO

import numpy as np

__all__ = [
    "MetricWriter",
    "ProgressBar",
    "format_eta",
    "format_progress_line",
    "read_jsonl",
    "summary",
]

_RESERVED = ("step", "time")


def _scalar(name: str, value: Any) -> float:
    """``value`` as a Python float; raises ``ValueError`` if not a scalar."""
    arr = np.asarray(value)
    if arr.size != 1:
        raise ValueError(f"metric {name!r} is not a scalar (shape {arr.shape})")
    return float(arr.reshape(()))


def _json_safe(x: Any) -> Any:
    """Recursively convert numpy / jax values to JSON types; NaN/inf -> None."""
    if isinstance(x, Mapping):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (str, bool)) or x is None:
        return x
    if isinstance(x, int):
        return x
    arr = np.asarray(x)
    if arr.ndim > 0:
        return [_json_safe(v) for v in arr.tolist()]
    v = arr.item()
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    return v


def read_jsonl(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Read a JSON-lines file, skipping blank and unparsable (torn) lines."""
    records: list[dict[str, Any]] = []
    if not os.path.exists(path):
        return records
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict):
                records.append(rec)
    return records


class MetricWriter:
    """Append-only ``metrics.jsonl`` plus TensorBoard scalars (tensorboardX).

    Every record is one JSON object ``{"step", "time" (unix wall time), ...}``
    written on its own line and flushed immediately.  NaN/inf become ``null``
    in JSON (TensorBoard receives the raw float).

    Resuming: reopening the same ``logdir`` appends.  With ``resume_step=s``
    the JSON file is first rewritten (atomically, tmp + rename) without
    records of step ``> s``, and TensorBoard gets ``purge_step=s + 1`` so the
    steps replayed after restoring a checkpoint are not duplicated.  A torn
    last line from a crash is skipped by :func:`read_jsonl` and never glued to
    the next record.
    """

    def __init__(
        self,
        logdir: str | os.PathLike[str],
        *,
        tensorboard: bool = True,
        filename: str = "metrics.jsonl",
        resume_step: int | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.logdir = os.fspath(logdir)
        os.makedirs(self.logdir, exist_ok=True)
        self.path = os.path.join(self.logdir, filename)
        self._clock = clock
        if resume_step is not None and os.path.exists(self.path):
            kept = [r for r in read_jsonl(self.path) if int(r.get("step", -1)) <= resume_step]
            tmp = self.path + ".tmp"
            with open(tmp, "w", encoding="utf-8") as f:
                for r in kept:
                    f.write(json.dumps(r) + "\n")
            os.replace(tmp, self.path)
        needs_newline = False
        if os.path.exists(self.path) and os.path.getsize(self.path) > 0:
            with open(self.path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                needs_newline = f.read(1) != b"\n"
        self._file: TextIO | None = open(self.path, "a", encoding="utf-8")
        if needs_newline:
            self._file.write("\n")
            self._file.flush()
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            purge = None if resume_step is None else resume_step + 1
            self._tb = SummaryWriter(self.logdir, purge_step=purge)

    def _write_line(self, record: Mapping[str, Any]) -> None:
        if self._file is None:
            raise RuntimeError("MetricWriter is closed")
        self._file.write(json.dumps(_json_safe(record), allow_nan=False) + "\n")
        self._file.flush()

    def write_scalars(self, step: int, scalars: Mapping[str, Any]) -> None:
        """Log scalar metrics (Python / NumPy / JAX scalars) at ``step``."""
        values = {}
        for k, v in scalars.items():
            if k in _RESERVED:
                raise ValueError(f"metric name {k!r} is reserved")
            values[k] = _scalar(k, v)
        self._write_line({"step": int(step), "time": self._clock(), **values})
        if self._tb is not None:
            for k, v in values.items():
                self._tb.add_scalar(k, v, int(step))

    def write_json(self, step: int, data: Mapping[str, Any]) -> None:
        """Log an arbitrary JSON-able record (e.g. per-class IoU) to the jsonl only."""
        if any(k in _RESERVED for k in data):
            raise ValueError(f"keys {_RESERVED} are reserved")
        self._write_line({"step": int(step), "time": self._clock(), **data})

    def flush(self) -> None:
        """Flush both sinks."""
        if self._file is not None:
            self._file.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        """Flush and close (idempotent)."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self) -> "MetricWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def format_eta(seconds: float) -> str:
    """``H:MM:SS`` (``Dd HH:MM:SS`` beyond a day); ``?`` for NaN/inf/negative."""
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(round(seconds))
    days, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    if days:
        return f"{days}d {h:02d}:{m:02d}:{s:02d}"
    return f"{h}:{m:02d}:{s:02d}"


def format_progress_line(
    *,
    step: int,
    total: int,
    elapsed: float,
    steps_done: int,
    loss: float | None = None,
    lr: float | None = None,
    frames_per_s: float | None = None,
    extra: Mapping[str, float] | None = None,
) -> str:
    """One progress line, e.g.

    ``[ 250/1000  25.0%] loss 0.1235 | lr 8.00e-04 | 12.0 frames/s |
    elapsed 0:00:50 | ETA 0:02:30``

    ETA = remaining steps x (elapsed / steps_done).
    """
    width = len(str(total))
    pct = 100.0 * step / total if total > 0 else float("nan")
    parts = []
    if loss is not None:
        parts.append(f"loss {float(loss):.4f}")
    if lr is not None:
        parts.append(f"lr {float(lr):.2e}")
    for k, v in (extra or {}).items():
        parts.append(f"{k} {float(v):.4g}")
    if frames_per_s is not None:
        parts.append(f"{frames_per_s:.1f} frames/s")
    eta = (total - step) * elapsed / steps_done if steps_done > 0 else float("nan")
    parts.append(f"elapsed {format_eta(elapsed)}")
    parts.append(f"ETA {format_eta(eta)}")
    return f"[{step:>{width}}/{total} {pct:5.1f}%] " + " | ".join(parts)


class ProgressBar:
    """Progress of a training loop: a ``tqdm`` bar on a terminal, plain lines elsewhere.

    TTY streams: a ``tqdm`` bar (its own rate and ETA; loss, lr and frames/s as postfix),
    redrawn at most every ``min_interval_s`` seconds; :meth:`close` ends it. Non-TTY streams
    (logs, CI): one :func:`format_progress_line` every ``print_every`` steps and at ``total``.
    Rates are measured from construction (``start_step`` supports resuming), so the first line
    includes jit-compilation time.
    """

    def __init__(
        self,
        total: int,
        *,
        start_step: int = 0,
        print_every: int = 50,
        stream: TextIO | None = None,
        is_tty: bool | None = None,
        min_interval_s: float = 0.1,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total = int(total)
        self.start_step = int(start_step)
        self.print_every = max(1, int(print_every))
        self.stream = stream if stream is not None else sys.stdout
        if is_tty is None:
            isatty = getattr(self.stream, "isatty", None)
            is_tty = bool(isatty()) if callable(isatty) else False
        self.is_tty = is_tty
        self._clock = clock
        self._t0 = clock()
        self._frames = 0
        self._have_frames = False
        self._step = self.start_step
        self._bar = None
        if is_tty:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.total, initial=self.start_step, file=self.stream, unit="step",
                             mininterval=float(min_interval_s), dynamic_ncols=True, leave=True)

    def update(
        self,
        step: int,
        *,
        loss: float | None = None,
        lr: float | None = None,
        frames: int | None = None,
        extra: Mapping[str, float] | None = None,
    ) -> None:
        """Report that ``step`` is done; ``frames`` = scans processed since the last call."""
        if frames is not None:
            self._frames += int(frames)
            self._have_frames = True
        elapsed = self._clock() - self._t0
        fps = self._frames / elapsed if self._have_frames and elapsed > 0 else None
        if self._bar is not None:
            post = {k: f"{v:.4g}" for k, v in (("loss", loss), ("lr", lr), ("frames/s", fps)) if v is not None}
            post.update({k: f"{float(v):.4g}" for k, v in (extra or {}).items()})
            self._bar.set_postfix(post, refresh=False)
            self._bar.update(step - self._step)
            self._step = step
            return
        self._step = step
        if step < self.total and step % self.print_every != 0:
            return
        line = format_progress_line(
            step=step, total=self.total, elapsed=elapsed,
            steps_done=step - self.start_step, loss=loss, lr=lr,
            frames_per_s=fps, extra=extra,
        )
        self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        """End the bar (TTY only)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def summary(
    stats: Mapping[str, Any],
    *,
    title: str = "Summary",
    stream: TextIO | None = None,
) -> str:
    """Print an aligned ``key : value`` block (end of training); returns the text."""
    width = max((len(str(k)) for k in stats), default=0)
    lines = [title, "=" * max(len(title), 1)]
    for k, v in stats.items():
        if isinstance(v, float) or isinstance(v, np.floating):
            v = f"{float(v):.6g}"
        lines.append(f"{str(k).ljust(width)} : {v}")
    text = "\n".join(lines)
    print(text, file=stream if stream is not None else sys.stdout, flush=True)
    return text

"""Training logs behind ``clu.metric_writers``' interface: JSON lines, TensorBoard, logging.

:func:`create_default_writer` mirrors ``clu.metric_writers.create_default_writer``: process 0
writes ``metrics.jsonl`` and TensorBoard events (tensorboardX) and logs; other processes
(``just_logging=True``) only log and write no file. The classes keep clu's method names
(``write_scalars``, ``flush``, ``close``) so that a clu writer could stand in for them, without
clu's dependency: ``import clu.metric_writers`` (clu 0.0.12) imports TensorFlow.
:class:`ProgressBar` reports steps/s, frames/s and the ETA (a ``tqdm`` bar on a terminal).
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from typing import Any, Callable, Mapping, Sequence, TextIO

import numpy as np

from sfpnet_jax.train.jsonsafe import jsonable

__all__ = [
    "JsonlWriter",
    "LoggingWriter",
    "MetricWriter",
    "MultiWriter",
    "ProgressBar",
    "TensorBoardWriter",
    "create_default_writer",
    "format_eta",
    "format_progress_line",
    "read_jsonl",
    "summary",
]

log = logging.getLogger(__name__)
_RESERVED = ("step", "time")


def _scalars(scalars: Mapping[str, Any]) -> dict[str, float]:
    """``scalars`` as Python floats; ``ValueError`` for a non-scalar or a reserved name."""
    out = {}
    for k, v in scalars.items():
        arr = np.asarray(v)
        if arr.size != 1:
            raise ValueError(f"metric {k!r} is not a scalar (shape {arr.shape})")
        if k in _RESERVED:
            raise ValueError(f"metric name {k!r} is reserved")
        out[k] = float(arr.reshape(()))
    return out


def read_jsonl(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Read a JSON-lines file, skipping blank and unparsable (torn) lines."""
    if not os.path.exists(path):
        return []
    records = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict):
                records.append(rec)
    return records


class MetricWriter:
    """What the training loop calls (``clu.metric_writers.MetricWriter``'s names)."""

    def write_scalars(self, step: int, scalars: Mapping[str, Any]) -> None:
        """Log scalar metrics (Python / NumPy / JAX scalars) at ``step``."""
        raise NotImplementedError

    def flush(self) -> None:
        """Push buffered records to their sink."""

    def close(self) -> None:
        """Flush and release the sink (idempotent)."""
        self.flush()

    def __enter__(self) -> "MetricWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class JsonlWriter(MetricWriter):
    """Append-only ``metrics.jsonl``: one ``{"step", "time" (unix wall time), ...}`` object per
    line, flushed at once; NaN/inf as ``null``. Opening an existing file rewrites it
    (atomically, tmp + rename) without torn lines and, with ``resume_step=s``, without the
    records of steps ``> s`` (replayed after restoring a checkpoint)."""

    def __init__(self, path: str | os.PathLike[str], resume_step: int | None = None) -> None:
        self.path = os.fspath(path)
        if os.path.exists(self.path):
            kept = [r for r in read_jsonl(self.path)
                    if resume_step is None or int(r.get("step", -1)) <= resume_step]
            with open(self.path + ".tmp", "w", encoding="utf-8") as f:
                f.writelines(json.dumps(r) + "\n" for r in kept)
            os.replace(self.path + ".tmp", self.path)
        self._file: TextIO | None = open(self.path, "a", encoding="utf-8")

    def write_scalars(self, step: int, scalars: Mapping[str, Any]) -> None:
        if self._file is None:
            raise RuntimeError("JsonlWriter is closed")
        record = {"step": int(step), "time": time.time(), **_scalars(scalars)}
        self._file.write(json.dumps(jsonable(record), allow_nan=False) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _summary_writer_class():
    """``tensorboardX.SummaryWriter``, imported without PyTorch unless this process has it already.

    ``tensorboardX.writer`` imports ``torch`` at import time whenever it is installed (to accept
    torch tensors), as it is for anyone who converts the authors' checkpoints: measured here,
    ``import tensorboardX`` takes 3.6 s and 311 MB with torch installed against 0.9 s and 70 MB
    without, on every training run. These writers only receive numbers, so torch is hidden from
    that one import (``sys.modules['torch'] = None`` makes ``import torch`` fail as if absent)."""
    if "tensorboardX" in sys.modules or "torch" in sys.modules:
        from tensorboardX import SummaryWriter
        return SummaryWriter
    sys.modules["torch"] = None  # type: ignore[assignment]
    try:
        from tensorboardX import SummaryWriter
    finally:
        if sys.modules.get("torch", 0) is None:
            del sys.modules["torch"]
    return SummaryWriter


class TensorBoardWriter(MetricWriter):
    """TensorBoard event files in ``logdir`` (tensorboardX); with ``resume_step=s`` TensorBoard
    drops the events of steps ``> s`` (``purge_step``). NaN/inf are written as they are."""

    def __init__(self, logdir: str | os.PathLike[str], resume_step: int | None = None) -> None:
        SummaryWriter = _summary_writer_class()
        self._tb = SummaryWriter(os.fspath(logdir), purge_step=None if resume_step is None else resume_step + 1)

    def write_scalars(self, step: int, scalars: Mapping[str, Any]) -> None:
        for k, v in _scalars(scalars).items():
            self._tb.add_scalar(k, v, int(step))

    def flush(self) -> None:
        self._tb.flush()

    def close(self) -> None:
        self._tb.close()


class LoggingWriter(MetricWriter):
    """Each record as one INFO line of the ``logging`` module (``clu``'s ``LoggingWriter``)."""

    def write_scalars(self, step: int, scalars: Mapping[str, Any]) -> None:
        log.info("[%d] %s", int(step), ", ".join(f"{k}={v:.6g}" for k, v in _scalars(scalars).items()))


class MultiWriter(MetricWriter):
    """Every record to each of ``writers``."""

    def __init__(self, writers: Sequence[MetricWriter]) -> None:
        self.writers = list(writers)

    def write_scalars(self, step: int, scalars: Mapping[str, Any]) -> None:
        for w in self.writers:
            w.write_scalars(step, scalars)

    def flush(self) -> None:
        for w in self.writers:
            w.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()


def create_default_writer(logdir: str | os.PathLike[str], *, just_logging: bool = False,
                          tensorboard: bool = True, resume_step: int | None = None) -> MetricWriter:
    """The training loop's writer: logging, plus ``logdir/metrics.jsonl`` and (``tensorboard``)
    TensorBoard events unless ``just_logging`` (processes other than 0: no files)."""
    writers: list[MetricWriter] = [LoggingWriter()]
    if not just_logging:
        os.makedirs(logdir, exist_ok=True)
        writers.append(JsonlWriter(os.path.join(logdir, "metrics.jsonl"), resume_step))
        if tensorboard:
            writers.append(TensorBoardWriter(logdir, resume_step))
    return MultiWriter(writers)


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


def format_progress_line(*, step: int, total: int, elapsed: float, steps_done: int, loss: float | None = None,
                         lr: float | None = None, frames_per_s: float | None = None) -> str:
    """One progress line, e.g. ``[ 250/1000  25.0%] loss 0.1235 | lr 8.00e-04 | 12.0 frames/s |
    elapsed 0:00:50 | ETA 0:02:30``; ETA = remaining steps x (elapsed / steps_done)."""
    parts = [f"loss {float(loss):.4f}"] if loss is not None else []
    if lr is not None:
        parts.append(f"lr {float(lr):.2e}")
    if frames_per_s is not None:
        parts.append(f"{frames_per_s:.1f} frames/s")
    eta = (total - step) * elapsed / steps_done if steps_done > 0 else float("nan")
    parts += [f"elapsed {format_eta(elapsed)}", f"ETA {format_eta(eta)}"]
    pct = 100.0 * step / total if total > 0 else float("nan")
    return f"[{step:>{len(str(total))}}/{total} {pct:5.1f}%] " + " | ".join(parts)


class ProgressBar:
    """Progress of a training loop: a ``tqdm`` bar on a terminal, plain lines elsewhere.

    TTY streams: a ``tqdm`` bar (its own rate and ETA; loss, lr and frames/s as postfix),
    redrawn at most every ``min_interval_s`` seconds; :meth:`close` ends it. Non-TTY streams
    (logs, CI): one :func:`format_progress_line` every ``print_every`` steps and at ``total``.
    Rates are measured from construction (``start_step`` supports resuming), so the first line
    includes jit-compilation time.
    """

    def __init__(self, total: int, *, start_step: int = 0, print_every: int = 50, stream: TextIO | None = None,
                 is_tty: bool | None = None, min_interval_s: float = 0.1,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.total, self.start_step, self._step = int(total), int(start_step), int(start_step)
        self.print_every = max(1, int(print_every))
        self.stream = stream if stream is not None else sys.stdout
        if is_tty is None:
            isatty = getattr(self.stream, "isatty", None)
            is_tty = bool(isatty()) if callable(isatty) else False
        self.is_tty = is_tty
        self._clock, self._t0 = clock, clock()
        self._frames: int | None = None
        self._bar = None
        if is_tty:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.total, initial=self.start_step, file=self.stream, unit="step",
                             mininterval=float(min_interval_s), dynamic_ncols=True, leave=True)

    def update(self, step: int, *, loss: float | None = None, lr: float | None = None,
               frames: int | None = None) -> None:
        """Report that ``step`` is done; ``frames`` = scans processed since the last call."""
        if frames is not None:
            self._frames = (self._frames or 0) + int(frames)
        elapsed = self._clock() - self._t0
        fps = self._frames / elapsed if self._frames is not None and elapsed > 0 else None
        done, self._step = step - self._step, step
        if self._bar is not None:
            post = {k: f"{v:.4g}" for k, v in (("loss", loss), ("lr", lr), ("frames/s", fps)) if v is not None}
            self._bar.set_postfix(post, refresh=False)
            self._bar.update(done)
        elif step >= self.total or step % self.print_every == 0:
            self.stream.write(format_progress_line(step=step, total=self.total, elapsed=elapsed,
                                                   steps_done=step - self.start_step, loss=loss, lr=lr,
                                                   frames_per_s=fps) + "\n")
            self.stream.flush()

    def close(self) -> None:
        """End the bar (TTY only)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def summary(stats: Mapping[str, Any], *, title: str = "Summary", stream: TextIO | None = None) -> str:
    """Print an aligned ``key : value`` block (end of training); returns the text."""
    width = max((len(str(k)) for k in stats), default=0)
    lines = [title, "=" * max(len(title), 1)]
    for k, v in stats.items():
        if isinstance(v, (float, np.floating)):
            v = f"{float(v):.6g}"
        lines.append(f"{str(k).ljust(width)} : {v}")
    text = "\n".join(lines)
    print(text, file=stream if stream is not None else sys.stdout, flush=True)
    return text

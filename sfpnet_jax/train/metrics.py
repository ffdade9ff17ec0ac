"""Semantic-segmentation metrics: confusion matrix, IoU / accuracy, tables.

Convention everywhere: ``conf[i, j]`` counts points whose ground truth is class
``i`` (row) and whose prediction is class ``j`` (column).

Typical use: compute a per-batch confusion matrix on device with
:func:`confusion_matrix` (int32), accumulate it on the host in int64 (a whole
validation set can exceed 2**31 points), then call :func:`segmentation_metrics`.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sfpnet_jax.train.jsonsafe import jsonable

__all__ = [
    "confusion_matrix",
    "confusion_matrix_np",
    "segmentation_metrics",
    "format_table",
    "metrics_to_json",
]


def confusion_matrix(
    pred: jax.Array,
    label: jax.Array,
    num_classes: int,
    ignore_label: int,
    valid: jax.Array | None = None,
) -> jax.Array:
    """Jit-able ``[K, K]`` int32 confusion matrix (rows = GT, cols = prediction).

    Implemented as one ``bincount`` of ``label * K + pred`` of static length
    ``K*K + 1``; excluded rows (``label == ignore_label``, ``valid == False``,
    or label / prediction outside ``[0, K)``) go to the extra last bin, which is
    dropped.  Out-of-range values are silently excluded here (no raising under
    jit); :func:`confusion_matrix_np` raises on them instead.
    """
    k = int(num_classes)
    pred = jnp.asarray(pred).astype(jnp.int32).reshape(-1)
    label = jnp.asarray(label).astype(jnp.int32).reshape(-1)
    include = (label != ignore_label) & (label >= 0) & (label < k) & (pred >= 0) & (pred < k)
    if valid is not None:
        include = include & jnp.asarray(valid).astype(bool).reshape(-1)
    idx = jnp.where(include, label * k + pred, k * k)
    counts = jnp.bincount(idx, length=k * k + 1)
    return counts[: k * k].reshape(k, k).astype(jnp.int32)


def confusion_matrix_np(
    pred: np.ndarray,
    label: np.ndarray,
    num_classes: int,
    ignore_label: int,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Host (NumPy) ``[K, K]`` int64 confusion matrix, same convention.

    Raises ``ValueError`` if a non-excluded label or prediction lies outside
    ``[0, K)`` (catches label-mapping bugs that the jnp version cannot report).
    """
    k = int(num_classes)
    pred = np.asarray(pred).astype(np.int64).reshape(-1)
    label = np.asarray(label).astype(np.int64).reshape(-1)
    if pred.shape != label.shape:
        raise ValueError(f"pred {pred.shape} and label {label.shape} differ in shape")
    include = label != ignore_label
    if valid is not None:
        include &= np.asarray(valid).astype(bool).reshape(-1)
    p, g = pred[include], label[include]
    if g.size and (g.min() < 0 or g.max() >= k):
        raise ValueError(f"labels outside [0, {k}) that are not ignore_label={ignore_label}")
    if p.size and (p.min() < 0 or p.max() >= k):
        raise ValueError(f"predictions outside [0, {k})")
    return np.bincount(g * k + p, minlength=k * k).reshape(k, k).astype(np.int64)


def _safe_div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """Elementwise ``num / den`` with NaN where ``den == 0``."""
    num = np.asarray(num, np.float64)
    den = np.asarray(den, np.float64)
    out = np.full(np.broadcast(num, den).shape, np.nan)
    np.divide(num, den, out=out, where=den > 0)
    return out


def _nanmean(x: np.ndarray) -> float:
    """``nanmean`` that returns NaN (without a warning) for all-NaN input."""
    x = np.asarray(x, np.float64)
    finite = ~np.isnan(x)
    return float(x[finite].mean()) if finite.any() else float("nan")


def segmentation_metrics(conf: np.ndarray) -> dict[str, Any]:
    """IoU / accuracy metrics from a ``[K, K]`` confusion matrix (rows = GT).

    Returns a dict with

    * ``iou``  ``[K]`` float64: ``TP / (TP + FP + FN)``;
    * ``acc``  ``[K]`` float64: per-class recall ``TP / (TP + FN)``;
    * ``miou``, ``macc``: NaN-aware means of the above;
    * ``oa``: overall accuracy ``trace / total``;
    * ``support`` ``[K]`` int64 (GT points per class), ``num_points`` (total).

    Absent classes (documented choice): a class with no ground-truth AND no
    predicted points has IoU NaN and is excluded from ``miou`` (nanmean); a
    class with no ground truth but some predictions has IoU 0 and counts.
    Per-class accuracy is NaN whenever the class has no ground truth and is
    excluded from ``macc``.  On a full validation split every class normally
    occurs, so this only matters for partial evaluations.  An empty matrix gives
    NaN everywhere.
    """
    conf = np.asarray(conf, np.int64)
    if conf.ndim != 2 or conf.shape[0] != conf.shape[1]:
        raise ValueError(f"conf must be square [K, K], got {conf.shape}")
    tp = np.diag(conf)
    gt = conf.sum(axis=1)
    pr = conf.sum(axis=0)
    iou = _safe_div(tp, gt + pr - tp)
    acc = _safe_div(tp, gt)
    total = int(conf.sum())
    return {
        "iou": iou,
        "acc": acc,
        "miou": _nanmean(iou),
        "macc": _nanmean(acc),
        "oa": float(tp.sum() / total) if total > 0 else float("nan"),
        "support": gt,
        "num_points": total,
    }


def _abbreviate(name: str, width: int | None) -> str:
    """Truncate ``name`` to ``width`` characters (``None``: unchanged)."""
    return name if width is None or len(name) <= width else name[:width]


def _pct(x: float) -> str:
    """Percentage with one decimal, ``-`` for NaN."""
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100.0 * x:.1f}"


def format_table(
    metrics: Mapping[str, Any],
    class_names: Sequence[str],
    title: str = "",
    *,
    abbrev: int | None = None,
) -> str:
    """Per-class IoU table in the layout of the SFPNet paper's result tables.

    A header row ``mIoU | <class names...>``, one row with mIoU followed by the
    per-class IoU, all x100 with one decimal (``-`` for NaN/absent classes),
    then a line with mAcc and OA.  ``abbrev`` truncates class names to that many
    characters (the paper rotates them instead).  Returns the string; print it.
    """
    iou = np.asarray(metrics["iou"], np.float64)
    if len(class_names) != iou.shape[0]:
        raise ValueError(f"{len(class_names)} class names for {iou.shape[0]} classes")
    names = ["mIoU"] + [_abbreviate(str(n), abbrev) for n in class_names]
    values = [_pct(float(metrics["miou"]))] + [_pct(float(v)) for v in iou]
    widths = [max(len(n), len(v), 4) for n, v in zip(names, values)]
    header = " | ".join(n.rjust(w) for n, w in zip(names, widths))
    row = " | ".join(v.rjust(w) for v, w in zip(values, widths))
    rule = "-" * len(header)
    lines = [title] if title else []
    lines += [rule, header, rule, row, rule]
    lines.append(f"mAcc {_pct(float(metrics['macc']))}   OA {_pct(float(metrics['oa']))}")
    return "\n".join(lines)


def metrics_to_json(
    metrics: Mapping[str, Any],
    class_names: Sequence[str],
    path: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """JSON-serialisable dict of ``metrics`` (fractions in [0, 1], NaN -> null).

    Keys: ``miou``, ``macc``, ``oa``, ``num_points``, and per-class dicts
    ``iou``, ``acc``, ``support`` keyed by class name.  If ``path`` is given the
    dict is also written there (strict JSON, indent 2).
    """
    iou = np.asarray(metrics["iou"], np.float64)
    acc = np.asarray(metrics["acc"], np.float64)
    names = [str(n) for n in class_names]
    if len(names) != iou.shape[0]:
        raise ValueError(f"{len(names)} class names for {iou.shape[0]} classes")
    out: dict[str, Any] = {k: np.float64(metrics[k]) for k in ("miou", "macc", "oa")}
    out.update(iou=dict(zip(names, iou)), acc=dict(zip(names, acc)))
    if "support" in metrics:
        out["support"] = dict(zip(names, np.asarray(metrics["support"]).astype(np.int64)))
    if "num_points" in metrics:
        out["num_points"] = int(metrics["num_points"])
    out = jsonable(out)
    if path is not None:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(out, f, indent=2, allow_nan=False)
            f.write("\n")
    return out

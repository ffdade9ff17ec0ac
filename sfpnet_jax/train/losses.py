"""Classification losses for per-point / per-voxel semantic segmentation.

All functions are pure, jit-able and work on fixed-capacity (padded) batches:
rows can be excluded either through ``labels == ignore_label`` or through an
explicit ``valid`` mask (padding rows of the sparse engine).
"""

from __future__ import annotations

from typing import Iterable

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["softmax_focal_loss", "focal_loss_terms", "label_counts", "frequency_class_weights"]


def focal_loss_terms(
    logits: jax.Array,
    labels: jax.Array,
    *,
    gamma: float | jax.Array = 2.0,
    ignore_label: int,
    class_weights: jax.Array | None = None,
    valid: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Numerator, denominator and included-row count of the focal loss, so that a loss over
    several devices is ``psum(numerator) / psum(denominator)`` exactly.

    Per included row ``i`` with label ``y``::

        l_i = -w_y * (1 - p_y) ** gamma * log p_y,   p = softmax(logits_i)

    ``log p`` comes from ``jax.nn.log_softmax`` and ``1 - p_y`` from
    ``-expm1(log p_y)`` (accurate when ``p_y`` is close to 1).  ``1 - p_y`` is
    clamped to the smallest normal float so that ``d/dp (1-p)**gamma`` stays
    finite even at ``p_y == 1`` (e.g. ``gamma == 0`` would otherwise give
    ``0 * inf = NaN``).  ``gamma == 0`` reduces exactly to cross-entropy.

    Reduction (a deliberate choice, documented here):

    * without ``class_weights``: plain mean over included rows;
    * with ``class_weights``: ``sum_i w_{y_i} l_i / sum_i w_{y_i}`` -- the same
      normalisation as ``torch.nn.CrossEntropyLoss(weight=w, reduction='mean')``;
    * no included row (or zero total weight): the loss is exactly ``0``, not NaN,
      and all gradients are zero.

    Excluded rows (``labels == ignore_label``, ``valid == False``, or labels
    outside ``[0, K)``) never index out of range (their label is replaced by 0
    before the gather) and their logits are replaced by zeros before the
    softmax, so garbage (even NaN/inf) in padding rows cannot leak into the loss
    or into the gradients; their gradient is exactly zero.

    The computation runs in float32 (or the logits' dtype if wider), so bf16
    logits are fine.

    Args:
      logits: ``[N, K]`` unnormalised class scores.
      labels: ``[N]`` integer labels; ``ignore_label`` marks unlabeled rows.
      gamma: focusing parameter (Python float or traced scalar), ``>= 0``.
        Default 2.0, the common choice of the focal-loss paper.
      ignore_label: label value to exclude (e.g. 255 or 0, dataset dependent).
      class_weights: optional ``[K]`` per-class weights ``w``.
      valid: optional ``[N]`` bool mask; ``False`` rows are excluded.

    Returns:
      ``(numerator, denominator, num_valid)``: ``sum_i w_i l_i``, ``sum_i w_i`` and the
      number of included rows.
    """
    if logits.ndim != 2:
        raise ValueError(f"logits must be [N, K], got shape {logits.shape}")
    if labels.shape != logits.shape[:1]:
        raise ValueError(f"labels must be [N]={logits.shape[:1]}, got {labels.shape}")
    num_classes = logits.shape[1]
    dtype = jnp.promote_types(logits.dtype, jnp.float32)
    labels = labels.astype(jnp.int32)

    include = (labels != ignore_label) & (labels >= 0) & (labels < num_classes)
    if valid is not None:
        include = include & valid.astype(bool)

    safe_labels = jnp.where(include, labels, 0)
    safe_logits = jnp.where(include[:, None], logits.astype(dtype), 0.0)
    log_p = jax.nn.log_softmax(safe_logits, axis=-1)
    log_p_y = jnp.take_along_axis(log_p, safe_labels[:, None], axis=-1)[:, 0]

    one_minus_p = jnp.maximum(-jnp.expm1(log_p_y), jnp.finfo(dtype).tiny)
    modulator = jnp.power(one_minus_p, jnp.asarray(gamma, dtype))
    per_row = -modulator * log_p_y

    if class_weights is None:
        w = include.astype(dtype)
    else:
        class_weights = jnp.asarray(class_weights, dtype)
        w = jnp.where(include, class_weights[safe_labels], 0.0)

    numerator = jnp.sum(jnp.where(include, w * per_row, 0.0))
    denominator = jnp.sum(w)
    return numerator, denominator, jnp.sum(include, dtype=jnp.int32)


def softmax_focal_loss(
    logits: jax.Array,
    labels: jax.Array,
    *,
    gamma: float | jax.Array = 2.0,
    ignore_label: int,
    class_weights: jax.Array | None = None,
    valid: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Multi-class softmax focal loss (Lin et al. 2017) with ignore / padding; see
    :func:`focal_loss_terms` for the definition and the reduction.

    Returns:
      ``(loss, num_valid)``: a float32 scalar and the int32 number of included rows.
    """
    numerator, denominator, num_valid = focal_loss_terms(
        logits, labels, gamma=gamma, ignore_label=ignore_label, class_weights=class_weights,
        valid=valid)
    positive = denominator > 0
    loss = jnp.where(positive, numerator / jnp.where(positive, denominator, 1.0), 0.0)
    return loss.astype(jnp.float32), num_valid


def label_counts(labels: Iterable[np.ndarray | None], num_classes: int, ignore_label: int) -> np.ndarray:
    """``[K]`` int64 number of points per class over ``labels`` (host; ignored and
    out-of-range labels are not counted; ``None`` entries, e.g. test frames, are skipped)."""
    counts = np.zeros(num_classes, np.int64)
    for lab in labels:
        if lab is None:
            continue
        lab = np.asarray(lab).reshape(-1)
        lab = lab[(lab != ignore_label) & (lab >= 0) & (lab < num_classes)]
        counts += np.bincount(lab.astype(np.int64), minlength=num_classes)
    return counts


def frequency_class_weights(counts: np.ndarray, power: float = 0.5) -> np.ndarray:
    """Per-class weights ``w_c = (n_c / max_c n_c) ** -power``, the usual inverse-frequency
    family (``power`` 0.5: inverse square root, 1: inverse frequency, 0: uniform).

    Classes with no points get the largest weight of the present ones (they cannot affect the
    loss of this data, and a later split may contain them). The focal loss normalises by
    ``sum_i w_{y_i}``, so only the ratios matter.
    """
    counts = np.asarray(counts, np.float64)
    if counts.ndim != 1 or (counts < 0).any():
        raise ValueError(f"counts must be a non-negative [K] vector, got {counts}")
    if power < 0:
        raise ValueError(f"power must be >= 0, got {power}")
    present = counts > 0
    if not present.any():
        return np.ones(counts.shape, np.float32)
    w = np.ones_like(counts)
    w[present] = (counts[present] / counts.max()) ** -power
    w[~present] = w[present].max()
    return w.astype(np.float32)


def with_frequency_weights(loss_cfg, dataset):
    """``loss_cfg`` with ``class_weights`` filled from the label frequencies of ``dataset``
    when ``loss_cfg.class_weight_power`` > 0 and no explicit weights are given (one pass over
    the split's labels on the host); otherwise ``loss_cfg`` unchanged."""
    power = float(loss_cfg.get("class_weight_power", 0.0))
    if power <= 0 or len(loss_cfg.class_weights):
        return loss_cfg
    info = dataset.info
    counts = label_counts((dataset[i].labels for i in range(len(dataset))), info.num_classes,
                          info.ignore_label)
    out = loss_cfg.copy_and_resolve_references()
    out.class_weights = tuple(float(w) for w in frequency_class_weights(counts, power))
    return out

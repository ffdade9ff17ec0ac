"""Tests for sfpnet_jax.train.losses."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sfpnet_jax.train.losses import softmax_focal_loss

IGNORE = 255


def _np_focal(
    logits: np.ndarray,
    labels: np.ndarray,
    gamma: float,
    ignore: int,
    weights: np.ndarray | None = None,
    valid: np.ndarray | None = None,
) -> tuple[float, int]:
    """Direct float64 reference: -w (1-p)^g log p, weighted mean."""
    x = logits.astype(np.float64)
    x = x - x.max(axis=1, keepdims=True)
    p = np.exp(x) / np.exp(x).sum(axis=1, keepdims=True)
    keep = labels != ignore
    if valid is not None:
        keep &= valid
    idx = np.nonzero(keep)[0]
    py = p[idx, labels[idx]]
    per = -((1.0 - py) ** gamma) * np.log(py)
    w = np.ones_like(per) if weights is None else weights[labels[idx]].astype(np.float64)
    if w.sum() == 0:
        return 0.0, int(keep.sum())
    return float((w * per).sum() / w.sum()), int(keep.sum())


def _random_batch(seed: int, n: int = 64, k: int = 7):
    rng = np.random.default_rng(seed)
    logits = rng.normal(scale=3.0, size=(n, k)).astype(np.float32)
    labels = rng.integers(0, k, size=n).astype(np.int32)
    labels[rng.random(n) < 0.2] = IGNORE
    valid = rng.random(n) < 0.85
    # Padding rows may hold garbage.
    logits[~valid] = np.nan
    return logits, labels, valid


@pytest.mark.parametrize("gamma", [0.0, 0.5, 2.0, 3.0])
def test_matches_numpy_reference(gamma: float) -> None:
    logits, labels, valid = _random_batch(0)
    loss, nv = jax.jit(
        lambda a, b, v: softmax_focal_loss(a, b, gamma=gamma, ignore_label=IGNORE, valid=v)
    )(logits, labels, valid)
    ref, ref_nv = _np_focal(logits, labels, gamma, IGNORE, valid=valid)
    np.testing.assert_allclose(float(loss), ref, rtol=2e-5, atol=1e-7)
    assert int(nv) == ref_nv


def test_gamma_zero_is_cross_entropy() -> None:
    logits, labels, _ = _random_batch(1)
    keep = labels != IGNORE
    loss, _ = softmax_focal_loss(logits, labels, gamma=0.0, ignore_label=IGNORE)
    ce = optax.softmax_cross_entropy_with_integer_labels(logits[keep], labels[keep]).mean()
    np.testing.assert_allclose(float(loss), float(ce), rtol=1e-6)


def test_traced_gamma() -> None:
    logits, labels, valid = _random_batch(2)
    f = jax.jit(lambda g: softmax_focal_loss(logits, labels, gamma=g, ignore_label=IGNORE, valid=valid)[0])
    ref, _ = _np_focal(logits, labels, 1.5, IGNORE, valid=valid)
    np.testing.assert_allclose(float(f(jnp.float32(1.5))), ref, rtol=2e-5)


def test_class_weights_match_numpy() -> None:
    logits, labels, valid = _random_batch(3)
    weights = np.linspace(0.2, 3.0, logits.shape[1]).astype(np.float32)
    loss, _ = softmax_focal_loss(
        logits, labels, gamma=2.0, ignore_label=IGNORE, class_weights=weights, valid=valid
    )
    ref, _ = _np_focal(logits, labels, 2.0, IGNORE, weights=weights, valid=valid)
    np.testing.assert_allclose(float(loss), ref, rtol=2e-5)


def test_weighted_gamma_zero_matches_torch_style_weighted_ce() -> None:
    logits, labels, _ = _random_batch(4)
    keep = labels != IGNORE
    weights = np.arange(1, logits.shape[1] + 1, dtype=np.float32)
    loss, _ = softmax_focal_loss(
        logits, labels, gamma=0.0, ignore_label=IGNORE, class_weights=weights
    )
    ce = optax.softmax_cross_entropy_with_integer_labels(logits[keep], labels[keep])
    w = weights[labels[keep]]
    np.testing.assert_allclose(float(loss), float((w * ce).sum() / w.sum()), rtol=1e-5)


@pytest.mark.parametrize("gamma", [0.0, 2.0])
def test_gradients_finite_and_zero_on_excluded_rows(gamma: float) -> None:
    logits, labels, valid = _random_batch(5)
    # Extreme logits: p_y == 1 exactly in float32.
    logits[0] = 0.0
    logits[0, 0] = 200.0
    labels[0], valid[0] = 0, True
    grad = jax.grad(
        lambda x: softmax_focal_loss(x, labels, gamma=gamma, ignore_label=IGNORE, valid=valid)[0]
    )(jnp.asarray(logits))
    grad = np.asarray(grad)
    assert np.all(np.isfinite(grad))
    excluded = (labels == IGNORE) | ~valid
    assert np.all(grad[excluded] == 0.0)
    assert np.any(grad[~excluded] != 0.0)


def test_all_ignored_gives_zero_loss_and_grads() -> None:
    logits = jnp.asarray(np.random.default_rng(6).normal(size=(16, 5)), jnp.float32)
    labels = jnp.full((16,), IGNORE, jnp.int32)
    fn = lambda x: softmax_focal_loss(x, labels, gamma=2.0, ignore_label=IGNORE)
    (loss, nv), grad = jax.value_and_grad(fn, has_aux=True)(logits)
    assert float(loss) == 0.0 and int(nv) == 0
    assert np.all(np.asarray(grad) == 0.0)
    # Same through the valid mask and with class weights.
    labels2 = jnp.zeros((16,), jnp.int32)
    loss2, nv2 = softmax_focal_loss(
        logits, labels2, gamma=2.0, ignore_label=IGNORE,
        class_weights=jnp.ones(5), valid=jnp.zeros(16, bool),
    )
    assert float(loss2) == 0.0 and int(nv2) == 0


def test_bfloat16_logits() -> None:
    logits, labels, valid = _random_batch(7)
    logits = np.where(valid[:, None], logits, 0.0)
    loss, _ = softmax_focal_loss(
        jnp.asarray(logits, jnp.bfloat16), labels, gamma=2.0, ignore_label=IGNORE, valid=valid
    )
    assert loss.dtype == jnp.float32
    ref, _ = _np_focal(np.asarray(jnp.asarray(logits, jnp.bfloat16), np.float32),
                       labels, 2.0, IGNORE, valid=valid)
    np.testing.assert_allclose(float(loss), ref, rtol=1e-4)


def test_label_counts_and_frequency_weights():
    from sfpnet_jax.train.losses import frequency_class_weights, label_counts

    labels = [np.array([0, 0, 0, 0, 1, 255, 7]), None, np.array([1, 2, 2, 2, 0])]
    counts = label_counts(labels, num_classes=4, ignore_label=255)
    np.testing.assert_array_equal(counts, [5, 2, 3, 0])          # 255 and out-of-range 7 dropped
    w = frequency_class_weights(counts, power=0.5)
    np.testing.assert_allclose(w[:3], np.sqrt(5 / np.array([5, 2, 3])), rtol=1e-6)
    assert w[3] == w.max()                                        # absent class: largest weight
    np.testing.assert_allclose(frequency_class_weights(counts, power=1.0)[:3], 5 / np.array([5, 2, 3]),
                               rtol=1e-6)
    np.testing.assert_array_equal(frequency_class_weights(counts, power=0.0), 1.0)
    with pytest.raises(ValueError):
        frequency_class_weights(np.array([1, -1]))

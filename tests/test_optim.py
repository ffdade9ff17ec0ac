"""Tests for sfpnet_jax.train.optim."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from sfpnet_jax.train.optim import decay_mask, default_optimizer_config, make_optimizer


def _config(**overrides) -> ml_collections.ConfigDict:
    cfg = default_optimizer_config()
    cfg.total_steps = 1000
    for k, v in overrides.items():
        cfg[k] = v
    return cfg


def _params() -> dict:
    return {
        "conv": {"kernel": jnp.ones((27, 4, 8)), "bias": jnp.ones((8,))},
        "norm": {"scale": jnp.ones((8,)), "offset": jnp.ones((8,))},
        "dense": {"kernel": jnp.ones((8, 3))},
        "alpha": jnp.ones(()),
    }


def test_default_config_values() -> None:
    cfg = default_optimizer_config()
    assert cfg.lr == 8e-4 and cfg.weight_decay == 0.01 and cfg.power == 0.9
    assert cfg.warmup_steps == 0 and cfg.clip_grad_norm is None


def test_poly_schedule_values() -> None:
    _, sched = make_optimizer(_config())
    lr, T = 8e-4, 1000
    for t in [0, 1, 250, 500, 999, 1000, 1500]:
        expected = lr * max(0.0, 1 - t / T) ** 0.9
        np.testing.assert_allclose(float(sched(t)), expected, rtol=1e-4, atol=1e-12)  # float32 schedule
    assert float(sched(0)) == pytest.approx(8e-4)
    assert float(sched(T)) == 0.0


def test_warmup_schedule() -> None:
    _, sched = make_optimizer(_config(warmup_steps=100, lr=1e-3))
    np.testing.assert_allclose(float(sched(0)), 0.0, atol=1e-12)
    np.testing.assert_allclose(float(sched(50)), 5e-4, rtol=1e-5)
    np.testing.assert_allclose(float(sched(100)), 1e-3, rtol=1e-5)
    np.testing.assert_allclose(float(sched(550)), 1e-3 * 0.5 ** 0.9, rtol=1e-5)
    assert float(sched(1000)) == 0.0


def test_decay_mask_excludes_1d_params() -> None:
    mask = decay_mask(_params())
    assert mask["conv"]["kernel"] and mask["dense"]["kernel"]
    assert not mask["conv"]["bias"] and not mask["norm"]["scale"]
    assert not mask["norm"]["offset"] and not mask["alpha"]


def test_weight_decay_applies_only_to_kernels() -> None:
    # Zero gradients: the Adam part of the update is exactly 0, so what is left
    # is the decoupled decay -lr * wd * p, only on >= 2-D leaves.
    tx, _ = make_optimizer(_config(weight_decay=0.1, lr=1e-2))
    params = _params()
    state = tx.init(params)
    grads = jax.tree.map(jnp.zeros_like, params)
    updates, _ = jax.jit(tx.update)(grads, state, params)
    np.testing.assert_allclose(updates["conv"]["kernel"], -1e-2 * 0.1, rtol=1e-6)
    np.testing.assert_allclose(updates["dense"]["kernel"], -1e-2 * 0.1, rtol=1e-6)
    for leaf in [updates["conv"]["bias"], updates["norm"]["scale"],
                 updates["norm"]["offset"], updates["alpha"]]:
        np.testing.assert_array_equal(leaf, 0.0)


def test_clipping_bounds_the_gradient_seen_by_adam() -> None:
    params = _params()
    rng = np.random.default_rng(0)
    grads = jax.tree.map(lambda p: jnp.asarray(rng.normal(scale=100.0, size=p.shape), jnp.float32), params)
    gnorm = float(optax.tree.norm(grads))
    clip = 1.0
    assert gnorm > 10 * clip

    tx_clip, _ = make_optimizer(_config(clip_grad_norm=clip, weight_decay=0.0))
    tx_plain, _ = make_optimizer(_config(weight_decay=0.0))
    s_clip = tx_clip.init(params)
    s_plain = tx_plain.init(params)
    pre_clipped = jax.tree.map(lambda g: g * (clip / gnorm), grads)
    # Two steps so that Adam's normalisation does not hide the clipping.
    for g_big, g_small in [(grads, pre_clipped), (pre_clipped, pre_clipped)]:
        u_clip, s_clip = tx_clip.update(g_big, s_clip, params)
        u_plain, s_plain = tx_plain.update(g_small, s_plain, params)
        for a, b in zip(jax.tree.leaves(u_clip), jax.tree.leaves(u_plain)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-9)
    # First moment after the first (clipped) step has norm (1 - b1) * clip.
    mu = s_clip[1][0].mu
    assert float(optax.tree.norm(mu)) <= clip * (1 + 1e-5)


def test_no_clip_when_disabled() -> None:
    tx, _ = make_optimizer(_config(clip_grad_norm=None))
    # plain adamw (no chain wrapper) state: (ScaleByAdamState, ...)
    state = tx.init(_params())
    assert isinstance(state[0], optax.ScaleByAdamState)


def test_a_warmup_longer_than_the_run_warms_up_over_half_of_it():
    """The default config's 16-step warm-up on a 4-step run (a smoke test, num_train_steps=4):
    2 warm-up steps, then the decay (a warm-up shorter than the run is kept as it is)."""
    from experiments.configs import synthetic
    from sfpnet_jax.train.config import optimizer_config

    config = synthetic.get_config()
    assert config.optimizer.warmup_steps == 16
    short = optimizer_config(config, 4)
    assert short.warmup_steps == 2 and short.total_steps == 4
    _, sched = make_optimizer(short)
    lr = float(config.optimizer.lr)
    np.testing.assert_allclose([float(sched(t)) for t in range(4)],
                               [0.0, lr / 2, lr, lr * 0.5 ** 0.9], rtol=1e-6)
    assert optimizer_config(config, 312).warmup_steps == 16

"""The train state: everything that changes during training, as one pytree.

A plain :func:`flax.struct.dataclass` rather than ``flax.training.train_state.TrainState``:
the latter carries ``apply_fn`` and ``tx`` as static fields, which would have to be rebuilt
for every checkpoint restore target and would differ between single and stacked (vmapped)
states; this one is pure data, so ``tree_map(np.asarray, state)`` is a restore target and
``jnp.stack`` of several states is a stacked state with a leading variant axis.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, dummy_batch

__all__ = ["TrainState", "init_variables", "create_train_state"]


@struct.dataclass
class TrainState:
    """Everything that changes during training (a pytree)."""

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any


def init_variables(model_cfg: SFPNetConfig, seed: int) -> dict:
    """Initial parameters and BatchNorm statistics (shape-independent of the data)."""
    model = SFPNet(model_cfg)
    return jax.jit(model.init)(jax.random.PRNGKey(seed), dummy_batch(model_cfg))


def create_train_state(model_cfg: SFPNetConfig, optimizer: optax.GradientTransformation,
                       seed: int) -> TrainState:
    """Step 0: ``init_variables(model_cfg, seed)`` and the optimizer's initial state."""
    variables = init_variables(model_cfg, seed)
    params = variables["params"]
    return TrainState(step=jnp.asarray(0, jnp.int32), params=params,
                      batch_stats=variables["batch_stats"], opt_state=optimizer.init(params))

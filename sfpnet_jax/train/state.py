"""The train state: everything that changes during training, as one pytree.

A plain :func:`flax.struct.dataclass` rather than ``flax.training.train_state.TrainState``:
the latter carries ``apply_fn`` and ``tx`` as static fields, which would have to be rebuilt
for every checkpoint restore target and would differ between single and stacked (vmapped)
states; this one is pure data, so ``tree_map(np.asarray, state)`` is a restore target and
``jnp.stack`` of several states is a stacked state with a leading variant axis.

Initial values are drawn on the host (:func:`init_variables`): ``jax.jit(model.init)`` compiles
one threefry sampler per parameter (271 of them in the default model, 361 in the paper's) and
took ~16 s of compilation for any model size; the host draws the same distributions in well
under a second after a shape-only trace of the model.
"""

from __future__ import annotations

import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.extend import core as jex_core

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, dummy_batch

__all__ = ["TrainState", "init_variables", "init_variables_flax", "init_opt_state", "create_train_state"]


@struct.dataclass
class TrainState:
    """Everything that changes during training (a pytree)."""

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any


def init_variables_flax(model_cfg: SFPNetConfig, seed: int) -> dict:
    """``model.init`` compiled: the modules' own initializers (the oracle of the host draw)."""
    model = SFPNet(model_cfg)
    return jax.jit(model.init)(jax.random.PRNGKey(seed), dummy_batch(model_cfg))


def _leaf_rng(seed: int, path: str) -> np.random.Generator:
    # one stream per (seed, parameter path): a parameter's value does not depend on which
    # other parameters exist (a variant with fewer layers keeps the others' initial values)
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(path.encode())])


def _init_module(path: str, leaves: dict, seed: int) -> dict:
    """Initial values of one module's parameters, by the authors' (PyTorch/spconv) formulas:
    a ``kernel`` (``[in, out]`` Dense or ``[K, C_in, C_out]`` conv) and its ``bias`` are
    U(-b, b) with b = 1/sqrt(fan_in), fan_in = all but the kernel's last dim (as
    :func:`sfpnet_jax.sparse.nn.torch_default_init` / ``torch_bias_init``); a norm's ``scale``
    is 1 and its ``bias`` 0."""
    names = set(leaves)
    out = {}
    if "kernel" in names and names <= {"kernel", "bias"}:
        shape = leaves["kernel"].shape
        bound = 1.0 / np.sqrt(float(np.prod(shape[:-1])))
        for name, leaf in leaves.items():
            u = _leaf_rng(seed, f"{path}/{name}").random(leaf.shape, np.float32)
            # (2u - 1) * b in place: the same float32 operations as the expression, without its
            # three temporaries (the paper model's 107M parameters: ~1 s of allocation)
            np.multiply(u, np.float32(2.0), out=u)
            np.subtract(u, np.float32(1.0), out=u)
            np.multiply(u, np.float32(bound), out=u)
            out[name] = u.astype(leaf.dtype, copy=False)
        return out
    if "scale" in names and names <= {"scale", "bias"}:
        return {name: (np.ones if name == "scale" else np.zeros)(leaf.shape, leaf.dtype)
                for name, leaf in leaves.items()}
    raise TypeError(f"init_variables: no initialisation rule for the parameters {sorted(names)} of "
                    f"module {path!r}; add one to sfpnet_jax.train.state._init_module")


def _init_params(tree: Any, seed: int, path: str = "") -> Any:
    """A module's own parameters (the leaves of its dict) by :func:`_init_module`; its
    submodules (the dicts) recursively."""
    own = {k: v for k, v in tree.items() if isinstance(v, jax.ShapeDtypeStruct)}
    out = _init_module(path, own, seed) if own else {}
    out.update({k: _init_params(v, seed, f"{path}/{k}") for k, v in tree.items() if k not in own})
    return {k: out[k] for k in tree}


def _init_stats(tree: Any, path: str = "") -> Any:
    """BatchNorm running statistics: ``mean`` 0, ``var`` 1 (PyTorch's reset)."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, jax.ShapeDtypeStruct):
            if k not in ("mean", "var"):
                raise TypeError(f"init_variables: no initial value for the statistic {path}/{k}")
            out[k] = (np.zeros if k == "mean" else np.ones)(v.shape, v.dtype)
        else:
            out[k] = _init_stats(v, f"{path}/{k}")
    return out


def init_variables(model_cfg: SFPNetConfig, seed: int) -> dict:
    """Initial parameters and BatchNorm statistics for ``seed`` (host NumPy arrays).

    The structure and shapes come from ``jax.eval_shape(model.init, ...)`` (a trace, nothing
    compiled); the values follow the authors' initialisation (see :func:`_init_module`), drawn
    from one NumPy stream per ``(seed, parameter path)``: deterministic for a seed on every
    machine. :func:`init_variables_flax` (the modules' own initializers, compiled) draws the same
    distributions from JAX's PRNG; ``tests/test_init.py`` checks both against the formulas."""
    model = SFPNet(model_cfg)
    abstract = jax.eval_shape(model.init, jax.random.PRNGKey(0), dummy_batch(model_cfg))
    return {"params": _init_params(abstract["params"], seed),
            "batch_stats": _init_stats(abstract.get("batch_stats", {}))}


def _constant_outputs(fn, *args) -> list | None:
    """The outputs of ``fn(*args)`` as host arrays, when every one is a constant of the trace (a
    literal, or a ``broadcast_in_dim`` of a literal: an optimizer's zeros and counts) and so does
    not depend on ``args``' values; ``None`` when any output is computed."""
    closed = jax.make_jaxpr(fn)(*args)
    made_by = {eqn.outvars[0]: eqn for eqn in closed.jaxpr.eqns if len(eqn.outvars) == 1}
    out = []
    for v in closed.jaxpr.outvars:
        if isinstance(v, jex_core.Literal):
            out.append(np.asarray(v.val, v.aval.dtype))
            continue
        eqn = made_by.get(v)
        if eqn is None or eqn.primitive.name != "broadcast_in_dim" or not isinstance(eqn.invars[0], jex_core.Literal):
            return None
        value = eqn.invars[0].val
        # zeros (AdamW's moments: two copies of the parameters) from calloc'd pages, which
        # the device copy reads without this process ever writing them
        zero = value == 0 and not np.signbit(value)
        out.append(np.zeros(v.aval.shape, v.aval.dtype) if zero else np.full(v.aval.shape, value, v.aval.dtype))
    return out


def init_opt_state(optimizer: optax.GradientTransformation, params: Any, *,
                   stacked: bool = False) -> Any:
    """``optimizer.init(params)`` (``stacked``: ``jax.vmap(optimizer.init)`` over the leading
    entry axis of stacked parameters). When its state is constants (AdamW's: zeros and step
    counts), they are made on the host and placed with the parameters' transfer, not compiled: a
    program of one output per leaf took 1.5 s (default model) to 2.7 s (paper) of XLA
    compilation. Otherwise (a state computed from the parameters) it is jitted."""
    init = jax.vmap(optimizer.init) if stacked else optimizer.init
    leaves = _constant_outputs(init, params)
    if leaves is None:
        return jax.jit(init)(params)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(jax.eval_shape(init, params)), leaves)


def create_train_state(model_cfg: SFPNetConfig, optimizer: optax.GradientTransformation,
                       seed: int) -> TrainState:
    """Step 0: ``init_variables(model_cfg, seed)`` and the optimizer's initial state."""
    variables = init_variables(model_cfg, seed)
    opt_state = init_opt_state(optimizer, variables["params"])
    # Copied onto the device, not aliased (on CPU device_put may wrap the NumPy buffers), so
    # that the first training step donates the state like every later one instead of holding
    # a second copy of it.
    if any(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(opt_state)):
        variables = jax.device_put(variables, may_alias=False)   # computed on the device from them
        return TrainState(step=jnp.asarray(0, jnp.int32), params=variables["params"],
                          batch_stats=variables["batch_stats"], opt_state=opt_state)
    # one transfer of everything (host arrays)
    return jax.device_put(TrainState(step=np.asarray(0, np.int32), params=variables["params"],
                                     batch_stats=variables["batch_stats"], opt_state=opt_state),
                          may_alias=False)

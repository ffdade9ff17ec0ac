"""Several SFPNet variants x seeds as one stacked state (a leading entry axis).

Variants that only change :class:`~sfpnet_jax.model.sfpnet.Switches` (fewer focal levels, no
global pooling, no SFP blocks) share one network, so every (variant, seed) entry is one slice
of a stacked :class:`~sfpnet_jax.train.state.TrainState` and of stacked switches;
``make_train_step(..., vmapped=True)`` trains them all on the same batches and
:class:`~sfpnet_jax.train.evaluator.Evaluator` (``vmapped=True``) evaluates them all at once.

Entry ``(variant, seed s)`` of a run with ``config.seed`` initialises from
``PRNGKey(config.seed + s)``: all variants of one seed start from the same parameters. Each
entry draws its own drop-path masks (the training step folds the entry's index into the key), as
separate runs would, rather than common random numbers; entry 0 draws those of the model trained
alone from the same run seed.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import Switches
from sfpnet_jax.train.state import TrainState, init_opt_state, init_variables

__all__ = ["Variant", "Entry", "entries_for", "stack", "index", "stacked_switches",
           "init_stacked_variables", "create_stacked_state"]


@dataclasses.dataclass(frozen=True)
class Variant:
    """A design given by switches.

    ``focal_drop``: focal levels removed from the configured number (``model.focal_level``).
    ``paper``: the paper's mIoU change of this design against the optimal one, per dataset.
    """

    name: str
    label: str
    focal_drop: int = 0
    global_pool: bool = True
    sfp_blocks: bool = True
    paper: tuple = ()

    def switches(self, focal_level: int) -> Switches:
        return Switches.make(focal_levels=max(1, focal_level - self.focal_drop),
                             global_pool=self.global_pool, sfp_blocks=self.sfp_blocks)

    def describe(self, focal_level: int) -> str:
        return self.label.format(L=focal_level - self.focal_drop)


@dataclasses.dataclass(frozen=True)
class Entry:
    """One slice of the stacked state: a variant trained from one seed offset."""

    variant: Variant
    seed: int

    @property
    def name(self) -> str:
        return f"{self.variant.name}/seed{self.seed}"


def entries_for(variants: Sequence[Variant], seeds: Sequence[int]) -> list[Entry]:
    """Variant-major order: all seeds of variant 0, then variant 1, ..."""
    return [Entry(v, s) for v in variants for s in seeds]


def stack(trees: Sequence[Any]) -> Any:
    """Pytrees of equal structure -> one pytree with a leading axis (host arrays stay on the
    host: one ``jnp.stack`` per leaf shape would compile a program each)."""
    def stack_leaf(*xs):
        if all(isinstance(x, (np.ndarray, np.generic)) for x in xs):
            return np.stack(xs)
        return jnp.stack([jnp.asarray(x) for x in xs])
    return jax.tree_util.tree_map(stack_leaf, *trees)


def index(tree: Any, i: int) -> Any:
    """Slice ``i`` of a stacked pytree."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def stacked_switches(entries: Sequence[Entry], focal_level: int) -> Switches:
    """The entries' switches with a leading entry axis."""
    return stack([e.variant.switches(focal_level) for e in entries])


def init_stacked_variables(model_cfg: SFPNetConfig, seeds: Sequence[int]) -> dict:
    """The initial variables of every seed, stacked; slice i equals
    ``sfpnet_jax.train.state.init_variables(model_cfg, seeds[i])``."""
    return stack([init_variables(model_cfg, int(s)) for s in seeds])


def create_stacked_state(model_cfg: SFPNetConfig, optimizer, seeds: Sequence[int]) -> TrainState:
    """A TrainState with a leading entry axis (slice i: ``create_train_state(.., seeds[i])``)."""
    variables = init_stacked_variables(model_cfg, seeds)
    params = variables["params"]
    opt_state = init_opt_state(optimizer, params, stacked=True)
    # one transfer of everything, copied (not aliased to the host arrays) so that the first
    # step can donate it
    return jax.device_put(TrainState(step=np.zeros((len(seeds),), np.int32), params=params,
                                     batch_stats=variables["batch_stats"], opt_state=opt_state),
                          may_alias=False)

"""Rematerialisation (``SFPNetConfig.remat``) and the conv lowering chosen by the model config:
same training-mode loss, gradients and BatchNorm statistics as without, on a small config."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, Switches
from sfpnet_jax.sparse.batch import build_batch
from sfpnet_jax.train.state import init_variables
from sfpnet_jax.train.step_profile import saved_activation_bytes
from tests.test_model import make_frame

# Two levels, one residual block per stage, two focal levels: the smallest config that has every
# remat unit (residual blocks, stacks, SFP blocks, down/up), so that it compiles quickly.
SMALL = SFPNetConfig(input_c=3, m=8, classes=5, layers=(8, 12), block_reps=1, focal_level=2,
                     focal_r=((3, 1, 1),), focal_th=((3, 1, 1),), focal_h=((3, 1, 1),),
                     unet_layers=(1, 2))


@pytest.fixture(scope="module")
def setup():
    batch = build_batch([make_frame(0), make_frame(1, 250)], SMALL.kernels_per_level(), tile=32)
    variables = init_variables(SMALL, 0)
    r = jnp.asarray(np.random.default_rng(0).standard_normal((batch.feats.shape[0], SMALL.classes)),
                    jnp.float32)
    return batch, variables, r


def _compiled_step(cfg, batch, variables, r):
    """Compiled training-mode loss, gradients and new statistics (drop-path on: rng inside)."""
    model = SFPNet(cfg)

    def loss(params, stats, batch):
        logits, new = model.apply({"params": params, "batch_stats": stats}, batch,
                                  Switches.full(cfg.focal_level), train=True,
                                  rngs={"dropout": jax.random.PRNGKey(3)}, mutable=["batch_stats"])
        return (logits * r).sum(), new["batch_stats"]

    f = jax.jit(jax.value_and_grad(loss, has_aux=True))
    return f.lower(variables["params"], variables["batch_stats"], batch).compile()


def _run(compiled, batch, variables):
    (l, stats), g = compiled(variables["params"], variables["batch_stats"], batch)
    return l, stats, g


@pytest.mark.slow      # compiles the gradient for every remat choice (~30 s)
def test_remat_gives_the_same_loss_grads_and_stats(setup):
    batch, variables, r = setup
    assert SMALL.remat == "none" and SMALL.drop_path_rate > 0
    base = _compiled_step(SMALL, batch, variables, r)
    l0, s0, g0 = _run(base, batch, variables)
    temps0 = base.memory_analysis().temp_size_in_bytes
    for mode in ("block", "level"):
        comp = _compiled_step(SMALL.replace(remat=mode), batch, variables, r)
        # The recomputation starts from the incoming gradient, so XLA cannot run it early and
        # hold it through the forward pass (as it does with nn.remat, whose temporaries here
        # did not shrink): measured 3.23 -> 2.29 MB on this config.
        temps = comp.memory_analysis().temp_size_in_bytes
        assert temps < 0.85 * temps0, (mode, temps, temps0)
        l1, s1, g1 = _run(comp, batch, variables)
        np.testing.assert_array_equal(np.asarray(l1), np.asarray(l0), err_msg=mode)
        for a, b in zip(jax.tree_util.tree_leaves((g1, s1)), jax.tree_util.tree_leaves((g0, s0))):
            # the loss is bit-identical; gradients agree to float32 reassociation (XLA fuses the
            # recomputed forward differently): measured up to 8e-5 abs. on values of ~20
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4, err_msg=mode)


def _saved_activation_bytes(cfg, batch, variables) -> int:
    """Bytes of the activations autodiff keeps for the backward pass (traced, not compiled)."""
    return saved_activation_bytes(SFPNet(cfg), variables["params"], variables["batch_stats"],
                                  batch, Switches.full(cfg.focal_level))[0]


@pytest.mark.slow      # ~25 s cold; fast: the remat config and lowering selection tests
def test_norm_remat_recomputes_only_normalisations_and_activations(setup):
    """``remat="norm"``: the normalisation/activation outputs that feed a convolution or a
    linear layer are recomputed in the backward pass instead of kept; the loss is
    bit-identical, the gradients and statistics equal to float32 reassociation, and what
    autodiff keeps shrinks (this config: 0.70x; the paper configuration at 32.5k voxels:
    1.73 -> 1.13 GB)."""
    batch, variables, r = setup
    lean = SMALL.replace(remat="norm")
    kept, kept_lean = (_saved_activation_bytes(c, batch, variables) for c in (SMALL, lean))
    assert kept_lean < 0.75 * kept, (kept_lean, kept)
    l0, s0, g0 = _run(_compiled_step(SMALL, batch, variables, r), batch, variables)
    l1, s1, g1 = _run(_compiled_step(lean, batch, variables, r), batch, variables)
    np.testing.assert_array_equal(np.asarray(l1), np.asarray(l0))
    for a, b in zip(jax.tree_util.tree_leaves((g1, s1)), jax.tree_util.tree_leaves((g0, s0))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_model_config_selects_the_chunked_lowering(setup):
    """``conv_impl="chunked"`` (tiny chunks: several per conv) matches the CPU lowering."""
    batch, variables, r = setup
    cfg = SMALL.replace(conv_impl="chunked", conv_chunk_bytes=64 << 10)
    l0, s0, g0 = _run(_compiled_step(SMALL, batch, variables, r), batch, variables)
    l1, s1, g1 = _run(_compiled_step(cfg, batch, variables, r), batch, variables)
    np.testing.assert_allclose(np.asarray(l1), np.asarray(l0), rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves((g1, s1)), jax.tree_util.tree_leaves((g0, s0))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_bad_runtime_choices_are_user_errors():
    from sfpnet_jax.model.config import CONV_IMPLS
    from sfpnet_jax.sparse.ops import IMPLS

    from sfpnet_jax.deploy import export
    from sfpnet_jax.sparse import lowering

    # one list of lowering names (the same object), and a module per concrete lowering
    assert CONV_IMPLS is IMPLS is export._IMPLS is lowering.IMPLS
    assert lowering.LOWERINGS == ("scan", "flat", "chunked", "grouped")
    for name in lowering.LOWERINGS:
        assert callable(importlib.import_module(f"sfpnet_jax.sparse.lowering.{name}").conv), name
    with pytest.raises(UserInputError, match="remat"):
        SFPNetConfig(remat="all")
    with pytest.raises(UserInputError, match="conv_impl"):
        SFPNetConfig(conv_impl="cuda")
    with pytest.raises(UserInputError, match="conv_chunk_bytes"):
        SFPNetConfig(conv_chunk_bytes=-1)

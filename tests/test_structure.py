"""sfpnet_jax.model.structure on real parameter trees: every variable of the model is named by
meaning (level, side, block, SFP part, focal level, kind, layout, kernel size) and built back to
its exact path; anything else is rejected."""

import collections

import jax
import numpy as np
import pytest

from sfpnet_jax.model import structure
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, dummy_batch
from sfpnet_jax.model.structure import UnknownPath, VariablePath

CONFIGS = {
    # 3 levels, SFP blocks everywhere, 3 focal levels, isotropic kernels, global gate
    "small": SFPNetConfig(input_c=3, m=8, classes=5, layers=(8, 12, 16), unet_layers=(1, 2, 3)),
    # 4 levels, one residual block, SFP blocks at levels 1 and 3 only, two anisotropic focal
    # levels, MLP ratio 2, no global gate
    "sparse-anisotropic": SFPNetConfig(
        input_c=4, m=8, classes=7, block_reps=1, layers=(8, 8, 16, 24), focal_level=2,
        focal_r=((5, 1, 1), (3, 1, 1), (3, 1, 1), (3, 1, 1)),
        focal_th=((3, 1, 1), (3, 1, 1), (5, 1, 1), (3, 1, 1)),
        focal_h=((1, 1, 1), (3, 1, 1), (3, 1, 1), (3, 1, 1)),
        mlp_ratio=2.0, global_pool=False, unet_layers=(1, 3)),
}


@pytest.fixture(scope="module", params=list(CONFIGS), ids=list(CONFIGS))
def tree(request):
    cfg = CONFIGS[request.param]
    variables = jax.eval_shape(lambda k: SFPNet(cfg).init(k, dummy_batch(cfg)), jax.random.PRNGKey(0))
    return cfg, {c: variables[c] for c in ("params", "batch_stats")}


def test_every_variable_round_trips(tree):
    cfg, variables = tree
    named = structure.variables(variables)
    assert len(named) > 100
    for (col, *path), v in named.items():
        assert v.path == tuple(path) and v.collection == col, (col, path, v)
        assert structure.parse(path) == v
        assert str(v) == "/".join(path)


def test_levels_blocks_parts_and_focal_levels_follow_the_config(tree):
    cfg, variables = tree
    named = list(structure.variables(variables).values())
    unet = [v for v in named if v.in_unet]
    assert {v.level for v in unet} == set(range(cfg.num_levels))
    assert {v.unet_level for v in unet} == set(range(1, cfg.num_levels + 1))
    assert {v.module for v in named if not v.in_unet} == {"input_conv", "output_layer", "linear"}
    assert all(v.level == 0 and v.side is None for v in named if not v.in_unet)
    # the coarsest level has no down/up path and no decoder stack
    last = cfg.num_levels - 1
    assert {v.module for v in unet if v.level == last} <= {"blocks", "focalblk"}
    for v in unet:
        assert v.side == ("encoder" if v.module in ("blocks", "focalblk", "conv") else "decoder")
    for mod in ("blocks", "blocks_tail"):
        for lvl in range(cfg.num_levels if mod == "blocks" else last):
            assert {v.block for v in unet if v.module == mod and v.level == lvl} == set(range(cfg.block_reps))
    sfp = [v for v in unet if v.module == "focalblk"]
    assert {v.unet_level for v in sfp} == set(cfg.unet_layers)
    parts = collections.Counter((v.unet_level, v.part) for v in sfp)
    for lvl in cfg.unet_layers:
        # norms: 2 LayerNorms x (scale, bias); MLP: 2 Dense x (kernel, bias); SFPM: f, h, proj
        # (kernel, bias) + per focal level a conv (kernel, bias) and a LayerNorm (scale, bias)
        assert parts[(lvl, "norm")] == 4 and parts[(lvl, "mlp")] == 4
        assert parts[(lvl, "modulation")] == 6 + 4 * cfg.focal_level
        assert {v.focal_level for v in sfp if v.unet_level == lvl and v.focal_level is not None} \
            == set(range(cfg.focal_level))
    # the 1x1 shortcut exists exactly where a stack changes the width: the first block of every
    # decoder stack (its input is the skip and the up path concatenated)
    assert {(v.module, v.level, v.block) for v in unet if v.layer == "i_branch"} \
        == {("blocks_tail", lvl, 0) for lvl in range(last)}


def test_kind_layout_and_kernel_size_match_the_arrays(tree):
    cfg, variables = tree
    for (col, *path), v in structure.variables(variables).items():
        shape = structure.lookup(variables[col], path).shape
        if v.layout == "conv":
            assert len(shape) == 3 and v.kind in ("subm", "down", "up")
            assert shape[0] == int(np.prod(v.kernel_size(cfg))), (path, shape, v.kernel_size(cfg))
        elif v.layout == "linear":
            assert len(shape) == 2 and v.kind == "dense"
        else:
            assert len(shape) == 1 and v.leaf != "kernel"
        if v.kind in ("bn", "ln"):
            assert v.kernel_size(cfg) is None
        assert (col == "batch_stats") == (v.leaf in ("mean", "var"))
    ctx = VariablePath("focalblk", "ctx", "kernel", cfg.unet_layers[-1] - 1, part="modulation",
                       focal_level=cfg.focal_level - 1)
    assert ctx.kernel_size(cfg) == cfg.focal_kernels(ctx.level)[-1].size
    assert structure.lookup(variables["params"], ctx.path).shape[0] == cfg.focal_kernels(ctx.level)[-1].volume


def test_levels_read_and_written(tree):
    cfg, variables = tree
    named = structure.variables(variables).values()
    for v in named:
        assert v.input_level == v.level + (v.module == "deconv")
    # the down path of level l writes level l + 1, everything else its own level
    assert structure.module_output_level("conv", 1) == 2
    assert [structure.module_output_level(m, 1) for m in ("blocks", "focalblk", "deconv", "blocks_tail")] == [1] * 4


def test_module_paths_and_sfpm_paths(tree):
    cfg, variables = tree
    params = variables["params"]
    for v in structure.variables(variables).values():
        assert structure.parse_module(v.module_path) == (v.module, v.level)
        structure.lookup(params, v.module_path)
    for lvl in range(cfg.num_levels):
        if cfg.has_sfp_block(lvl):
            assert set(structure.lookup(params, structure.sfpm_path(lvl))) >= {"f", "h", "proj"}
        else:
            with pytest.raises(KeyError, match="focalblk not in the tree"):
                structure.lookup(params, structure.sfpm_path(lvl))
    assert structure.parse_module("unet.u.u.focalblk".split(".")) == ("focalblk", 2)
    assert structure.module_path("deconv", 2) == ("unet", "u", "u", "deconv")
    assert structure.module_path("linear") == ("linear",)


@pytest.mark.parametrize("path", [
    ("unet", "blocks", "0", "bn1", "scale"),                        # block index without 'block'
    ("unet", "blocks", "block01", "bn1", "scale"),                  # not the model's spelling
    ("unet", "blocks", "block0", "bn3", "scale"),
    ("unet", "blocks", "block0", "conv1", "scale"),                 # a conv has no scale
    ("unet", "blocks", "block0", "bn1", "kernel"),
    ("unet", "focalblk", "fc1", "kernel"),                          # Dense kernels sit in 'dense'
    ("unet", "focalblk", "norm1", "dense", "scale"),
    ("unet", "focalblk", "modulation", "ctx", "kernel"),            # ctx needs its focal level
    ("unet", "focalblk", "modulation", "focal_layers_0", "h", "kernel"),
    ("unet", "focalblk", "modulation", "norm1", "scale"),
    ("unet", "focalblk", "h", "kernel"),                            # h is inside the SFPM
    ("unet", "conv", "down", "kernel"),                             # the conv shares the scope
    ("unet", "conv", "bn", "kernel"),
    ("unet", "u", "input_conv", "kernel"),
    ("unet", "u"),
    ("unet",),
    ("input_conv", "bias", "kernel"),
    ("linear", "kernel"),
    ("output_layer", "kernel"),
    ("bogus", "kernel"),
])
def test_unknown_paths_are_rejected(path):
    with pytest.raises(UnknownPath, match="not a variable of SFPNet"):
        structure.parse(path)


def test_collection_is_checked():
    p = ("unet", "blocks", "block0", "bn1", "mean")
    assert structure.parse(p, "batch_stats").collection == "batch_stats"
    with pytest.raises(UnknownPath, match="params/unet/blocks/block0/bn1/mean"):
        structure.parse(p, "params")
    with pytest.raises(UnknownPath):
        structure.parse(("unet", "blocks", "block0", "bn1", "scale"), "batch_stats")


@pytest.mark.parametrize("kwargs", [
    dict(module="blocks", layer="bn1", leaf="scale"),                             # no block index
    dict(module="focalblk", layer="fc1", leaf="kernel", part="modulation"),       # wrong part
    dict(module="focalblk", layer="ctx", leaf="kernel", part="modulation"),       # no focal level
    dict(module="input_conv", layer="input_conv", leaf="kernel", level=1),        # runs on level 0
    dict(module="conv", layer="up", leaf="kernel"),
    dict(module="linear", layer="linear", leaf="scale"),
])
def test_inconsistent_meanings_are_rejected(kwargs):
    with pytest.raises(UnknownPath):
        VariablePath(**kwargs)

"""``sfpnet_jax.train.step_profile``: useful FLOPs against hand-computed pair counts, tile
utilisation of hand-built rulebooks, the profile table's sums, and every kind of layer timed."""

import itertools

import numpy as np
import pytest
from flax.traverse_util import flatten_dict

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.sparse import ops
from sfpnet_jax.sparse.batch import FrameVoxels, Level, SparseBatch, build_batch
from sfpnet_jax.sparse.tables import KernelSpec
from sfpnet_jax.train import step_profile
from sfpnet_jax.train.state import init_variables

SMALL = SFPNetConfig(input_c=3, m=8, classes=5, layers=(8, 12, 16), focal_r=((3, 1, 1, 1),),
                     focal_th=((3, 1, 1, 1),), focal_h=((3, 1, 1, 1),), unet_layers=(1, 2, 3))

# A 4x4x4 cube of voxels: per axis, a line of 4 voxels has 2+3+3+2 = 10 (voxel, neighbour within
# 1) pairs, 3+4+4+3 = 14 within 2 and 16 within 3, so a k3 / k5 / k7 submanifold conv has
# 10^3 = 1000 / 14^3 = 2744 / 16^3 = 4096 pairs, the centre included. Downsampled it is a 2x2x2
# cube (8 voxels, 4^3 = 64 pairs for every kernel), then a single voxel.
CUBE = np.array(list(itertools.product(range(4), repeat=3)), np.int32)
VOXELS = [64, 8, 1]
PAIRS = {"k3": [1000, 64, 1], "k5": [2744, 64, 1], "k7": [4096, 64, 1]}


@pytest.fixture(scope="module")
def cube_batch() -> SparseBatch:
    frame = FrameVoxels(coords=CUBE, feats=CUBE.astype(np.float32))
    return build_batch([frame], SMALL.kernels_per_level())


@pytest.fixture(scope="module")
def small_layers(cube_batch):
    params = init_variables(SMALL, 0)["params"]
    return params, step_profile.step_layers(SMALL, params, cube_batch)


def test_conv_flops_are_twice_pairs_times_channels(small_layers):
    params, layers = small_layers
    by_path = {r["path"]: r for r in layers}
    # the input conv: k3 at level 0, 9 input features (coordinates + embedding) -> m = 8
    r = by_path["input_conv"]
    assert (r["kind"], r["level"], r["rulebook"], r["cin"], r["cout"]) == ("subm", 0, "k3", 9, 8)
    assert r["pairs"] == PAIRS["k3"][0] and r["flops"] == 2 * 1000 * 9 * 8 and r["input_layer"]
    # focal convs of every size at every level, and a residual conv two levels down
    for lvl, prefix in enumerate(["unet", "unet/u", "unet/u/u"]):
        for i, k in enumerate(("k3", "k5", "k7")):
            r = by_path[f"{prefix}/focalblk/modulation/focal_layers_{i}/ctx"]
            c = SMALL.layers[lvl]
            assert (r["group"], r["level"], r["rulebook"]) == (f"focal {k}", lvl, k)
            assert r["pairs"] == PAIRS[k][lvl] and r["flops"] == 2 * PAIRS[k][lvl] * c * c
    r = by_path["unet/u/u/blocks/block0/conv1"]
    assert (r["group"], r["pairs"], r["flops"]) == ("residual k3", 1, 2 * 1 * 16 * 16)
    # stride-2 down and inverse up conv: one pair per fine voxel
    r = by_path["unet/u/conv"]
    assert (r["kind"], r["level"], r["pairs"], r["flops"]) == ("down", 1, 8, 2 * 8 * 12 * 16)
    r = by_path["unet/deconv"]
    assert (r["kind"], r["level"], r["pairs"], r["flops"]) == ("up", 0, 64, 2 * 64 * 12 * 8)
    # linear layers: one row per valid voxel of their level; a pointwise conv likewise
    r = by_path["unet/u/focalblk/fc1/dense"]
    assert (r["kind"], r["rows"], r["gelu"], r["flops"]) == ("dense", 8, 48, 2 * 8 * 12 * 48)
    r = by_path["unet/blocks_tail/block0/i_branch"]
    assert (r["kind"], r["rows"], r["flops"]) == ("pointwise", 64, 2 * 64 * 16 * 8)
    # the up path's BatchNorm normalises the coarse level
    r = by_path["unet/deconv/bn"]
    assert (r["kind"], r["level"], r["rows"], r["flops"]) == ("bn", 1, 8, 0)
    # one record per kernel / scale leaf of the parameter tree, nothing else
    leaves = [p for p in flatten_dict(params) if p[-1] in ("kernel", "scale")]
    assert [r["path"] for r in layers] == ["/".join(p[:-1]) for p in leaves]


def test_useful_flops_count_backward_twice_but_not_the_input_gradient(small_layers):
    _, layers = small_layers
    fwd = sum(r["flops"] for r in layers)
    input_conv = 2 * 1000 * 9 * 8
    flops = step_profile.useful_flops(layers)
    assert flops == {"forward": fwd, "dx": fwd - input_conv, "dw": fwd, "total": 3 * fwd - input_conv}


def test_tile_utilization_of_hand_built_rulebooks():
    cap = 8
    # two tiles of 4 slots, 4 real pairs (padding rows are cap + position)
    sub = ops.Rulebook(in_rows=np.array([[0, 1, 2, cap], [3, cap + 1, cap + 2, cap + 3]], np.int32),
                       out_rows=np.array([[1, 0, 3, cap], [2, cap + 1, cap + 2, cap + 3]], np.int32),
                       kernel=np.array([4, 22], np.int32))
    down = ops.Rulebook(in_rows=np.array([[0, 1, 2, 3, 4, cap + 5, cap + 6, cap + 7]], np.int32),
                        out_rows=np.array([[0, 0, 1, 1, 1, 4, 4, 4]], np.int32),
                        kernel=np.array([0], np.int32))
    valid = np.arange(cap) < 5
    coarse_valid = np.arange(4) < 2
    levels = (Level(coords=np.zeros((cap, 4), np.int32), valid=valid, sample_id=np.zeros(cap, np.int32),
                    rulebooks={KernelSpec.cubic(3): sub}, down=down),
              Level(coords=np.zeros((4, 4), np.int32), valid=coarse_valid, sample_id=np.zeros(4, np.int32),
                    rulebooks={}))
    batch = SparseBatch(feats=np.zeros((cap, 3), np.float32), labels=None, levels=levels)
    assert step_profile.tile_utilization(batch) == {
        "level1/k3": dict(pairs=4, tiles=2, utilization=0.5),
        "level1/down": dict(pairs=5, tiles=1, utilization=5 / 8)}


def test_tile_utilization_counts_the_real_pairs_of_a_built_batch(cube_batch):
    util = step_profile.tile_utilization(cube_batch)
    assert set(util) == {f"level{i}/{k}" for i in (1, 2, 3) for k in ("k3", "k5", "k7")} | {
        "level1/down", "level2/down"}
    for lvl in range(3):
        for k in ("k3", "k5", "k7"):
            u = util[f"level{lvl + 1}/{k}"]
            slots = np.asarray(cube_batch.levels[lvl].rulebook(KernelSpec.cubic(int(k[1]))).in_rows).size
            assert u["pairs"] == PAIRS[k][lvl] - VOXELS[lvl]          # the centre is not in the rulebook
            assert u["utilization"] == u["pairs"] / slots <= 1
    for lvl in range(2):
        u = util[f"level{lvl + 1}/down"]
        slots = np.asarray(cube_batch.levels[lvl].down.in_rows).size
        assert u["pairs"] == VOXELS[lvl] and u["utilization"] == VOXELS[lvl] / slots


def test_profile_table_sums_per_level_and_group():
    timed = [dict(level=0, group="focal k3", flops=100, fwd_s=1.0, bwd_s=2.0, input_layer=True),
             dict(level=0, group="focal k3", flops=50, fwd_s=0.5, bwd_s=0.5),
             dict(level=1, group="down", flops=10, fwd_s=0.25, bwd_s=0.25),
             dict(level=0, group="norm/act", flops=0, fwd_s=0.125, bwd_s=0.125)]
    t = step_profile.profile_table(timed, opt_s=0.5, step_s=6.0, dense_flops=10.0)
    assert [(r["level"], r["group"], r["layers"]) for r in t["rows"]] == [
        (1, "focal k3", 2), (1, "norm/act", 1), (2, "down", 1)]
    focal = t["rows"][0]
    # useful FLOPs: 3 passes each, minus the input layer's input gradient
    assert focal["gflop"] == (3 * 100 - 100 + 3 * 50) / 1e9 and focal["fwd_gflop"] == 150 / 1e9
    assert (focal["fwd_ms"], focal["bwd_ms"]) == (1500.0, 2500.0)
    assert focal["mfu"] == pytest.approx(350 / 4.0 / 10.0)
    assert (t["modules_fwd_s"], t["modules_bwd_s"], t["sum_s"]) == (1.875, 2.875, 5.25)
    assert t["unaccounted_s"] == pytest.approx(0.75)


def test_median_time_warms_up_once_then_takes_the_median():
    calls = []
    assert step_profile.median_time(lambda: calls.append(1), repeats=5) >= 0.0
    assert len(calls) == 6


def test_every_kind_of_layer_is_timed_once_per_shape(small_layers, cube_batch):
    _, layers = small_layers
    one_of_each = {}
    for r in layers:
        one_of_each.setdefault(r["kind"], r)
    assert set(one_of_each) == {"subm", "pointwise", "dense", "down", "up", "bn", "ln"}
    picked = list(one_of_each.values())
    timed = step_profile.profile_layers(picked + picked[:1], cube_batch, SMALL, repeats=1)
    assert len(timed) == len(picked) + 1
    for r, t in zip(picked, timed):
        assert {k: t[k] for k in r} == r
        assert t["fwd_s"] > 0 and t["bwd_s"] >= 0
    # the repeated layer is not timed again: its times are those of its first occurrence
    assert (timed[-1]["fwd_s"], timed[-1]["bwd_s"]) == (timed[0]["fwd_s"], timed[0]["bwd_s"])

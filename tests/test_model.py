"""SFPNet model: parameter count, parity with the authors' model, checkpoint conversion,
per-frame independence, and ablation switches equal to the smaller static architectures."""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from sfpnet_jax.model.config import PAPER_CONFIG, SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, Switches, count_params
from sfpnet_jax.official import parity
from sfpnet_jax.official.convert import convert_state_dict
from sfpnet_jax.official.state_dict import CheckpointMismatch, read_state_dict
from sfpnet_jax.sparse import ops
from sfpnet_jax.sparse.batch import FrameVoxels, build_batch
from sfpnet_jax.sparse.capacity import repad, shape_signature
from sfpnet_jax.train.state import init_variables

@functools.lru_cache(maxsize=None)
def _jitted(cfg):
    model = SFPNet(cfg)
    return None, jax.jit(model.apply)


def init(cfg, seed: int):
    """Initial variables (the host draw of ``create_train_state``: no compilation)."""
    return init_variables(cfg, seed)


def apply(cfg, variables, batch, switches=None):
    """Eval-mode forward, compiled once per config (and batch shape)."""
    return _jitted(cfg)[1](variables, batch, switches if switches is not None else Switches.full(cfg.focal_level))


SMALL = SFPNetConfig(input_c=3, m=8, classes=5, layers=(8, 12, 16), focal_r=((3, 1, 1, 1),),
                     focal_th=((3, 1, 1, 1),), focal_h=((3, 1, 1, 1),), unet_layers=(1, 2, 3))


def test_paper_config_parameter_count():
    # computed with jax.eval_shape: nothing is allocated
    assert count_params(PAPER_CONFIG) == 107_535_938


def test_parity_with_official_model(official_small):
    checks = parity.check_operators(official_small) + parity.check_network(official_small)
    checks.append(parity.check_param_count(official_small))
    bad = [str(c) for c in checks if not c.ok]
    assert not bad, bad
    assert {c.name for c in checks} >= {"logits", "unet.focalblk", "unet.u.u.u.u.focalblk",
                                        "unet.conv", "unet.deconv", "input_conv.in (embedding)"}


def test_dataparallel_pth_loads_like_npz(official_small, official_pth):
    cfg = SFPNetConfig.from_official(parity.load_meta(official_small)["config"])
    a = convert_state_dict(read_state_dict(official_pth), cfg)
    b = convert_state_dict(read_state_dict(official_small / "state_dict.npz"), cfg)
    chex.assert_trees_all_equal(a, b, strict=True)          # values, dtypes and shapes


def test_converter_is_strict(official_small):
    cfg = SFPNetConfig.from_official(parity.load_meta(official_small)["config"])
    sd = read_state_dict(official_small / "state_dict.npz")
    extra = dict(sd, **{"unet.bogus.weight": np.zeros(3, np.float32)})
    with pytest.raises(CheckpointMismatch, match="unknown key.*unet.bogus.weight"):
        convert_state_dict(extra, cfg)
    missing = {k: v for k, v in sd.items() if k != "linear.bias"}
    with pytest.raises(CheckpointMismatch, match="missing.*linear/dense/bias"):
        convert_state_dict(missing, cfg)
    wrong = dict(sd, **{"linear.weight": np.zeros((3, 8), np.float32)})
    with pytest.raises(CheckpointMismatch, match="shape mismatch.*linear.weight"):
        convert_state_dict(wrong, cfg)


def make_frame(seed, n=300, name="f"):
    rng = np.random.default_rng(seed)
    c = np.unique(rng.integers(0, 20, (n, 3)), axis=0)
    xyz = (c + rng.uniform(0, 1, c.shape)) * 0.2
    return FrameVoxels(coords=c, feats=xyz.astype(np.float32), name=name)


@pytest.fixture(scope="module")
def small_setup():
    frames = [make_frame(0), make_frame(1, 250)]
    batch = build_batch(frames, SMALL.kernels_per_level(), tile=32)
    variables = init(SMALL, 0)
    variables = randomize_stats(variables)
    return frames, batch, variables


def randomize_stats(variables, seed=1):
    """Non-trivial BatchNorm statistics so eval mode is exercised."""
    rng = np.random.default_rng(seed)
    stats = jax.tree_util.tree_map(lambda s: jnp.asarray(rng.uniform(0.5, 1.5, s.shape), jnp.float32),
                                   variables["batch_stats"])
    return {"params": variables["params"], "batch_stats": stats}


def rows_by_coords(batch, frame_idx, coords):
    lvl = batch.levels[0]
    n = int(np.asarray(lvl.valid).sum())
    ref = np.concatenate([np.full((len(coords), 1), frame_idx), coords], 1)
    return parity.match_rows(np.asarray(lvl.coords)[:n], ref)


def test_frame_alone_equals_frame_in_batch(small_setup):
    frames, batch, variables = small_setup
    both = apply(SMALL, variables, batch)
    for i, f in enumerate(frames):
        # alone in its batch (the other frame slot empty), re-padded to the two-frame batch's
        # capacities as the training loop pads (capacity.repad): the one compiled forward of
        # `batch` serves all three calls, and only the other frame's voxels differ
        alone_batch = repad(build_batch([f], SMALL.kernels_per_level(), tile=32, num_frames=2), batch)
        assert shape_signature(alone_batch) == shape_signature(batch)
        assert int(np.asarray(alone_batch.valid).sum()) == len(f.coords)
        alone = apply(SMALL, variables, alone_batch)
        r_alone = rows_by_coords(alone_batch, 0, f.coords)
        r_both = rows_by_coords(batch, i, f.coords)
        np.testing.assert_allclose(np.asarray(alone)[r_alone], np.asarray(both)[r_both], rtol=1e-5, atol=1e-5)


def test_point_logits_follow_inverse_index():
    """Per-point logits are a row lookup through the inverse index (``broadcast_segments``)."""
    logits = jnp.arange(12.0).reshape(4, 3)
    pv = jnp.asarray([2, 0, 4, 1])           # 4 = padding sentinel
    out = ops.broadcast_segments(logits, pv)
    np.testing.assert_array_equal(out[0], logits[2])
    np.testing.assert_array_equal(out[2], 0.0)


def _insert_column(kernel, bias, at, rng):
    k = np.asarray(kernel)
    b = np.asarray(bias)
    col = rng.standard_normal((k.shape[0], 1)).astype(np.float32)
    return (jnp.asarray(np.concatenate([k[:, :at], col, k[:, at:]], 1)),
            jnp.asarray(np.concatenate([b[:at], rng.standard_normal(1).astype(np.float32), b[at:]])))


def _embed(small_vars, full_vars, fix_f):
    """Full-model variables that carry the static model's weights (plus unused extras)."""
    rng = np.random.default_rng(0)
    out = {}
    for col in ("params", "batch_stats"):
        flat_full = traverse_util.flatten_dict(full_vars[col])
        flat_small = traverse_util.flatten_dict(small_vars[col])
        merged = dict(flat_full)
        for k, v in flat_small.items():
            merged[k] = v
        if col == "params":
            for k in list(merged):
                if k[-3:] == ("f", "dense", "kernel") and k in flat_small:
                    bk = k[:-1] + ("bias",)
                    merged[k], merged[bk] = fix_f(flat_small[k], flat_small[bk], rng)
        out[col] = traverse_util.unflatten_dict(merged)
    return out


def _compare(full_cfg, small_cfg, switches, fix_f, batch):
    full = randomize_stats(init(full_cfg, 1))
    small = randomize_stats(init(small_cfg, 2), seed=3)
    merged = _embed(small, full, fix_f)
    want = apply(small_cfg, small, batch)
    got = apply(full_cfg, merged, batch, switches)
    valid = np.asarray(batch.valid)
    np.testing.assert_allclose(np.asarray(got)[valid], np.asarray(want)[valid], rtol=2e-5, atol=2e-5)
    return full, merged


def test_switch_two_focal_levels_equals_static_two_level_model(small_setup):
    _, batch, _ = small_setup
    small = SMALL.replace(focal_level=2, focal_r=((3, 1, 1),), focal_th=((3, 1, 1),), focal_h=((3, 1, 1),))
    small = SFPNetConfig.from_official(dataclasses.asdict(small))
    # static gates [g1, g2, g_global]; switched model's are [g1, g2, g3 (unused), g_global]
    fix = lambda k, b, rng: _insert_column(k, b, k.shape[1] - 1, rng)
    _compare(SMALL, small, Switches.make(focal_levels=2), fix, batch)


def test_switch_no_global_pool_equals_static_model(small_setup):
    _, batch, _ = small_setup
    small = SMALL.replace(global_pool=False)
    fix = lambda k, b, rng: _insert_column(k, b, k.shape[1], rng)
    _compare(SMALL, small, Switches.make(global_pool=False), fix, batch)


def test_switch_no_sfp_blocks_equals_static_model(small_setup):
    _, batch, _ = small_setup
    small = SMALL.replace(unet_layers=())
    _compare(SMALL, small, Switches.make(sfp_blocks=False), lambda k, b, rng: (k, b), batch)


def test_vmap_over_stacked_params_and_switches(small_setup):
    _, batch, variables = small_setup
    model = SFPNet(SMALL)
    v2 = randomize_stats(init(SMALL, 5), seed=7)
    stacked = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), variables, v2)
    sw = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), Switches.make(),
                                Switches.make(focal_levels=2, global_pool=False))
    out = jax.jit(jax.vmap(lambda v, s: model.apply(v, batch, s)))(stacked, sw)
    np.testing.assert_allclose(out[0], apply(SMALL, variables, batch, Switches.make()), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out[1], apply(SMALL, v2, batch, Switches.make(focal_levels=2, global_pool=False)),
                               rtol=1e-5, atol=1e-5)


def test_train_mode_statistics_ignore_padding_and_drop_path_is_per_voxel(small_setup):
    _, batch, variables = small_setup
    model = SFPNet(SMALL.replace(drop_path_rate=0.9))
    valid = np.asarray(batch.valid)
    garbage = dataclasses.replace(batch, feats=np.where(valid[:, None], batch.feats, 1e3).astype(np.float32))
    train_apply = jax.jit(lambda v, b, key: model.apply(v, b, train=True, rngs={"dropout": key},
                                                          mutable=["batch_stats"]))
    out1, st1 = train_apply(variables, batch, jax.random.PRNGKey(3))
    out2, st2 = train_apply(variables, garbage, jax.random.PRNGKey(3))
    np.testing.assert_allclose(np.asarray(out1)[valid], np.asarray(out2)[valid], rtol=1e-4, atol=1e-4)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5),
                           st1["batch_stats"], st2["batch_stats"])
    # running statistics moved, and a different dropout rng changes the output
    before = traverse_util.flatten_dict(variables["batch_stats"])
    after = traverse_util.flatten_dict(st1["batch_stats"])
    assert any(not np.allclose(before[k], after[k]) for k in before)
    out3, _ = train_apply(variables, batch, jax.random.PRNGKey(4))
    assert not np.allclose(np.asarray(out1)[valid], np.asarray(out3)[valid])


def test_input_scale_multiplies_the_point_features_only(small_setup):
    """``input_scale`` (our addition, off in the authors' network) equals feeding the scaled
    features to the model without it: same parameters, and the positional embedding still
    comes from the unscaled positions."""
    _, batch, variables = small_setup
    scale = (0.1, 0.5, 2.0)
    scaled_cfg = SMALL.replace(input_scale=scale)
    assert SFPNetConfig.from_official(dataclasses.asdict(scaled_cfg)).input_scale == scale   # meta.json round trip
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_array_equal(a.shape, b.shape),
                           init(scaled_cfg, 0), init(SMALL, 0))
    got = apply(scaled_cfg, variables, batch)
    pre = batch.replace(feats=batch.feats * jnp.asarray(scale, jnp.float32), xyz=batch.positions)
    want = apply(SMALL, variables, pre)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)
    assert not np.allclose(np.asarray(got), np.asarray(apply(SMALL, variables, batch)), atol=1e-3)
    with pytest.raises(Exception, match="input_scale has 2 factors, the input has input_c=3"):
        SMALL.replace(input_scale=(1.0, 2.0))

"""Interpretability figures and the visualize CLI on a small random SFPNet (one compile, shared)."""

import types

import jax
import matplotlib.image as mpimg
import numpy as np
import pytest

from sfpnet_jax import viz
from sfpnet_jax.data import get_dataset, write_synthetic
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, dummy_batch
from sfpnet_jax.train.checkpoint import save_converted
from sfpnet_jax.viz import analysis, figures

CFG = SFPNetConfig(input_c=4, m=8, classes=12, layers=(8, 12, 16), focal_r=((3, 1, 1, 1),),
                   focal_th=((3, 1, 1, 1),), focal_h=((3, 1, 1, 1),), unet_layers=(1, 2, 3))
VOXEL = 0.2      # experiments/configs/synthetic.py voxel_size: the CLI test reuses the compile
CROP = 8.0
DPI = 50


def random_variables(cfg: SFPNetConfig, seed: int = 0) -> dict:
    """Random variables of the right tree (``eval_shape`` of init: no 30 s init compile)."""
    shapes = jax.eval_shape(SFPNet(cfg).init, jax.random.PRNGKey(0), dummy_batch(cfg))
    rng = np.random.default_rng(seed)

    def fill(path, s):
        name, col = path[-1].key, path[0].key
        if col == "batch_stats":
            return (np.zeros if name == "mean" else np.ones)(s.shape, s.dtype)
        if name == "scale":
            return np.ones(s.shape, s.dtype)
        if name == "bias":
            return rng.normal(0, 0.02, s.shape).astype(s.dtype)
        fan_in = int(np.prod(s.shape[:-1]))
        return (rng.uniform(-1, 1, s.shape) / np.sqrt(fan_in)).astype(s.dtype)

    return jax.tree_util.tree_map_with_path(fill, shapes)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viz")
    root = write_synthetic(str(tmp / "synthetic"), num_frames=3, seed=3)
    ds = get_dataset("synthetic", root, "val")
    frame = ds[0]
    variables = random_variables(CFG)
    inputs = viz.prepare_frame(frame.points, frame.labels, CFG, VOXEL, crop=CROP)
    logits, inter = viz.forward(CFG, variables, inputs.batch)
    ckpt = save_converted(tmp / "ckpt", CFG, variables)
    return types.SimpleNamespace(tmp=tmp, root=root, ds=ds, info=ds.info, frame=frame,
                                 variables=variables, inputs=inputs, logits=logits, inter=inter,
                                 ckpt=ckpt)


def _check_png(path, size):
    img = mpimg.imread(str(path))
    assert img.shape[:2] == (size[1], size[0]), (path, img.shape)
    assert img[..., :3].std() > 0.01, f"{path} is blank"


def test_hierarchy_and_outputs(env):
    b = env.inputs.batch
    for level in (2, 3):
        rows = viz.level_rows(b, level)
        n0 = viz.num_voxels(b, 1)
        assert (rows[:n0] >= 0).all() and (rows[n0:] < 0).all()
        fine = np.asarray(b.levels[0].coords)[:n0, 1:]
        coarse = np.asarray(b.levels[level - 1].coords)[rows[:n0], 1:]
        np.testing.assert_array_equal(coarse, np.floor_divide(fine, 2 ** (level - 1)))
    pr = viz.point_rows(env.inputs, 3)
    assert pr.shape == (env.inputs.num_points,) and (pr >= 0).all()
    # voxel centres at the deepest level contain their points (horizontally)
    c = viz.voxel_centers(env.inputs, 3)[pr]
    half = env.inputs.voxel_size_at(3) / 2 + 1e-4
    assert (np.abs(env.inputs.points[:, :3] - c) <= half).all()
    for level in (1, 2, 3):
        o = viz.sfpm_outputs(env.inter, level)
        cap = b.levels[level - 1].capacity
        assert o["gates"].shape == (cap, CFG.focal_level + 1)
        assert o["modulator"].shape == (cap, CFG.layers[level - 1])
    sim = viz.cosine_similarity(viz.sfpm_outputs(env.inter, 3)["modulator"][:5], 2)
    assert sim[2] == pytest.approx(1.0, abs=1e-5) and (np.abs(sim) <= 1 + 1e-5).all()


def test_kernel_magnitudes_c_order(env):
    mags = viz.focal_kernel_magnitudes(env.variables["params"], CFG)
    assert sorted(mags) == [1, 2, 3]
    assert [m.shape for m in mags[2]] == [(3, 3, 3), (5, 5, 5), (7, 7, 7)]
    w = np.asarray(env.variables["params"]["unet"]["u"]["focalblk"]["modulation"]["focal_layers_1"]["ctx"]["kernel"])
    i, j, k = 1, 4, 2
    assert mags[2][1][i, j, k] == pytest.approx(np.abs(w[(i * 5 + j) * 5 + k]).mean(), rel=1e-6)
    # spread: a centre-only kernel is 0, a rim-heavy one beats uniform
    centre = np.zeros((5, 5, 5))
    centre[2, 2, 2] = 1
    rim = np.ones((5, 5, 5))
    rim[1:4, 1:4, 1:4] = 0
    uniform = analysis.uniform_spread((5, 5, 5))
    assert analysis.kernel_spread(centre) == 0
    assert analysis.kernel_spread(np.pad(np.ones((3, 3, 3)), 1)) < uniform < analysis.kernel_spread(rim)
    r, prof = analysis.radial_profile(rim)
    assert list(r) == [0, 1, 2] and prof[0] == prof[1] == 0
    assert analysis.embed_dilated(np.ones((3, 3, 3)), (2, 1, 1))[0].shape == (5, 3, 3)


def test_kernels_png(env, tmp_path):
    mags = viz.focal_kernel_magnitudes(env.variables["params"], CFG)
    fig = viz.kernel_grid_figure([mags[l] for l in (1, 2, 3)], ["l1", "l2", "l3"],
                                 ["f1", "f2", "f3"], size=(700, 520), dpi=DPI)
    _check_png(viz.save_figure(fig, tmp_path / "k.png"), (700, 520))


def test_gates_pngs(env, tmp_path):
    level = 1
    n = viz.num_voxels(env.inputs.batch, level)
    gates = viz.sfpm_outputs(env.inter, level)["gates"][:n]
    rows = viz.point_rows(env.inputs, level)
    names = viz.gate_names(3, True, ["k3", "k5", "k7"])
    fig = viz.gates_bev_figure(env.inputs.points[:, :2], rows, gates, names, size=(900, 240), dpi=DPI)
    _check_png(viz.save_figure(fig, tmp_path / "bev.png"), (900, 240))
    counts = viz.voxel_label_counts(rows, env.inputs.labels, n, 12)
    assert counts.sum() == (env.inputs.labels != 255).sum()
    fig = viz.gates_hist_figure(gates, viz.majority_labels(counts), names, env.info.class_names,
                                env.info.palette, size=(640, 400), dpi=DPI)
    _check_png(viz.save_figure(fig, tmp_path / "hist.png"), (640, 400))


def test_correlation_png(env, tmp_path):
    level = 3
    n = viz.num_voxels(env.inputs.batch, level)
    rows = viz.point_rows(env.inputs, level)
    counts = viz.voxel_label_counts(rows, env.inputs.labels, n, 12)
    car = viz.default_query_class(env.info.class_names)
    assert env.info.class_names[car] == "car"
    q = viz.pick_query(counts, car)
    sim = viz.cosine_similarity(viz.sfpm_outputs(env.inter, level)["modulator"][:n], q)
    fig = viz.correlation_figure(env.inputs.points[:, :2], sim[rows], viz.voxel_centers(env.inputs, level)[q, :2],
                                 query_size=env.inputs.voxel_size_at(level), size=(600, 300), dpi=DPI)
    _check_png(viz.save_figure(fig, tmp_path / "corr.png"), (600, 300))


def test_predictions_pngs(env, tmp_path):
    pv = env.inputs.point_voxel
    pred = np.where(pv >= 0, env.logits.argmax(1)[np.maximum(pv, 0)], 255)
    fig = viz.predictions_figure(env.inputs.points[:, :3], env.inputs.labels, pred, env.info.class_names,
                                 env.info.palette, size=(750, 500), dpi=DPI)
    _check_png(viz.save_figure(fig, tmp_path / "pred.png"), (750, 500))
    counts = np.bincount(env.frame.labels[env.frame.labels < 12], minlength=12)
    fig = viz.label_distribution_figure(counts, env.info.class_names, env.info.palette, ignore_count=3,
                                        size=(500, 260), dpi=DPI)
    _check_png(viz.save_figure(fig, tmp_path / "dist.png"), (500, 260))


@pytest.mark.slow      # every figure through the command (~20 s); the figures' own tests stay quick
def test_cli_all(env, tmp_path):
    from experiments import visualize

    out = tmp_path / "out"
    paths = visualize.run(["all", "--checkpoint", str(env.ckpt), "--dataset", "synthetic",
                           "--data_root", env.root, "--split", "val", "--frame", "0",
                           "--crop", str(CROP), "--dpi", str(DPI), "--out", str(out)])
    names = sorted(p.split("/")[-1] for p in paths)
    assert names == ["correlation_level3.png", "gates_bev_level1.png", "gates_hist_level1.png",
                     "kernels.png", "label_distribution_val.png", "predictions_val_0.png"]

    def scaled(name, **kw):
        w, h = figures.default_size(name, **kw)
        return round(w * DPI / 100), round(h * DPI / 100)

    expect = {
        "kernels.png": scaled("kernel_grid_figure", rows=3, cols=3),
        "gates_bev_level1.png": scaled("gates_bev_figure", gates=4),
        "gates_hist_level1.png": scaled("gates_hist_figure", gates=4),
        "correlation_level3.png": scaled("correlation_figure"),
        "predictions_val_0.png": scaled("predictions_figure"),
        "label_distribution_val.png": scaled("label_distribution_figure", bars=13),
    }
    for name, size in expect.items():
        _check_png(out / name, size)
    # a query by voxel index and by class, at another level
    paths = visualize.run(["correlation", "--checkpoint", str(env.ckpt), "--data_root", env.root,
                           "--crop", str(CROP), "--dpi", str(DPI), "--level", "2", "--voxel", "0",
                           "--out", str(out)])
    _check_png(out / "correlation_level2.png", scaled("correlation_figure"))
    from sfpnet_jax.cli import UsageError

    with pytest.raises(UsageError, match="without an SFP block"):
        visualize.run(["gates", "--checkpoint", str(env.ckpt), "--data_root", env.root, "--level", "4",
                       "--crop", str(CROP), "--out", str(out)])


def test_cli_kernels_per_workdir_step(env, tmp_path):
    from experiments import common, visualize
    from sfpnet_jax.train.checkpoint import CheckpointManager

    wd = tmp_path / "wd"
    config = common.load_config("synthetic")
    config.model.update(dict(m=CFG.m, layers=CFG.layers, unet_layers=CFG.unet_layers,
                             block_reps=CFG.block_reps))
    common.save_config(wd, config)
    mgr = CheckpointManager(str(wd), async_save=False)
    for step in (3, 5):
        v = jax.tree_util.tree_map(lambda x: np.asarray(x) * step, env.variables)
        mgr.save(step, {"params": v["params"], "batch_stats": v["batch_stats"]})
    mgr.close()
    out = tmp_path / "k"
    paths = visualize.run(["kernels", "--workdir", str(wd), "--steps", "all", "--dpi", str(DPI),
                           "--out", str(out)])
    assert sorted(p.split("/")[-1] for p in paths) == ["kernels_step3.png", "kernels_step5.png"]
    w, h = figures.default_size("kernel_grid_figure", rows=3, cols=3)
    _check_png(out / "kernels_step3.png", (round(w * DPI / 100), round(h * DPI / 100)))

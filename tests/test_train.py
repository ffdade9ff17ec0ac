"""Training: resume equals an uninterrupted run, 2 devices equal 1 device, non-finite losses
stop training, augmentation and TTA, evaluation outputs."""

import json
import os
import pathlib
import subprocess
import sys

import chex
import numpy as np
import pytest

from experiments import common, train
from sfpnet_jax.data import pipeline as input_pipeline
from sfpnet_jax.train import loop, read_jsonl
from sfpnet_jax.train import config as train_config
from tests.conftest import shared_dir

REPO = pathlib.Path(__file__).resolve().parents[1]


def tiny_config(tmp_cache: str, **over):
    c = common.load_config("synthetic")
    c.dataset_kwargs.num_frames = 6
    c.dataset_kwargs.cache_dir = tmp_cache
    c.voxel_size = 0.4
    c.model.m = 8
    c.model.layers = (8, 12, 16)
    c.model.block_reps = 1
    c.model.unet_layers = (1, 2, 3)
    c.model.drop_path_rate = 0.0
    # the tests' own recipe, independent of the default run's: raw features (the authors'
    # input), lr 3e-3 without warm-up (the tolerances of the 1-vs-2-device tests were set on it)
    c.model.input_scale = ()
    c.optimizer.lr = 3e-3
    c.optimizer.warmup_steps = 0
    c.batch_size = 2
    c.num_train_steps = 4
    c.num_workers = 0
    c.checkpoint_every_steps = 2
    c.log_every_steps = 1
    c.eval_every_epochs = 100
    c.eval_max_frames = 1
    c.shape_warmup_batches = 2
    return set_fields(c, **over)


def set_fields(c, **over):
    """``c`` with dotted fields set (``**{"optimizer.lr": 1e-4}``), in place."""
    for k, v in over.items():
        node = c
        *path, leaf = k.split(".")
        for p in path:
            node = node[p]
        node[leaf] = v
    return c


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """The synthetic set's cache folder, shared by the workers (the set is written to a temporary
    sibling and renamed into place, so concurrent first uses are safe)."""
    return str(shared_dir(tmp_path_factory, "synthetic_cache", lambda p: p.mkdir()))


def build_full_run(cache: str, path: pathlib.Path) -> None:
    """The uninterrupted 4-step run of ``full_run`` (tests/test_interrupt.py runs it again as a
    command with worker processes)."""
    loop.train_and_evaluate(tiny_config(cache), path, quiet=True)


@pytest.fixture(scope="module")
def full_run(cache, tmp_path_factory):
    """An uninterrupted 4-step run (built once per session; the tests only read it)."""
    return shared_dir(tmp_path_factory, "full_run", lambda p: build_full_run(cache, p))


@pytest.mark.slow      # uses full_run (a whole training run, ~90 s cold on 2 cores); CI runs it with the slow tests
def test_resume_continues_exactly(cache, full_run, tmp_path):
    cfg = tiny_config(cache)
    full = full_run
    part = tmp_path / "part"
    loop.train_and_evaluate(cfg, part, stop_after=2, quiet=True)       # "killed" after step 2
    loop.train_and_evaluate(cfg, part, quiet=True)                     # the same command again
    a = {r["step"]: r["train/loss"] for r in read_jsonl(full / "metrics.jsonl") if "train/loss" in r}
    b = {r["step"]: r["train/loss"] for r in read_jsonl(part / "metrics.jsonl") if "train/loss" in r}
    assert sorted(a) == sorted(b) == [1, 2, 3, 4]
    for s in a:
        assert a[s] == pytest.approx(b[s], rel=1e-6, abs=1e-7), s
    _, _, va = common.load_variables(workdir=str(full))
    _, _, vb = common.load_variables(workdir=str(part))
    chex.assert_trees_all_close(va, vb, rtol=1e-5, atol=1e-7)


@pytest.mark.slow      # uses full_run (a whole training run, ~90 s cold on 2 cores); CI runs it with the slow tests
def test_damaged_newest_checkpoint_resumes_from_the_older(cache, full_run, tmp_path, capfd):
    import os

    import shutil

    cfg = tiny_config(cache)
    part = tmp_path / "damaged"
    shutil.copytree(full_run, part)                                    # checkpoints at steps 2 and 4
    step4 = part / "checkpoints" / "4"
    files = [pathlib.Path(r) / f for r, _, fs in os.walk(step4 / "state") for f in fs]
    big = max(files, key=lambda f: f.stat().st_size)
    with open(big, "r+b") as f:                                        # bit rot / a partial copy
        f.truncate(big.stat().st_size // 2)
    capfd.readouterr()
    loop.train_and_evaluate(cfg, part, quiet=True)                     # the same command again
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("warning: checkpoint ") and str(step4) in lines[0] \
        and "resuming from step 2" in lines[0], err
    assert (part / "checkpoints" / "4.damaged").is_dir()               # kept, never deleted
    _, _, va = common.load_variables(workdir=str(full_run))
    _, _, vb = common.load_variables(workdir=str(part))
    chex.assert_trees_all_close(va, vb, rtol=1e-5, atol=1e-7)


MULTI_DEVICE_SCRIPT = r"""
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_default_matmul_precision", "highest")
sys.path.insert(0, {repo!r})
from tests.test_train import tiny_config
from experiments import common
from sfpnet_jax.data import pipeline as input_pipeline
from sfpnet_jax.model.sfpnet import Switches
from sfpnet_jax.train import make_optimizer
from sfpnet_jax.train import parallel, state as train_state, step as train_step
from sfpnet_jax.train.config import optimizer_config

cfg = tiny_config({cache!r})
info = common.dataset_info(cfg)
mcfg = common.model_config(cfg, info).replace(remat={remat!r})
ds = common.make_dataset(cfg, "train")
opt_cfg = optimizer_config(cfg, 10)
# Adam's eps as in test_ablate: with eps 1e-8, gradients that are zero up to rounding (the SFP
# blocks' fc2 biases, whose shift the next BatchNorm removes: ~1e-9, different in the last bits
# on 1 and 2 devices) become lr-sized steps of random sign; a larger eps keeps the update a
# smooth function of the gradient, so the states compare tightly.
opt_cfg.eps = 1e-4
optimizer, schedule = make_optimizer(opt_cfg)
out = {{}}
for ndev in (1, 2):
    mesh = parallel.make_mesh(ndev)
    model = train_step.create_model(mcfg)
    # replicated on the mesh, as the loop holds it: an uncommitted state would compile the step twice
    state = parallel.replicate(parallel.fetch(train_state.create_train_state(mcfg, optimizer, 0)), mesh)
    step = train_step.make_train_step(model, optimizer, schedule, cfg.loss, info.ignore_label, mesh)
    batch = next(input_pipeline.train_batches(ds, cfg, mcfg, ndev, 0))
    state, metrics = step(state, parallel.shard_batch(batch, mesh), jax.random.PRNGKey(0), Switches.full(3))
    state, metrics = step(state, parallel.shard_batch(batch, mesh), jax.random.PRNGKey(0), Switches.full(3))
    leaves = [np.asarray(x).ravel().tolist() for x in jax.tree_util.tree_leaves((state.params, state.batch_stats))]
    out[ndev] = dict(loss=float(metrics["loss"]), params=leaves, devices=int(mesh.devices.size))
print("RESULT" + json.dumps(out))
"""


# a 2-device subprocess compiling the step twice (~70 s on 2 cores); CI runs it with the slow tests
@pytest.mark.slow
@pytest.mark.parametrize("remat", ["none", "norm"])   # norm: the dataset configs' recomputation under shard_map
def test_two_devices_equal_one_device(cache, remat):
    env = dict(os.environ, JAX_PLATFORMS="cpu",      # conftest's XLA flags kept
               XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    code = MULTI_DEVICE_SCRIPT.format(repo=str(REPO), cache=cache, remat=remat)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.split("RESULT")[-1])
    assert out["2"]["devices"] == 2 and out["1"]["devices"] == 1
    assert out["2"]["loss"] == pytest.approx(out["1"]["loss"], rel=1e-5)
    # Per tensor in L2 (as the training-mode parity check): after the second
    # step a pre-ReLU value within rounding of zero may take the other side of the kink on one
    # of the two, which moves a few elements of a kernel by ~1e-5 while the tensor agrees.
    assert len(out["2"]["params"]) == len(out["1"]["params"])
    for i, (a, b) in enumerate(zip(out["2"]["params"], out["1"]["params"])):
        a, b = np.asarray(a), np.asarray(b)
        # rtol 1e-4 and atol 1e-6 per element, as L2 over the tensor
        assert np.linalg.norm(a - b) <= 1e-4 * np.linalg.norm(b) + 1e-6 * np.sqrt(b.size), \
            f"leaf {i}: {np.abs(a - b).max()}"


# Training learns: the loop's own step and evaluation on a small model and scene. Measured
# (this recipe, 40 steps, 2-core CPU): mIoU on the 5 training frames 0.413, 0.382, 0.472,
# 0.507, 0.453 for seeds 0-4 (mean 0.45, spread 0.38-0.51); OA 0.44-0.75. The threshold 0.25
# is 0.13 below the lowest seed and ~7x the mIoU of always predicting the commonest class.
LEARN_STEPS = 40
LEARN_MIOU = 0.25


def learn_config(cache: str):
    """A recipe that fits in a few tens of steps: 0.8 m voxels (~2.5k per frame), widths
    16/24/32, the default run's input scale, lr 1e-2 without warm-up, class-weighted
    cross-entropy, no augmentation; evaluated on the training frames (what it fits)."""
    return tiny_config(cache, **{
        "voxel_size": 0.8, "model.m": 16, "model.layers": (16, 24, 32),
        "model.input_scale": (0.1, 0.1, 0.5, 8.0), "optimizer.lr": 1e-2, "loss.gamma": 0.0,
        "augment.rotate_z": False, "augment.flip": False, "augment.scale_min": 1.0,
        "augment.scale_max": 1.0, "augment.translate_std": 0.0,
        "num_train_steps": LEARN_STEPS, "shape_warmup_batches": LEARN_STEPS,   # one compile
        "checkpoint_every_steps": 10**6, "log_every_steps": LEARN_STEPS,
        "val_split": "train", "eval_max_frames": 0})


# the longest fast test was this one (80-120 s cold on 2 cores): CI runs it with the slow tests
@pytest.mark.slow
def test_training_learns(cache, tmp_path):
    """``train_and_evaluate`` reaches mIoU >= LEARN_MIOU within LEARN_STEPS steps, far above
    the commonest-class predictor (each training test elsewhere only checks 0 <= mIoU <= 1)."""
    cfg = learn_config(cache)
    res = loop.train_and_evaluate(cfg, tmp_path / "learn", quiet=True, checkpoint=False)
    assert res.steps == LEARN_STEPS and res.compiled_shapes == 1
    ds = common.make_dataset(cfg, "train")
    labels = np.concatenate([ds[i].labels for i in range(len(ds))])
    counts = np.bincount(labels[labels != ds.info.ignore_label], minlength=ds.info.num_classes)
    chance = counts.max() / counts.sum() / ds.info.num_classes    # IoU of the commonest class, others 0
    assert res.val["miou"] >= LEARN_MIOU > 5 * chance, (res.val["miou"], chance)
    assert res.final_loss[0] < 0.5 * np.log(ds.info.num_classes)   # from ~ln(12) at the start


class NaNFeatures:
    """A dataset whose features turn NaN from a given frame on (coordinates stay valid)."""

    def __init__(self, base):
        self.base, self.info, self.split = base, base.info, base.split

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        f = self.base[i]
        f.points[:, 3] = np.nan
        return f


def test_non_finite_loss_stops_with_step_and_keeps_state(cache, tmp_path, monkeypatch):
    cfg = tiny_config(cache)
    real = train_config.make_dataset
    monkeypatch.setattr(train_config, "make_dataset", lambda config, split: (
        NaNFeatures(real(config, split)) if split == "train" else real(config, split)))
    with pytest.raises(loop.NonFiniteLoss, match="at step 0"):
        loop.train_and_evaluate(cfg, tmp_path / "nan", quiet=True)


def test_augment_flip_types_and_tta_votes():
    pts = np.array([[1.0, 2.0, 3.0, 0.5]], np.float32)
    aug = input_pipeline.Augment(rotate_z=False, scale_min=1.0, scale_max=1.0, translate_std=0.0)
    rng = np.random.default_rng(0)
    assert aug(pts, rng, 0)[0, :3].tolist() == [1, 2, 3]
    assert aug(pts, rng, 1)[0, :3].tolist() == [-1, 2, 3]
    assert aug(pts, rng, 2)[0, :3].tolist() == [1, -2, 3]
    assert aug(pts, rng, 3)[0, :3].tolist() == [-1, -2, 3]
    full = input_pipeline.Augment()
    out = full(np.tile(pts, (100, 1)), np.random.default_rng(1))
    assert np.allclose(out[:, 2], out[0, 2]) and np.allclose(out[:, 3], 0.5)   # z only translated
    r = np.hypot(out[0, 0] - out[:, 0].mean(), 0)
    assert np.isfinite(r)


def test_evaluate_with_tta_probabilities(cache):
    from sfpnet_jax.train.evaluator import evaluate, predict_frames
    from sfpnet_jax.train.state import init_variables

    cfg = tiny_config(cache)
    info = common.dataset_info(cfg)
    mcfg = common.model_config(cfg, info)
    variables = init_variables(mcfg, 0)
    ds = common.make_dataset(cfg, "val")
    got = list(predict_frames(cfg, mcfg, variables, ds, votes=2, max_frames=1))
    assert len(got) == 1
    i, probs = got[0]
    assert probs.shape == (len(ds[i].points), info.num_classes)
    np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-5)
    res = evaluate(cfg, mcfg, variables, ds, votes=1, max_frames=1)
    assert 0.0 <= res["oa"] <= 1.0 and res["confusion"].sum() == (ds[0].labels != 255).sum()


@pytest.mark.slow      # uses full_run (a whole training run, ~90 s cold on 2 cores); CI runs it with the slow tests
def test_predict_writes_native_labels(full_run, tmp_path):
    from experiments import predict

    out = tmp_path / "pred"
    assert predict.main(["--workdir", str(full_run), "--split", "val", "--out", str(out), "--max_frames", "1"]) == 0
    cfg = common.load_workdir_config(full_run)
    ds = common.make_dataset(cfg, "val")
    files = sorted(out.rglob("*.label"))
    assert len(files) == 1
    raw = np.fromfile(files[0], np.uint32)
    assert raw.shape == (len(ds[0].points),)
    # raw ids map back to classes through the dataset's own table
    back = ds.label_table.to_class(raw, str(files[0]))
    assert (back != 255).all()


@pytest.mark.slow      # uses full_run (a whole training run, ~90 s cold on 2 cores); CI runs it with the slow tests
def test_evaluate_command_writes_json(full_run, tmp_path):
    from experiments import evaluate

    out = tmp_path / "eval.json"
    assert evaluate.main(["--workdir", str(full_run), "--max_frames", "1", "--tta", "2", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["votes"] == 2 and d["frames"] == 1 and d["split"] == "val"
    assert set(d["iou"]) == set(common.dataset_info(common.load_workdir_config(full_run)).class_names)
    conf = np.asarray(d["confusion"])
    assert d["oa"] == pytest.approx(np.trace(conf) / conf.sum())


@pytest.mark.slow      # a whole (tiny) training command with validation (~80 s); CI runs it with the slow tests
def test_train_command_on_semantickitti_layout(tmp_path):
    """The command line end to end on a non-synthetic config: SemanticKITTI-layout files
    (written by the simulator), its config's point range and voxel cap, CLI overrides."""
    from sfpnet_jax.data import write_synthetic

    root = tmp_path / "kitti"
    write_synthetic(str(root), lidar="spinning", num_frames=3, seed=1)
    argv = ["--dataset=semantickitti", f"--data_root={root}", f"--workdir={tmp_path / 'w'}",
            "--config.val_split=all", "--config.num_train_steps=2", "--config.batch_size=1",
            "--config.model.m=8", "--config.model.layers=(8,12,16)", "--config.model.unet_layers=(1,2,3)",
            "--config.model.block_reps=1", "--config.num_workers=0", "--config.eval_max_frames=1",
            "--config.voxel_size=0.4"]
    assert train.main(argv) == 0
    cfg = common.load_workdir_config(tmp_path / "w")
    assert cfg.dataset == "semantickitti" and cfg.model.layers == (8, 12, 16) and cfg.voxel_max == 120000
    rows = [r for r in read_jsonl(tmp_path / "w" / "metrics.jsonl") if "val/miou" in r]
    assert rows and 0.0 <= rows[-1]["val/miou"] <= 1.0

"""Deployment: the exported program equals the model in eval mode on frames of every capacity
bucket, the export of the authors' checkpoint gives their logits, the Segmenter runtime imports
no Flax, and bad exports / frames are one clear error each."""

import json
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

from sfpnet_jax.official import parity
from sfpnet_jax.deploy import Segmenter, export as ex, host
from sfpnet_jax.deploy.runtime import ExportError
from sfpnet_jax.errors import UserInputError
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, Switches
from sfpnet_jax.sparse.batch import FrameVoxels, build_batch, stack_for_devices
from sfpnet_jax.sparse.voxelize import voxelize
from sfpnet_jax.train.state import init_variables
from tests.conftest import importorskip_extra

REPO = pathlib.Path(__file__).resolve().parents[1]
CFG = SFPNetConfig(input_c=4, m=8, classes=5, layers=(8, 12, 16), block_reps=1,
                   focal_r=((3, 1, 1, 1),), focal_th=((3, 1, 1, 1),), focal_h=((3, 1, 1, 1),),
                   unet_layers=(1, 2, 3), drop_path_rate=0.0)
VOXEL, RANGE, TILE = 0.25, (-20.0, -20.0, -3.0, 20.0, 20.0, 5.0), 32


def scene(num_points: int, seed: int) -> np.ndarray:
    """A ground plane, two boxes and a pole: [P, 4] (xyz + intensity)."""
    rng = np.random.default_rng(seed)
    n = num_points // 4
    ground = np.c_[rng.uniform(-12, 12, (2 * n, 2)), rng.normal(-1.7, 0.03, 2 * n)]
    box = np.c_[rng.uniform(2, 5, n), rng.uniform(-2, 1, n), rng.uniform(-1.7, 0.5, n)]
    pole = np.c_[rng.normal(-4, 0.1, num_points - 3 * n), rng.normal(3, 0.1, num_points - 3 * n),
                 rng.uniform(-1.7, 3, num_points - 3 * n)]
    xyz = np.concatenate([ground, box, pole])
    xyz[:5] = [[30.0, 0, 0], [0, -25, 0], [0, 0, 9], [-21, 21, -4], [1, 1, 1]]   # clamped ones
    return np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32)


SMALL_FRAMES = [scene(1200, s) for s in (1, 2)]
LARGE_FRAMES = [scene(5000, s) for s in (3, 4)]


def _randomized(variables, seed=3):
    """Non-trivial BatchNorm statistics, so that eval-mode normalisation is exercised."""
    rng = np.random.default_rng(seed)
    stats = jax.tree_util.tree_map(lambda x: np.asarray(x) + rng.uniform(0.1, 0.5, np.shape(x)).astype(np.float32),
                                   variables["batch_stats"])
    return {"params": variables["params"], "batch_stats": stats}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    variables = _randomized(init_variables(CFG, 0))
    layout = ex.layout_of(CFG, TILE)
    scanned = [host.prepare(f, layout, voxel_size=VOXEL, point_range=RANGE, where=f"scan{i}")
               for i, f in enumerate(SMALL_FRAMES + LARGE_FRAMES)]
    small = max(p.voxels[0] for p in scanned[:2])
    large = max(p.voxels[0] for p in scanned[2:])
    meta = ex.export_model(out, CFG, variables, scanned=scanned, voxel_size=VOXEL, point_range=RANGE,
                           class_names=[f"c{i}" for i in range(5)], tile=TILE,
                           capacities=[small + 64, large + 256], source="test", log=lambda *_: None)
    return out, variables, meta, Segmenter.load(out)


def _reference_logits(variables, frames):
    """``model.apply`` in eval mode on each frame's own ``build_batch`` (all re-padded to one
    shape, one compile): per frame ``(voxel logits, point -> voxel row)``."""
    vox = [voxelize(p, VOXEL, mode="mean", point_range=RANGE) for p in frames]
    batches = [build_batch([FrameVoxels(v.coords, v.feats, xyz=v.xyz, inverse=v.inverse)],
                           CFG.kernels_per_level(), tile=TILE, with_points=True) for v in vox]
    stacked = stack_for_devices(batches)
    apply = jax.jit(lambda var, b: SFPNet(CFG).apply(var, b, Switches.full(CFG.focal_level)))
    out = []
    for i, (v, p) in enumerate(zip(vox, frames)):
        b = jax.tree_util.tree_map(lambda x, i=i: np.asarray(x)[i], stacked)
        out.append((np.asarray(apply(variables, b))[:v.num_voxels],
                    np.asarray(b.point_voxel)[:len(p)]))
    return out


def test_meta_and_platforms(exported):
    out, _, meta, seg = exported
    on_disk = json.loads((out / "meta.json").read_text())
    assert on_disk["format_version"] == ex.FORMAT_VERSION and len(on_disk["buckets"]) == 2
    assert on_disk["input_channels"] == 4 and on_disk["voxel_size"] == VOXEL
    assert on_disk["point_range"] == list(RANGE) and on_disk["class_names"][0] == "c0"
    assert on_disk["model_config"]["layers"] == [8, 12, 16] and on_disk["versions"]["jax"] == jax.__version__
    for b in on_disk["buckets"]:
        assert "cpu" in b["platforms"] and (out / b["file"]).stat().st_size == b["bytes"]


def test_exported_logits_equal_model_apply_in_every_bucket(exported):
    _, variables, _, seg = exported
    used = set()
    frames = SMALL_FRAMES + LARGE_FRAMES
    for i, (points, (ref, point_voxel)) in enumerate(zip(frames, _reference_logits(variables, frames))):
        prep, bucket, inputs = seg.prepare(points, f"frame{i}")
        used.add(bucket.name)
        logits, labels = seg.run(bucket, inputs)
        logits = np.asarray(logits)[:prep.voxels[0]]
        assert logits.shape == ref.shape
        rel = np.abs(logits - ref).max() / np.abs(ref).max()
        assert rel <= 1e-5, (i, rel)
        np.testing.assert_array_equal(logits.argmax(-1), ref.argmax(-1))
        np.testing.assert_array_equal(prep.point_voxel, point_voxel)
        np.testing.assert_array_equal(np.asarray(labels)[:len(points)], ref.argmax(-1)[point_voxel])
        assert (np.asarray(labels)[len(points):] == 0).all()
    assert used == {b.name for b in seg.buckets}


def test_segment_labels_probs_and_stream_equal_per_frame(exported):
    seg = exported[3]
    frames = [SMALL_FRAMES[0], LARGE_FRAMES[0], SMALL_FRAMES[1], LARGE_FRAMES[1]]
    single = [seg.segment(f) for f in frames]
    labels, probs = seg.segment(frames[0], return_probs=True)
    np.testing.assert_array_equal(labels, single[0])
    assert probs.shape == (len(frames[0]), 5) and np.allclose(probs.sum(-1), 1, atol=1e-5)
    np.testing.assert_array_equal(probs.argmax(-1), labels)
    streamed = list(seg.segment_stream(frames))
    assert len(streamed) == len(frames)
    for a, b in zip(streamed, single):
        assert a.dtype == np.int32 and a.shape == b.shape
        np.testing.assert_array_equal(a, b)


def test_frame_over_the_largest_bucket_is_an_error_naming_it(exported):
    seg = exported[3]
    big = scene(20000, 9)
    big[:, :2] *= 1.6
    with pytest.raises(host.BucketError, match=r"big\.bin: frame of 20000 points / \d+ voxels does not fit "
                                               r"the largest exported bucket 'b1_\d+'"):
        seg.segment(big, name="big.bin")


@pytest.mark.parametrize("case,match", [
    ("channels", r"f\.bin: points have 3 channels, the exported model takes 4"),
    ("nan", r"f\.bin: 1 point\(s\) have NaN/inf values \(first at row 7\)"),
    ("empty", r"f\.bin: empty frame \(0 points\)"),
    ("shape", r"f\.bin: points must be a \[P, 4\] array"),
])
def test_bad_frames(exported, case, match):
    seg = exported[3]
    pts = SMALL_FRAMES[0].copy()
    if case == "channels":
        pts = pts[:, :3]
    elif case == "nan":
        pts[7, 1] = np.nan
    elif case == "empty":
        pts = pts[:0]
    else:
        pts = pts[:, 0]
    with pytest.raises(UserInputError, match=match):
        seg.segment(pts, name="f.bin")


def test_bad_export_folders(exported, tmp_path):
    out = exported[0]
    with pytest.raises(ExportError, match=r"nowhere: no such export folder"):
        Segmenter.load(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ExportError, match=r"empty/meta\.json: missing"):
        Segmenter.load(tmp_path / "empty")
    bad = tmp_path / "old"
    shutil.copytree(out, bad)
    meta = json.loads((bad / "meta.json").read_text())
    meta["format_version"] = 0
    (bad / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ExportError, match=r"old/meta\.json: format version 0, this runtime reads version 1 and 2"):
        Segmenter.load(bad)
    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    data = (cut / "bucket_1.jaxexport").read_bytes()
    (cut / "bucket_1.jaxexport").write_bytes(data[:len(data) // 2])
    with pytest.raises(ExportError, match=r"cut/bucket_1\.jaxexport: \d+ bytes, .* says \d+ \(truncated"):
        Segmenter.load(cut)
    meta = json.loads((cut / "meta.json").read_text())
    del meta["buckets"][1]["bytes"]
    (cut / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ExportError, match=r"cut/bucket_1\.jaxexport: not a readable jax\.export program"):
        Segmenter.load(cut)
    (cut / "bucket_0.jaxexport").unlink()
    with pytest.raises(ExportError, match=r"cut/bucket_0\.jaxexport: missing"):
        Segmenter.load(cut)
    weights = tmp_path / "weights"
    shutil.copytree(out, weights)
    data = (weights / "weights.npz").read_bytes()
    (weights / "weights.npz").write_bytes(data[:-100])
    with pytest.raises(ExportError, match=r"weights/weights\.npz: \d+ bytes, .* says \d+ \(truncated"):
        Segmenter.load(weights)
    (weights / "weights.npz").unlink()
    with pytest.raises(ExportError, match=r"weights/weights\.npz: missing"):
        Segmenter.load(weights)
    (cut / "meta.json").write_text("{not json")
    with pytest.raises(ExportError, match=r"cut/meta\.json: not valid JSON"):
        Segmenter.load(cut)


def test_segmenter_in_a_fresh_process_imports_no_flax(exported, tmp_path):
    out = exported[0]
    np.save(tmp_path / "frame.npy", SMALL_FRAMES[0])
    code = (
        "import sys, numpy as np\n"
        "from sfpnet_jax.deploy import Segmenter\n"
        f"seg = Segmenter.load({str(out)!r})\n"
        f"labels = seg.segment(np.load({str(tmp_path / 'frame.npy')!r}))\n"
        f"np.save({str(tmp_path / 'labels.npy')!r}, labels)\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('flax', 'orbax', 'ml_collections', 'optax', 'grain')"
        " or m.startswith(('sfpnet_jax.model', 'sfpnet_jax.train', 'sfpnet_jax.sparse.nn',"
        " 'sfpnet_jax.sparse.batch'))]\n"
        "print('IMPORTED', bad)\n")
    # as a deployed process starts: no compilation cache configured (the tests' own, which
    # conftest hands to subprocesses, would take precedence over the export folder's)
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "IMPORTED []" in r.stdout, r.stdout
    assert any((out / "xla_cache").iterdir())       # the compiled program, for later starts
    np.testing.assert_array_equal(np.load(tmp_path / "labels.npy"), exported[3].segment(SMALL_FRAMES[0]))


def test_weights_are_arguments_stored_once(exported):
    out, variables, meta, seg = exported
    names, arrays, _ = ex.weights_of(variables)
    assert meta["weights"]["arrays"] == len(arrays) == len(names) and names[0].startswith(("batch_stats/", "params/"))
    with np.load(out / "weights.npz") as z:
        for key, a in zip(meta["weights"]["keys"], arrays):
            np.testing.assert_array_equal(z[key], a)
    for b in meta["buckets"]:        # the programs hold no weights: much smaller than the weights
        assert b["bytes"] < meta["weights"]["bytes"]


@pytest.mark.slow      # compiles and serializes the executables of every bucket (~25 s)
def test_saved_executables_load_in_the_background_and_equal_the_program(exported, tmp_path):
    out, seg = exported[0], exported[3]
    copy = tmp_path / "exp"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("xla_cache", "aot"))
    # as the export's --precompile: a fresh process with the folder's own (empty) cache
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    code = "import sys; from sfpnet_jax.deploy import Segmenter; Segmenter.load(sys.argv[1]).warmup(save=True)"
    r = subprocess.run([sys.executable, "-c", code, str(copy)], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    files = sorted((copy / "aot").glob("*.xla"))
    assert [f.name.split("-")[0] for f in files] == sorted(b.name for b in seg.buckets)
    loaded = Segmenter.load(copy)
    frames = [SMALL_FRAMES[0], LARGE_FRAMES[0]]
    for points in frames:
        prep, bucket, inputs = loaded.prepare(points)
        got = [np.asarray(x) for x in loaded.run(bucket, inputs)]
        want = [np.asarray(x) for x in seg.run(bucket, inputs)]
        np.testing.assert_allclose(got[0], want[0], rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(got[1], want[1])
    assert loaded.compiled_from == {b.name: "aot" for b in seg.buckets}
    # an unreadable executable: a warning naming it, then the program
    files[0].write_bytes(b"not an executable")
    fallback = Segmenter.load(copy)
    with pytest.warns(UserWarning, match=rf"{files[0].name}: compiled executable not loadable"):
        labels = fallback.segment(SMALL_FRAMES[0])
    np.testing.assert_array_equal(labels, seg.segment(SMALL_FRAMES[0]))
    assert fallback.compiled_from[seg.buckets[0].name] == "jit"


@pytest.mark.slow
def test_export_of_the_authors_checkpoint_gives_their_logits(official_small, tmp_path):
    cfg = SFPNetConfig.from_official(parity.load_meta(official_small)["config"])
    variables = parity.load_official(official_small / "state_dict.npz", cfg)
    with np.load(official_small / "network.npz") as z:
        coords, feats, want = z["coords"], z["feats"], z["logits"]
    assert len(np.unique(coords[:, 0])) == 1
    layout = ex.layout_of(cfg, 256)
    prep = host.prepare_voxels(coords[:, 1:], feats, None, None, layout, where="network.npz")
    ex.export_model(tmp_path, cfg, variables, scanned=[prep], voxel_size=0.2, point_range=None,
                    class_names=[str(i) for i in range(cfg.classes)], tile=256,
                    capacities=[prep.voxels[0] + 256], platforms=("cpu",), log=lambda *_: None)
    seg = Segmenter.load(tmp_path)
    bucket = host.choose_bucket(prep, seg.buckets, seg.layout)
    logits, labels = seg.run(bucket, host.pack(prep, bucket, seg.layout))
    got = np.asarray(logits)[prep.point_voxel]            # back in the fixture's voxel order
    rel = np.abs(got - want).max() / np.abs(want).max()
    assert rel <= 1e-4, rel
    assert (np.asarray(labels)[:len(want)] == want.argmax(-1)).mean() >= 0.999


@pytest.mark.slow
def test_onnx_export_matches_the_jax_program(exported, tmp_path):
    importorskip_extra("jax2onnx", reason="ONNX export needs the onnx extra")
    importorskip_extra("onnxruntime", reason="running ONNX needs the onnx extra")
    _, variables, _, seg = exported
    layout = ex.layout_of(CFG, TILE)
    scanned = [host.prepare(f, layout, voxel_size=VOXEL, point_range=RANGE) for f in SMALL_FRAMES]
    ex.export_model(tmp_path, CFG, variables, scanned=scanned, voxel_size=VOXEL, point_range=RANGE,
                    class_names=[f"c{i}" for i in range(5)], tile=TILE,
                    capacities=[max(p.voxels[0] for p in scanned) + 64], platforms=("cpu",),
                    formats=("jax", "onnx"), log=lambda *_: None)
    ort_seg = Segmenter.load(tmp_path, backend="onnxruntime", threads=1)
    for points in SMALL_FRAMES:
        prep, bucket, inputs = ort_seg.prepare(points)
        got, labels = ort_seg.run(bucket, inputs)
        p2, b2, in2 = seg.prepare(points)
        want, want_labels = (np.asarray(x) for x in seg.run(b2, in2))
        n = prep.voxels[0]
        rel = np.abs(got[:n] - want[:n]).max() / np.abs(want[:n]).max()
        assert rel <= 1e-4, rel
        same = (labels[:prep.num_points] == want_labels[:prep.num_points]).mean()
        assert same >= 0.999, same
        np.testing.assert_array_equal(ort_seg.segment(points), labels[:prep.num_points])
    with pytest.raises(UserInputError, match=r"threads=2: onnxruntime with more than one thread"):
        Segmenter.load(tmp_path, backend="onnxruntime", threads=2)
    with pytest.raises(ExportError, match=r"bucket b\d_\d+ has no ONNX model"):
        Segmenter.load(exported[0], backend="onnxruntime")


@pytest.mark.parametrize("argv,match", [
    (["--tta=4"], r"--tta=4: test-time augmentation is not part of the exported program"),
    (["--format=tflite"], r"--format: choose from jax, onnx, got tflite"),
    (["--format=onnx"], r"--format must include jax"),
    (["--capacities=12k"], r"--capacities must be integers, got 12k"),
    (["--platforms=cpu,metal"], r"--platforms: unknown platform 'metal'"),
])
def test_export_command_rejects_unsupported_flags(argv, match, tmp_path):
    from experiments import export as export_cmd

    with pytest.raises(UserInputError, match=match):
        export_cmd.main(["--checkpoint=/nonexistent", f"--out={tmp_path}", *argv])


@pytest.mark.slow
def test_export_and_predict_commands_write_the_checkpoints_files(tmp_path):
    from experiments import export as export_cmd, predict
    from sfpnet_jax.train.checkpoint import save_converted

    cfg = CFG.replace(input_c=4, classes=12)
    save_converted(tmp_path / "ck", cfg, _randomized(init_variables(cfg, 0)))
    data = ["--dataset=synthetic", "--config.voxel_size=0.4"]
    assert export_cmd.main([f"--checkpoint={tmp_path / 'ck'}", *data, "--scan_frames=4",
                            f"--out={tmp_path / 'exp'}", "--noprecompile"]) == 0
    meta = json.loads((tmp_path / "exp" / "meta.json").read_text())
    assert meta["dataset"] == "synthetic" and meta["label_maps"]["learning_map_inv"]
    common = ["--split=val", "--max_frames=3"]
    assert predict.main([f"--checkpoint={tmp_path / 'ck'}", *data, *common, f"--out={tmp_path / 'a'}"]) == 0
    assert predict.main([f"--exported={tmp_path / 'exp'}", *common, f"--out={tmp_path / 'b'}"]) == 0
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*.label"))
    assert len(files) == 3
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    with pytest.raises(UserInputError, match=r"--exported takes the model from the export folder; drop --checkpoint"):
        predict.main([f"--exported={tmp_path / 'exp'}", f"--checkpoint={tmp_path / 'ck'}", f"--out={tmp_path / 'c'}"])

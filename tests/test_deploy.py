"""Deployment: the exported program equals the model in eval mode on frames of every capacity
bucket, the export of the authors' checkpoint gives their logits, the Segmenter runtime imports
no Flax, and bad exports / frames are one clear error each."""

import hashlib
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


def _export_kwargs() -> dict:
    """The fixture's export arguments (two buckets: the small and the large frames)."""
    layout = ex.layout_of(CFG, TILE)
    scanned = [host.prepare(f, layout, voxel_size=VOXEL, point_range=RANGE, where=f"scan{i}")
               for i, f in enumerate(SMALL_FRAMES + LARGE_FRAMES)]
    small = max(p.voxels[0] for p in scanned[:2])
    large = max(p.voxels[0] for p in scanned[2:])
    return dict(scanned=scanned, voxel_size=VOXEL, point_range=RANGE,
                class_names=[f"c{i}" for i in range(5)], tile=TILE,
                capacities=[small + 64, large + 256], source="test", log=lambda *_: None)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    variables = _randomized(init_variables(CFG, 0))
    meta = ex.export_model(out, CFG, variables, **_export_kwargs())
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
    assert on_disk["platforms"] == ["cpu", "cuda"]        # asked for, and every program holds them
    for b in on_disk["buckets"]:
        assert b["platforms"] == ["cpu", "cuda"] and (out / b["file"]).stat().st_size == b["bytes"]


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
    with pytest.raises(ExportError, match=r"old/meta\.json: format version 0, this runtime reads version 1, 2 and 3"):
        Segmenter.load(bad)
    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    data = (cut / "bucket_1.jaxexport").read_bytes()
    (cut / "bucket_1.jaxexport").write_bytes(data[:len(data) // 2])
    with pytest.raises(ExportError, match=r"cut/bucket_1\.jaxexport: \d+ bytes, .* says \d+ \(truncated"):
        Segmenter.load(cut)
    meta = json.loads((cut / "meta.json").read_text())
    meta["format_version"] = 2                 # a folder of before the digests: size only
    del meta["buckets"][1]["bytes"], meta["buckets"][1]["sha256"]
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
        "import jax\n"
        "print('CACHE', jax.config.jax_compilation_cache_dir)\n"      # default: left alone
        f"Segmenter.load({str(out)!r}, compile_cache=True)\n"          # opt-in: the folder's
        "print('OPTED', jax.config.jax_compilation_cache_dir)\n"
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
    assert "CACHE None" in r.stdout and f"OPTED {out / 'xla_cache'}" in r.stdout, r.stdout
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
    code = ("import sys; from sfpnet_jax.deploy import Segmenter; "
            "Segmenter.load(sys.argv[1], compile_cache=True).warmup(save=True)")
    r = subprocess.run([sys.executable, "-c", code, str(copy)], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    files = sorted((copy / "aot").glob("*.xla"))
    assert [f.name.split("-")[0] for f in files] == sorted(b.name for b in seg.buckets)
    recorded = json.loads((copy / "meta.json").read_text())["executables"]
    assert sorted(recorded) == [f"aot/{f.name}" for f in files]
    for f in files:
        assert recorded[f"aot/{f.name}"]["sha256"] == hashlib.sha256(f.read_bytes()).hexdigest()
    assert Segmenter.load(copy).compiled_from == {}         # untrusted: aot/ is not even read
    loaded = Segmenter.load(copy, trust_executables=True)
    frames = [SMALL_FRAMES[0], LARGE_FRAMES[0]]
    for points in frames:
        prep, bucket, inputs = loaded.prepare(points)
        got = [np.asarray(x) for x in loaded.run(bucket, inputs)]
        want = [np.asarray(x) for x in seg.run(bucket, inputs)]
        np.testing.assert_allclose(got[0], want[0], rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(got[1], want[1])
    assert loaded.compiled_from == {b.name: "aot" for b in seg.buckets}
    # a replaced executable: an error naming it; one listed with its digest that does not load
    # (another JAX build): a warning naming it, then the program
    files[0].write_bytes(b"not an executable")
    with pytest.raises(ExportError, match=rf"{files[0].name}: sha256 .* \(replaced or corrupt\)"):
        Segmenter.load(copy, trust_executables=True)
    meta = json.loads((copy / "meta.json").read_text())
    meta["executables"][f"aot/{files[0].name}"]["sha256"] = hashlib.sha256(b"not an executable").hexdigest()
    (copy / "meta.json").write_text(json.dumps(meta))
    fallback = Segmenter.load(copy, trust_executables=True)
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
    (["--bucket_ratios={}"], r"--bucket_ratios needs --capacities"),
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


@pytest.mark.parametrize("name,present,want", [
    ("cpu", (), "cpu"), ("CPU", ("cpu",), "cpu"), ("tpu", ("tpu", "cpu"), "tpu"),
    ("cuda", (), "cuda"), ("rocm", (), "rocm"),
    ("gpu", ("cuda", "cpu"), "cuda"),      # jax.default_backend() on NVIDIA
    ("gpu", ("cpu", "rocm"), "rocm"),      # ... and on AMD
])
def test_canonical_platform_names(name, present, want):
    from sfpnet_jax.deploy.runtime import canonical_platform

    assert canonical_platform(name, present) == want


def test_platform_check_accepts_the_process_platform_by_canonical_name():
    """The runtime compares the program's platforms with the process's canonical platform: on
    NVIDIA ``jax.default_backend()`` says ``gpu``, the program ``cuda`` (issue 36, item 1)."""
    from jax._src import xla_bridge

    from sfpnet_jax.deploy.runtime import canonical_platform, check_platform, process_platform

    program = ("cpu", "cuda")                       # what export_model writes by default
    check_platform("b.jaxexport", program, canonical_platform("gpu", ("cuda", "cpu")))
    check_platform("b.jaxexport", program, "cpu")
    with pytest.raises(ExportError, match=r"b\.jaxexport: exported for cpu, cuda, this process runs on rocm"):
        check_platform("b.jaxexport", program, canonical_platform("gpu", ("rocm",)))
    with pytest.raises(ExportError, match=r"b\.jaxexport: exported for cpu, cuda, this process runs on tpu"):
        check_platform("b.jaxexport", program, "tpu")
    check_platform("b.jaxexport", ("cpu", "cuda", "tpu"), "tpu")
    with pytest.raises(ExportError, match=r"platform 'gpu': none of cuda, rocm"):
        canonical_platform("gpu", ("cpu",))
    assert process_platform() == canonical_platform(jax.default_backend(), xla_bridge.backends()) == "cpu"


def test_failed_accelerator_lowering_is_an_error_naming_it(monkeypatch):
    """A platform whose lowering fails is an ExportError naming it and the cause, not a program
    silently without it (issue 36, item 2); a CPU-only export is asked for explicitly."""
    class Program:                  # what a CPU lowering gives (the fixture checks a real one)
        platforms = ("cpu",)

        def serialize(self):
            return b"program"

    def no_cuda(fn, *, platforms=None, **kw):
        def lower(*_):
            if "cuda" in platforms:
                raise RuntimeError("MLIR translation rule for primitive 'gather' not found for platform cuda")
            return Program()
        return lower

    monkeypatch.setattr(jax.export, "export", no_cuda)
    variables = init_variables(CFG, 0)
    layout = ex.layout_of(CFG, TILE)
    prep = host.prepare(SMALL_FRAMES[0], layout, voxel_size=VOXEL, point_range=RANGE)
    bucket = host.make_buckets([prep], [prep.voxels[0] + 64], layout)[0]
    with pytest.raises(ExportError, match=r"bucket b0_\d+: lowering for cuda failed \(RuntimeError: MLIR "
                       r"translation rule .* platform cuda\); for a CPU-only export ask for it: --platforms=cpu"):
        ex.export_bucket(CFG, variables, layout, bucket)
    assert ex.export_bucket(CFG, variables, layout, bucket, platforms=("cpu",)) == (b"program", ("cpu",))


class _WritesAFile:
    """Unpickled, opens (creates) ``path``: stands for code in a hostile executable file."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_saved_executables_run_nothing_unless_trusted_and_their_digest_matches(exported, tmp_path):
    """Issue 38, item 1: an ``aot/*.xla`` is a pickle; the default load never reads it, and
    ``trust_executables=True`` checks its sha256 against meta.json before unpickling."""
    import pickle

    from sfpnet_jax.deploy.runtime import _aot_file, _sha256

    out, seg = exported[0], exported[3]
    folder = tmp_path / "hub"
    shutil.copytree(out, folder, ignore=shutil.ignore_patterns("xla_cache", "aot"))
    marker = tmp_path / "marker"
    first = min(seg.buckets, key=lambda b: b.voxels[0])
    entry = next(b for b in json.loads((folder / "meta.json").read_text())["buckets"] if b["name"] == first.name)
    evil = _aot_file(folder, first.name, _sha256((folder / entry["file"]).read_bytes()))
    evil.parent.mkdir()
    evil.write_bytes(pickle.dumps(_WritesAFile(marker)))

    default = Segmenter.load(folder)             # the default path: nothing from the folder runs
    np.testing.assert_array_equal(default.segment(SMALL_FRAMES[0]), seg.segment(SMALL_FRAMES[0]))
    assert not marker.exists() and default.compiled_from == {first.name: "jit"}

    with pytest.raises(ExportError, match=rf"{evil.name}: not listed with a sha256 in .*meta\.json"):
        Segmenter.load(folder, trust_executables=True)
    meta = json.loads((folder / "meta.json").read_text())
    meta["executables"] = {f"aot/{evil.name}": {"bucket": first.name, "sha256": "0" * 64}}
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ExportError, match=rf"{evil.name}: sha256 [0-9a-f]{{16}}\.\.\., .*meta\.json records "
                       r"0{16}\.\.\. \(replaced or corrupt\); not loaded"):
        Segmenter.load(folder, trust_executables=True)
    assert not marker.exists()                   # rejected before unpickling

    # the check is what stands between the file and its code: trusted with its digest, it runs
    meta["executables"][f"aot/{evil.name}"]["sha256"] = _sha256(evil.read_bytes())
    (folder / "meta.json").write_text(json.dumps(meta))
    trusted = Segmenter.load(folder, trust_executables=True)
    with pytest.warns(UserWarning, match=rf"{evil.name}: compiled executable not loadable"):
        trusted.segment(SMALL_FRAMES[0])
    assert marker.exists()


def _meta_only(exported, tmp_path, name, edit) -> pathlib.Path:
    """A folder holding only the fixture's meta.json, changed by ``edit(meta)`` (the fields are
    checked before any other file is read)."""
    folder = tmp_path / name
    folder.mkdir()
    meta = json.loads((exported[0] / "meta.json").read_text())
    edit(meta)
    (folder / "meta.json").write_text(json.dumps(meta))
    return folder


@pytest.mark.parametrize("edit,match", [
    (lambda m: m["layout"].update(kernels=5), r"field layout: not an input layout \(TypeError"),
    (lambda m: m["layout"].pop("tile"), r"field layout: not an input layout \(KeyError"),
    (lambda m: m["buckets"][0].update(voxels="many"), r"field buckets\[0\]: not a bucket \(ValueError"),
    (lambda m: m["buckets"][1].pop("tiles"), r"field buckets\[1\]: not a bucket \(KeyError"),
    (lambda m: m["buckets"][1]["tiles"].pop(), r"field buckets\[1\]: 3 levels and \d+ rulebooks, the layout has 3 and"),
    (lambda m: m.update(buckets={"b0": {}}), r"field buckets: expected a non-empty list"),
    (lambda m: m["buckets"].__setitem__(0, "bucket_0.jaxexport"), r"field buckets\[0\]: expected an object, got str"),
    (lambda m: m["buckets"][0].update(bytes="1k"), r"field buckets\[0\]\.bytes: expected an integer"),
    (lambda m: m["buckets"][0].pop("sha256"), r"field buckets\[0\]\.sha256: expected 64 hex digits, got None"),
    (lambda m: m["weights"].update(keys=3), r"field weights\.keys: expected a list of array names"),
    (lambda m: m["weights"].update(bytes=None), r"field weights\.bytes: expected an integer, got None"),
    (lambda m: m.update(class_names="c0 c1"), r"field class_names: expected a non-empty list of strings"),
    (lambda m: m.update(voxel_size="0.25"), r"field voxel_size: expected a positive number"),
    (lambda m: m.update(point_range=[0, 1]), r"field point_range: expected null or 6 numbers"),
    (lambda m: m.update(executables=[]), r"field executables: expected an object, got list"),
])
def test_wrong_nested_meta_fields_are_export_errors(exported, tmp_path, edit, match):
    """Issue 38, item 7: a valid meta.json with a wrong nested field names the file and the
    field (before: KeyError / TypeError / ValueError from inside the runtime)."""
    folder = _meta_only(exported, tmp_path, "m", edit)
    with pytest.raises(ExportError, match=r"m/meta\.json: " + match):
        Segmenter.load(folder)


def test_program_digests_are_checked_on_load(exported, tmp_path):
    """A program changed in place (same size) is an ExportError naming it (issue 38, item 7)."""
    folder = tmp_path / "flip"
    shutil.copytree(exported[0], folder, ignore=shutil.ignore_patterns("xla_cache", "aot"))
    meta = json.loads((folder / "meta.json").read_text())
    assert all(len(b["sha256"]) == 64 for b in meta["buckets"]) and len(meta["weights"]["sha256"]) == 64
    data = bytearray((folder / "bucket_1.jaxexport").read_bytes())
    data[len(data) // 2] ^= 0x01
    (folder / "bucket_1.jaxexport").write_bytes(bytes(data))
    with pytest.raises(ExportError, match=r"flip/bucket_1\.jaxexport: sha256 [0-9a-f]{16}\.\.\., .*meta\.json "
                       r"records [0-9a-f]{16}\.\.\. \(corrupt or replaced\)"):
        Segmenter.load(folder)


def _tree(folder: pathlib.Path) -> dict:
    return {str(f.relative_to(folder)): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(folder.rglob("*")) if f.is_file()}


@pytest.mark.parametrize("interrupt", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_an_interrupted_export_leaves_no_folder_and_the_old_one_intact(exported, tmp_path, monkeypatch,
                                                                       interrupt):
    """Issue 38, item 7: the export is written to a temporary sibling and renamed at the end.
    A write that fails after the weights (the first bucket's program) leaves no target folder, no
    temporary one, and an earlier export at the target unchanged and loadable."""
    def fails(*_, **__):
        raise interrupt

    monkeypatch.setattr(ex, "export_bucket", fails)
    variables = exported[1]
    fresh = tmp_path / "new"
    with pytest.raises(type(interrupt)):
        ex.export_model(fresh, CFG, variables, **_export_kwargs())
    assert not fresh.exists() and sorted(p.name for p in tmp_path.iterdir()) == []

    old = tmp_path / "old"
    shutil.copytree(exported[0], old, ignore=shutil.ignore_patterns("xla_cache", "aot"))
    before = _tree(old)
    with pytest.raises(type(interrupt)):
        ex.export_model(old, CFG, variables, **_export_kwargs())
    assert _tree(old) == before and sorted(p.name for p in tmp_path.iterdir()) == ["old"]
    Segmenter.load(old)


def test_export_replaces_an_earlier_export_as_a_whole(exported, tmp_path, monkeypatch):
    """A finished export takes the target's place (stale files of the earlier one go with it); a
    non-empty folder that is not an export is refused, not overwritten."""
    out = exported[0]
    programs = {b["name"]: (out / b["file"]).read_bytes() for b in exported[2]["buckets"]}
    monkeypatch.setattr(ex, "export_bucket", lambda cfg, v, layout, b, **_: (programs[b.name], ("cpu", "cuda")))
    old = tmp_path / "old"
    shutil.copytree(out, old, ignore=shutil.ignore_patterns("xla_cache", "aot"))
    (old / "aot").mkdir()
    (old / "aot" / "stale.xla").write_bytes(b"from the earlier export")
    meta = ex.export_model(old, CFG, exported[1], **_export_kwargs())
    assert not (old / "aot").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["old"]
    on_disk = json.loads((old / "meta.json").read_text())
    assert on_disk["buckets"] == meta["buckets"] and on_disk["created"] == meta["created"]
    Segmenter.load(old)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(UserInputError, match=r"mine: a non-empty folder that is not an export \(no meta\.json\)"):
        ex.export_model(tmp_path / "mine", CFG, exported[1], **_export_kwargs())
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_segment_stream_bad_frames_raise_or_skip(exported):
    """A frame over the largest bucket stops the stream with an error naming it, or, with
    ``on_bad_frame="skip"``, is yielded as a SkippedFrame in its place (issue 38, item 8)."""
    from sfpnet_jax.deploy import SkippedFrame

    seg = exported[3]
    big = scene(20000, 9)
    big[:, :2] *= 1.6
    frames = [("a.bin", SMALL_FRAMES[0]), ("big.bin", big), ("c.bin", SMALL_FRAMES[1])]
    with pytest.raises(host.BucketError, match=r"big\.bin: frame of 20000 points"):
        list(seg.segment_stream(frames))
    got = list(seg.segment_stream(frames, on_bad_frame="skip"))
    assert len(got) == 3 and isinstance(got[1], SkippedFrame) and got[1].name == "big.bin"
    assert "does not fit the largest exported bucket" in got[1].reason
    np.testing.assert_array_equal(got[0], seg.segment(SMALL_FRAMES[0]))
    np.testing.assert_array_equal(got[2], seg.segment(SMALL_FRAMES[1]))
    with pytest.raises(UserInputError, match=r"on_bad_frame='drop': expected one of 'raise', 'skip'"):
        list(seg.segment_stream(frames, on_bad_frame="drop"))


@pytest.mark.slow      # an export of its own, compiled, and two commands (~25 s)
def test_predict_exported_applies_the_bad_frame_policy_to_a_frame_over_the_largest_bucket(tmp_path, capsys):
    """``predict --exported``: the val frame larger than the export's one bucket is a bad frame
    under ``on_bad_frame``: ``raise`` names it, ``skip`` writes the other frames and reports it."""
    from experiments import common, predict
    from experiments.configs import synthetic

    cfg = CFG.replace(classes=12)
    config = synthetic.get_config()
    dataset = common.make_dataset(config, "val")
    layout = ex.layout_of(cfg, TILE)
    scanned = [host.prepare(dataset[i].points, layout, voxel_size=0.4, point_range=None) for i in range(3)]
    counts = sorted(p.voxels[0] for p in scanned)
    assert counts[1] < counts[2]
    big = next(i for i, p in enumerate(scanned) if p.voxels[0] == counts[2])
    ex.export_model(tmp_path / "exp", cfg, init_variables(cfg, 0), scanned=scanned, voxel_size=0.4,
                    point_range=None, class_names=dataset.info.class_names, tile=TILE,
                    capacities=[counts[1]], platforms=("cpu",), dataset="synthetic", log=lambda *_: None)
    argv = [f"--exported={tmp_path / 'exp'}", "--split=val", "--max_frames=3"]
    name = dataset[big].path
    with pytest.raises(host.BucketError, match=rf"{name}: frame of \d+ points / {counts[2]} voxels does not fit"):
        predict.main([*argv, f"--out={tmp_path / 'raise'}"])
    assert predict.main([*argv, f"--out={tmp_path / 'skip'}", "--config.dataset_kwargs.on_bad_frame=skip",
                         "--trust_executables"]) == 0          # (no aot/ here: the programs)
    files = sorted(p.name for p in (tmp_path / "skip").rglob("*.label"))
    assert files == sorted(f"{i:06d}.label" for i in range(3) if i != big)
    out = capsys.readouterr().out
    assert "wrote predictions for 2 frames" in out and f"skipped 1 bad frame(s): {name} (" in out, out


def test_bucket_ratios_size_buckets_without_frames(exported):
    """``host.BucketRatios`` from an export's meta.json give that export's buckets back, and bad
    ratios are one UserInputError naming where they came from."""
    layout = ex.layout_of(CFG, TILE)
    meta = exported[2]
    ratios = host.BucketRatios.from_json(meta, layout, where="meta.json")
    largest = max(meta["buckets"], key=lambda b: b["voxels"][0])
    (b,) = host.buckets_from_ratios([largest["voxels"][0]], ratios, layout)
    assert list(b.voxels) == largest["voxels"] and list(b.tiles) == largest["tiles"]
    assert b.points == largest["points"]
    assert host.BucketRatios.from_json(ratios.to_json(), layout) == ratios
    with pytest.raises(UserInputError, match=r"r\.json: 2 levels and 1 rulebooks, the model has 3 levels"):
        host.BucketRatios.from_json({"voxels": [1, 0.5], "tiles": [3], "points": 4}, layout, where="r.json")
    with pytest.raises(UserInputError, match=r"r\.json: expected .*\(KeyError: 'points'\)"):
        host.BucketRatios.from_json({"voxels": [1, 0.5, 0.2], "tiles": [3] * 5}, layout, where="r.json")
    with pytest.raises(UserInputError,
                       match=r"r\.json: an export of other kernels or tile \(tile 32, this model's is 256\)"):
        host.BucketRatios.from_json(meta, ex.layout_of(CFG, 256), where="r.json")


@pytest.mark.slow      # an export command of its own and a compile (~40 s)
def test_export_with_capacities_and_ratios_reads_no_frames(exported, tmp_path, monkeypatch):
    """Issue 38, item 6: ``--capacities`` with ``--bucket_ratios`` exports a checkpoint for a
    dataset whose frames are not there (no --data_root), reading no frame."""
    from experiments import export as export_cmd
    from sfpnet_jax.data import get_info
    from sfpnet_jax.train import config as train_config
    from sfpnet_jax.train.checkpoint import save_converted

    info = get_info("smid")
    cfg = CFG.replace(input_c=info.num_input_channels, classes=info.num_classes)
    save_converted(tmp_path / "ck", cfg, init_variables(cfg, 0))

    def no_reading(*_, **__):
        raise AssertionError("a dataset was opened")

    monkeypatch.setattr(train_config, "make_dataset", no_reading)
    monkeypatch.setattr(export_cmd.common, "make_dataset", no_reading)
    argv = [f"--checkpoint={tmp_path / 'ck'}", "--dataset=smid", f"--config.tile={TILE}",
            f"--config.voxel_size={VOXEL}", "--capacities=3000", "--noprecompile", "--platforms=cpu",
            f"--out={tmp_path / 'exp'}"]
    with pytest.raises(UserInputError, match=r"(?s)--dataset=smid needs --data_root.*give --bucket_ratios"):
        export_cmd.main(argv)                    # without ratios the scan needs the frames
    assert export_cmd.main([*argv, f"--bucket_ratios={exported[0]}"]) == 0
    seg = Segmenter.load(tmp_path / "exp")
    assert [b.voxels[0] for b in seg.buckets] == [3000] and seg.meta["bucket_rule"]["scanned_frames"] == 0
    labels = seg.segment(SMALL_FRAMES[0][:, :3])
    assert labels.shape == (len(SMALL_FRAMES[0]),)


def test_predict_trust_executables_needs_exported(tmp_path):
    from experiments import predict

    with pytest.raises(UserInputError, match=r"--trust_executables applies to --exported only"):
        predict.main(["--trust_executables", "--checkpoint=/nonexistent", f"--out={tmp_path}"])

"""Issue 27's faults, each with a test that fails on the code before the fix: bad frames never
borrow another frame's data and are reported across worker processes, checkpoints survive a
transient read error, one error model, bad input as one line, cached class-frequency counts."""

from __future__ import annotations

import io
import json
import pathlib

import numpy as np
import pytest

from experiments import common
from sfpnet_jax.cli import run
from sfpnet_jax.data import BadFrame, DatasetError, SkipLog, SyntheticDataset, write_synthetic
from sfpnet_jax.data import pipeline
from sfpnet_jax.errors import ConfigError, UserInputError

UNKNOWN_RAW_ID = 7777


def tiny_config(root: str, name: str = "synthetic", **over):
    c = common.load_config(name)
    c.data_root = root
    c.voxel_size = 0.4
    c.model.m = 8
    c.model.layers = (8, 12, 16)
    c.model.block_reps = 1
    c.model.unet_layers = (1, 2, 3)
    c.model.drop_path_rate = 0.0
    c.batch_size = 2
    c.num_workers = 0
    c.shape_warmup_batches = 1
    c.dataset_kwargs.on_bad_frame = "skip"
    for k, v in over.items():
        c[k] = v
    return c


def _split_files(root: pathlib.Path, split: str) -> list[pathlib.Path]:
    ds = SyntheticDataset(root=str(root), split=split)
    return [pathlib.Path(ds._items[i][3]) for i in range(len(ds))]


@pytest.fixture(scope="module")
def bad_root(tmp_path_factory) -> tuple[pathlib.Path, dict]:
    """A simulated SemanticKITTI-layout root with one frame per split whose label file holds an
    unknown raw id (it passes the size checks and fails on reading)."""
    root = tmp_path_factory.mktemp("bad") / "sim"
    write_synthetic(str(root), lidar="spinning", num_frames=8, seed=3, val_fraction=0.5)
    bad = {}
    for split, k in (("train", 1), ("val", 0)):
        lab = _split_files(root, split)[k]
        raw = np.fromfile(lab, np.uint32)
        raw[:5] = UNKNOWN_RAW_ID
        raw.tofile(lab)
        bad[split] = (k, str(lab))
    return root, bad


# ---------------------------------------------------------------------------------------------
# Fault 1: a bad frame is never replaced by its neighbour; the parent learns what was skipped


def test_a_bad_frame_is_itself_not_its_neighbour(bad_root):
    root, bad = bad_root
    k, lab = bad["train"]
    ds = SyntheticDataset(root=str(root), split="train", on_bad_frame="skip")
    got = ds.read(k)
    assert isinstance(got, BadFrame) and got.index == k and str(UNKNOWN_RAW_ID) in got.reason
    with pytest.raises(DatasetError, match=str(UNKNOWN_RAW_ID)):
        ds[k]                                    # before the fix: frame k + 1 under index k
    assert ds.read(k + 1).frame_id == ds.frame_ids[k + 1]


def _real_frames(batch) -> int:
    lv = batch.levels[0]
    return int(np.unique(np.asarray(lv.sample_id)[np.asarray(lv.valid)]).size)


def test_eval_batches_leave_the_bad_frame_out_and_the_worker_reports_it(bad_root):
    root, bad = bad_root
    k, lab = bad["val"]
    config = tiny_config(str(root))
    ds = common.make_dataset(config, "val")
    mcfg = common.model_config(config)
    skips = SkipLog()
    got = list(pipeline.eval_batches(ds, config, mcfg, 1, num_workers=1, skips=skips))  # a grain worker
    indices = [i for _, idx in got for i in idx]
    assert indices == [i for i in range(len(ds)) if i != k]
    assert sum(_real_frames(b) for b, _ in got) == len(ds) - 1
    assert [p for p, _ in skips.entries] == [ds._item_path(ds._items[k])]
    assert "skipped 1 bad frame(s): " in skips.summary() and str(UNKNOWN_RAW_ID) in skips.summary()


def test_training_batches_drop_the_bad_frame_without_a_duplicate(bad_root):
    root, bad = bad_root
    k, _ = bad["train"]
    ds = common.make_dataset(tiny_config(str(root)), "train")
    config = tiny_config(str(root), batch_size=len(ds))        # one step = the whole split
    mcfg = common.model_config(config)
    skips = SkipLog()
    it = pipeline.train_batches(ds, config, mcfg, 1, 0, skips=skips)
    b0, b1 = next(it), next(it)                                  # epochs 0 and 1
    it.close()
    assert _real_frames(b0) == _real_frames(b1) == len(ds) - 1  # before: len(ds) (one twice)
    assert len(skips) == 1 and skips.entries[0][0] == ds._item_path(ds._items[k])


def test_every_batch_bad_still_gives_a_batch_with_nothing_to_learn(bad_root):
    root, bad = bad_root
    config = tiny_config(str(root))
    mcfg = common.model_config(config)
    pack = pipeline.PackGood(pipeline.packer(config, mcfg, 1, True, 255, frames=2), 4)
    out = pack([(0, BadFrame(0, "a", "x")), (1, BadFrame(1, "b", "y"))])
    assert out.indices == () and len(out.bad) == 2
    assert (np.asarray(out.batch.labels) == 255).all() and (np.asarray(out.batch.point_labels) == 255).all()


def test_on_bad_frame_is_a_validated_config_field():
    from experiments import train

    _, config = train.parse_args(["--config.dataset_kwargs.on_bad_frame=skip", "--config.num_workers=0"])
    assert config.dataset_kwargs.on_bad_frame == "skip"    # before: "no such field"
    with pytest.raises(ConfigError, match="on_bad_frame='maybe': expected 'raise' or 'skip'"):
        train.parse_args(["--config.dataset_kwargs.on_bad_frame=maybe"])
    err = io.StringIO()
    assert run(lambda: train.parse_args(["--config.dataset_kwargs.on_bad_frame=maybe"]), stderr=err) == 2
    assert err.getvalue().count("\n") == 1 and err.getvalue().startswith("error: ")


@pytest.fixture(scope="module")
def untrained_workdir(bad_root, tmp_path_factory) -> pathlib.Path:
    """A workdir holding an untrained checkpoint of the tiny model (no training needed)."""
    root, _ = bad_root
    config = tiny_config(str(root))
    config.dataset_kwargs.on_bad_frame = "raise"
    return _untrained_workdir(config, tmp_path_factory.mktemp("wd"))


def _untrained_workdir(config, wd: pathlib.Path) -> pathlib.Path:
    """``wd`` with ``config`` and an untrained step-0 checkpoint of its model."""
    from sfpnet_jax.train import config as config_lib
    from sfpnet_jax.train.checkpoint import CheckpointManager
    from sfpnet_jax.train.state import create_train_state

    config_lib.save_config(wd, config)
    optimizer, _ = config_lib.make_optimizer_for(config, 4)
    state = create_train_state(common.model_config(config), optimizer, 0)
    with CheckpointManager(str(wd), async_save=False) as mgr:
        mgr.save(0, state, meta={"step": 0}, force=True)
    return wd


@pytest.mark.slow          # two commands, each compiling the forward (~40 s each on 2 cores)
def test_predict_and_evaluate_skip_the_bad_frame(bad_root, untrained_workdir, tmp_path, capsys):
    from experiments import evaluate, predict

    root, bad = bad_root
    k, lab = bad["val"]
    ds = SyntheticDataset(root=str(root), split="val")
    out = tmp_path / "pred"
    argv = ["--workdir", str(untrained_workdir), "--split", "val", "--config.num_workers=0"]
    with pytest.raises(DatasetError, match=str(UNKNOWN_RAW_ID)):     # the default: raise
        predict.main(argv + ["--out", str(out)])
    capsys.readouterr()
    assert predict.main(argv + ["--out", str(out), "--config.dataset_kwargs.on_bad_frame=skip"]) == 0
    printed = capsys.readouterr().out
    written = sorted(p.stem for p in out.rglob("*.label"))
    assert written == sorted(ds.frame_ids[i].split("/")[-1] for i in range(len(ds)) if i != k)
    assert f"skipped 1 bad frame(s): {ds._item_path(ds._items[k])}" in printed
    js = tmp_path / "eval.json"
    assert evaluate.main(argv + ["--out", str(js), "--config.dataset_kwargs.on_bad_frame=skip"]) == 0
    d = json.loads(js.read_text())
    assert d["frames"] == len(ds) - 1 and len(d["skipped_frames"]) == 1
    assert "skipped 1 bad frame(s)" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# Fault 6: the class-frequency counts are cached in the workdir under the dataset's fingerprint


def test_class_counts_cached_by_fingerprint(tmp_path, monkeypatch):
    from sfpnet_jax.data.semantickitti import KittiLayoutDataset
    from sfpnet_jax.train.loop import CLASS_COUNTS_FILE, class_counts

    root = tmp_path / "sim"
    write_synthetic(str(root), lidar="spinning", num_frames=4, seed=4, val_fraction=0.5)
    reads = []
    load = KittiLayoutDataset._load
    monkeypatch.setattr(KittiLayoutDataset, "_load", lambda self, item: reads.append(item) or load(self, item))
    ds = SyntheticDataset(root=str(root), split="val")
    first = class_counts(ds, tmp_path)
    assert len(reads) == len(ds) and (tmp_path / CLASS_COUNTS_FILE).exists()
    reads.clear()
    again = class_counts(SyntheticDataset(root=str(root), split="val"), tmp_path)  # a second start
    assert reads == [] and (again == first).all()
    # a changed label file changes the fingerprint: counted again
    lab = pathlib.Path(ds._items[1][3])
    raw = np.fromfile(lab, np.uint32)
    raw[:10] = raw[10]
    raw.tofile(lab)
    third = class_counts(SyntheticDataset(root=str(root), split="val"), tmp_path)
    assert len(reads) == len(ds) and third.sum() == first.sum()


def test_unknown_dataset_is_a_user_error():
    from sfpnet_jax.data import canonical_name

    with pytest.raises(UserInputError, match="unknown dataset 'kitti360'"):
        canonical_name("kitti360")


# ---------------------------------------------------------------------------------------------
# Fault 2: a transient read error is retried and raised, never taken for a damaged checkpoint


def _two_steps(tmp_path):
    from sfpnet_jax.train.checkpoint import CheckpointManager

    with CheckpointManager(tmp_path, async_save=False) as mngr:
        mngr.save(1, {"x": np.zeros(3, np.float32)}, meta={"step": 1})
        mngr.save(2, {"x": np.ones(3, np.float32)}, meta={"step": 2})
    return CheckpointManager(tmp_path, async_save=False, retry_backoff_s=0.0)


def _failing_reads(monkeypatch, mngr, error: OSError, times: int) -> list[int]:
    """The orbax manager's restore raises ``error`` (as orbax would, wrapped) ``times`` times."""
    calls: list[int] = []
    real = mngr._mngr.restore

    def restore(step, *a, **k):
        calls.append(step)
        if len(calls) <= times:
            try:
                raise error
            except OSError as e:
                raise ValueError(f"reading step {step} failed") from e
        return real(step, *a, **k)

    monkeypatch.setattr(mngr._mngr, "restore", restore)
    return calls


@pytest.mark.parametrize("code", ["EIO", "ETIMEDOUT"])
def test_transient_read_error_is_retried_not_set_aside(tmp_path, monkeypatch, code):
    import errno

    mngr = _two_steps(tmp_path)
    calls = _failing_reads(monkeypatch, mngr, OSError(getattr(errno, code), "flaky NFS"), times=2)
    state, meta = mngr.restore(target_like={"x": np.zeros(3, np.float32)})
    assert meta == {"step": 2} and np.asarray(state["x"]).tolist() == [1, 1, 1]   # the newest
    assert calls == [2, 2, 2]
    assert not any(n.endswith(".damaged") for n in __import__("os").listdir(mngr.directory))
    mngr.close()


def test_persistent_read_error_raises_and_leaves_the_step(tmp_path, monkeypatch):
    import errno
    import os

    mngr = _two_steps(tmp_path)
    calls = _failing_reads(monkeypatch, mngr, OSError(errno.EIO, "disk gone"), times=100)
    with pytest.raises(ValueError) as e:
        mngr.restore(target_like={"x": np.zeros(3, np.float32)})
    assert isinstance(e.value.__cause__, OSError) and e.value.__cause__.errno == errno.EIO
    assert calls == [2] * (mngr.read_retries + 1)         # bounded; before: step 1 restored
    assert sorted(os.listdir(mngr.directory)) == ["1", "2"] and mngr.all_steps() == [1, 2]
    mngr.close()


def test_missing_file_is_still_damage(tmp_path, monkeypatch, capfd):
    import os

    mngr = _two_steps(tmp_path)
    calls = _failing_reads(monkeypatch, mngr, FileNotFoundError(2, "no such file", "x/_METADATA"), times=1)
    _, meta = mngr.restore(target_like={"x": np.zeros(3, np.float32)})
    assert meta == {"step": 1} and calls == [2, 1]        # no retry of a missing file
    assert os.path.isdir(os.path.join(mngr.directory, "2.damaged"))
    mngr.close()


# ---------------------------------------------------------------------------------------------
# Fault 4: one error model (the library raises UserInputError subclasses, never SystemExit)


def test_library_raises_user_input_errors_not_system_exit(bad_root):
    from sfpnet_jax.sparse import MissingKernelError, TableError
    from sfpnet_jax.sparse.tables import KernelSpec

    assert issubclass(TableError, UserInputError) and issubclass(MissingKernelError, UserInputError)
    with pytest.raises(TableError):
        KernelSpec((2, 3, 3))
    root, _ = bad_root
    config = tiny_config(str(root), batch_size=3)
    mcfg = common.model_config(config)
    with pytest.raises(ConfigError, match="batch_size=3 is not divisible by 2 devices"):
        pipeline.packer(config, mcfg, 2, False, 255)
    ds = common.make_dataset(config, "train")
    with pytest.raises(ConfigError, match="does not split into 2 process shards"):
        next(pipeline.train_batches(ds, config, mcfg, 1, 0, num_shards=2))
    from sfpnet_jax.train.loop import train_and_evaluate

    with pytest.raises(ConfigError, match="fewer than batch_size=99"):
        train_and_evaluate(tiny_config(str(root), batch_size=99), root.parent / "w99", quiet=True)


def test_commands_raise_usage_errors_that_in_process_callers_can_catch(tmp_path):
    from sfpnet_jax.cli import UsageError

    with pytest.raises(UsageError, match="give --workdir, --checkpoint or --official"):
        common.load_variables()
    with pytest.raises(UsageError, match="not a training workdir"):
        common.load_workdir_config(tmp_path)
    assert not hasattr(common, "die")


# ---------------------------------------------------------------------------------------------
# Fault 7: bad input as a new user types it: one line, exit 2 (or a report)


def test_misspelt_config_field_is_one_line_with_the_suggestion():
    from experiments import train

    err = io.StringIO()
    assert run(lambda: train.main(["--config.optimizr.lr=1"]), stderr=err) == 2   # before: KeyError
    assert err.getvalue() == "error: --config.optimizr.lr: no such field 'optimizr' (did you mean 'optimizer'?)\n"
    err = io.StringIO()
    assert run(lambda: train.main(["--config.optimizer.lrr=1"]), stderr=err) == 2
    assert err.getvalue() == "error: --config.optimizer.lrr: no such field 'lrr' (did you mean 'lr'?)\n"


def test_inspect_data_unknown_dataset_is_one_line(tmp_path):
    from experiments import inspect_data

    err = io.StringIO()
    assert run(lambda: inspect_data.main(["--dataset=kitti360", f"--data_root={tmp_path}"]), stderr=err) == 2
    assert err.getvalue().startswith("error: unknown dataset 'kitti360'; choose from semantickitti")
    assert err.getvalue().count("\n") == 1


def test_inspect_data_counts_nan_points_of_a_semantickitti_scan(tmp_path, capsys):
    from experiments import inspect_data

    root = tmp_path / "kitti"
    write_synthetic(str(root), lidar="spinning", num_frames=3, seed=2)
    scan = sorted((root / "sequences" / "00" / "velodyne").glob("*.bin"))[0]
    pts = np.fromfile(scan, np.float32).reshape(-1, 4)
    pts[[1, 4], 2] = np.nan
    pts.tofile(scan)
    capsys.readouterr()
    assert inspect_data.main(["--dataset=semantickitti", f"--data_root={root}", "--split=all"]) == 0
    out = capsys.readouterr().out
    assert "NaN/inf points: 2 in 1 of" in out and f"{scan}: 2 points (2 in xyz)" in out, out


def test_check_parity_without_config_in_meta(official_small, tmp_path, capsys):
    import importlib.util
    import shutil

    fixture = tmp_path / "fixture"
    fixture.mkdir()
    shutil.copy(official_small / "state_dict.npz", fixture)
    meta = json.loads((official_small / "meta.json").read_text())
    del meta["config"]
    (fixture / "meta.json").write_text(json.dumps(meta))
    spec = importlib.util.spec_from_file_location(
        "check_parity", pathlib.Path(__file__).resolve().parents[1] / "scripts" / "check_parity.py")
    check_parity = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check_parity)
    assert check_parity.main(["--fixture", str(fixture)]) == 0      # before: KeyError: 'config'
    out = capsys.readouterr().out
    assert "meta.json has no config to compare with" in out and "n_params" in out


# ---------------------------------------------------------------------------------------------
# Fault 3: the capacities are agreed across processes once per window, not per step


def test_shapes_agreed_once_per_window(bad_root):
    import itertools

    from sfpnet_jax.sparse.capacity import ShapeStabilizer, shape_signature

    root, _ = bad_root
    config = tiny_config(str(root), batch_size=1)
    ds = common.make_dataset(config, "train")
    mcfg = common.model_config(config)
    raw = list(itertools.islice(pipeline.train_batches(ds, config, mcfg, 1, 0), 7))
    seen = []

    def agree(template):                 # stands in for parallel.agree_shapes (a collective)
        seen.append(shape_signature(template))
        return template

    st = ShapeStabilizer(255, agree=agree, agree_every=3)
    out = list(st.stabilized(iter(raw), warmup=3))
    assert len(out) == 7 and st.agreements == len(seen) == 3        # windows 3 + 3 + 1; before: 7
    for window in (out[:3], out[3:6]):
        assert len({shape_signature(b) for b in window}) == 1       # one agreed shape per window
    st = ShapeStabilizer(255, agree=agree, agree_every=3)
    taken = iter(raw)
    assert len(list(st.stabilized(taken, warmup=3, limit=4))) == 4
    assert len(list(taken)) == 3          # a window never reads past the batches that will be used
    plain = ShapeStabilizer(255)
    assert [shape_signature(b) for b in plain.stabilized(iter(raw), warmup=3)][:3] == \
        [shape_signature(b) for b in out[:3]]


def test_resumed_stabilizer_pads_as_the_uninterrupted_run(bad_root):
    """The padded shapes saved with a checkpoint make a resumed run pad each batch exactly as
    the uninterrupted run did, with and without per-window agreement (the read-ahead window is
    sized from step 0, so a run resumed inside or after it must not size a new one)."""
    import itertools
    import json

    from sfpnet_jax.sparse.capacity import ShapeStabilizer, shape_signature

    root, _ = bad_root
    config = tiny_config(str(root), batch_size=1)
    ds = common.make_dataset(config, "train")
    mcfg = common.model_config(config)
    raw = list(itertools.islice(pipeline.train_batches(ds, config, mcfg, 1, 0), 8))
    # batch 5 is the largest: a run resumed at 4 that sized a window of its own would grow early
    big = max(range(8), key=lambda i: np.asarray(raw[i].levels[0].valid).sum())
    raw[5], raw[big] = raw[big], raw[5]
    for agree in (None, lambda t: t):
        full = ShapeStabilizer(255, agree=agree, agree_every=2)
        want = [shape_signature(b) for b in full.stabilized(iter(raw), warmup=3)]
        assert want[4] != want[5]           # the shapes grow at batch 5 (the largest)
        for stop in (2, 4, 6):
            first = ShapeStabilizer(255, agree=agree, agree_every=2)
            got = [shape_signature(b) for b in itertools.islice(first.stabilized(iter(raw), warmup=3), stop)]
            saved = json.loads(json.dumps(first.state_dict()))      # as the checkpoint's meta holds it
            second = ShapeStabilizer(255, agree=agree, agree_every=2)
            second.load_state_dict(saved)
            got += [shape_signature(b) for b in second.stabilized(iter(raw[stop:]), warmup=3, position=stop)]
            assert got == want, (agree, stop)
    other = ShapeStabilizer(255)
    other.load_state_dict(dict(saved, structure="PyTreeDef(None)"))
    with pytest.raises(ValueError, match="another batch structure"):
        list(other.stabilized(iter(raw[:1])))


@pytest.mark.slow          # a whole (tiny) training run with validation
def test_train_command_skips_and_reports_bad_frames(bad_root, tmp_path, capsys):
    from experiments import train

    root, bad = bad_root
    argv = ["--dataset=synthetic", f"--data_root={root}", f"--workdir={tmp_path / 'w'}",
            "--config.dataset_kwargs.on_bad_frame=skip", "--config.num_train_steps=2",
            "--config.batch_size=2", "--config.model.m=8", "--config.model.layers=(8,12,16)",
            "--config.model.unet_layers=(1,2,3)", "--config.model.block_reps=1", "--config.num_workers=1",
            "--config.voxel_size=0.4", "--config.shape_warmup_batches=1", "--config.eval_every_epochs=100"]
    assert train.main(argv) == 0
    out = capsys.readouterr().out
    train_ds = SyntheticDataset(root=str(root), split="train")
    val_ds = SyntheticDataset(root=str(root), split="val")
    assert "bad frames" in out and "skipped 2 bad frame(s)" in out, out      # the val frame and the train one
    assert val_ds._item_path(val_ds._items[bad["val"][0]]) in out
    assert train_ds._item_path(train_ds._items[bad["train"][0]]) in out


# ---------------------------------------------------------------------------------------------
# Issue 38, item 5: a frame with a NaN/inf coordinate or feature is a bad frame under either
# policy, in the reader, through the worker processes and through predict


def _kitti_root(path: pathlib.Path) -> pathlib.Path:
    """A SemanticKITTI-layout root: train = sequence 00 (3 frames), val = sequence 08 (3)."""
    write_synthetic(str(path), lidar="spinning", num_frames=6, seed=5, val_fraction=0.5)
    (path / "sequences" / "01").rename(path / "sequences" / "08")
    return path


@pytest.fixture(scope="module")
def kitti_clean(tmp_path_factory) -> pathlib.Path:
    return _kitti_root(tmp_path_factory.mktemp("kitti") / "clean")


NONFINITE = {"nan_xyz": (1, np.nan, "NaN/inf coordinates"),      # column, value, what the error says
             "nan_feature": (3, np.nan, "a NaN/inf feature 'remission'"),
             "inf_feature": (3, np.inf, "a NaN/inf feature 'remission'")}


def _poison(root: pathlib.Path, tmp_path: pathlib.Path, kind: str, seq: str = "08", frame: int = 1):
    """A copy of ``root`` whose scan ``frame`` of ``seq`` holds one non-finite value (row 3)."""
    import shutil

    col, value, _ = NONFINITE[kind]
    out = tmp_path / f"{kind}_{seq}"
    shutil.copytree(root, out)
    scan = out / "sequences" / seq / "velodyne" / f"{frame:06d}.bin"
    pts = np.fromfile(scan, np.float32).reshape(-1, 4)
    pts[3, col] = value
    pts.tofile(scan)
    return out, str(scan)


@pytest.mark.parametrize("kind", sorted(NONFINITE))
def test_nonfinite_frame_is_a_bad_frame_of_the_reader(kitti_clean, tmp_path, kind):
    from sfpnet_jax.data import SemanticKITTI

    root, scan = _poison(kitti_clean, tmp_path, kind)
    what = NONFINITE[kind][2]
    with pytest.raises(DatasetError, match=rf"{scan}: frame seq08/000001: 1 point\(s\) have {what} \(first at row 3\)"):
        SemanticKITTI(str(root), "val").read(1)              # before: the frame, NaN and all
    ds = SemanticKITTI(str(root), "val", on_bad_frame="skip")
    got = ds.read(1)
    assert isinstance(got, BadFrame) and got.index == 1 and got.path == scan and what in got.reason
    assert ds.read(0).frame_id == "seq08/000000" and ds.read(2).frame_id == "seq08/000002"
    assert not np.isfinite(ds[1].points).all()               # dataset[i] is the frame as stored
    assert not np.isfinite(ds.read(1, finite=False).points).all()     # what inspect_data counts


def test_eval_workers_skip_or_name_the_nonfinite_frame(kitti_clean, tmp_path):
    """Through a grain worker (a feature: the training test below)."""
    kind = "nan_xyz"
    root, scan = _poison(kitti_clean, tmp_path, kind)
    config = tiny_config(str(root), name="semantickitti")
    mcfg = common.model_config(config)
    ds = common.make_dataset(config, "val")
    skips = SkipLog()
    got = list(pipeline.eval_batches(ds, config, mcfg, 1, num_workers=1, skips=skips))  # a grain worker
    assert [i for _, idx in got for i in idx] == [0, 2]      # before (nan_xyz): VoxelizationError
    assert skips.entries[0][0] == scan and NONFINITE[kind][2] in skips.summary()
    config.dataset_kwargs.on_bad_frame = "raise"
    ds = common.make_dataset(config, "val")
    with pytest.raises(DatasetError, match=rf"{scan}: frame seq08/000001"):
        list(pipeline.eval_batches(ds, config, mcfg, 1, num_workers=1))


def test_training_batches_drop_the_frame_with_a_nan_feature(kitti_clean, tmp_path):
    root, scan = _poison(kitti_clean, tmp_path, "nan_feature", seq="00", frame=2)
    ds = common.make_dataset(tiny_config(str(root), name="semantickitti"), "train")
    config = tiny_config(str(root), name="semantickitti", batch_size=len(ds))
    skips = SkipLog()
    it = pipeline.train_batches(ds, config, common.model_config(config), 1, 0, num_workers=1, skips=skips)
    b0 = next(it)
    it.close()
    assert np.isfinite(np.asarray(b0.feats)).all()          # before: the NaN reached the loss
    assert _real_frames(b0) == len(ds) - 1 and [p for p, _ in skips.entries] == [scan]


def test_voxelizer_rejection_is_a_bad_frame_under_skip():
    from sfpnet_jax.sparse.voxelize import VoxelizationError

    frame = pipeline.Frame(points=np.array([[0, 0, 0], [3e9, 0, 0]], np.float32), labels=None,
                           frame_id="f", path="/d/f.bin")          # voxel coordinates past int32
    vox = pipeline.Voxelizer(0.1, False)
    with pytest.raises(VoxelizationError, match="/d/f.bin"):
        pipeline.FrameTransform(None, vox).random_map((4, frame), np.random.default_rng(0))
    index, bad = pipeline.FrameTransform(None, vox, skip_bad=True).random_map((4, frame), np.random.default_rng(0))
    assert index == 4 and isinstance(bad, BadFrame) and bad.path == "/d/f.bin" and "int32" in bad.reason


@pytest.fixture(scope="module")
def kitti_workdir(kitti_clean, tmp_path_factory) -> pathlib.Path:
    """A workdir holding an untrained checkpoint of the tiny model on SemanticKITTI."""
    config = tiny_config(str(kitti_clean), name="semantickitti")
    config.dataset_kwargs.on_bad_frame = "raise"        # workers: the eval_batches test above
    return _untrained_workdir(config, tmp_path_factory.mktemp("kwd"))


@pytest.mark.slow          # four predict runs (~70 s on 2 loaded cores); the reader-level tests stay fast
def test_predict_skips_or_names_the_nonfinite_frame(kitti_clean, kitti_workdir, tmp_path, capsys):
    """The issue's command: a val split of three frames, the second with a NaN coordinate, then
    with an inf feature (before: the first stopped with the voxelizer's error and wrote nothing,
    the second wrote a prediction of the inf frame under the default policy)."""
    from experiments import predict

    for kind in ("nan_xyz", "inf_feature"):
        root, scan = _poison(kitti_clean, tmp_path, kind)
        argv = ["--workdir", str(kitti_workdir), f"--data_root={root}", "--split=val"]
        out = tmp_path / f"pred_{kind}"
        err = io.StringIO()
        assert run(lambda: predict.main(argv + [f"--out={out}"]), stderr=err) == 2
        assert err.getvalue().startswith(f"error: {scan}: frame seq08/000001: 1 point(s) have")
        assert not (out / "sequences" / "08" / "predictions" / "000001.label").exists()
        capsys.readouterr()
        assert predict.main(argv + [f"--out={out}", "--config.dataset_kwargs.on_bad_frame=skip"]) == 0
        assert sorted(p.name for p in out.rglob("*.label")) == ["000000.label", "000002.label"]
        assert f"skipped 1 bad frame(s): {scan} (" in capsys.readouterr().out


@pytest.mark.slow          # a whole (tiny) training run with validation, two worker processes
def test_train_command_skips_nonfinite_frames_in_training_and_validation(kitti_clean, tmp_path, capsys):
    """Before: the NaN coordinate stopped the run in a worker (VoxelizationError) although
    on_bad_frame=skip, and a NaN feature alone would have reached the loss (NonFiniteLoss)."""
    from experiments import train

    root, train_scan = _poison(kitti_clean, tmp_path, "nan_xyz", seq="00", frame=1)
    val_scan = root / "sequences" / "08" / "velodyne" / "000000.bin"
    pts = np.fromfile(val_scan, np.float32).reshape(-1, 4)
    pts[5, 3] = np.nan
    pts.tofile(val_scan)
    argv = ["--dataset=semantickitti", f"--data_root={root}", f"--workdir={tmp_path / 'w'}",
            "--config.dataset_kwargs.on_bad_frame=skip", "--config.num_train_steps=2",
            "--config.batch_size=2", "--config.model.m=8", "--config.model.layers=(8,12,16)",
            "--config.model.unet_layers=(1,2,3)", "--config.model.block_reps=1", "--config.num_workers=2",
            "--config.voxel_size=0.4", "--config.shape_warmup_batches=1", "--config.eval_every_epochs=100"]
    assert train.main(argv) == 0
    out = capsys.readouterr().out
    assert "skipped 2 bad frame(s)" in out and train_scan in out and str(val_scan) in out, out


@pytest.mark.slow          # a command in a fresh process (JAX import, compile from the cache)
def test_a_worker_error_is_one_line_and_leaks_no_shared_memory(kitti_clean, kitti_workdir, tmp_path):
    """A bad frame under on_bad_frame=raise stops predict in a worker process; the batches the
    other worker had handed over were left in shared memory until exit (before: "resource_tracker:
    There appear to be 48 leaked shared_memory objects" after the error line)."""
    import os
    import subprocess
    import sys

    root, scan = _poison(kitti_clean, tmp_path, "nan_xyz")
    repo = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo), JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-m", "experiments.predict", f"--workdir={kitti_workdir}",
                        f"--data_root={root}", "--split=val", f"--out={tmp_path / 'o'}", "--config.num_workers=2",
                        "--config.batch_size=1"], cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    assert p.stderr == f"error: {scan}: frame seq08/000001: 1 point(s) have NaN/inf coordinates (first at row 3)\n"

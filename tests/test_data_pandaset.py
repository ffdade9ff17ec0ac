"""PandaSet (PandarGT) reader on pickled DataFrames in the native layout."""

import gzip
import json
import os
import shutil
import sys

import numpy as np
import pytest

pd = pytest.importorskip("pandas")

from sfpnet_jax.data import DatasetError, PandaSet, get_dataset  # noqa: E402
from sfpnet_jax.data.pandaset import (  # noqa: E402
    PANDASET_CLASS_IDS,
    PANDASET_CLASSES,
    PANDASET_LAYOUT,
    pandar64_to_pandargt,
    pandaset_split,
    quaternion_to_matrix,
    read_pickled_frame,
    sensor_to_world,
    world_to_sensor,
)
from sfpnet_jax.errors import UserInputError  # noqa: E402

FIXTURE = os.path.join(os.path.dirname(__file__), "data", "pandas-1.0.5")

C = {n: i for i, n in enumerate(PANDASET_CLASSES)}
ID_TO_EXPECTED = [
    (1, C["reflection"]), (2, C["reflection"]), (3, C["reflection"]), (4, C["reflection"]),
    (5, C["vegetation"]), (6, C["ground"]), (7, C["road"]), (8, C["lane line"]), (9, C["stop line"]),
    (10, C["road"]), (11, C["sidewalk"]), (12, C["road"]), (13, C["car"]), (14, C["truck"]), (15, C["truck"]),
    (16, C["truck"]), (17, 255), (18, C["motorcycle"]), (19, 255), (22, 255), (23, 255), (26, 255),
    (30, C["pedestrian"]), (31, C["pedestrian"]), (34, 255), (35, 255), (36, C["signs"]),
    (38, C["signs"]), (39, 255), (41, C["building"]), (42, 255),
]


def random_pose(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return {"position": dict(zip("xyz", rng.uniform(-500, 500, 3).tolist())),
            "heading": dict(zip("wxyz", q.tolist()))}


def write_frame(root, seq, k, sensor_pts, d, cls, pose_list, rng, semseg=True):
    """sensor_pts in the pose's frame; written in world coordinates."""
    ld = os.path.join(root, seq, "lidar")
    os.makedirs(ld, exist_ok=True)
    pose = random_pose(rng)
    pose_list.append(pose)
    world = sensor_to_world(sensor_pts, pose)
    df = pd.DataFrame({"x": world[:, 0], "y": world[:, 1], "z": world[:, 2],
                       "i": rng.uniform(0, 255, len(d)), "t": 1.5e9 + rng.uniform(0, 0.1, len(d)),
                       "d": np.asarray(d, np.int64)})
    df.index = rng.permutation(len(d)) + 1000  # arbitrary index like the real files
    df.to_pickle(os.path.join(ld, f"{k:02d}.pkl.gz"), compression="gzip")
    if semseg:
        sd = os.path.join(root, seq, "annotations", "semseg")
        os.makedirs(sd, exist_ok=True)
        pd.DataFrame({"class": np.asarray(cls, np.int64)}).to_pickle(
            os.path.join(sd, f"{k:02d}.pkl.gz"), compression="gzip")
        with open(os.path.join(sd, "classes.json"), "w") as f:
            json.dump({str(i): n for i, n in PANDASET_CLASS_IDS.items()}, f)
    return df


def finish_seq(root, seq, poses):
    with open(os.path.join(root, seq, "lidar", "poses.json"), "w") as f:
        json.dump(poses, f)


@pytest.fixture
def root(tmp_path):
    rng = np.random.default_rng(0)
    r = str(tmp_path / "pandaset")
    ids = np.array([i for i, _ in ID_TO_EXPECTED])
    truth = {}
    for seq in ("001", "002", "005", "011", "023", "040"):
        poses = []
        for k in range(2):
            n = len(ids) * 2
            sensor = rng.normal(0, 20, (n, 3))
            d = rng.integers(0, 2, n)
            cls = np.concatenate([ids, ids])
            write_frame(r, seq, k, sensor, d, cls, poses, rng, semseg=seq != "040")
            truth[(seq, k)] = (sensor, d, cls)
        finish_seq(r, seq, poses)
    return r, truth


def test_quaternion_and_pose_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = rng.normal(size=4)
        R = quaternion_to_matrix(*q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
    # 90 deg about z maps x -> y
    c = np.sqrt(0.5)
    np.testing.assert_allclose(quaternion_to_matrix(c, 0, 0, c) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    pose = {"position": {"x": 10.0, "y": -2.0, "z": 1.5}, "heading": {"w": c, "x": 0.0, "y": 0.0, "z": c}}
    # a point 1 m ahead of the sensor (x) is at world (10, -1, 1.5)
    np.testing.assert_allclose(sensor_to_world(np.array([[1.0, 0, 0]]), pose), [[10.0, -1.0, 1.5]])
    np.testing.assert_allclose(world_to_sensor(np.array([[10.0, -1.0, 1.5]]), pose), [[1.0, 0, 0]], atol=1e-12)
    p = rng.normal(0, 50, (100, 3))
    np.testing.assert_allclose(world_to_sensor(sensor_to_world(p, pose), pose), p, atol=1e-9)


def test_points_in_sensor_frame_and_labels(root):
    r, truth = root
    ds = PandaSet(r, "train")
    p64 = PandaSet(r, "train", frame="pandar64")
    assert ds.frame == "pandargt" and PandaSet(r, "train", sensor=0).frame == "pandar64"
    assert ds.info.lidar_kind == "solid_state" and ds.info.num_input_channels == 4
    for i, fid in enumerate(ds.frame_ids):
        seq, k = fid.split("/")
        sensor, d, cls = truth[(seq, int(k))]  # sensor: the poses.json (Pandar64) frame
        f = ds[i]
        keep = d == 1
        assert f.points.shape == (keep.sum(), 4) and f.points.dtype == np.float32
        np.testing.assert_allclose(p64[i].points[:, :3], sensor[keep], atol=2e-4)
        np.testing.assert_allclose(f.points[:, :3], pandar64_to_pandargt(sensor[keep]), atol=2e-4)
        assert np.abs(f.points[:, :3] - sensor[keep]).max() > 1.0  # the extrinsic is applied
        exp = dict(ID_TO_EXPECTED)
        np.testing.assert_array_equal(f.labels, [exp[c] for c in cls[keep]])
        assert np.all((f.points[:, 3] >= 0) & (f.points[:, 3] <= 255))
    assert PandaSet(r, "val", feature_columns=())[0].points.shape[1] == 3


def test_splits(root):
    r, _ = root
    tr, va = PandaSet(r, "train"), get_dataset("pandaset", r, "val")
    assert tr.sequences == ("001", "002", "005", "011") and va.sequences == ("023",)
    assert tr.frame_ids[:2] == ["001/00", "001/01"]
    assert PandaSet(r, "all").sequences == ("001", "002", "005", "011", "023")
    assert tr.sequences_without_semseg == ("040",)
    seqs = [f"{i:03d}" for i in range(1, 11)]
    assert pandaset_split(seqs, "val") == ("005", "010")
    assert len(pandaset_split(seqs, "train")) == 8
    with pytest.raises(ValueError, match="no test split"):
        PandaSet(r, "test")


def test_layout_errors(tmp_path):
    with pytest.raises(DatasetError, match="Expected layout") as e:
        PandaSet(str(tmp_path / "nope"), "train")
    assert "semseg/" in str(e.value) and "poses.json" in str(e.value)
    os.makedirs(tmp_path / "noss" / "001" / "lidar")
    with pytest.raises(DatasetError, match="no sequence folder with lidar/ and annotations/semseg/"):
        PandaSet(str(tmp_path / "noss"), "train")


def _single(tmp_path, d, cls):
    rng = np.random.default_rng(5)
    r = str(tmp_path / "one")
    n = len(d)
    poses = []
    write_frame(r, "001", 0, rng.normal(0, 5, (n, 3)), d, cls, poses, rng)
    finish_seq(r, "001", poses)
    return r


def test_bad_frames(tmp_path):
    r = _single(tmp_path, [1, 1, 0, 1], [7, 13, 7, 43])
    with pytest.raises(DatasetError, match=r"unknown raw label id\(s\) 43") as e:
        PandaSet(r, "all")[0]
    assert "semseg/00.pkl.gz" in str(e.value)
    r = _single(tmp_path / "b", [0, 0, 0], [7, 7, 7])
    with pytest.raises(DatasetError, match="empty frame") as e:
        PandaSet(r, "all")[0]
    assert "lidar/00.pkl.gz" in str(e.value)
    r = _single(tmp_path / "c", [1, 1, 1], [7, 7, 7])
    sem = os.path.join(r, "001", "annotations", "semseg", "00.pkl.gz")
    pd.DataFrame({"class": [7, 7]}).to_pickle(sem, compression="gzip")
    with pytest.raises(DatasetError, match="2 semseg rows but its lidar frame .* has 3 rows"):
        PandaSet(r, "all")[0]
    lid = os.path.join(r, "001", "lidar", "00.pkl.gz")
    data = open(lid, "rb").read()
    open(lid, "wb").write(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt") as e:
        PandaSet(r, "all")[0]
    assert lid in str(e.value)
    # unknown class name in classes.json
    r = _single(tmp_path / "d", [1, 1, 1], [7, 7, 7])
    cj = os.path.join(r, "001", "annotations", "semseg", "classes.json")
    classes = json.load(open(cj))
    classes["7"] = "Hoverboard"
    json.dump(classes, open(cj, "w"))
    with pytest.raises(DatasetError, match="unknown PandaSet class name 'Hoverboard'"):
        PandaSet(r, "all")[0]


def test_missing_pandas_message(tmp_path, monkeypatch):
    r = _single(tmp_path, [1, 1], [7, 7])
    ds = PandaSet(r, "all")
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(ImportError, match=r"pip install 'sfpnet-jax\[pandas\]'"):
        ds[0]


def test_time_feature_is_relative(root):
    r, _ = root
    f = PandaSet(r, "train", feature_columns=("i", "t"))[0]
    t = f.points[:, 4]
    assert t.min() == 0.0 and 0.0 < t.max() < 0.1



def test_pandargt_extrinsic_geometry(root):
    # The published front_gt entry: the PandarGT sits ~0.6 m ahead of (Pandar64 -y, the
    # vehicle's front by the devkit's camera calibration) and ~0.3 m above the Pandar64, turned
    # ~180 deg about z, so its +y is the Pandar64's -y (forward).
    gt_origin_in_p64 = np.array([[0.0241, -0.5981, 0.3152]])
    np.testing.assert_allclose(pandar64_to_pandargt(gt_origin_in_p64), [[0, 0, 0]], atol=2e-4)
    ahead = pandar64_to_pandargt(np.array([[0.0, -20.0, 0.0]]))[0]
    assert 19.0 < ahead[1] < 19.6 and abs(ahead[0]) < 1.0 and abs(ahead[2]) < 1.0
    up = pandar64_to_pandargt(np.array([[0.0, 0.0, 1.0]])) - pandar64_to_pandargt(np.zeros((1, 3)))
    np.testing.assert_allclose(np.linalg.norm(up), 1.0, atol=1e-9)
    assert up[0, 2] > 0.99
    r, _ = root
    with pytest.raises(UserInputError, match="unknown frame 'lidar'"):
        PandaSet(r, "all", frame="lidar")


# ---------------------------------------------------------------------------------------------
# Uncompressed frames (NN.pkl), as the copies on the public dataset hubs ship them


def decompress_tree(src: str, dst: str) -> None:
    """Copy a PandaSet root, every NN.pkl.gz written as the NN.pkl it decompresses to."""
    for dirpath, _, files in os.walk(src):
        out = os.path.join(dst, os.path.relpath(dirpath, src))
        os.makedirs(out, exist_ok=True)
        for name in files:
            if name.endswith(".pkl.gz"):
                with gzip.open(os.path.join(dirpath, name), "rb") as fi, \
                        open(os.path.join(out, name[: -len(".gz")]), "wb") as fo:
                    shutil.copyfileobj(fi, fo)
            else:
                shutil.copy(os.path.join(dirpath, name), os.path.join(out, name))


def test_decompressed_layout_matches_gzipped(root, tmp_path):
    r, _ = root
    plain = str(tmp_path / "plain")
    decompress_tree(r, plain)
    lidar = os.listdir(os.path.join(plain, "001", "lidar"))
    assert "00.pkl" in lidar and not any(n.endswith(".gz") for n in lidar)
    for split in ("train", "val", "all"):
        a, b = get_dataset("pandaset", r, split), get_dataset("pandaset", plain, split)
        assert a.frame_ids == b.frame_ids and len(b) > 0
        for i in range(len(a)):
            fa, fb = a[i], b[i]
            np.testing.assert_array_equal(fa.points, fb.points)
            np.testing.assert_array_equal(fa.labels, fb.labels)
            assert fb.path.endswith(".pkl") and fa.path.endswith(".pkl.gz")


def test_mixed_files_prefer_gzipped(root, tmp_path):
    r, _ = root
    mixed = str(tmp_path / "mixed")
    shutil.copytree(r, mixed)
    ldir = os.path.join(mixed, "001", "lidar")
    sdir = os.path.join(mixed, "001", "annotations", "semseg")
    # frame 00: both forms, the .pkl a decoy that must not be read
    pd.DataFrame({"x": [0.0]}).to_pickle(os.path.join(ldir, "00.pkl"), compression=None)
    pd.DataFrame({"class": [1]}).to_pickle(os.path.join(sdir, "00.pkl"), compression=None)
    # frame 01: lidar uncompressed only, semseg uncompressed only
    for d in (ldir, sdir):
        with gzip.open(os.path.join(d, "01.pkl.gz"), "rb") as fi, open(os.path.join(d, "01.pkl"), "wb") as fo:
            shutil.copyfileobj(fi, fo)
        os.remove(os.path.join(d, "01.pkl.gz"))
    ref, ds = PandaSet(r, "train"), PandaSet(mixed, "train")
    assert ds.frame_ids == ref.frame_ids  # 00 counted once
    assert ds[0].path.endswith(os.path.join("001", "lidar", "00.pkl.gz"))
    assert ds[1].path.endswith(os.path.join("001", "lidar", "01.pkl"))
    for i in (0, 1):
        np.testing.assert_array_equal(ds[i].points, ref[i].points)
        np.testing.assert_array_equal(ds[i].labels, ref[i].labels)


def test_layout_error_names_both_forms(tmp_path):
    r = tmp_path / "noframes"
    for sub in ("lidar", os.path.join("annotations", "semseg")):
        os.makedirs(r / "001" / sub)
    (r / "001" / "lidar" / "00.bin").write_bytes(b"")  # not a PandaSet frame
    with pytest.raises(DatasetError, match=r"no lidar/NN\.pkl\.gz or lidar/NN\.pkl frames") as e:
        PandaSet(str(r), "all")
    msg = str(e.value)
    assert "Expected layout" in msg and "or 00.pkl" in msg and "00.pkl.gz" in msg
    assert "or 00.pkl" in PANDASET_LAYOUT


def test_bad_uncompressed_frames(tmp_path):
    r = _single(tmp_path, [1, 1, 1], [7, 7, 7])
    decompress_tree(r, str(tmp_path / "plain"))
    p = str(tmp_path / "plain")
    lid = os.path.join(p, "001", "lidar", "00.pkl")
    sem = os.path.join(p, "001", "annotations", "semseg", "00.pkl")
    assert PandaSet(p, "all")[0].num_points == 3
    data = open(lid, "rb").read()
    open(lid, "wb").write(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt pickle") as e:
        PandaSet(p, "all")[0]
    assert lid in str(e.value)
    open(lid, "wb").write(data)
    with open(sem, "wb") as f:  # a pickle, but not of a DataFrame
        f.write(__import__("pickle").dumps([1, 2, 3]))
    with pytest.raises(DatasetError, match="expected a pickled pandas DataFrame, got list") as e:
        PandaSet(p, "all")[0]
    assert sem in str(e.value)
    os.remove(sem)
    with pytest.raises(DatasetError, match=r"semseg/00\.pkl\.gz \(or 00\.pkl\): semseg file missing"):
        PandaSet(p, "all")[0]


# ---------------------------------------------------------------------------------------------
# Pickles written by pandas 1.0.5 (tests/data/pandas-1.0.5/README.md)


def _fixture_recipe():
    """The fixture's values, regenerated from its recipe (numpy's legacy stream, seed 0)."""
    rs = np.random.RandomState(0)
    n = 40
    cols = {"x": rs.uniform(-50, 50, n), "y": rs.uniform(-50, 50, n), "z": rs.uniform(-2, 5, n),
            "i": rs.uniform(0, 255, n), "t": 1.5e9 + rs.uniform(0, 0.1, n)}
    cols["d"] = rs.randint(0, 2, n).astype(np.int64)
    cls = rs.randint(1, 43, n).astype(np.int64)
    return cols, cls


@pytest.mark.parametrize("name", ["lidar_00.pkl.gz", "lidar_00.pkl"])
def test_pandas_1_0_5_lidar_pickle(name):
    df = read_pickled_frame(os.path.join(FIXTURE, name))
    cols, _ = _fixture_recipe()
    assert list(df.columns) == ["x", "y", "z", "i", "t", "d"] and len(df) == 40
    assert [str(t) for t in df.dtypes] == ["float64"] * 5 + ["int64"]
    np.testing.assert_array_equal(df.index.to_numpy(), np.arange(40))
    for c, v in cols.items():
        np.testing.assert_array_equal(df[c].to_numpy(), v)  # bit for bit
    assert set(df["d"].unique()) == {0, 1} and int(df["d"].sum()) == 21
    assert (df["x"].abs() <= 50).all() and df["z"].between(-2, 5).all()


def test_pandas_1_0_5_semseg_pickle():
    sem = read_pickled_frame(os.path.join(FIXTURE, "semseg_00.pkl.gz"))
    _, cls = _fixture_recipe()
    assert list(sem.columns) == ["class"] and str(sem["class"].dtype) == "int64"
    np.testing.assert_array_equal(sem["class"].to_numpy(), cls)
    assert sem["class"].between(1, 42).all()


@pytest.mark.parametrize("lidar_name", ["lidar_00.pkl.gz", "lidar_00.pkl"])
def test_pandas_1_0_5_frame_through_reader(tmp_path, lidar_name):
    """The old pickles as one PandaSet frame, read end to end (identity pose, frame pandar64)."""
    r = tmp_path / "old"
    suffix = ".pkl.gz" if lidar_name.endswith(".gz") else ".pkl"
    for sub in ("lidar", os.path.join("annotations", "semseg")):
        os.makedirs(r / "001" / sub)
    shutil.copy(os.path.join(FIXTURE, lidar_name), r / "001" / "lidar" / f"00{suffix}")
    shutil.copy(os.path.join(FIXTURE, "semseg_00.pkl.gz"), r / "001" / "annotations" / "semseg" / "00.pkl.gz")
    identity = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "heading": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}}
    (r / "001" / "lidar" / "poses.json").write_text(json.dumps([identity]))
    (r / "001" / "annotations" / "semseg" / "classes.json").write_text(
        json.dumps({str(i): n for i, n in PANDASET_CLASS_IDS.items()}))
    f = PandaSet(str(r), "all", frame="pandar64")[0]
    cols, cls = _fixture_recipe()
    keep = cols["d"] == 1
    np.testing.assert_allclose(f.points[:, :3], np.stack([cols[c][keep] for c in "xyz"], 1), atol=1e-5)
    np.testing.assert_allclose(f.points[:, 3], cols["i"][keep], rtol=1e-6)
    exp = PandaSet(str(r), "all").label_table("001").to_class(cls[keep])
    np.testing.assert_array_equal(f.labels, exp)


def test_predictions_one_file_per_frame_aligned_with_the_lidar_rows(root, tmp_path):
    """PandaSet predictions: OUT/<seq>/predictions/NN.npy, uint8 PandaSet class id per row of
    lidar/NN (0 on the other sensor's rows), readable with allow_pickle=False (issue 38 item 4:
    before, PandaSet had no write_prediction)."""
    r, truth = root
    ds = PandaSet(r, "val")
    out = str(tmp_path / "pred")
    for i, fid in enumerate(ds.frame_ids):
        seq, k = fid.split("/")
        _, d, cls = truth[(seq, int(k))]
        f = ds[i]
        pred = np.where(f.labels == 255, 0, f.labels)
        path = ds.write_prediction(out, fid, pred)
        assert path == os.path.join(out, seq, "predictions", f"{k}.npy")
        got = np.load(path, allow_pickle=False)
        assert got.dtype == np.uint8 and got.shape == (len(d),)     # one per lidar row, as semseg
        assert (got[d == 0] == 0).all()
        np.testing.assert_array_equal(ds.label_table(seq).to_class(got[d == 1]), pred)
        ids = got[d == 1]
        keep = f.labels != 255          # an ignored point is predicted as class 0 above
        np.testing.assert_array_equal(ds.label_table(seq).to_class(cls[d == 1])[keep], f.labels[keep])
        assert set(ids.tolist()) <= set(PANDASET_CLASS_IDS)
    with pytest.raises(DatasetError, match="predictions for the"):
        ds.write_prediction(out, ds.frame_ids[0], np.zeros(3, np.int64))


@pytest.mark.slow          # a whole predict run; the reader's write_prediction test stays fast
def test_predict_command_on_pandaset(root, tmp_path, capsys):
    """``python -m experiments.predict --dataset=pandaset ...`` writes one file per frame
    (before: AttributeError: 'PandaSet' object has no attribute 'write_prediction')."""
    from experiments import common, predict
    from sfpnet_jax.train import config as config_lib
    from sfpnet_jax.train.checkpoint import CheckpointManager
    from sfpnet_jax.train.state import create_train_state

    r, _ = root
    c = common.load_config("pandaset")
    c.data_root, c.voxel_size, c.batch_size, c.num_workers, c.shape_warmup_batches = r, 2.0, 2, 0, 1
    c.model.m, c.model.layers, c.model.unet_layers, c.model.block_reps = 8, (8, 12, 16), (1, 2, 3), 1
    c.model.drop_path_rate = 0.0
    wd = tmp_path / "wd"
    config_lib.save_config(wd, c)
    optimizer, _ = config_lib.make_optimizer_for(c, 4)
    with CheckpointManager(str(wd), async_save=False) as mgr:
        mgr.save(0, create_train_state(common.model_config(c), optimizer, 0), meta={"step": 0}, force=True)
    out = tmp_path / "pred"
    assert predict.main([f"--workdir={wd}", "--dataset=pandaset", f"--data_root={r}", "--split=val",
                         f"--out={out}"]) == 0
    ds = PandaSet(r, "val")
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*.npy")) == \
        sorted(os.path.join(f.split("/")[0], "predictions", f.split("/")[1] + ".npy") for f in ds.frame_ids)
    assert f"wrote predictions for {len(ds)} frames" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# Issue 38 item 2: a one-time conversion to a pickle-free layout that the reader then prefers


def _no_unpickling(monkeypatch):
    """pandas' read_pickle (and the pickle module's loaders) raise from here on."""
    import pickle

    def refuse(*a, **k):
        raise AssertionError("unpickled a frame")

    monkeypatch.setattr(pd, "read_pickle", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)


def _frames(ds):
    return [(f.frame_id, f.points, f.labels) for f in (ds.read(i) for i in range(len(ds)))]


def _same_frames(got, want):
    assert [g[0] for g in got] == [w[0] for w in want]
    for (_, gp, gl), (_, wp, wl) in zip(got, want):
        assert gp.dtype == wp.dtype and gl.dtype == wl.dtype
        np.testing.assert_array_equal(gp, wp)          # identical, not close
        np.testing.assert_array_equal(gl, wl)


def test_converted_layout_reads_identical_frames_without_unpickling(root, tmp_path, monkeypatch):
    from experiments import convert_pandaset

    r, _ = root
    want = {split: _frames(PandaSet(r, split, feature_columns=("i", "t"))) for split in ("train", "val")}
    out = str(tmp_path / "converted")
    assert convert_pandaset.main([f"--data_root={r}", f"--out={out}", "--quiet"]) == 0
    assert not [n for _, _, files in os.walk(out) for n in files if ".pkl" in n or n.endswith(".tmp")]
    _no_unpickling(monkeypatch)
    with __import__("warnings").catch_warnings():
        __import__("warnings").simplefilter("error")       # no pickle warning: there is none
        for split in ("train", "val"):
            ds = PandaSet(out, split, feature_columns=("i", "t"), allow_pickle=False)
            assert ds.pickled_files == 0
            _same_frames(_frames(ds), want[split])
    ds = PandaSet(out, "val")
    f = ds[0]
    path = ds.write_prediction(str(tmp_path / "pred"), f.frame_id, np.zeros(f.num_points, np.int64))
    assert np.load(path, allow_pickle=False).shape[0] >= f.num_points


def test_conversion_in_place_is_preferred_and_resumes(root, tmp_path, monkeypatch, capsys):
    from experiments import convert_pandaset

    r, _ = root
    want = _frames(PandaSet(r, "all"))
    assert convert_pandaset.main([f"--data_root={r}"]) == 0
    assert "converted 22 pickled frame file(s)" in capsys.readouterr().out   # 6 seqs x 2 lidar + 5 x 2 semseg
    assert convert_pandaset.main([f"--data_root={r}", "--quiet"]) == 0
    assert "converted 0 pickled frame file(s)" in capsys.readouterr().out    # up to date: nothing rewritten
    _no_unpickling(monkeypatch)
    ds = PandaSet(r, "all")                     # the pickles are still there: the .npz is read
    assert all(ds._item_path(it).endswith(".npz") for it in ds._items) and ds.pickled_files == 0
    _same_frames(_frames(ds), want)


def test_conversion_writes_atomically(root, monkeypatch):
    r, _ = root
    calls = []

    def fail_midway(f, **arrays):
        calls.append(1)
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", fail_midway)
    from sfpnet_jax.data.pandaset import convert_to_npz

    with pytest.raises(OSError, match="disk full"):
        convert_to_npz(r)
    assert calls == [1]
    left = [n for _, _, files in os.walk(r) for n in files if n.endswith((".npz", ".tmp"))]
    assert left == []                           # neither a half-written frame nor its temporary


def test_pickles_are_warned_about_and_can_be_refused(root):
    r, _ = root
    with pytest.warns(UserWarning, match=r"Python pickles: unpickling one runs any code.*convert_pandaset"):
        ds = PandaSet(r, "val")
    assert ds.pickled_files == 2 * 2 * len(ds.sequences)
    with pytest.raises(DatasetError, match=r"\.pkl\.gz: a pickled frame .* allow_pickle=False; convert them once: "
                                           r"python -m experiments\.convert_pandaset --data_root="):
        PandaSet(r, "val", allow_pickle=False)
    assert "runs any" in PANDASET_LAYOUT and "convert_pandaset" in PANDASET_LAYOUT


def test_bad_converted_frames_and_convert_errors(root, tmp_path):
    import io

    from experiments import convert_pandaset
    from sfpnet_jax.cli import run
    from sfpnet_jax.data.pandaset import convert_to_npz, write_npz_frame

    r, _ = root
    out = str(tmp_path / "c")
    convert_to_npz(r, out)
    ds = PandaSet(out, "val")
    lid = ds._item_path(ds._items[0])
    data = open(lid, "rb").read()
    open(lid, "wb").write(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt .npz frame") as e:
        ds[0]
    assert lid in str(e.value)
    with pytest.raises(DatasetError, match="holds Python objects"):
        write_npz_frame(str(tmp_path / "x.npz"), {"x": np.array([object()])})
    err = io.StringIO()
    assert run(lambda: convert_pandaset.main([f"--data_root={tmp_path / 'none'}"]), stderr=err) == 2
    assert err.getvalue().startswith("error: PandaSet: data root") and "Expected layout" in err.getvalue()

"""SemanticKITTI reader on small files in the exact native layout."""

import os

import numpy as np
import pytest

from sfpnet_jax.data import BadFrame, DatasetError, SemanticKITTI, get_dataset
from sfpnet_jax.data.semantickitti import SEMANTICKITTI_CLASSES, SEMANTICKITTI_TABLE

C = {n: i for i, n in enumerate(SEMANTICKITTI_CLASSES)}
# hand-picked raw ids -> expected class
RAW_TO_EXPECTED = [
    (0, 255), (1, 255), (10, C["car"]), (252, C["car"]), (11, C["bicycle"]), (13, C["other-vehicle"]),
    (16, C["other-vehicle"]), (257, C["other-vehicle"]), (259, C["other-vehicle"]), (15, C["motorcycle"]),
    (18, C["truck"]), (258, C["truck"]), (30, C["person"]), (254, C["person"]), (31, C["bicyclist"]),
    (253, C["bicyclist"]), (255, C["motorcyclist"]), (40, C["road"]), (60, C["road"]), (44, C["parking"]),
    (48, C["sidewalk"]), (49, C["other-ground"]), (50, C["building"]), (51, C["fence"]), (52, 255),
    (70, C["vegetation"]), (71, C["trunk"]), (72, C["terrain"]), (80, C["pole"]), (81, C["traffic-sign"]),
    (99, 255),
]


def write_scan(root, seq, stem, points, raw=None, scan_dir="velodyne"):
    vd = os.path.join(root, "sequences", seq, scan_dir)
    os.makedirs(vd, exist_ok=True)
    path = os.path.join(vd, stem + ".bin")
    np.asarray(points, np.float32).tofile(path)
    if raw is not None:
        ld = os.path.join(root, "sequences", seq, "labels")
        os.makedirs(ld, exist_ok=True)
        np.asarray(raw, np.uint32).tofile(os.path.join(ld, stem + ".label"))
    return path


def make_root(tmp_path, rng=None):
    rng = rng or np.random.default_rng(0)
    root = str(tmp_path / "kitti")
    raws = np.array([r for r, _ in RAW_TO_EXPECTED], np.uint32)
    frames = {}
    for seq, stem, labelled in [("00", "000000", True), ("00", "000001", True), ("08", "000000", True),
                                ("11", "000000", False)]:
        pts = rng.normal(0, 10, (len(raws) * 2, 4)).astype(np.float32)
        raw = np.concatenate([raws, raws]) | (rng.integers(0, 50, len(raws) * 2).astype(np.uint32) << 16)
        write_scan(root, seq, stem, pts, raw if labelled else None)
        frames[(seq, stem)] = (pts, raw)
    return root, frames


def test_points_labels_mapping(tmp_path):
    root, frames = make_root(tmp_path)
    ds = SemanticKITTI(root, "train")
    assert len(ds) == 2
    assert ds.frame_ids == ["seq00/000000", "seq00/000001"]
    f = ds[0]
    pts, _ = frames[("00", "000000")]
    np.testing.assert_array_equal(f.points, pts)
    assert f.points.dtype == np.float32 and f.points.shape[1] == ds.info.num_input_channels == 4
    expected = np.array([e for _, e in RAW_TO_EXPECTED] * 2, np.int32)
    np.testing.assert_array_equal(f.labels, expected)
    assert f.labels.dtype == np.int32
    assert f.frame_id == "seq00/000000" and f.path.endswith("sequences/00/velodyne/000000.bin")
    assert ds[-1].frame_id == "seq00/000001"
    with pytest.raises(IndexError):
        ds[2]


def test_splits(tmp_path):
    root, _ = make_root(tmp_path)
    val = SemanticKITTI(root, "val")
    assert val.frame_ids == ["seq08/000000"] and val[0].labels is not None
    test = SemanticKITTI(root, "test")
    assert test.frame_ids == ["seq11/000000"] and test[0].labels is None
    allf = SemanticKITTI(root, "all")
    assert allf.frame_ids == ["seq00/000000", "seq00/000001", "seq08/000000"]
    assert set(SemanticKITTI(root, "trainval").frame_ids) == set(allf.frame_ids)
    assert "01" in SemanticKITTI(root, "train").missing_sequences
    with pytest.raises(ValueError, match="unknown split"):
        SemanticKITTI(root, "bogus")
    # registry and passing the 'sequences' folder itself
    ds = get_dataset("semantic_kitti", os.path.join(root, "sequences"), "val")
    assert ds.frame_ids == ["seq08/000000"]


def test_feature_columns(tmp_path):
    root, frames = make_root(tmp_path)
    ds = SemanticKITTI(root, "val", feature_columns=())
    assert ds[0].points.shape[1] == 3 == ds.info.num_input_channels
    assert ds.info.feature_names == ()
    with pytest.raises(ValueError, match="not available"):
        SemanticKITTI(root, "val", feature_columns=("intensity",))


def test_inverse_map_and_submission(tmp_path):
    t = SEMANTICKITTI_TABLE
    inv = t.to_raw(np.arange(19))
    np.testing.assert_array_equal(inv, [10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81])
    np.testing.assert_array_equal(t.to_class(inv), np.arange(19))
    assert t.to_raw(np.array([255]))[0] == 0
    assert len(t.learning_map) == 34 and t.learning_map[252] == 0 and t.learning_map_inv[4] == 20
    root, _ = make_root(tmp_path)
    ds = SemanticKITTI(root, "val")
    f = ds[0]
    pred = np.where(f.labels == 255, 0, f.labels)
    path = ds.write_prediction(str(tmp_path / "sub"), f.frame_id, pred)
    assert path.endswith(os.path.join("sub", "sequences", "08", "predictions", "000000.label"))
    np.testing.assert_array_equal(np.fromfile(path, np.uint32), t.to_raw(pred))


def test_missing_root_shows_layout(tmp_path):
    with pytest.raises(DatasetError) as e:
        SemanticKITTI(str(tmp_path / "nope"), "train")
    msg = str(e.value)
    assert "Expected layout" in msg and "└── sequences/" in msg and "velodyne/" in msg
    (tmp_path / "wrong").mkdir()
    with pytest.raises(DatasetError, match="no 'sequences/' folder") as e:
        SemanticKITTI(str(tmp_path / "wrong"), "train")
    assert "labels/" in str(e.value)
    # the common mistake: passing the parent of 'dataset/'
    write_scan(str(tmp_path / "parent" / "dataset"), "08", "000000", np.zeros((3, 4)), np.zeros(3))
    with pytest.raises(DatasetError, match="Hint: found"):
        SemanticKITTI(str(tmp_path / "parent"), "val")
    # a labelled split whose labels/ folder is missing
    write_scan(str(tmp_path / "nolab"), "08", "000000", np.zeros((3, 4)))
    with pytest.raises(DatasetError, match="needs labels"):
        SemanticKITTI(str(tmp_path / "nolab"), "val")
    # split with no frames at all
    with pytest.raises(DatasetError, match="no frames for split 'train'"):
        SemanticKITTI(str(tmp_path / "nolab"), "train")


def _single(tmp_path, points_bytes=None, points=None, raw=None):
    root = str(tmp_path / "bad")
    path = write_scan(root, "08", "000000", np.zeros((0, 4)) if points is None else points, raw)
    if points_bytes is not None:
        with open(path, "wb") as f:
            f.write(points_bytes)
    return root, path


def test_truncated_bin(tmp_path):
    root, path = _single(tmp_path, points=np.ones((5, 4)), raw=np.full(5, 40))
    with open(path, "ab") as f:
        f.write(b"\0\0\0")  # 83 bytes
    ds = SemanticKITTI(root, "val")
    with pytest.raises(DatasetError, match="truncated") as e:
        ds[0]
    assert path in str(e.value)


def test_label_length_mismatch(tmp_path):
    root, path = _single(tmp_path, points=np.ones((5, 4)), raw=np.full(4, 40))
    with pytest.raises(DatasetError, match="4 labels but its scan .* has 5 points") as e:
        SemanticKITTI(root, "val")[0]
    assert "000000.label" in str(e.value)


def test_unknown_raw_id(tmp_path):
    root, path = _single(tmp_path, points=np.ones((5, 4)), raw=[40, 40, 7, 7, 300 | (3 << 16)])
    with pytest.raises(DatasetError, match=r"unknown raw label id\(s\) 7 \(x2\), 300 \(x1\)") as e:
        SemanticKITTI(root, "val")[0]
    assert "000000.label" in str(e.value)


def test_empty_frame(tmp_path):
    root, path = _single(tmp_path, points=np.zeros((0, 4)), raw=np.zeros(0))
    with pytest.raises(DatasetError, match="empty") as e:
        SemanticKITTI(root, "val")[0]
    assert path in str(e.value)


def test_skip_policy(tmp_path):
    root = str(tmp_path / "skip")
    good = np.ones((4, 4), np.float32)
    write_scan(root, "08", "000000", good, np.full(4, 40))
    write_scan(root, "08", "000001", good, np.full(3, 40))  # length mismatch -> dropped at init
    write_scan(root, "08", "000002", np.zeros((0, 4)), np.zeros(0))  # empty -> dropped at init
    write_scan(root, "08", "000003", good, np.full(4, 7))  # unknown id -> a BadFrame on read
    write_scan(root, "08", "000004", good * 2, np.full(4, 50))
    with pytest.warns(UserWarning, match="skipped 2 bad frame"):
        ds = SemanticKITTI(root, "val", on_bad_frame="skip")
    assert ds.frame_ids == ["seq08/000000", "seq08/000003", "seq08/000004"]
    assert [os.path.basename(p) for p, _ in ds.skipped] == ["000001.label", "000002.bin"]
    bad = ds.read(1)  # bad on read: its own index and file, never the next frame
    assert isinstance(bad, BadFrame) and bad.index == 1 and bad.path.endswith("000003.bin")
    assert "unknown raw label id" in bad.reason
    assert ds.read(2).frame_id == "seq08/000004" and len(ds.skipped) == 2
    with pytest.raises(DatasetError, match="unknown raw label id"):
        ds[1]  # indexing is always frame i or its error
    with pytest.raises(DatasetError):
        SemanticKITTI(root, "val").read(1)  # default policy raises
    with pytest.raises(DatasetError, match="on_bad_frame='ignore'"):
        SemanticKITTI(root, "val", on_bad_frame="ignore")


def test_picklable_for_worker_processes(tmp_path):
    import pickle

    root, _ = make_root(tmp_path)
    ds = SemanticKITTI(root, "train")
    ds2 = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(ds2[1].labels, ds[1].labels)
    assert ds2.frame_ids == ds.frame_ids and ds2.info == ds.info

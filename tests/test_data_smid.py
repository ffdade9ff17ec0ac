"""S.MID reader on small files in the native layout (sequences/NN/hybrid)."""

import os

import numpy as np
import pytest

from sfpnet_jax.data import SMID, DatasetError, get_dataset
from sfpnet_jax.data.smid import SMID_CLASSES, SMID_TABLE

C = {n: i for i, n in enumerate(SMID_CLASSES)}
RAW_TO_EXPECTED = [
    (0, 255), (1, 255), (101, C["knife switch"]), (102, C["main transformer"]), (103, C["arrester"]),
    (104, C["arrester"]), (105, C["knife switch"]), (106, C["voltage transformer"]), (107, C["busbar"]),
    (108, 255), (109, C["switch"]), (110, C["current transformer"]), (111, C["scaffold"]),
    (112, C["support column"]), (116, C["road"]), (117, C["other-ground"]), (118, 255), (119, C["fence"]),
    (120, C["fire shelter"]), (121, C["wall"]), (122, 255), (200, 255), (201, 255), (202, 255), (203, 255),
    (204, C["arrester"]),
]


def write(root, seq, stem, pts, raw=None):
    d = os.path.join(root, "sequences", seq, "hybrid")
    os.makedirs(d, exist_ok=True)
    np.asarray(pts, np.float32).tofile(os.path.join(d, stem + ".bin"))
    if raw is not None:
        ld = os.path.join(root, "sequences", seq, "labels")
        os.makedirs(ld, exist_ok=True)
        np.asarray(raw, np.uint32).tofile(os.path.join(ld, stem + ".label"))
    return os.path.join(d, stem + ".bin")


@pytest.fixture
def root(tmp_path):
    rng = np.random.default_rng(1)
    r = str(tmp_path / "smid")
    raws = np.array([a for a, _ in RAW_TO_EXPECTED], np.uint32)
    for seq in ("01", "02"):
        write(r, seq, "000000", rng.normal(0, 5, (len(raws), 4)), raws | (np.uint32(5) << 16))
    write(r, "03", "000000", rng.normal(0, 5, (7, 4)))
    return r


def test_mapping_and_xyz_only(root):
    ds = SMID(root, "train")
    assert ds.info.num_input_channels == 3 and ds.info.lidar_kind == "hybrid_solid"
    f = ds[0]
    assert f.points.shape == (len(RAW_TO_EXPECTED), 3)
    raw_pts = np.fromfile(os.path.join(root, "sequences", "01", "hybrid", "000000.bin"), np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(f.points, raw_pts[:, :3])
    np.testing.assert_array_equal(f.labels, [e for _, e in RAW_TO_EXPECTED])
    assert SMID(root, "train", feature_columns=("intensity",))[0].points.shape[1] == 4


def test_splits(root):
    assert SMID(root, "train").frame_ids == ["seq01/000000"]
    assert SMID(root, "val").frame_ids == ["seq02/000000"]
    t = get_dataset("s.mid", root, "test")
    assert t.frame_ids == ["seq03/000000"] and t[0].labels is None
    assert SMID(root, "all").frame_ids == ["seq01/000000", "seq02/000000"]


def test_inverse_map():
    raw = SMID_TABLE.to_raw(np.arange(14))
    np.testing.assert_array_equal(raw, [101, 102, 103, 106, 107, 109, 110, 111, 112, 116, 117, 119, 120, 121])
    np.testing.assert_array_equal(SMID_TABLE.to_class(raw), np.arange(14))


def test_errors(tmp_path, root):
    with pytest.raises(DatasetError, match="Expected layout") as e:
        SMID(str(tmp_path / "missing"), "train")
    assert "hybrid/" in str(e.value)
    r = str(tmp_path / "bad")
    write(r, "01", "000000", np.ones((3, 4)), [101, 113, 101])
    with pytest.raises(DatasetError, match=r"unknown raw label id\(s\) 113") as e:
        SMID(r, "train")[0]
    assert "000000.label" in str(e.value)
    p = write(r, "02", "000000", np.ones((3, 4)), [101, 101])
    with pytest.raises(DatasetError, match="2 labels but"):
        SMID(r, "val")[0]
    with open(p, "ab") as f:
        f.write(b"\1")
    with pytest.raises(DatasetError, match="truncated"):
        SMID(r, "val")[0]


def test_predictions_in_the_kitti_layout_with_smid_raw_ids(root, tmp_path):
    """S.MID's layout is SemanticKITTI's (scans under hybrid/): predictions are
    OUT/sequences/NN/predictions/XXXXXX.label, uint32 raw ids of Mid.yaml (issue 38 item 4)."""
    ds = SMID(root, "test")
    pred = np.arange(ds[0].num_points) % 14
    path = ds.write_prediction(str(tmp_path / "out"), ds.frame_ids[0], pred)
    assert path == ds.prediction_path(str(tmp_path / "out"), "seq03/000000")
    assert path.endswith(os.path.join("out", "sequences", "03", "predictions", "000000.label"))
    raw = np.fromfile(path, np.uint32)
    np.testing.assert_array_equal(raw, SMID_TABLE.to_raw(pred))
    np.testing.assert_array_equal(SMID_TABLE.to_class(raw), pred)        # reads back as labels
    assert ds.finish_predictions(str(tmp_path / "out")) == []

"""nuScenes-lidarseg reader on a tiny dataset in the exact devkit layout."""

import json
import os

import numpy as np
import pytest

from sfpnet_jax.data import DatasetError, NuScenes, get_dataset
from sfpnet_jax.data.nuscenes import (
    NUSCENES_CATEGORY_TO_CLASS,
    NUSCENES_CLASSES,
    NUSCENES_MINI_TRAIN,
    NUSCENES_MINI_VAL,
    NUSCENES_VAL_SCENES,
)

# The 32 lidarseg categories in their official index order.
CATEGORIES = list(NUSCENES_CATEGORY_TO_CLASS)
C = {n: i for i, n in enumerate(NUSCENES_CLASSES)}


def tok(*parts):
    return "t" + "_".join(str(p) for p in parts)


def make_nuscenes(root, version, scenes, frames_per_scene=2, labelled=True, perm=None, n_points=40, seed=0):
    """Write tables + files for `scenes`. `perm`: category index permutation."""
    rng = np.random.default_rng(seed)
    vdir = os.path.join(root, version)
    os.makedirs(vdir, exist_ok=True)
    os.makedirs(os.path.join(root, "samples", "LIDAR_TOP"), exist_ok=True)
    idx = list(range(len(CATEGORIES))) if perm is None else [int(p) for p in perm]
    cats = [{"token": tok("cat", i), "name": n, "description": "", "index": idx[i]} for i, n in enumerate(CATEGORIES)]
    scene_rows, sample_rows, sd_rows, ls_rows = [], [], [], []
    truth = {}
    for si, name in enumerate(scenes):
        st = tok("scene", name)
        samples = [tok("sample", name, k) for k in range(frames_per_scene)]
        scene_rows.append({"token": st, "log_token": "log", "nbr_samples": frames_per_scene,
                           "first_sample_token": samples[0], "last_sample_token": samples[-1],
                           "name": name, "description": ""})
        for k, s in enumerate(samples):
            ts = 1_500_000_000_000_000 + si * 1000_000 + k * 500_000
            sample_rows.append({"token": s, "timestamp": ts, "prev": "", "next": "", "scene_token": st})
            sd = tok("sd", name, k)
            fn = f"samples/LIDAR_TOP/n008-2018__LIDAR_TOP__{ts}.pcd.bin"
            sd_rows.append({"token": sd, "sample_token": s, "ego_pose_token": "e", "calibrated_sensor_token": "c",
                            "timestamp": ts, "fileformat": "pcd", "is_key_frame": True, "height": 0, "width": 0,
                            "filename": fn, "prev": "", "next": ""})
            # distractors: a camera key frame and a non-key lidar sweep
            sd_rows.append({"token": tok("cam", name, k), "sample_token": s, "timestamp": ts, "is_key_frame": True,
                            "filename": f"samples/CAM_FRONT/x{ts}.jpg", "fileformat": "jpg"})
            sd_rows.append({"token": tok("sweep", name, k), "sample_token": s, "timestamp": ts + 50_000,
                            "is_key_frame": False, "filename": f"sweeps/LIDAR_TOP/x{ts}.pcd.bin",
                            "fileformat": "pcd"})
            pts = rng.normal(0, 10, (n_points, 5)).astype(np.float32)
            pts[:, 3] = rng.uniform(0, 255, n_points)
            pts[:, 4] = rng.integers(0, 32, n_points)
            pts.tofile(os.path.join(root, fn))
            cat_ids = rng.integers(0, len(CATEGORIES), n_points)
            truth[sd] = (pts, cat_ids)
            if labelled:
                lt = tok("ls", name, k)
                lfn = f"lidarseg/{version}/{lt}_lidarseg.bin"
                os.makedirs(os.path.join(root, "lidarseg", version), exist_ok=True)
                np.array([idx[c] for c in cat_ids], np.uint8).tofile(os.path.join(root, lfn))
                ls_rows.append({"token": lt, "sample_data_token": sd, "filename": lfn})
    tables = {"scene": scene_rows, "sample": sample_rows, "sample_data": sd_rows}
    if labelled:
        tables.update(lidarseg=ls_rows, category=cats)
    else:
        tables["category"] = [{k: v for k, v in c.items() if k != "index"} for c in cats]
    for k, v in tables.items():
        with open(os.path.join(vdir, k + ".json"), "w") as f:
            json.dump(v, f)
    return truth


def expected_labels(cat_ids):
    out = []
    for c in cat_ids:
        cls = NUSCENES_CATEGORY_TO_CLASS[CATEGORIES[c]]
        out.append(255 if cls is None else C[cls])
    return np.array(out, np.int32)


@pytest.fixture(autouse=True)
def _cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("SFPNET_JAX_CACHE_DIR", str(tmp_path / "cache"))


def test_val_split_list():
    assert len(NUSCENES_VAL_SCENES) == 150 == len(set(NUSCENES_VAL_SCENES))
    assert set(NUSCENES_MINI_VAL) <= set(NUSCENES_VAL_SCENES)
    assert len(NUSCENES_MINI_TRAIN) == 8 and len(CATEGORIES) == 32


def test_trainval_points_labels_splits(tmp_path):
    root = str(tmp_path / "nus")
    truth = make_nuscenes(root, "v1.0-trainval", ["scene-0001", "scene-0003", "scene-0061"])
    tr = NuScenes(root, "train", cache_index=False)
    assert tr.version == "v1.0-trainval"
    assert [fid.split("/")[0] for fid in tr.frame_ids] == ["scene-0001"] * 2 + ["scene-0061"] * 2
    va = NuScenes(root, "val", cache_index=False)
    assert [fid.split("/")[0] for fid in va.frame_ids] == ["scene-0003"] * 2
    assert len(get_dataset("nuscenes", root, "all", cache_index=False)) == 6
    f = va[1]
    sd = f.frame_id.split("/")[1]
    pts, cats = truth[sd]
    assert sd == va.sample_data_tokens[1]
    np.testing.assert_array_equal(f.points, pts[:, :4])
    np.testing.assert_array_equal(f.labels, expected_labels(cats))
    assert f.path.endswith(".pcd.bin") and "samples/LIDAR_TOP" in f.path
    # feature options
    g = NuScenes(root, "val", feature_columns=("intensity", "ring"), intensity_scale=1 / 255, cache_index=False)[1]
    np.testing.assert_allclose(g.points[:, 3], pts[:, 3] / 255, rtol=1e-6)
    np.testing.assert_array_equal(g.points[:, 4], pts[:, 4])
    with pytest.raises(ValueError, match="needs version v1.0-test"):
        NuScenes(root, "test", version="v1.0-trainval", cache_index=False)


def test_mapping_by_name_not_position(tmp_path):
    root = str(tmp_path / "nus")
    perm = np.random.default_rng(3).permutation(32)
    truth = make_nuscenes(root, "v1.0-trainval", ["scene-0003"], frames_per_scene=1, perm=perm, n_points=300)
    ds = NuScenes(root, "val", cache_index=False)
    f = ds[0]
    np.testing.assert_array_equal(f.labels, expected_labels(truth[f.frame_id.split("/")[1]][1]))
    t = ds.label_table
    # hand-picked categories
    for name, cls in [("vehicle.car", "car"), ("human.pedestrian.adult", "pedestrian"),
                      ("human.pedestrian.police_officer", "pedestrian"), ("vehicle.bus.bendy", "bus"),
                      ("vehicle.bus.rigid", "bus"), ("flat.driveable_surface", "driveable_surface"),
                      ("movable_object.trafficcone", "traffic_cone"), ("static.manmade", "manmade")]:
        raw = perm[CATEGORIES.index(name)]
        assert t.to_class(np.array([raw]))[0] == C[cls], name
    for name in ("noise", "animal", "vehicle.ego", "static.other", "vehicle.emergency.police",
                 "human.pedestrian.stroller", "movable_object.debris"):
        assert t.to_class(np.array([perm[CATEGORIES.index(name)]]))[0] == 255, name
    assert t.to_raw(np.array([C["pedestrian"]]))[0] == perm[CATEGORIES.index("human.pedestrian.adult")]


def test_mini_and_test_versions(tmp_path):
    root = str(tmp_path / "nus")
    make_nuscenes(root, "v1.0-mini", ["scene-0061", "scene-0103", "scene-0553"], frames_per_scene=1)
    assert [f.split("/")[0] for f in NuScenes(root, "mini_train", cache_index=False).frame_ids] == \
        ["scene-0061", "scene-0553"]
    assert [f.split("/")[0] for f in NuScenes(root, "val", cache_index=False).frame_ids] == ["scene-0103"]
    make_nuscenes(root, "v1.0-test", ["scene-0077"], frames_per_scene=2, labelled=False, seed=1)
    t = NuScenes(root, "test", cache_index=False)
    assert t.version == "v1.0-test" and len(t) == 2 and t[0].labels is None and t[0].points.shape == (40, 4)
    with pytest.raises(ValueError, match="unknown split"):
        NuScenes(root, "mini_val", version="v1.0-test", cache_index=False)


def test_index_cache(tmp_path):
    root = str(tmp_path / "nus")
    make_nuscenes(root, "v1.0-trainval", ["scene-0001", "scene-0003"], frames_per_scene=1)
    a = NuScenes(root, "train")
    files = list((tmp_path / "cache" / "nuscenes_index").glob("*.json"))
    assert len(files) == 1
    b = NuScenes(root, "train")
    assert a.frame_ids == b.frame_ids
    np.testing.assert_array_equal(a[0].labels, b[0].labels)


def test_layout_errors(tmp_path):
    with pytest.raises(DatasetError, match="Expected layout") as e:
        NuScenes(str(tmp_path / "nope"), "train")
    assert "lidarseg.json" in str(e.value) and "LIDAR_TOP" in str(e.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no version folder") as e:
        NuScenes(str(tmp_path / "empty"), "train")
    assert "v1.0-trainval" in str(e.value)
    root = str(tmp_path / "nus")
    make_nuscenes(root, "v1.0-trainval", ["scene-0001"], frames_per_scene=1)
    os.remove(os.path.join(root, "v1.0-trainval", "lidarseg.json"))
    with pytest.raises(DatasetError, match="missing table .*lidarseg.json"):
        NuScenes(root, "train", cache_index=False)


def _one_frame(tmp_path, **kw):
    root = str(tmp_path / "nus1")
    make_nuscenes(root, "v1.0-trainval", ["scene-0001"], frames_per_scene=1, **kw)
    ds = NuScenes(root, "train", cache_index=False)
    return root, ds, ds._items[0]


def test_bad_frames(tmp_path):
    root, ds, (_, _, scan, lab) = _one_frame(tmp_path)
    with open(scan, "ab") as f:
        f.write(b"\0" * 7)
    with pytest.raises(DatasetError, match="truncated") as e:
        ds[0]
    assert scan in str(e.value)
    np.zeros((40, 5), np.float32).tofile(scan)
    np.zeros(39, np.uint8).tofile(lab)
    with pytest.raises(DatasetError, match="39 labels but its scan") as e:
        ds[0]
    assert lab in str(e.value)
    np.full(40, 40, np.uint8).tofile(lab)
    with pytest.raises(DatasetError, match=r"unknown raw label id\(s\) 40") as e:
        ds[0]
    assert lab in str(e.value)
    open(scan, "wb").close()
    with pytest.raises(DatasetError, match="empty"):
        ds[0]
    with pytest.warns(UserWarning), pytest.raises(DatasetError, match="every frame is bad"):
        NuScenes(root, "all", cache_index=False, on_bad_frame="skip")


def test_bad_category_tables(tmp_path):
    root = str(tmp_path / "nus")
    make_nuscenes(root, "v1.0-trainval", ["scene-0001"], frames_per_scene=1)
    cpath = os.path.join(root, "v1.0-trainval", "category.json")
    cats = json.load(open(cpath))
    json.dump([{k: v for k, v in c.items() if k != "index"} for c in cats], open(cpath, "w"))
    with pytest.raises(DatasetError, match="no 'index' field"):
        NuScenes(root, "train", cache_index=False)
    cats[5]["name"] = "vehicle.hovercraft"
    json.dump(cats, open(cpath, "w"))
    with pytest.raises(DatasetError, match="unknown lidarseg category 'vehicle.hovercraft'"):
        NuScenes(root, "train", cache_index=False)


def test_predictions_in_the_lidarseg_challenge_layout(tmp_path):
    """nuScenes predictions: OUT/lidarseg/<split>/<sample_data token>_lidarseg.bin, uint8 class
    index 1..16 per point in scan order, and OUT/<split>/submission.json (issue 38 item 4)."""
    root = str(tmp_path / "nus")
    make_nuscenes(root, "v1.0-test", ["scene-0077"], frames_per_scene=2, labelled=False, seed=1)
    ds = NuScenes(root, "test", cache_index=False)
    out = str(tmp_path / "pred")
    pred = np.arange(ds[1].num_points) % len(NUSCENES_CLASSES)
    path = ds.write_prediction(out, ds.frame_ids[1], pred)
    token = ds.sample_data_tokens[1]
    assert path == os.path.join(out, "lidarseg", "test", f"{token}_lidarseg.bin")
    got = np.fromfile(path, np.uint8)
    assert got.shape == (ds[1].num_points,) and got.min() >= 1 and got.max() <= 16
    np.testing.assert_array_equal(got, pred + 1)
    assert [NUSCENES_CLASSES[i - 1] for i in got[:3]] == ["barrier", "bicycle", "bus"]
    (meta,) = ds.finish_predictions(out)
    assert meta == os.path.join(out, "test", "submission.json")
    assert json.load(open(meta))["meta"]["use_lidar"] is True
    with pytest.raises(DatasetError, match="outside"):
        ds.write_prediction(out, ds.frame_ids[1], pred + 16)

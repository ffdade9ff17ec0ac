"""Simulator (patterns, determinism, class mix, timing) and synthetic datasets."""

import os
import time

import numpy as np
import pytest

from sfpnet_jax.data import SemanticKITTI, SyntheticDataset, get_dataset, simulate_frame, write_synthetic
from sfpnet_jax.data import synthetic as synth
from sfpnet_jax.data.simulator import LIDARS, SYNTHETIC_CLASSES, SYNTHETIC_TABLE, simulate_scan
from sfpnet_jax.data.simulator.patterns import hybrid_dirs


def angles(xyz):
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    return az, el, np.linalg.norm(xyz, axis=1)


@pytest.fixture(scope="module")
def frames():
    out, times = {}, {}
    for lidar in LIDARS:
        ts = []
        for seed in (0, 1):
            t0 = time.perf_counter()
            out[(lidar, seed)] = simulate_frame(lidar, seed)
            ts.append(time.perf_counter() - t0)
        times[lidar] = ts
    print("\nsimulator seconds/frame:", {k: [round(t, 3) for t in v] for k, v in times.items()},
          "points:", {k: v.num_points for k, v in out.items()})
    return out


def test_determinism(frames):
    a, b = simulate_frame("spinning", 0), frames[("spinning", 0)]
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert not np.array_equal(frames[("spinning", 1)].points[:100], b.points[:100])
    s1, s2 = simulate_scan("solid_state", 7, "industrial", 3), simulate_scan("solid_state", 7, "industrial", 3)
    np.testing.assert_array_equal(s1.raw_labels, s2.raw_labels)


def test_spinning_pattern(frames):
    f = frames[("spinning", 0)]
    assert 25_000 <= f.num_points <= 35_200
    az, el, r = angles(f.xyz)
    assert el.min() >= -30.67 - 0.05 and el.max() <= 10.67 + 0.05
    assert np.histogram(az, bins=36, range=(-180, 180))[0].min() > 0  # full 360
    assert r.max() <= LIDARS["spinning"].max_range + 0.2
    assert f.points.dtype == np.float32 and f.points.shape[1] == 4
    assert 0.0 <= f.points[:, 3].min() and f.points[:, 3].max() <= 1.0


def test_solid_state_pattern(frames):
    f = frames[("solid_state", 0)]
    az, el, _ = angles(f.xyz)
    assert f.num_points > 15_000
    assert np.abs(az).max() <= 30.0 + 0.05 and np.abs(el).max() <= 10.0 + 0.05
    assert np.abs(az).max() > 29.0 and el.max() > 9.0  # fills its FOV


def test_hybrid_pattern(frames):
    f = frames[("hybrid_solid", 0)]
    az, el, _ = angles(f.xyz)
    assert el.min() >= -7.0 - 0.05 and el.max() <= 52.0 + 0.05
    assert np.histogram(az, bins=8, range=(-180, 180))[0].min() > 0
    spec = LIDARS["hybrid_solid"]
    d0, d1 = hybrid_dirs(spec, 0.0, 0), hybrid_dirs(spec, 0.0, 1)
    assert not np.allclose(d0, d1, atol=1e-3)
    # non-repetitive: frame 1's directions are not a permutation of frame 0's
    q0 = {tuple(v) for v in np.round(d0, 4)}
    assert np.mean([tuple(v) in q0 for v in np.round(d1, 4)]) < 0.05
    g0, g1 = simulate_frame("hybrid_solid", 3, frame_index=0), simulate_frame("hybrid_solid", 3, frame_index=1)
    assert g0.num_points != g1.num_points or not np.allclose(g0.points, g1.points)


def test_class_mix_long_tail(frames):
    labels = np.concatenate([frames[("spinning", s)].labels for s in (0, 1)])
    counts = np.bincount(labels[labels != 255], minlength=len(SYNTHETIC_CLASSES))
    single = np.bincount(frames[("spinning", 0)].labels[frames[("spinning", 0)].labels != 255],
                         minlength=len(SYNTHETIC_CLASSES))
    print("class histogram (2 spinning frames):", dict(zip(SYNTHETIC_CLASSES, counts.tolist())))
    assert (single > 0).sum() >= 8
    C = {n: i for i, n in enumerate(SYNTHETIC_CLASSES)}
    big = counts[C["road"]] + counts[C["building"]] + counts[C["vegetation"]] + counts[C["sidewalk"]] + \
        counts[C["terrain"]]
    assert big > 0.6 * counts.sum()
    assert counts[C["person"]] < 0.02 * counts.sum() and counts[C["traffic-sign"]] < 0.02 * counts.sum()
    assert (labels == 255).sum() > 0  # spurious returns are ignored


def test_industrial_scene():
    f = simulate_frame("hybrid_solid", 0, "industrial")
    assert f.num_points > 1000
    assert set(np.unique(f.labels)) >= {SYNTHETIC_CLASSES.index("pole"), SYNTHETIC_CLASSES.index("fence")}
    with pytest.raises(ValueError, match="unknown scene"):
        simulate_frame("spinning", 0, "moon")
    with pytest.raises(ValueError, match="unknown lidar"):
        simulate_frame("flash", 0)


def test_make_synthetic_round_trip(tmp_path):
    from experiments import make_synthetic

    out = str(tmp_path / "synth")
    assert make_synthetic.main(["--lidar=solid_state", "--frames", "5", "--out", out, "--seed", "3",
                                "--test_frames", "1", "--quiet"]) == 0
    for split, n in (("train", 4), ("val", 1), ("test", 1)):
        ds = get_dataset("synthetic", out, split)
        assert len(ds) == n and ds.info.lidar_kind == "solid_state"
    ds = SyntheticDataset(out, split="train")
    f = ds[2]
    scan = simulate_scan("solid_state", synth._frame_seed(3, 0, 2), "street", 0)
    np.testing.assert_array_equal(f.points, scan.points)
    np.testing.assert_array_equal(f.labels, scan.labels)
    assert f.frame_id == "seq00/000002"
    # the same files read through the SemanticKITTI table (raw ids are KITTI's)
    k = SemanticKITTI(out, "all")
    assert len(k) == 6
    kl = k[2].labels
    names = np.array(SYNTHETIC_CLASSES + ("ignore",))[np.where(f.labels == 255, len(SYNTHETIC_CLASSES), f.labels)]
    from sfpnet_jax.data.semantickitti import SEMANTICKITTI_CLASSES

    knames = np.array(SEMANTICKITTI_CLASSES + ("ignore",))[np.where(kl == 255, 19, kl)]
    np.testing.assert_array_equal(names, knames)  # same class names for the shared classes
    with pytest.raises(FileExistsError):
        make_synthetic.main(["--frames", "2", "--out", out, "--quiet"])
    with pytest.raises(ValueError, match="holds lidar='solid_state'"):
        SyntheticDataset(out, lidar="spinning")


def test_cache_generation_is_atomic(tmp_path, monkeypatch):
    monkeypatch.setenv("SFPNET_JAX_CACHE_DIR", str(tmp_path / "cache"))
    expected = tmp_path / "cache" / "synthetic" / "hybrid_solid_3_0"
    real = synth.simulate_scan
    calls = {"n": 0}

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(synth, "simulate_scan", flaky)
    with pytest.raises(KeyboardInterrupt):
        SyntheticDataset(lidar="hybrid_solid", num_frames=3)
    assert not expected.exists()
    assert os.listdir(expected.parent) == []  # no half-written temp dir left
    monkeypatch.setattr(synth, "simulate_scan", real)
    ds = SyntheticDataset(lidar="hybrid_solid", num_frames=3, split="val")
    assert ds.root == str(expected) and len(ds) == 1
    meta_path = expected / synth.META_NAME
    mtime = meta_path.stat().st_mtime_ns
    assert len(SyntheticDataset(lidar="hybrid_solid", num_frames=3)) == 2
    assert meta_path.stat().st_mtime_ns == mtime  # reused, not regenerated
    # a cache from another simulator version is regenerated in place
    monkeypatch.setattr(synth, "SIMULATOR_VERSION", synth.SIMULATOR_VERSION + 1)
    SyntheticDataset(lidar="hybrid_solid", num_frames=3)
    assert meta_path.stat().st_mtime_ns != mtime
    assert sorted(os.listdir(expected.parent)) == ["hybrid_solid_3_0"]


def test_label_table_roundtrip():
    t = synth.LabelTable.from_json(SYNTHETIC_TABLE.to_json())
    assert t.class_names == SYNTHETIC_TABLE.class_names
    assert t.learning_map == SYNTHETIC_TABLE.learning_map
    assert t.learning_map[60] == SYNTHETIC_CLASSES.index("road")  # lane marking -> road


def test_predictions_in_the_kitti_layout(tmp_path):
    """Synthetic predictions: OUT/sequences/NN/predictions/XXXXXX.label, uint32 raw ids of the
    set's own table (issue 38 item 4)."""
    out = str(tmp_path / "synth")
    write_synthetic(out, lidar="spinning", num_frames=2, seed=1)
    ds = SyntheticDataset(out, split="val")
    f = ds[0]
    pred = np.where(f.labels == 255, 0, f.labels)
    path = ds.write_prediction(str(tmp_path / "pred"), f.frame_id, pred)
    assert path.endswith(os.path.join("pred", "sequences", "01", "predictions", "000000.label"))
    np.testing.assert_array_equal(ds.label_table.to_class(np.fromfile(path, np.uint32)), pred)

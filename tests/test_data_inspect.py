"""experiments.inspect_data: statistics and BEV rendering; voxel counting."""

import os
import subprocess
import sys

import numpy as np

from sfpnet_jax.data import count_voxels, get_info, simulate_frame, synthetic_info
from sfpnet_jax.data.render import render_bev

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_count_voxels_matches_brute_force():
    rng = np.random.default_rng(0)
    xyz = rng.normal(0, 3, (5000, 3)).astype(np.float32)
    for vs in (0.05, 0.5, 2.0):
        brute = len({tuple(c) for c in np.floor(xyz.astype(np.float64) / vs).astype(int)})
        assert count_voxels(xyz, vs) == brute
    assert count_voxels(np.zeros((0, 3)), 0.1) == 0
    # duplicates collapse, negative coordinates work
    assert count_voxels(np.array([[-0.01, 0, 0], [-0.02, 0.01, 0.01], [0.01, 0, 0]]), 0.1) == 2


def test_render_png(tmp_path):
    f = simulate_frame("spinning", 0)
    p = render_bev(f, synthetic_info("spinning"), str(tmp_path / "a" / "bev.png"))
    data = open(p, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_inspect_main_and_render(tmp_path, capsys):
    from experiments import inspect_data, make_synthetic

    root = str(tmp_path / "synth")
    make_synthetic.main(["--frames", "3", "--out", root, "--quiet"])
    png = str(tmp_path / "frame.png")
    assert inspect_data.main(["--data_root", root, "--split", "train", "--voxel_size", "0.1",
                              "--render", png, "--frame", "1"]) == 0
    out = capsys.readouterr().out
    assert "frames: 2" in out and "voxels per frame at 0.1 m" in out and "building" in out
    assert "rendered seq00/000001" in out
    assert os.path.getsize(png) > 10_000
    # SemanticKITTI reader on the same root, stats over a subset
    assert inspect_data.main(["--dataset", "semantickitti", "--data_root", root, "--split", "all",
                              "--max_frames", "2"]) == 0
    out = capsys.readouterr().out
    assert "frames: 3  (statistics over 2" in out and "traffic-sign" in out


def test_inspect_subprocess_default_synthetic(tmp_path):
    env = dict(os.environ, SFPNET_JAX_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=REPO)
    png = str(tmp_path / "bev.png")
    r = subprocess.run([sys.executable, "-m", "experiments.inspect_data", "--num_frames", "2",
                        "--lidar", "hybrid_solid", "--render", png],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "lidar hybrid_solid" in r.stdout and "per-class points" in r.stdout
    assert os.path.getsize(png) > 5_000
    assert os.path.isdir(tmp_path / "cache" / "synthetic" / "hybrid_solid_2_0")


def test_get_info():
    assert get_info("semantickitti").num_classes == 19
    assert get_info("nuscenes").num_classes == 16
    assert get_info("pandaset").num_classes == 13
    i = get_info("s.mid")
    assert i.num_classes == 14 and i.num_input_channels == 3 and i.ignore_label == 255
    assert get_info("semantickitti", feature_columns=()).num_input_channels == 3
    assert get_info("synthetic", lidar="solid_state").lidar_kind == "solid_state"
    for name in ("semantickitti", "nuscenes", "pandaset", "smid", "synthetic"):
        info = get_info(name)
        assert len(info.palette) == info.num_classes


def test_inspect_reports_nonfinite_points(tmp_path, capsys):
    from experiments import inspect_data, make_synthetic

    root = tmp_path / "synth"
    make_synthetic.main(["--frames", "3", "--out", str(root), "--quiet"])
    scan = sorted((root / "sequences" / "00" / "velodyne").glob("*.bin"))[1]
    pts = np.fromfile(scan, np.float32).reshape(-1, 4)
    pts[:3, 0] = np.nan
    pts[5, 3] = np.inf
    pts.tofile(scan)
    capsys.readouterr()
    assert inspect_data.main(["--data_root", str(root), "--split", "train", "--voxel_size", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "NaN/inf points: 4 in 1 of 2 frames" in out, out
    assert f"{scan}: 4 points (3 in xyz)" in out        # the frame's file
    assert "skipped 0 bad frames" in out

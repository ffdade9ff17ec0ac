"""Exports from points (``tables="points"``): one program from padded raw points to per-point
labels (voxelization and neighbour tables inside); the runtime only checks and pads, and the
labels are the host-table export's on every point."""

import json

import numpy as np
import pytest

from sfpnet_jax.deploy import Segmenter, export as ex, host
from sfpnet_jax.deploy.runtime import SkippedFrame
from sfpnet_jax.errors import UserInputError
from sfpnet_jax.train.state import init_variables
from tests.test_deploy import LARGE_FRAMES, RANGE, SMALL_FRAMES, VOXEL, _randomized
from tests.test_onnx_export import TINY

TILE = 32


def _export(out, tables, variables, *, formats=("jax",), ratios=None):
    layout = ex.layout_of(TINY, TILE)
    scanned = [host.prepare(f, layout, voxel_size=VOXEL, point_range=RANGE)
               for f in SMALL_FRAMES + LARGE_FRAMES]
    caps = [max(p.voxels[0] for p in scanned[:2]) + 64, max(p.voxels[0] for p in scanned[2:]) + 256]
    return ex.export_model(out, TINY, variables, scanned=[] if ratios else scanned, voxel_size=VOXEL,
                           point_range=RANGE, class_names=[f"c{i}" for i in range(TINY.classes)],
                           tile=TILE, capacities=caps, platforms=("cpu",), formats=formats,
                           ratios=ratios, tables=tables, log=lambda *_: None)


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    variables = _randomized(init_variables(TINY, 0))
    out = {}
    for tables in ("host", "points"):
        d = tmp_path_factory.mktemp(f"export-{tables}")
        _export(d, tables, variables)
        out[tables] = Segmenter.load(d)
    return out


def test_export_from_points_gives_the_host_exports_labels(both):
    seg_h, seg_p = both["host"], both["points"]
    assert seg_p.tables == "points"
    meta = json.loads((seg_p.root / "meta.json").read_text())
    assert meta["input_names"] == ["points", "num_points"]
    assert meta["outputs"][-1].startswith("point_voxel")
    frames = SMALL_FRAMES + LARGE_FRAMES
    for i, points in enumerate(frames):
        prep_h, bucket_h, _ = seg_h.prepare(points, f"f{i}")
        prep, bucket, inputs = seg_p.prepare(points, f"f{i}")
        assert [x.shape for x in inputs] == [(bucket.points, 4), ()]       # padded points only
        logits, labels, needs, point_voxel = (np.asarray(x) for x in seg_p.run(bucket, inputs))
        if bucket.name == bucket_h.name:
            # the program's counts are the host tables' own; its voxels are the host voxelizer's
            assert needs[:TINY.num_levels].tolist() == list(prep_h.voxels)
            assert needs[TINY.num_levels:-2].tolist() == list(prep_h.tiles)
            assert needs[-2:].tolist() == [1, 0]
            v = host.prepare_points(points, seg_h.layout, voxel_size=VOXEL, point_range=RANGE)
            np.testing.assert_array_equal(point_voxel[:len(points)], v.inverse)
        lab_h, prob_h = seg_h.segment(points, return_probs=True)
        lab_p, prob_p = seg_p.segment(points, return_probs=True)
        np.testing.assert_array_equal(lab_p, lab_h)                       # every point
        np.testing.assert_allclose(prob_p, prob_h, atol=1e-6)
    streamed = list(seg_p.segment_stream(frames))
    for a, points in zip(streamed, frames):
        np.testing.assert_array_equal(a, seg_h.segment(points))


def test_frame_with_more_voxels_than_its_bucket_runs_in_the_next(both, tmp_path):
    """The runtime picks a bucket by the points alone; a frame whose voxels overflow it (the
    program counts them) runs again in the next bucket; one that fits no bucket is an error
    naming it, or a skipped frame in a stream. Nothing is truncated."""
    seg = both["points"]
    small, large = sorted(seg.buckets, key=lambda b: b.voxels[0])
    rng = np.random.default_rng(0)
    # few points per voxel: the points fit the small bucket, the voxels do not
    n = min(small.points, small.voxels[0] + 40)
    sparse = np.c_[rng.uniform(-19, 19, (n, 3)), rng.uniform(0, 1, n)].astype(np.float32)
    sparse[:, 2] = rng.uniform(-2.9, 4.9, n)
    prep, bucket, inputs = seg.prepare(sparse, "sparse")
    assert bucket.name == small.name
    needs = np.asarray(seg.run(bucket, inputs)[2])
    assert needs[0] > small.voxels[0]
    assert "voxels at level 0" in host.needs_overflow(needs, small, seg.layout, n)
    labels = seg.segment(sparse, name="sparse")
    want = np.asarray(seg.run(large, host.pack_points(prep, large))[1])[:n]
    np.testing.assert_array_equal(labels, want)
    np.testing.assert_array_equal(labels, both["host"].segment(sparse))
    many = np.c_[rng.uniform(-19, 19, (large.points + 1, 3)), np.ones(large.points + 1)].astype(np.float32)
    with pytest.raises(UserInputError, match="many: frame of .* points does not fit"):
        seg.segment(many, name="many")
    out = list(seg.segment_stream([("many", many), ("sparse", sparse)], on_bad_frame="skip"))
    assert isinstance(out[0], SkippedFrame) and out[0].name == "many"
    np.testing.assert_array_equal(out[1], labels)


def test_bad_points_are_refused_before_the_program(both):
    seg = both["points"]
    bad = SMALL_FRAMES[0].copy()
    bad[3, 1] = np.nan
    with pytest.raises(UserInputError, match="f7: 1 point.* NaN"):
        seg.segment(bad, name="f7")
    with pytest.raises(UserInputError, match="channels"):
        seg.segment(SMALL_FRAMES[0][:, :3], name="f8")


@pytest.mark.onnx
def test_onnx_from_points_equals_its_jax_program(tmp_path):
    """The whole program from points as one ONNX model (the float64 voxelizer and the float32
    network joined): onnxruntime's voxels and counts are the jax program's, its labels the
    host-table export's."""
    from tests.test_onnx_export import _extra

    _extra()
    variables = _randomized(init_variables(TINY, 0))
    _export(tmp_path / "p", "points", variables, formats=("jax", "onnx"))
    meta = json.loads((tmp_path / "p" / "meta.json").read_text())
    assert meta["onnx_inputs"] == ["points", "num_points"]
    jax_p = Segmenter.load(tmp_path / "p")
    ort_p = Segmenter.load(tmp_path / "p", backend="onnxruntime", threads=1)
    seg_h = Segmenter.load(_export(tmp_path / "h", "host", variables) and tmp_path / "h")
    for i, points in enumerate(SMALL_FRAMES + LARGE_FRAMES[:1]):
        prep, bucket, inputs = jax_p.prepare(points, f"f{i}")
        want = [np.asarray(x) for x in jax_p.run(bucket, inputs)]
        got = ort_p.run(bucket, inputs)
        np.testing.assert_array_equal(got[2], want[2])                  # needs
        np.testing.assert_array_equal(got[3], want[3])                  # point_voxel
        nv = int(want[2][0])
        rel = np.abs(got[0][:nv] - want[0][:nv]).max() / np.abs(want[0][:nv]).max()
        assert rel <= 1e-4, rel
        np.testing.assert_array_equal(ort_p.segment(points), seg_h.segment(points))

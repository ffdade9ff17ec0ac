"""Exports with device tables (``tables="device"``): the program builds its neighbour tables
from padded voxels, and gives what the host-table export gives on every frame and bucket."""

import json

import numpy as np
import pytest

from sfpnet_jax.deploy import Segmenter, export as ex, host
from sfpnet_jax.deploy.runtime import SkippedFrame
from sfpnet_jax.errors import UserInputError
from tests.test_deploy import CFG, LARGE_FRAMES, SMALL_FRAMES, TILE, _export_kwargs, _randomized
from sfpnet_jax.train.state import init_variables

FRAMES = SMALL_FRAMES + LARGE_FRAMES


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    """The same model exported with host and with device tables (the same buckets)."""
    variables = _randomized(init_variables(CFG, 0))
    out = {}
    for tables in ("host", "device"):
        d = tmp_path_factory.mktemp(f"export-{tables}")
        ex.export_model(d, CFG, variables, platforms=("cpu",), tables=tables, **_export_kwargs())
        out[tables] = Segmenter.load(d)
    return out


@pytest.mark.slow      # two exports and four bucket compiles: ~7 minutes on 2 busy cores
def test_device_tables_export_gives_the_host_exports_outputs(both):
    seg_h, seg_d = both["host"], both["device"]
    assert seg_d.tables == "device" and seg_h.tables == "host"
    meta = json.loads((seg_d.root / "meta.json").read_text())
    assert meta["input_names"] == ["coords", "num_voxels", "feats", "xyz", "point_voxel"]
    used = set()
    for i, points in enumerate(FRAMES):
        ph, bh, ih = seg_h.prepare(points, f"f{i}")
        pd, bd, idv = seg_d.prepare(points, f"f{i}")
        assert bh.name == bd.name                # the same bucket, so the same capacities
        used.add(bd.name)
        lh, labh = (np.asarray(x) for x in seg_h.run(bh, ih))
        ld, labd, needs = (np.asarray(x) for x in seg_d.run(bd, idv))
        # the device program's logits are in the voxelizer's row order, the host's sorted
        n = ph.voxels[0]
        order = np.lexsort((pd.coords[:, 2], pd.coords[:, 1], pd.coords[:, 0]))
        np.testing.assert_allclose(ld[:n][order], lh[:n], rtol=0, atol=1e-6 * np.abs(lh).max())
        np.testing.assert_array_equal(labd, labh)                      # every point, padding too
        # the program's counts are the host tables' own
        assert needs[:CFG.num_levels].tolist() == list(ph.voxels)
        assert needs[CFG.num_levels:-2].tolist() == list(ph.tiles)
        assert needs[-2:].tolist() == [1, 0]
    assert used == {b.name for b in seg_d.buckets}
    for points in FRAMES[:2]:
        lab_h, prob_h = seg_h.segment(points, return_probs=True)
        lab_d, prob_d = seg_d.segment(points, return_probs=True)
        np.testing.assert_array_equal(lab_d, lab_h)
        np.testing.assert_allclose(prob_d, prob_h, atol=1e-6)
    streamed = list(seg_d.segment_stream(FRAMES))
    for a, points in zip(streamed, FRAMES):
        np.testing.assert_array_equal(a, seg_h.segment(points))


@pytest.mark.slow
def test_overflowing_rulebooks_run_in_the_next_bucket(tmp_path):
    """A frame whose level-0 voxels fit the small bucket but whose rulebooks do not: the program
    reports it and the runtime runs the next bucket (never truncated); a frame that fits no
    bucket is an error naming it, or a skipped frame in a stream."""
    variables = init_variables(CFG, 0)
    layout = ex.layout_of(CFG, TILE)
    kw = _export_kwargs()
    scanned = kw.pop("scanned")
    caps = kw.pop("capacities")
    small = max(p.voxels[0] for p in scanned[:2])
    # tiles per voxel: those of the small frames for the large bucket, a tenth of them for the small
    ratios = host.BucketRatios(voxels=tuple(v / small for v in scanned[0].voxels),
                               tiles=tuple(1.2 * t / small for t in scanned[0].tiles), points=8.0)
    kw.update(scanned=[], capacities=caps, ratios=ratios)
    ex.export_model(tmp_path / "e", CFG, variables, platforms=("cpu",), tables="device", **kw)
    seg = Segmenter.load(tmp_path / "e")
    b_small, b_large = sorted(seg.buckets, key=lambda b: b.voxels[0])
    assert b_small.tiles[0] < b_large.tiles[0]
    # a dense frame: many neighbours per voxel, more tiles per voxel than the ratios give
    rng = np.random.default_rng(0)
    dense = np.c_[rng.uniform(0, 2.0, (1500, 3)), rng.uniform(0, 1, 1500)].astype(np.float32)
    prep, bucket, inputs = seg.prepare(dense, "dense")
    assert bucket.name == b_small.name                 # chosen by its level-0 voxels
    needs = np.asarray(seg.run(bucket, inputs)[2])
    why = host.needs_overflow(needs, b_small, layout, prep.num_points)
    assert why and "rulebook tiles" in why
    labels = seg.segment(dense, name="dense")
    want = np.asarray(seg.run(b_large, host.pack_voxels(prep, b_large))[1])[:len(dense)]
    np.testing.assert_array_equal(labels, want)
    # too dense for every bucket
    solid = np.c_[rng.uniform(0, 2.4, (20000, 3)), rng.uniform(0, 1, 20000)].astype(np.float32)
    with pytest.raises(UserInputError, match="solid: does not fit"):
        seg.segment(solid, name="solid")
    out = list(seg.segment_stream([("solid", solid), ("dense", dense)], on_bad_frame="skip"))
    assert isinstance(out[0], SkippedFrame) and out[0].name == "solid"
    np.testing.assert_array_equal(out[1], labels)


def test_unknown_tables_choice_is_refused(tmp_path):
    variables = init_variables(CFG, 0)
    with pytest.raises(UserInputError, match="tables must be one of host, device"):
        ex.export_model(tmp_path / "t", CFG, variables, tables="gpu", **_export_kwargs())


@pytest.mark.onnx
def test_onnx_of_a_device_tables_export_equals_its_jax_program_and_the_host_form(tmp_path):
    """The whole program, tables included, as ONNX (jax2onnx converts the sort, the binary
    searches' loops, the cumsums and the scatters): onnxruntime gives the jax program's counts
    exactly and its labels, and the host-table export's labels."""
    from tests.test_onnx_export import TINY, _export, _extra

    _extra()
    variables = _randomized(init_variables(TINY, 0))
    frames = SMALL_FRAMES
    _export(tmp_path / "d", TINY, variables, frames, tables="device")
    _export(tmp_path / "h", TINY, variables, frames, tables="host")
    meta = json.loads((tmp_path / "d" / "meta.json").read_text())
    assert meta["tables"] == "device" and meta["onnx_inputs"] == ["coords", "num_voxels", "feats", "xyz",
                                                                  "point_voxel"]
    jax_d = Segmenter.load(tmp_path / "d")
    ort_d = Segmenter.load(tmp_path / "d", backend="onnxruntime", threads=1)
    ort_h = Segmenter.load(tmp_path / "h", backend="onnxruntime", threads=1)
    for i, points in enumerate(frames):
        prep, bucket, inputs = jax_d.prepare(points, f"f{i}")
        want_logits, want_labels, want_needs = (np.asarray(x) for x in jax_d.run(bucket, inputs))
        logits, labels, needs = ort_d.run(bucket, inputs)
        np.testing.assert_array_equal(needs, want_needs)
        n = prep.num_voxels
        rel = np.abs(logits[:n] - want_logits[:n]).max() / np.abs(want_logits[:n]).max()
        assert rel <= 1e-4, rel
        assert (labels[:prep.num_points] == want_labels[:prep.num_points]).mean() >= 0.999
        np.testing.assert_array_equal(ort_d.segment(points), ort_h.segment(points))

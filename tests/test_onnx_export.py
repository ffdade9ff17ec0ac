"""The ONNX export (issue 38, item 6): the weights are the model's only large initializers and
live in ONNX external data beside the graph, the broadcasts jax2onnx would materialise stay
ops, onnxruntime agrees with the jax program, and an exporter failure is one ExportError that
leaves the target folder as it was. Needs the onnx extra."""

import hashlib
import json
import shutil

import numpy as np
import pytest

from sfpnet_jax.deploy import Segmenter, export as ex, host
from sfpnet_jax.deploy.runtime import ExportError
from sfpnet_jax.model.config import PAPER_CONFIG, SFPNetConfig
from sfpnet_jax.train.state import init_variables
from tests.conftest import importorskip_extra
from tests.test_deploy import RANGE, SMALL_FRAMES, VOXEL, _randomized

# two levels, one focal level, one SFP block: the smallest network with every block kind
TINY = SFPNetConfig(input_c=4, m=8, classes=5, layers=(8, 16), block_reps=1, focal_level=1,
                    focal_r=((3, 1),), focal_th=((3, 1),), focal_h=((3, 1),), unet_layers=(1,),
                    drop_path_rate=0.0)
TILE = 32
pytestmark = pytest.mark.onnx       # CI runs these once the onnx extra is installed (.ci/run, step 3)


def _extra():
    importorskip_extra("jax2onnx", reason="ONNX export needs the onnx extra")
    importorskip_extra("onnxruntime", reason="running ONNX needs the onnx extra")
    return importorskip_extra("onnx", reason="ONNX export needs the onnx extra")


def _export(out, cfg, variables, frames, *, tile=TILE, voxel=VOXEL, headroom=64, **kw):
    layout = ex.layout_of(cfg, tile)
    scanned = [host.prepare(f, layout, voxel_size=voxel, point_range=RANGE) for f in frames]
    return ex.export_model(out, cfg, variables, scanned=scanned, voxel_size=voxel, point_range=RANGE,
                           class_names=[f"c{i}" for i in range(cfg.classes)], tile=tile,
                           capacities=[max(p.voxels[0] for p in scanned) + headroom], platforms=("cpu",),
                           formats=("jax", "onnx"), log=lambda *_: None, **kw)


def _agree(out, frames, *, rel_tol=1e-4):
    """onnxruntime (1 thread) against the jax program of the same folder on ``frames``:
    the largest deviation relative to the largest logit, labels equal."""
    seg = Segmenter.load(out)
    ort = Segmenter.load(out, backend="onnxruntime", threads=1)
    worst = 0.0
    for points in frames:
        prep, bucket, inputs = seg.prepare(points)
        want, want_labels = (np.asarray(x) for x in seg.run(bucket, inputs))
        got, labels = ort.run(bucket, inputs)
        n = prep.voxels[0]
        rel = float(np.abs(got[:n] - want[:n]).max() / np.abs(want[:n]).max())
        assert rel <= rel_tol, rel
        assert (labels[:prep.num_points] == want_labels[:prep.num_points]).mean() >= 0.999
        np.testing.assert_array_equal(ort.segment(points), labels[:prep.num_points])
        worst = max(worst, rel)
    return worst


def _check_layout(onnx, out, meta):
    """Every bucket's graph keeps its weights (and nothing else of size) as external data in
    the file meta.json names, with that file's bytes and sha256; the initializers are the
    weights (the broadcasts jax2onnx materialised are ops again)."""
    weights = meta["weights"]
    shapes = {f"w{i:04d}": s for i, s in enumerate(weights["shapes"])}
    weight_bytes = sum(int(np.prod(s, dtype=np.int64)) * np.dtype(d).itemsize
                       for s, d in zip(weights["shapes"], weights["dtypes"]))
    for b in meta["buckets"]:
        graph, data = out / b["onnx_file"], out / b["onnx_data_file"]
        assert b["onnx_data_file"] == b["onnx_file"] + ".data"
        assert graph.stat().st_size == b["onnx_bytes"] and data.stat().st_size == b["onnx_data_bytes"]
        assert hashlib.sha256(data.read_bytes()).hexdigest() == b["onnx_data_sha256"]
        model = onnx.load(str(graph), load_external_data=False)
        inits = {t.name: t for t in model.graph.initializer}
        assert set(shapes) <= set(inits)                     # every weight, under its npz key
        for name, t in inits.items():
            external = t.data_location == onnx.TensorProto.EXTERNAL
            nbytes = (int(dict((e.key, e.value) for e in t.external_data)["length"]) if external
                      else len(t.raw_data) or onnx.numpy_helper.to_array(t).nbytes)
            if name in shapes:
                assert list(t.dims) == shapes[name]
                assert external == (nbytes >= ex.ONNX_EXTERNAL_THRESHOLD), name
                if external:
                    assert dict((e.key, e.value) for e in t.external_data)["location"] == data.name
            else:       # jax2onnx's own constants: only small ones (shapes, indices, scalars)
                assert nbytes < ex.ONNX_FILL_MIN_BYTES and not external, (name, list(t.dims))
        total = b["onnx_initializers"]["bytes"]
        assert weight_bytes <= total <= weight_bytes * 1.02 + 256 * 1024, (total, weight_bytes)
        assert b["onnx_initializers"]["count"] == len(inits)
        assert any(n.op_type == "ConstantOfShape" for n in model.graph.node)


@pytest.fixture(scope="module")
def tiny_onnx(tmp_path_factory):
    onnx = _extra()
    out = tmp_path_factory.mktemp("onnx") / "export"
    variables = _randomized(init_variables(TINY, 0))
    meta = _export(out, TINY, variables, SMALL_FRAMES)
    return onnx, out, variables, meta


def test_onnx_export_keeps_the_weights_as_external_data_and_agrees_with_jax(tiny_onnx):
    onnx, out, _, meta = tiny_onnx
    _check_layout(onnx, out, meta)
    assert sorted(p.name for p in out.iterdir()) == ["bucket_0.jaxexport", "bucket_0.onnx",
                                                     "bucket_0.onnx.data", "meta.json", "weights.npz"]
    _agree(out, SMALL_FRAMES)


def test_onnx_external_data_is_checked_and_one_file_models_still_load(tiny_onnx, tmp_path):
    onnx, out, _, _ = tiny_onnx
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    data = copy / "bucket_0.onnx.data"
    blob = bytearray(data.read_bytes())
    blob[100] ^= 1
    data.write_bytes(bytes(blob))
    with pytest.raises(ExportError, match=r"bucket_0\.onnx\.data: sha256 .* \(corrupt or replaced\)"):
        Segmenter.load(copy, backend="onnxruntime", threads=1)
    data.unlink()
    with pytest.raises(ExportError, match=r"bucket_0\.onnx\.data: missing \(the external data of bucket_0\.onnx"):
        Segmenter.load(copy, backend="onnxruntime", threads=1)
    # the layout of earlier exports: the whole model in bucket_<i>.onnx, no onnx_data_* fields
    model = onnx.load(str(out / "bucket_0.onnx"))          # reads the external data in
    onnx.save_model(model, str(copy / "bucket_0.onnx"))
    meta = json.loads((copy / "meta.json").read_text())
    entry = meta["buckets"][0]
    for k in ("onnx_data_file", "onnx_data_bytes", "onnx_data_sha256"):
        entry.pop(k)
    entry["onnx_sha256"] = hashlib.sha256((copy / "bucket_0.onnx").read_bytes()).hexdigest()
    (copy / "meta.json").write_text(json.dumps(meta))
    _agree(copy, SMALL_FRAMES[:1])


def test_broadcast_constants_become_ops_bit_exactly():
    """constants_as_ops: a fill (NaN, -0.0 kept), a row repeated along axis 0 and a column
    repeated along axis 1 become ConstantOfShape / Expand; a constant that is no broadcast and
    the kept names stay initializers; onnxruntime computes the same bits."""
    onnx = _extra()
    import onnx_ir as ir
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    consts = {"fill": np.full((64, 32), -0.0, np.float32), "nan": np.full((2, 300), np.nan, np.float32),
              "rows": np.broadcast_to(rng.normal(size=(1, 40)), (50, 40)).astype(np.float32),
              "cols": np.broadcast_to(np.arange(30, dtype=np.int32)[:, None], (30, 20)).copy(),
              "noise": rng.normal(size=(40, 40)).astype(np.float32),
              "kept": np.zeros((40, 40), np.float32)}
    x = ir.Value(name="x", shape=ir.Shape([]), type=ir.TensorType(ir.DataType.FLOAT))
    graph = ir.Graph([x], [], nodes=[], opset_imports={"": 23}, name="g")
    for name, arr in consts.items():
        v = ir.Value(name=name, shape=ir.Shape(arr.shape), type=ir.TensorType(ir.DataType.from_numpy(arr.dtype)),
                     const_value=ir.tensor(arr, name=name))
        graph.register_initializer(v)
        node = ir.node("Identity", [v])
        node.outputs[0].name = f"{name}_out"
        graph.append(node)
        graph.outputs.append(node.outputs[0])
    graph.inputs.clear()
    model = ir.Model(graph, ir_version=10)
    got = ex.constants_as_ops(model, keep={"kept"})
    assert got["replaced"] == 4
    assert set(model.graph.initializers) == {"noise", "kept", "rows_core", "cols_core", "fill_shape",
                                             "nan_shape", "rows_shape", "cols_shape"}
    assert sorted(n.op_type for n in model.graph if n.op_type != "Identity") == \
        ["ConstantOfShape", "ConstantOfShape", "Expand", "Expand"]
    sess = ort.InferenceSession(ir.to_proto(model).SerializeToString(), providers=["CPUExecutionProvider"])
    outs = sess.run(None, {})
    for (name, want), have in zip(consts.items(), outs):
        assert have.shape == want.shape and have.dtype == want.dtype
        np.testing.assert_array_equal(have.view(f"u{have.itemsize}"), want.view(f"u{want.itemsize}"), name)
    assert onnx is not None


def _bomb(what):
    def raise_(*_, **__):
        from google.protobuf.message import EncodeError

        raise EncodeError(f"Failed to serialize proto ({what})")
    return raise_


@pytest.mark.parametrize("where", ["jax2onnx.to_onnx", "onnx_ir.save", "onnx.checker.check_model"])
def test_an_onnx_exporter_failure_is_an_export_error_and_leaves_the_target_as_it_was(tiny_onnx, tmp_path,
                                                                                    monkeypatch, where):
    """Issue 38, item 6: the converter, the serializer or onnx's checker failing (e.g. protobuf's
    ``EncodeError: Failed to serialize proto`` past its 2 GiB cap) is an ExportError naming the
    format and the bucket; an earlier export at the target stays as it was, and nothing
    partial is left beside it."""
    import importlib

    _, out, variables, meta = tiny_onnx
    target = tmp_path / "export"
    shutil.copytree(out, target)
    before = {p.name: p.read_bytes() for p in target.iterdir()}
    module, attr = where.rsplit(".", 1)
    if where != "jax2onnx.to_onnx":
        # what the converter gave (the fixture's model, its weights already initializers) and
        # the fixture's jax programs, so that only the failing step runs
        import jax2onnx
        import onnx_ir as ir

        programs = {b["name"]: (out / b["file"]).read_bytes() for b in meta["buckets"]}
        monkeypatch.setattr(ex, "export_bucket", lambda cfg, v, layout, b, **_: (programs[b.name], ("cpu",)))
        monkeypatch.setattr(jax2onnx, "to_onnx", lambda *_, **__: ir.load(out / "bucket_0.onnx"))
    monkeypatch.setattr(importlib.import_module(module), attr, _bomb(where))
    name = meta["buckets"][0]["name"]
    with pytest.raises(ExportError, match=rf"--format=onnx: bucket {name}: the ONNX export failed "
                       rf"\(EncodeError: Failed to serialize proto \({where}\)\)"):
        _export(target, TINY, variables, SMALL_FRAMES)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export"]
    assert {p.name: p.read_bytes() for p in target.iterdir()} == before


@pytest.mark.slow      # converts the paper network (107.5 M parameters, 410 MiB of weights)
def test_onnx_export_of_the_paper_network_at_a_small_capacity(tmp_path):
    """The issue's failing case: the paper configuration exported to ONNX for small frames
    (S.MID-like, ~1,000 points: a bucket of ~1,300 level-0 voxels). It used to reach protobuf's
    2 GiB cap (capacity-shaped constants); now the initializers are the weights, stored as
    external data, and onnxruntime agrees with the jax program on a small frame."""
    onnx = _extra()
    variables = _randomized(init_variables(PAPER_CONFIG, 0))
    frames = [f[:, :3] for f in SMALL_FRAMES]
    meta = _export(tmp_path / "export", PAPER_CONFIG, variables, frames, tile=256, voxel=0.2, headroom=256)
    out = tmp_path / "export"
    _check_layout(onnx, out, meta)
    b = meta["buckets"][0]
    assert b["voxels"][0] <= 40000
    assert b["onnx_bytes"] < 64 * 2**20 and b["onnx_data_bytes"] >= 0.99 * meta["weights"]["bytes"]
    assert meta["weights"]["bytes"] > 400 * 2**20
    _agree(out, frames[:1])

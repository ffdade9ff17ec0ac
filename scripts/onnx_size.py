"""The ONNX export's size: initializers (count, bytes) that jax2onnx produced and that the
folder holds, the files (graph ``.onnx``, external data) against ``weights.npz``, the wall time.

    PYTHONPATH=. python scripts/onnx_size.py --config paper --capacity 39936 [--voxel 0.1]
        [--frames spinning|small] [--check] [--keep DIR] [--json J]

Exports one bucket of level-0 capacity ``--capacity`` (the other dimensions from the benchmark's
simulated spinning frame, or with ``--frames small`` from two S.MID-like frames of 1,200
points, the issue's failing case; ``host.make_buckets``) of the ``default`` (synthetic config) or
``paper`` (PandaSet config) model with random weights, ``formats=("jax", "onnx")``, CPU only.
``jax2onnx.to_onnx`` is wrapped to record what it returns, so the same script measures an older
export (``PYTHONPATH=<older checkout>``: the model straight from jax2onnx, weights as
constants) and this one (weights as inputs; the folder's numbers come from ``meta.json``).
An export that fails is reported with its error (the older one past protobuf's 2 GiB cap).
``--check``: also run a frame that fits the bucket (the frame cropped to a box) in onnxruntime
(1 thread) and in the jax program, and report the deviation.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile
import time
import types

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))


def _stats(model) -> dict:
    """Count and bytes of the initializers of an ``onnx_ir.Model`` or ``onnx.ModelProto``, the
    largest five, and how many are the whole capacity's rows (first dimension >= 1000)."""
    import numpy as np

    if hasattr(model.graph, "initializers"):
        sizes = [(n, list(v.const_value.shape), int(v.const_value.nbytes))
                 for n, v in model.graph.initializers.items() if v.const_value is not None]
        inputs = len(model.graph.inputs)
    else:
        from onnx import helper

        sizes = [(t.name, list(t.dims), int(np.prod(t.dims, dtype=np.int64))
                  * helper.tensor_dtype_to_np_dtype(t.data_type).itemsize) for t in model.graph.initializer]
        inputs = len(model.graph.input)
    sizes.sort(key=lambda s: -s[2])
    return {"count": len(sizes), "bytes": sum(s[2] for s in sizes), "graph_inputs": inputs,
            "largest": sizes[:5], "row_shaped": sum(1 for s in sizes if s[1] and s[1][0] >= 1000),
            "row_shaped_bytes": sum(s[2] for s in sizes if s[1] and s[1][0] >= 1000)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", choices=("default", "paper"), default="paper")
    ap.add_argument("--capacity", type=int, default=39936)
    ap.add_argument("--voxel", type=float, default=None, help="voxel size (default 0.1 paper, 0.2 default)")
    ap.add_argument("--frames", choices=("spinning", "small"), default="spinning",
                    help="frames that size the bucket: the benchmark's simulated spinning frame, or two "
                    "S.MID-like frames of 1,200 points (tests/test_deploy.py's scene)")
    ap.add_argument("--check", action="store_true", help="onnxruntime against the jax program on one frame")
    ap.add_argument("--keep", default=None, help="export here (default: a temporary folder, deleted)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    import jax
    import jax2onnx
    import numpy as np

    from harness.frames import paper_frame_batch
    from sfpnet_jax.deploy import Segmenter, export as ex, host
    from sfpnet_jax.train.state import init_variables

    voxel = args.voxel or (0.1 if args.config == "paper" else 0.2)
    config, info, cfg, frames, _, _, _ = paper_frame_batch(args.config, voxel, 1, "float32")
    variables = init_variables(cfg, 0)
    layout = ex.layout_of(cfg, int(config.tile))
    pr = tuple(config.point_range) or None
    if args.frames == "small":
        from tests.test_deploy import scene

        frames = [types.SimpleNamespace(points=scene(1200, s)[:, :cfg.input_c]) for s in (1, 2)]
    scanned = [host.prepare(f.points, layout, voxel_size=voxel, point_range=pr) for f in frames]
    res = {"config": args.config, "frames": args.frames, "voxel_size": voxel, "capacity": args.capacity,
           "params": int(sum(np.size(x) for x in jax.tree_util.tree_leaves(variables["params"]))),
           "frame_voxels": int(scanned[0].voxels[0]), "export_module": ex.__file__}
    seen = []
    real = jax2onnx.to_onnx

    def recording(*a, **k):
        t0 = time.perf_counter()
        model = real(*a, **k)
        seen.append({"to_onnx_s": time.perf_counter() - t0, **_stats(model)})
        return model

    jax2onnx.to_onnx = recording
    tmp = tempfile.TemporaryDirectory(dir=args.keep and pathlib.Path(args.keep).parent)
    out = pathlib.Path(args.keep) if args.keep else pathlib.Path(tmp.name) / "export"
    t0 = time.perf_counter()
    try:
        meta = ex.export_model(out, cfg, variables, scanned=scanned, voxel_size=voxel, point_range=pr,
                               class_names=info.class_names, tile=int(config.tile),
                               capacities=[args.capacity], platforms=("cpu",), formats=("jax", "onnx"),
                               source="random weights", log=print)
        res["ok"] = True
    except Exception as e:  # noqa: BLE001  (the older export's failure is a result)
        meta, res["ok"] = None, False
        res["error"] = f"{type(e).__name__}: {str(e)[:400]}"
    res["export_s"] = time.perf_counter() - t0
    res["to_onnx"] = seen
    if meta is not None:
        b = meta["buckets"][0]
        res["bucket"] = {k: b[k] for k in ("name", "voxels", "tiles", "points")}
        res["files"] = {"weights.npz": meta["weights"]["bytes"], b["onnx_file"]: b["onnx_bytes"]}
        if b.get("onnx_data_file"):
            res["files"][b["onnx_data_file"]] = b["onnx_data_bytes"]
        res["onnx_initializers"] = b.get("onnx_initializers")
        if args.check:
            # the frame cropped to the points whose voxels fit the bucket (nearest first)
            pts = frames[0].points
            order = np.argsort(np.linalg.norm(pts[:, :2], axis=1))
            seg = Segmenter.load(out)
            ort = Segmenter.load(out, backend="onnxruntime", threads=1)
            keep = len(pts)
            while True:
                try:
                    prep, bucket, inputs = seg.prepare(pts[np.sort(order[:keep])])
                    break
                except host.BucketError:
                    keep = int(keep * 0.9)
            want, want_labels = (np.asarray(x) for x in seg.run(bucket, inputs))
            t1 = time.perf_counter()
            got, labels = ort.run(bucket, inputs)
            n = prep.voxels[0]
            res["check"] = {"points": int(prep.num_points), "voxels": int(n),
                            "onnxruntime_s": time.perf_counter() - t1,
                            "max_rel": float(np.abs(got[:n] - want[:n]).max() / np.abs(want[:n]).max()),
                            "labels_equal": float((labels[:prep.num_points] == want_labels[:prep.num_points]).mean())}
    print("RESULT " + json.dumps(res))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

"""Inference latency of a deployed SFPNet: host preparation, the jitted model, the exported
program (and its start-up), onnxruntime, the authors' PyTorch eval forward, and
``Segmenter.segment_stream`` against ``segment`` one frame at a time.

    python scripts/bench_infer.py [--configs default,paper] [--repeats 10] [--stream_frames 50]
                                  [--paper_stream_frames 8] [--paper_lidar 64x1900]
                                  [--onnx default] [--official DIR] [--no_starts] [--json J]

Per configuration (``default``: the synthetic config's model on bench_train's simulated
spinning frame at 0.2 m; ``paper``: the paper configuration at 0.1 m, bench_train's
``paper_frame_batch``; ``--paper_lidar BEAMSxAZIMUTH``: the paper configuration's frames from a
spinning LiDAR with that many beams and azimuth steps instead, e.g. ``64x1900``: 112,613
points, 45,399 voxels at 0.1 m for seed 0), with random weights (latency does not depend on
their values):

1. this process (Flax): the jitted model (``model.apply``, eval mode) on the frame's own batch;
   the export (``sfpnet_jax.deploy.export.export_model``; buckets from the frames used) and,
   for configs in ``--onnx``, the ONNX export;
2. the precompile of ``experiments.export`` (every bucket compiled in a fresh process, its
   executable saved under ``DIR/aot``; ``precompile_s``);
3. a fresh process that imports only the runtime (``sfpnet_jax.deploy``: no Flax): import,
   ``Segmenter.load`` (deserialize) and the first ``segment`` (= ready time; its process CPU
   time and the load average beside it), on a copy of the export without compiled code, once
   with an empty compile cache (``runtime_cold_start``: XLA compiles) and once from the cache
   that start filled (``runtime_compile_cache``), then on the precompiled export (``runtime``:
   the saved executables; ``--no_starts`` leaves out the first two starts); there also p50/p95 per frame
   of host preparation (voxelize, tables, padding) and of the exported program; onnxruntime with
   1 and 2 threads; frames/s of ``segment_stream`` vs ``segment`` over ``--stream_frames``
   frames (one run of each, interleaved twice, best of the two);
4. ``--official DIR`` (the authors' repository, ``DIR/model/backbone.py``): their ``Semantic``
   network's eval forward under ``torch.no_grad`` with 1 and 2 threads on the same voxels, if
   torch and spconv import (otherwise the reason is recorded).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
if str(REPO / "scripts") not in sys.path:
    sys.path.insert(0, str(REPO / "scripts"))           # harness/


def _stats(times) -> dict:
    import numpy as np

    t = np.asarray(times, np.float64)
    return {"p50_s": float(np.percentile(t, 50)), "p95_s": float(np.percentile(t, 95)), "n": int(t.size)}


def _timed(fn, repeats: int) -> dict:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return _stats(out)


def model_and_frames(which: str, count: int, lidar=None):
    """Config, model config and ``count`` simulated frames (bench_train's frame and configs;
    ``lidar``: a simulator ``LidarSpec`` for every frame instead of the default spinning one)."""
    from sfpnet_jax.data import simulate_frame

    from harness.frames import paper_frame_batch

    voxel = 0.1 if which == "paper" else 0.2
    config, info, model_cfg, frames, _, _, _ = paper_frame_batch(which, voxel, 1, "float32", lidar)
    frames += [simulate_frame("spinning" if lidar is None else lidar, seed=s) for s in range(1, count)]
    return config, info, model_cfg, frames


def parent(which: str, args, tmp: pathlib.Path) -> dict:
    import jax
    import numpy as np

    from sfpnet_jax.deploy import export as ex, host
    from sfpnet_jax.model.sfpnet import SFPNet, Switches
    from sfpnet_jax.sparse.batch import FrameVoxels, build_batch
    from sfpnet_jax.sparse.voxelize import voxelize
    from sfpnet_jax.train.state import init_variables

    from harness.frames import lidar_of

    lidar = lidar_of(args.paper_lidar) if which == "paper" else None
    config, info, model_cfg, frames = model_and_frames(which, args.stream_frames, lidar)
    variables = init_variables(model_cfg, 0)
    voxel, pr = float(config.voxel_size), tuple(config.point_range) or None
    res = {"config": which, "voxel_size": voxel, "points_per_frame": int(len(frames[0].points)),
           "lidar": None if lidar is None else {"beams": lidar.n_beams, "azimuth": lidar.n_azimuth},
           "params": int(sum(np.size(x) for x in jax.tree_util.tree_leaves(variables["params"])))}
    # the jitted model on frame 0's own batch (the library's path)
    v = voxelize(frames[0].points, voxel, mode="mean", point_range=pr)
    res["voxels_per_frame"] = v.num_voxels
    batch = build_batch([FrameVoxels(v.coords, v.feats, xyz=v.xyz, inverse=v.inverse)],
                        model_cfg.kernels_per_level(), tile=int(config.tile))
    model = SFPNet(model_cfg)
    apply = jax.jit(lambda var, b: model.apply(var, b, Switches.full(model_cfg.focal_level)))
    t0 = time.perf_counter()
    apply(variables, batch).block_until_ready()
    res["jit_first_call_s"] = time.perf_counter() - t0
    res["jit_model"] = _timed(lambda: apply(variables, batch).block_until_ready(), args.repeats)
    # export (buckets sized from the frames benchmarked)
    layout = ex.layout_of(model_cfg, int(config.tile))
    scanned = [host.prepare(f.points, layout, voxel_size=voxel, point_range=pr) for f in frames]
    out = tmp / which
    t0 = time.perf_counter()
    formats = ("jax", "onnx") if which in args.onnx else ("jax",)
    meta = ex.export_model(out, model_cfg, variables, scanned=scanned, voxel_size=voxel,
                           point_range=pr, class_names=info.class_names, tile=int(config.tile),
                           formats=formats, source="random weights", log=lambda *_: None)
    res["export_s"] = time.perf_counter() - t0
    res["buckets"] = [{k: b[k] for k in ("name", "voxels", "points", "platforms", "bytes")} for b in meta["buckets"]]
    res["weights_bytes"] = int(meta["weights"]["bytes"])
    # a copy without compiled code, for the cold start and the compile-cache-only start
    shutil.copytree(out, tmp / f"{which}_nocompiled")
    # what experiments.export --precompile does: compile every bucket in a fresh runtime
    # process, filling DIR/xla_cache and writing DIR/aot (the saved executables)
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    code = ("import sys; from sfpnet_jax.deploy import Segmenter; "
            "print(Segmenter.load(sys.argv[1], compile_cache=True).warmup(save=True))")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True, env=env)
    if r.returncode:
        raise SystemExit(f"precompile failed:\n{r.stderr[-3000:]}")
    res["precompile_s"] = time.perf_counter() - t0
    res["aot_files"] = sorted(f.name for f in (out / "aot").glob("*.xla"))
    np.savez(tmp / f"{which}_frames.npz", *[f.points for f in frames])
    return res


def child(export_dir: str, frames_file: str, repeats: int, onnx: bool, full: bool = True) -> dict:
    """Runs in a fresh process: the deployment runtime only (``full=False``: start-up only)."""
    t0 = time.perf_counter()
    import numpy as np

    from sfpnet_jax.deploy import Segmenter
    t_import = time.perf_counter() - t0
    with np.load(frames_file) as z:
        frames = [z[k] for k in z.files]
    load_avg = os.getloadavg()[0]
    c0, t0 = time.process_time(), time.perf_counter()
    # the benchmark wrote these executables and this cache itself (scripts/bench_infer.py prepare)
    seg = Segmenter.load(export_dir, trust_executables=True, compile_cache=True)
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    seg.segment(frames[0])
    t_first = time.perf_counter() - t0
    res = {"import_s": t_import, "load_deserialize_s": t_load, "first_frame_s": t_first,
           "ready_s": t_load + t_first, "ready_with_import_s": t_import + t_load + t_first,
           "ready_cpu_s": time.process_time() - c0, "load_average_1min": load_avg,
           "compiled_from": dict(seg.compiled_from)}
    if not full:
        return res
    prep_times = []
    for f in frames[:max(repeats, 1)]:
        t0 = time.perf_counter()
        seg.prepare(f)
        prep_times.append(time.perf_counter() - t0)
    res["host_prep"] = _stats(prep_times)
    prep, bucket, inputs = seg.prepare(frames[0])
    run = lambda: [np.asarray(x) for x in seg.run(bucket, inputs)]     # noqa: E731
    run()
    res["exported_program"] = _timed(run, repeats)
    res["bucket"] = bucket.name
    host_s, program_s = res["host_prep"]["p50_s"], res["exported_program"]["p50_s"]
    res["host_share_of_frame"] = host_s / (host_s + program_s)
    for b in seg.buckets:                       # warm every bucket before the stream
        for f in frames:
            p, bb, ins = seg.prepare(f)
            if bb.name == b.name:
                seg.run(bb, ins)[1].block_until_ready()
                break
    seq, stream = [], []
    for _ in range(2):
        t0 = time.perf_counter()
        a = [seg.segment(f) for f in frames]
        seq.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        b = list(seg.segment_stream(frames))
        stream.append(time.perf_counter() - t0)
        assert all((x == y).all() for x, y in zip(a, b))
    res["segment_fps"] = len(frames) / min(seq)
    res["segment_stream_fps"] = len(frames) / min(stream)
    res["stream_speedup"] = res["segment_stream_fps"] / res["segment_fps"]
    res["stream_frames"] = len(frames)
    res["flax_imported"] = sorted(m for m in sys.modules if m.split(".")[0] in ("flax", "orbax", "ml_collections"))
    if onnx:
        for threads in (1, 2):
            o = Segmenter.load(export_dir, backend="onnxruntime", threads=threads,
                               allow_inexact_threads=True)
            orun = lambda: o.run(bucket, inputs)                         # noqa: E731
            orun()
            res[f"onnxruntime_{threads}t"] = _timed(orun, repeats)
            logits = orun()[0][:prep.voxels[0]]
            ref = np.asarray(seg.run(bucket, inputs)[0])[:prep.voxels[0]]
            res[f"onnxruntime_{threads}t"]["max_rel_vs_jax"] = float(np.abs(logits - ref).max() / np.abs(ref).max())
            labels = orun()[1][:prep.num_points]
            ref_labels = np.asarray(seg.run(bucket, inputs)[1])[:prep.num_points]
            res[f"onnxruntime_{threads}t"]["labels_equal"] = float((labels == ref_labels).mean())
    return res


def official_eval(official_dir: str, which: str, repeats: int, lidar=None) -> dict:
    """The authors' eval forward (torch.no_grad) on the benchmark frame's voxels, 1 and 2 threads."""
    try:
        import torch
        import spconv.pytorch as spconv  # noqa: F401
    except ImportError as e:
        return {"skipped": f"torch/spconv not importable ({e})"}
    import numpy as np

    from harness.official import build_semantic, import_backbone

    backbone = import_backbone(official_dir)        # CPU positional embedding patched there
    import spconv.pytorch as spconv

    from sfpnet_jax.sparse.voxelize import voxelize

    # spconv's CPU path asserts "cpu don't support act and bias" in its inference branch (bias
    # fused into the kernel): on CPU its convolutions take the training branch (bias added
    # after; a strided conv's index generation also builds its backward pairs), still under
    # torch.no_grad with the network in eval mode (BatchNorm running statistics)
    from spconv.pytorch.conv import SparseConvolution

    def cpu_conv_forward(self, input, add_input=None):
        training = self.training or not input.features.is_cuda
        return self._conv_forward(training, input, self.weight, self.bias, add_input, name=self.name,
                                  sparse_unique_name=self._sparse_unique_name, act_type=self.act_type,
                                  act_alpha=self.act_alpha, act_beta=self.act_beta)

    SparseConvolution.forward = cpu_conv_forward

    config, info, mc, frames = model_and_frames(which, 1, lidar)
    v = voxelize(frames[0].points, float(config.voxel_size), mode="mean",
                 point_range=tuple(config.point_range) or None)
    coords = np.concatenate([np.zeros((v.num_voxels, 1), np.int64), v.coords.astype(np.int64)], 1)
    coords[:, 1:] -= coords[:, 1:].min(0)
    net = build_semantic(backbone, mc).eval()
    idx = torch.from_numpy(coords.astype(np.int32))
    shape = (coords[:, 1:].max(0) + 1).tolist()
    f_t = torch.from_numpy(v.feats)
    xyz = torch.from_numpy(v.xyz.copy())
    ids = torch.zeros(v.num_voxels, dtype=torch.long)
    out = {"torch": torch.__version__, "spconv": __import__("spconv").__version__,
           "voxels": int(v.num_voxels), "threads_timed": [1, 2]}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        with torch.no_grad():
            fwd = lambda: net(spconv.SparseConvTensor(f_t, idx, shape, 1), xyz, ids)  # noqa: E731
            fwd()
            out[f"eval_forward_{threads}t"] = _timed(fwd, repeats)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", default="default,paper")
    ap.add_argument("--repeats", type=int, default=10, help="timed calls per measurement (paper: min(repeats, 5))")
    ap.add_argument("--stream_frames", type=int, default=50, help="frames of the stream (paper: min(this, 8))")
    ap.add_argument("--paper_stream_frames", type=int, default=8, help="frames of the paper config's stream")
    ap.add_argument("--paper_lidar", default=None, metavar="BEAMSxAZIMUTH",
                    help="the paper config's frames from this spinning LiDAR (e.g. 64x1900)")
    ap.add_argument("--no_starts", action="store_true",
                    help="leave out the starts without saved executables (cold, compile cache)")
    ap.add_argument("--onnx", default="default", help="configs also exported and timed as ONNX")
    ap.add_argument("--official", default=None, help="the authors' repository (DIR/model/backbone.py)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--_child", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._child:
        export_dir, frames_file, repeats = args._child
        onnx = (pathlib.Path(export_dir) / "bucket_0.onnx").exists()
        full = int(repeats) > 0
        print("RESULT " + json.dumps(child(export_dir, frames_file, abs(int(repeats)), onnx, full)))
        return 0
    args.onnx = [c for c in args.onnx.split(",") if c]
    import platform

    results = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
               "load_average_at_start": os.getloadavg(), "configs": []}
    try:
        results["cpu_model"] = next(line.split(":", 1)[1].strip() for line in
                                    open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for which in args.configs.split(","):
            reps = min(args.repeats, 5) if which == "paper" else args.repeats
            frames = args.paper_stream_frames if which == "paper" else args.stream_frames
            sub = argparse.Namespace(**{**vars(args), "repeats": reps, "stream_frames": frames})
            res = parent(which, sub, tmp)
            # the copy without compiled code: the first start compiles and fills its
            # xla_cache, the second starts from that cache; then the precompiled export
            # (saved executables, aot/) with all measurements
            nocomp = str(tmp / f"{which}_nocompiled")
            starts = [] if args.no_starts else [("runtime_cold_start", nocomp, -reps),
                                                 ("runtime_compile_cache", nocomp, -reps)]
            for key, folder, n in starts + [("runtime", str(tmp / which), reps)]:
                r = subprocess.run([sys.executable, __file__, "--_child", folder,
                                    str(tmp / f"{which}_frames.npz"), str(n)],
                                   capture_output=True, text=True, cwd=REPO,
                                   env={k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"})
                line = next((x for x in r.stdout.splitlines() if x.startswith("RESULT ")), None)
                if line is None:
                    raise SystemExit(f"runtime child failed:\n{r.stderr[-3000:]}")
                res[key] = json.loads(line[len("RESULT "):])
            if args.official:
                from harness.frames import lidar_of

                lidar = lidar_of(args.paper_lidar) if which == "paper" else None
                res["official"] = official_eval(args.official, which, reps, lidar)
            else:
                res["official"] = {"skipped": "no --official DIR given"}
            results["configs"].append(res)
            print(json.dumps(res, indent=1), flush=True)
    results["load_average_at_end"] = os.getloadavg()
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(results, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run, use_huge_pages

    use_huge_pages()
    sys.exit(run(main))

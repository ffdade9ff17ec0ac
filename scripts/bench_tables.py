"""Neighbour tables and rulebooks: the host builder (NumPy) against the device builder
(``build_batch(..., on_device=True)``, jitted XLA) on the same frames, and the device builder
compiled for accelerators without one.

    python scripts/bench_tables.py [--sizes 30k,115k] [--repeats 5]
        [--targets h100-80gb] [--no_cpu] [--segmenter default,paper] [--json PATH]

Frames: the simulated spinning LiDAR of scripts/bench_memory.py at 0.05 m voxels (30k: 32 beams,
~32.3k voxels; 115k: 96 beams, ~115k voxels, seed 0), the paper configuration's kernels
(3^3/5^3/7^3 at five levels). Per size: the host builder's median time (after one
warm-up), the device builder's compile time and median time at the host batch's capacities
(so both build the same arrays, checked equal), and their ratio. ``--targets``: each named
accelerator target's compiled memory (temporaries) and, on GPUs, kernel launches of the device
builder (needs the compiler plugin, docs/accelerators.md; missing plugins are reported).
``--segmenter``: ``Segmenter.segment()`` latency and host share with host tables, device tables and
from points (``--forms``)
(scripts/bench_infer.py's frames: ``default`` a 32-beam frame at 0.2 m, ``paper`` a
``--paper_lidar`` frame at 0.1 m), and whether their labels agree.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import statistics
import sys
import time

os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
sys.path.insert(0, str(REPO))

SIZES = {"30k": (32, 1500), "115k": (96, 2150)}   # = bench_memory.SIZES
VOXEL_SIZE = 0.05


def frame_voxels(size: str, seed: int = 0):
    from sfpnet_jax.data.simulator import LIDARS, simulate_scan
    from sfpnet_jax.sparse import voxelize
    from sfpnet_jax.sparse.batch import FrameVoxels

    beams, azimuth = SIZES[size]
    spec = dataclasses.replace(LIDARS["spinning"], n_beams=beams, n_azimuth=azimuth)
    vox = voxelize(simulate_scan(spec, seed=seed).points, voxel_size=VOXEL_SIZE)
    return FrameVoxels(vox.coords, vox.feats, name=f"sim-{size}-seed{seed}")


def _median_time(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def bench_cpu(size: str, kernels, repeats: int) -> dict:
    import jax
    import numpy as np

    from sfpnet_jax.sparse import device_tables
    from sfpnet_jax.sparse.batch import build_batch

    frame = frame_voxels(size)
    host = build_batch([frame], kernels)                                  # warm-up
    caps = device_tables.TableCapacities.of_batch(host)
    t0 = time.perf_counter()
    device = jax.block_until_ready(build_batch([frame], kernels, on_device=True, capacities=caps))
    first = time.perf_counter() - t0
    same = all(np.array_equal(np.asarray(a), np.asarray(b))
               for a, b in zip(jax.tree_util.tree_leaves(host), jax.tree_util.tree_leaves(device)))
    # interleaved rounds, so that drift of the shared machine hits both alike
    host_t, dev_t = [], []
    for _ in range(repeats):
        host_t.append(_median_time(lambda: build_batch([frame], kernels), 1)[0])
        dev_t.append(_median_time(lambda: jax.block_until_ready(
            build_batch([frame], kernels, on_device=True, capacities=caps)), 1)[0])
    h, d = statistics.median(host_t), statistics.median(dev_t)
    return {"size": size, "voxels": int(len(frame.coords)), "pairs": int(sum(
                int((np.asarray(rb.out_rows) < lv.capacity).sum()) for lv in host.levels
                for rb in lv.rulebooks.values())),
            "host_s": h, "device_s": d, "device_over_host": d / h,
            "device_first_call_s": first, "identical": bool(same),
            "host_times": host_t, "device_times": dev_t, "capacities": dataclasses.asdict(caps)}


def bench_target(target: str, size: str, kernels) -> dict:
    from sfpnet_jax.aot.compile import table_builder_report
    from sfpnet_jax.aot.targets import TargetError
    from sfpnet_jax.sparse import device_tables
    from sfpnet_jax.sparse.batch import build_batch

    caps = device_tables.TableCapacities.of_batch(build_batch([frame_voxels(size)], kernels))
    try:
        out = table_builder_report(target, caps)
    except TargetError as e:
        return {"target": target, "size": size, "skipped": str(e)}
    out["size"] = size
    return out


FORMS = ("host", "device", "points")


def bench_segmenter(which: str, repeats: int, tmp: pathlib.Path, lidar: str | None,
                    forms: tuple[str, ...] = FORMS, platforms: tuple[str, ...] = ("cpu",)) -> dict:
    """``Segmenter.segment()`` of one simulated frame (bench_infer's frames and configs, random
    weights), exported with host tables, with device tables and from points (the same single
    bucket): p50 latency and the host's share of it (:meth:`Segmenter.prepare`: voxelize +
    tables + padding, voxelize + padding, or checking + padding)."""
    import numpy as np

    from bench_infer import model_and_frames
    from harness.frames import lidar_of
    from sfpnet_jax.deploy import Segmenter, export as ex, host
    from sfpnet_jax.train.state import init_variables

    config, info, model_cfg, frames = model_and_frames(which, 1, lidar_of(lidar) if lidar else None)
    points = frames[0].points
    variables = init_variables(model_cfg, 0)
    voxel, pr = float(config.voxel_size), tuple(config.point_range) or None
    layout = ex.layout_of(model_cfg, int(config.tile))
    scanned = [host.prepare(points, layout, voxel_size=voxel, point_range=pr)]
    res = {"config": which, "points": int(len(points)), "voxels": int(scanned[0].voxels[0])}
    segs = {}
    for tables in forms:
        out = tmp / f"{which}-{tables}"
        ex.export_model(out, model_cfg, variables, scanned=scanned, voxel_size=voxel, point_range=pr,
                        class_names=info.class_names, tile=int(config.tile), platforms=platforms,
                        tables=tables, source="random weights", log=lambda *_: None)
        seg = Segmenter.load(out)
        t0 = time.perf_counter()
        seg.segment(points)
        res[f"{tables}_first_segment_s"] = time.perf_counter() - t0
        segs[tables] = seg
    labels = {t: seg.segment(points) for t, seg in segs.items()}
    for t in forms[1:]:
        res[f"labels_equal_{t}"] = float(np.mean(labels[forms[0]] == labels[t]))
    rows = {t: {"segment": [], "prepare": []} for t in segs}
    for _ in range(repeats):                      # interleaved: drift hits both alike
        for t, seg in segs.items():
            t0 = time.perf_counter()
            seg.segment(points)
            rows[t]["segment"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            seg.prepare(points)
            rows[t]["prepare"].append(time.perf_counter() - t0)
    res["forms"] = {}
    for t, r in rows.items():
        seg_s, prep_s = statistics.median(r["segment"]), statistics.median(r["prepare"])
        res["forms"][t] = {"segment_p50_s": seg_s, "prepare_p50_s": prep_s, "host_share": prep_s / seg_s,
                  "segment_times": r["segment"]}
    for t in forms[1:]:
        res[f"{t}_over_{forms[0]}"] = res["forms"][t]["segment_p50_s"] / res["forms"][forms[0]]["segment_p50_s"]
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="30k,115k")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--targets", default="", help="accelerator targets to compile for (e.g. h100-80gb)")
    ap.add_argument("--no_cpu", action="store_true", help="skip the CPU timings")
    ap.add_argument("--segmenter", default="", help="configs (default,paper) whose Segmenter.segment() "
                    "is timed with host tables, device tables and from points")
    ap.add_argument("--forms", default=",".join(FORMS), help="the export forms --segmenter compares "
                    "(the first is the baseline)")
    ap.add_argument("--keep_exports", default="", help="write --segmenter's exports here (for "
                    "scripts/aot_check.py --export) instead of a temporary folder")
    ap.add_argument("--export_platforms", default="cpu", help="platforms of --segmenter's exports")
    ap.add_argument("--paper_lidar", default="64x1900", help="BEAMSxAZIMUTH of the paper config's frame")
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    sizes = [s for s in args.sizes.split(",") if s]
    bad = [s for s in sizes if s not in SIZES]
    if bad:
        ap.error(f"--sizes: {', '.join(bad)} not in {', '.join(SIZES)}")
    from sfpnet_jax.model.config import PAPER_CONFIG

    kernels = PAPER_CONFIG.kernels_per_level()
    result = {"config": "paper", "voxel_size": VOXEL_SIZE, "cpu": [], "targets": []}
    if not args.no_cpu:
        print(f"{'size':>6} {'voxels':>8} {'pairs':>10} {'host s':>8} {'device s':>9} {'dev/host':>9} "
              f"{'1st call s':>10} identical")
        for size in sizes:
            r = bench_cpu(size, kernels, args.repeats)
            result["cpu"].append(r)
            print(f"{size:>6} {r['voxels']:>8} {r['pairs']:>10} {r['host_s']:>8.3f} {r['device_s']:>9.3f} "
                  f"{r['device_over_host']:>8.2f}x {r['device_first_call_s']:>10.1f} {r['identical']}")
    for target in filter(None, args.targets.split(",")):
        for size in sizes:
            r = bench_target(target, size, kernels)
            result["targets"].append(r)
            if "skipped" in r:
                print(f"{target} {size}: skipped ({r['skipped']})")
                continue
            print(f"{target} {size}: rows {r['rows']}, temporaries {r['temp_bytes'] / 1e9:.3f} GB, "
                  f"peak {r['peak_bytes'] / 1e9:.3f} GB, kernels {r.get('kernels', '-')}, "
                  f"loop iterations {r.get('loop_iterations', '-')}, compile {r['compile_s']:.1f} s")
    result["segmenter"] = []
    forms = tuple(args.forms.split(","))
    for which in filter(None, args.segmenter.split(",")):
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            r = bench_segmenter(which, args.repeats, pathlib.Path(args.keep_exports or tmp),
                                args.paper_lidar if which == "paper" else None, forms,
                                tuple(args.export_platforms.split(",")))
        result["segmenter"].append(r)
        for t in forms:
            print(f"Segmenter {which} ({r['points']} points, {r['voxels']} voxels), {t}: segment p50 "
                  f"{r['forms'][t]['segment_p50_s']:.3f} s, host share {100 * r['forms'][t]['host_share']:.1f}%, "
                  f"first segment {r[f'{t}_first_segment_s']:.1f} s")
        for t in forms[1:]:
            print(f"  {t} / {forms[0]}: {r[f'{t}_over_{forms[0]}']:.2f}x; labels equal on "
                  f"{100 * r[f'labels_equal_{t}']:.2f}% of points")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

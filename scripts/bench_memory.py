"""Memory of the training step at real sizes: XLA's memory analysis of the compiled paper step
for each conv lowering and remat choice, on simulated frames of ~30k, ~75k and ~115k voxels
(0.05 m, SemanticKITTI-like), and the largest per-device batch that fits an 80 GB / 141 GB
accelerator.

    python scripts/bench_memory.py [--points 30k:1,75k:1,115k:1,115k:2] [--impls scan,chunked,flat]
                                   [--remat none|norm|block|level,...] [--chunk-mb 64] [--config paper|default]
                                   [--run-cpu [--steps 3]] [--official DIR] [--json PATH]

Every point (frame size x frames per step x lowering x remat) is compiled in its own subprocess
(``jax.jit(step).lower(...).compile().memory_analysis()``: nothing is run, so the accelerator
lowerings are never executed at paper size here). Reported per point: XLA's argument, output,
aliased (donated state) and temporary bytes, the peak ``args + outputs - aliased + temps``,
temporary bytes per voxel, the temporaries' ratio to the ``scan`` lowering's at the same
point, and the bytes of activations JAX's autodiff saves for the backward pass
(``saved_residuals`` of the training forward, traced on shapes: it shows what remat changes
whatever a backend's scheduler then makes of it). Per lowering and remat choice the peak is fitted
linearly in the frames per step (from the measured batch sizes of the largest frame size: two or
more batch sizes give the slope; one batch size alone gives a conservative fit in which
everything but the train state scales with the batch) and the largest per-device batch that fits
80 GB (H100) and 141 GB (H200), state included, is **extrapolated** from that fit (the nominal
capacities; a JAX process can use about 75 % of it by default, ``XLA_PYTHON_CLIENT_MEM_FRACTION`` raises that).

``--run-cpu`` (alias ``--run``) also runs the step of each point: on CPU the process's peak RSS
(VmHWM) after compilation (state and batch allocated, program compiled), over the first step
(VmHWM reset after compilation; its state is host memory and cannot be donated) and in the
steady state (VmHWM reset after the first step, then ``--steps`` steps), on a GPU ``peak_bytes_in_use`` of the
device and the median step time. ``--official DIR`` trains the authors' network one step at a
time on the same frames (needs torch + spconv; skipped with a reason when they are missing) and
reports its peak RSS next to ours, measured the same way: through the first step, in the steady
state (VmHWM reset after the first step) and the whole run's peak (the larger).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import subprocess
import sys
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
sys.path.insert(0, str(REPO))

from harness.rss import reset_hwm, vm_bytes  # noqa: E402  (scripts/ is on the path now)
from sfpnet_jax.model.config import REMAT_CHOICES  # noqa: E402

# Simulated spinning lidar (beams, azimuth steps) per nominal frame size at 0.05 m voxels
# (measured: 32,541 / 74,568 / ~115k voxels for seed 0).
SIZES = {"30k": (32, 1500), "75k": (64, 1900), "115k": (96, 2150)}
VOXEL_SIZE = 0.05
CAPACITIES = {"80GB": 80e9, "141GB": 141e9}
IMPLS = ("scan", "flat", "chunked", "grouped", "accelerator")
REMATS = REMAT_CHOICES
DEFAULT_POINTS = "30k:1,75k:1,115k:1,115k:2"


class BenchArgumentError(ValueError):
    """A bad command-line argument (printed as ``error: ...``, exit 2)."""


def lidar_spec(size: str):
    from sfpnet_jax.data.simulator import LIDARS

    beams, azimuth = SIZES[size]
    return dataclasses.replace(LIDARS["spinning"], n_beams=beams, n_azimuth=azimuth)


def parse_points(text: str) -> list[tuple[str, int]]:
    """``"30k:1,115k:2"`` -> ``[("30k", 1), ("115k", 2)]``."""
    out = []
    for item in filter(None, (p.strip() for p in text.split(","))):
        size, _, batch = item.partition(":")
        if size not in SIZES:
            raise BenchArgumentError(f"--points: unknown frame size {size!r} in {item!r} "
                                     f"(choose from {', '.join(SIZES)})")
        try:
            b = int(batch or 1)
        except ValueError:
            raise BenchArgumentError(f"--points: batch of {item!r} is not an integer") from None
        if b < 1:
            raise BenchArgumentError(f"--points: batch of {item!r} must be >= 1")
        out.append((size, b))
    if not out:
        raise BenchArgumentError("--points is empty")
    return out


def parse_choices(text: str, allowed: tuple[str, ...], flag: str) -> list[str]:
    vals = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in vals if v not in allowed]
    if bad or not vals:
        raise BenchArgumentError(f"{flag}: {', '.join(bad) or 'nothing'} not in {', '.join(allowed)}")
    return vals


def _nbytes(tree) -> int:
    import jax
    import numpy as np

    return int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree)))


def residual_bytes(model_cfg, state, host, switches) -> dict:
    """What reverse-mode autodiff keeps for the backward pass of the model's training forward
    (``jax._src.ad_checkpoint.saved_residuals``, traced on shapes only): bytes of the
    activations saved (``saved``) and of saved values that are the step's own inputs
    (parameters, the batch and its rulebooks: ``inputs``). Independent of how a backend
    schedules the program, so it shows rematerialisation's effect even where XLA:CPU's
    temporaries do not."""
    import jax

    from sfpnet_jax.model.sfpnet import SFPNet
    from sfpnet_jax.train.step_profile import saved_activation_bytes

    model = SFPNet(model_cfg.replace(bn_axis_name=None))   # one device: no statistics all-reduce
    sds = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype)
    params = jax.tree_util.tree_map(sds, state.params)
    stats = jax.tree_util.tree_map(sds, state.batch_stats)
    batch0 = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), host)
    saved, inputs, count = saved_activation_bytes(model, params, stats, batch0, switches)
    return {"saved_residual_bytes": saved, "saved_input_bytes": inputs,
            "saved_residual_count": count}


def measure_point(config_name: str, size: str, batch: int, impl: str, remat: str, chunk_mb: int,
                  dtype: str, run_steps: int) -> dict:
    """In a subprocess: compile (and with ``run_steps`` > 0 run) one training step."""
    import jax
    import numpy as np

    from harness.frames import paper_frame_batch
    from sfpnet_jax.model.sfpnet import Switches, count_params
    from sfpnet_jax.train import make_optimizer
    from sfpnet_jax.train.heap import release_free_heap
    from sfpnet_jax.train.parallel import make_mesh, replicate, shard_batch
    from sfpnet_jax.train.state import create_train_state
    from sfpnet_jax.train.step import create_model, make_train_step

    t0 = time.perf_counter()
    config, info, model_cfg, frames, fv, host, _ = paper_frame_batch(
        config_name, VOXEL_SIZE if config_name == "paper" else 0.1, batch, dtype, lidar_spec(size))
    host_s = time.perf_counter() - t0
    model_cfg = model_cfg.replace(conv_impl=impl, remat=remat, conv_chunk_bytes=int(chunk_mb) << 20)
    opt_cfg = config.optimizer.copy_and_resolve_references()
    opt_cfg.total_steps = 1000
    opt_cfg.clip_grad_norm = None
    optimizer, schedule = make_optimizer(opt_cfg)
    mesh = make_mesh(1)
    model = create_model(model_cfg)
    step = make_train_step(model, optimizer, schedule, config.loss, info.ignore_label, mesh)
    key = jax.random.PRNGKey(0)
    sw = Switches.full(model_cfg.focal_level)
    valid = np.asarray(host.levels[0].valid)
    out = {"config": config_name, "size": size, "frames_per_step": batch, "impl": impl,
           "resolved_impl": __import__("sfpnet_jax.sparse.ops", fromlist=["x"]).resolve_impl(impl),
           "remat": remat, "chunk_mb": chunk_mb, "dtype": dtype, "params": count_params(model_cfg),
           "voxels": int(valid.sum()), "voxels_per_frame": [int(len(v.coords)) for v in fv],
           "capacity_rows": int(valid.size), "host_prep_s": host_s,
           "backend": jax.default_backend(), "device": str(jax.local_devices()[0].device_kind)}
    if run_steps > 0:
        state = create_train_state(model_cfg, optimizer, 0)      # as the training loop holds it
        args = (state, shard_batch(host, mesh), replicate(key, mesh), replicate(sw, mesh))
    else:
        state = jax.eval_shape(lambda: create_train_state(model_cfg, optimizer, 0))
        args = (state, host, key, sw)
    t0 = time.perf_counter()
    out.update(residual_bytes(model_cfg, state, host, sw))
    out["residuals_trace_s"] = time.perf_counter() - t0
    out["state_bytes"] = _nbytes(state)
    out["batch_bytes"] = _nbytes(host)
    t0 = time.perf_counter()
    compiled = step.lower(*args).compile()
    out["compile_s"] = time.perf_counter() - t0
    ma = compiled.memory_analysis()
    for name in ("argument", "output", "alias", "temp", "generated_code"):
        out[f"{name}_bytes"] = int(getattr(ma, f"{name}_size_in_bytes"))
    out["peak_bytes"] = out["argument_bytes"] + out["output_bytes"] - out["alias_bytes"] + out["temp_bytes"]
    out["temp_bytes_per_voxel"] = out["temp_bytes"] / max(out["voxels"], 1)
    out["rss_hwm_after_compile_bytes"] = vm_bytes("VmHWM")
    out["rss_after_compile_untrimmed_bytes"] = vm_bytes("VmRSS")
    release_free_heap()                  # as the training loop does after a compile
    if run_steps > 0:
        out.update(_run(compiled, args, run_steps))
    return out


def _run(compiled, args, steps: int) -> dict:
    """Run the compiled step ``steps`` + 1 times (the first is a warm-up), recording the
    first step's and the steady-state peak RSS (VmHWM reset after compilation and after the
    first step) or the device's peak memory."""
    import jax
    import numpy as np

    res = {"rss_after_compile_bytes": vm_bytes("VmRSS"), "hwm_reset": reset_hwm()}
    state, rest = args[0], args[1:]
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        state, m = compiled(state, *rest)
        jax.block_until_ready(m)
        if i:
            times.append(time.perf_counter() - t0)
        else:   # the first step's peak apart: its state was host memory, not donatable
            res["rss_first_step_hwm_bytes"] = vm_bytes("VmHWM")
            reset_hwm()
    res["step_s_median"] = float(np.median(times)) if times else None
    res["step_s_all"] = times
    res["loss"] = float(np.asarray(m["loss"]))
    res["rss_steady_hwm_bytes"] = vm_bytes("VmHWM")
    stats = jax.local_devices()[0].memory_stats() or {}
    res["device_peak_bytes"] = stats.get("peak_bytes_in_use")
    return res


def official_point(official_dir: str, size: str, steps: int) -> dict:
    """In a subprocess: the authors' network (torch + spconv) on the same frame, one frame per
    step: total and steady-state peak RSS (``harness.official.official_bench``) and step time."""
    try:
        import spconv  # noqa: F401
        import torch  # noqa: F401
    except ImportError as e:
        return {"size": size, "skipped": f"the authors' model needs torch and spconv ({e})"}
    from harness.official import official_bench

    out = official_bench(official_dir, steps, VOXEL_SIZE, 1, lidar=lidar_spec(size))
    out["size"] = size              # peak_rss_mb: total peak; rss_steady_hwm_bytes: steady state
    return out


def _child(cmd: list[str], timeout: float | None) -> dict:
    """Run ``cmd`` (this script in child mode) and return its RESULT json, or an error record."""
    t0 = time.perf_counter()
    try:
        res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout,
                             env=dict(os.environ))
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    for line in res.stdout.splitlines():
        if line.startswith("RESULT"):
            out = json.loads(line[len("RESULT"):])
            out["child_wall_s"] = time.perf_counter() - t0
            return out
    tail = (res.stderr or res.stdout).strip().splitlines()[-8:]
    return {"error": f"child exited {res.returncode}: " + " | ".join(tail)}


def fit_batches(rows: list[dict]) -> dict | None:
    """Linear fit of the peak in the batch's voxels, ``peak = intercept + slope * voxels``,
    over the rows (one lowering/remat/frame size), and the largest per-device batch of frames of
    that size's mean voxel count under each capacity (extrapolated). The fit is in voxels, not
    frames, because simulated frames of one nominal size differ (seeds 0 and 1 at "115k":
    117,052 and 135,149 voxels) and memory follows the voxels."""
    rows = [r for r in rows if "peak_bytes" in r]
    if not rows:
        return None
    xs = [float(r["voxels"]) for r in rows]
    ys = [float(r["peak_bytes"]) for r in rows]
    per_frame = sum(r["voxels"] / r["frames_per_step"] for r in rows) / len(rows)
    bs = sorted({r["frames_per_step"] for r in rows})
    if len(set(xs)) >= 2:
        mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
        slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
        intercept = my - slope * mx
        how = f"linear in voxels over batches {','.join(map(str, bs))}"
    else:
        state = max(r["state_bytes"] for r in rows)
        slope = (ys[0] - state) / xs[0]
        intercept = state
        how = f"one batch ({bs[0]}): all but the state ({state / 1e9:.2f} GB) assumed to scale with the voxels"
    per_frame_bytes = slope * per_frame
    fits = {name: (max(0, math.floor((cap - intercept) / per_frame_bytes)) if per_frame_bytes > 0 else None)
            for name, cap in CAPACITIES.items()}
    return {"intercept_bytes": intercept, "bytes_per_voxel": slope, "voxels_per_frame": per_frame,
            "bytes_per_frame": per_frame_bytes, "max_batch": fits, "fit": how, "batches": bs,
            "peak_at_8_bytes": intercept + 8 * per_frame_bytes}


def _gb(x) -> str:
    return "-" if x is None else f"{x / 1e9:.2f}"


def print_tables(points: list[dict], fits: list[dict], official: list[dict]) -> None:
    scan_temp = {(r["size"], r["frames_per_step"], r["remat"]): r["temp_bytes"]
                 for r in points if r.get("impl") == "scan" and "temp_bytes" in r}
    print("\n| frames | voxels | lowering | remat | args GB | out GB | aliased GB | temps GB | peak GB "
          "| temp B/voxel | temps / scan | saved activations GB | compile s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in points:
        if "error" in r:
            print(f"| {r.get('frames_per_step')} x {r.get('size')} | - | {r.get('impl')} | {r.get('remat')} "
                  f"| error: {r['error'][:80]} |")
            continue
        ref = scan_temp.get((r["size"], r["frames_per_step"], r["remat"]))
        ratio = f"{r['temp_bytes'] / ref:.2f}" if ref else "-"
        name = r["impl"] + (f" {r['chunk_mb']} MiB" if r["impl"] in ("chunked", "grouped", "accelerator") else "")
        if r.get("dtype", "float32") != "float32":
            name += f" {r['dtype']}"
        print(f"| {r['frames_per_step']} x {r['size']} | {r['voxels']:,} | {name} | {r['remat']} "
              f"| {_gb(r['argument_bytes'])} | {_gb(r['output_bytes'])} | {_gb(r['alias_bytes'])} "
              f"| {_gb(r['temp_bytes'])} | {_gb(r['peak_bytes'])} | {r['temp_bytes_per_voxel']:,.0f} "
              f"| {ratio} | {_gb(r.get('saved_residual_bytes'))} | {r['compile_s']:.0f} |")
    ran = [r for r in points if "step_s_median" in r]
    if ran:
        print("\n| frames | lowering | remat | step s | RSS HWM after compile GB | first step RSS HWM GB "
              "| steady-state RSS HWM GB | device peak GB |")
        print("|---|---|---|---|---|---|---|---|")
        for r in ran:
            print(f"| {r['frames_per_step']} x {r['size']} | {r['impl']} | {r['remat']} "
                  f"| {r['step_s_median']:.2f} | {_gb(r.get('rss_hwm_after_compile_bytes'))} "
                  f"| {_gb(r.get('rss_first_step_hwm_bytes'))} "
                  f"| {_gb(r.get('rss_steady_hwm_bytes'))} | {_gb(r.get('device_peak_bytes'))} |")
    if fits:
        print("\nLargest per-device batch (extrapolated, state included; nominal capacity):")
        print("| size | lowering | remat | fixed GB | B per voxel | voxels per frame | GB per frame "
              "| peak at 8 frames GB | max batch 80 GB | max batch 141 GB | fit |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for f in fits:
            print(f"| {f['size']} | {f['impl']} | {f['remat']} | {_gb(f['intercept_bytes'])} "
                  f"| {f['bytes_per_voxel']:,.0f} | {f['voxels_per_frame']:,.0f} | {_gb(f['bytes_per_frame'])} "
                  f"| {_gb(f['peak_at_8_bytes'])} | {f['max_batch']['80GB']} "
                  f"| {f['max_batch']['141GB']} | {f['fit']} |")
    for o in official:
        if "skipped" in o:
            print(f"\nauthors' model at {o['size']}: skipped ({o['skipped']})")
        elif "error" in o:
            print(f"\nauthors' model at {o.get('size')}: error ({o['error']})")
        else:
            print(f"\nauthors' model at {o['size']} ({o['voxels_per_frame']:.0f} voxels): step "
                  f"{o['step_s_median']:.2f} s, peak RSS {o['peak_rss_mb'] * 2**20 / 1e9:.2f} GB "
                  f"(whole run), steady-state RSS HWM {_gb(o.get('rss_steady_hwm_bytes'))} GB")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", default=DEFAULT_POINTS,
                    help=f"frame size:frames per step, comma separated (sizes {', '.join(SIZES)}; "
                         f"default {DEFAULT_POINTS})")
    ap.add_argument("--impls", default="scan,chunked,flat", help=f"lowerings ({', '.join(IMPLS)})")
    ap.add_argument("--remat", default="none", help=f"remat choices ({', '.join(REMATS)})")
    ap.add_argument("--chunk-mb", type=int, default=64, help="conv_chunk_bytes in MiB (chunked lowerings)")
    ap.add_argument("--config", default="paper", choices=("paper", "default"),
                    help="paper configuration (default) or the small default one (quick checks)")
    ap.add_argument("--dtype", default="float32", help="compute dtype: float32 or bfloat16")
    ap.add_argument("--run-cpu", "--run", dest="run", action="store_true",
                    help="also run each point's step: peak RSS after compilation and in the steady "
                         "state (CPU), peak device memory (GPU), step time")
    ap.add_argument("--steps", type=int, default=3, help="steps timed with --run-cpu (after one warm-up)")
    ap.add_argument("--official", default=None, metavar="DIR",
                    help="the authors' repository: their model's peak RSS on the same frames")
    ap.add_argument("--timeout", type=float, default=3600, help="seconds per point")
    ap.add_argument("--json", default=None)
    ap.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                    help="print the tables (and write --json) from earlier runs' JSON files, no compiling")
    ap.add_argument("--_point", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_official_size", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args._point:
        size, batch, impl, remat = args._point.split(":")
        print("RESULT" + json.dumps(measure_point(args.config, size, int(batch), impl, remat,
                                                  args.chunk_mb, args.dtype,
                                                  args.steps if args.run else 0)), flush=True)
        return 0
    if args._official_size:
        print("RESULT" + json.dumps(official_point(args.official, args._official_size, args.steps)),
              flush=True)
        return 0
    try:
        points = parse_points(args.points)
        impls = parse_choices(args.impls, IMPLS, "--impls")
        remats = parse_choices(args.remat, REMATS, "--remat")
        if args.chunk_mb <= 0:
            raise BenchArgumentError("--chunk-mb must be positive")
        if args.steps < 1:
            raise BenchArgumentError("--steps must be >= 1")
        if args.official and not (pathlib.Path(args.official) / "model" / "backbone.py").exists():
            raise BenchArgumentError(f"--official {args.official}: no model/backbone.py there")
    except BenchArgumentError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    if args.merge:
        results, official = [], []
        for path in args.merge:
            d = json.loads(pathlib.Path(path).read_text())
            results += d.get("points", [])
            official += d.get("official", [])
        return _report(results, official, [s for s in SIZES if any(r.get("size") == s for r in results)],
                       sorted({r["impl"] for r in results}, key=IMPLS.index),
                       sorted({r["remat"] for r in results}, key=REMATS.index), args.json)

    base = [sys.executable, __file__, "--config", args.config, "--chunk-mb", str(args.chunk_mb),
            "--dtype", args.dtype, "--steps", str(args.steps)] + (["--run"] if args.run else [])
    results = []
    for size, batch in points:
        for impl in impls:
            for remat in remats:
                print(f"compiling {batch} x {size}, {impl}, remat {remat} ...", file=sys.stderr, flush=True)
                r = _child(base + ["--_point", f"{size}:{batch}:{impl}:{remat}"], args.timeout)
                r.setdefault("size", size)
                r.setdefault("frames_per_step", batch)
                r.setdefault("impl", impl)
                r.setdefault("remat", remat)
                results.append(r)
                brief = (r["error"] if "error" in r else
                         f"temps {_gb(r['temp_bytes'])} GB, peak {_gb(r['peak_bytes'])} GB, "
                         f"compile {r['compile_s']:.0f} s")
                print(f"  {brief}", file=sys.stderr, flush=True)
    sizes = [s for s in SIZES if any(p[0] == s for p in points)]
    official = []
    if args.official:
        for size in sizes:
            o = _child([sys.executable, __file__, "--official", args.official, "--steps",
                        str(args.steps), "--_official_size", size], args.timeout)
            o.setdefault("size", size)
            official.append(o)
    return _report(results, official, sizes, impls, remats, args.json)


def _report(results: list[dict], official: list[dict], sizes: list[str], impls: list[str],
            remats: list[str], json_path: str | None) -> int:
    """Fits for the largest frame size, the tables, the JSON; exit status 1 if a point failed."""
    top = sizes[-1]
    fits = []
    variants = sorted({(r.get("dtype", "float32"), r.get("chunk_mb", 64)) for r in results})
    for impl in impls:
        for remat in remats:
            for dtype, chunk_mb in variants:
                f = fit_batches([r for r in results if r["size"] == top and r["impl"] == impl
                                 and r["remat"] == remat and r.get("dtype", "float32") == dtype
                                 and r.get("chunk_mb", 64) == chunk_mb])
                if f:
                    name = impl + (f" {chunk_mb} MiB" if impl in ("chunked", "grouped", "accelerator") else "")
                    name += "" if dtype == "float32" else f" {dtype}"
                    fits.append(dict(f, size=top, impl=name, remat=remat))
    print_tables(results, fits, official)
    if json_path:
        pathlib.Path(json_path).write_text(json.dumps(
            {"points": results, "fits": fits, "official": official, "voxel_size": VOXEL_SIZE,
             "sizes": {k: {"beams": v[0], "azimuth": v[1]} for k, v in SIZES.items()},
             "capacities_bytes": CAPACITIES}, indent=1))
    return 0 if all("error" not in r for r in results) else 1


if __name__ == "__main__":
    from sfpnet_jax.cli import run, use_huge_pages

    use_huge_pages()
    sys.exit(run(main))

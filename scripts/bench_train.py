"""Training throughput benchmark: step time, frames/s and peak memory of the jitted training
step (paper configuration and the small default) on a standard simulated frame, the input
pipeline's frames/s, and optionally the embedded default run end to end.

    python scripts/bench_train.py [--configs paper,default] [--steps 5] [--json PATH]
                                  [--profile] [--official DIR [--torch_threads 1] [--rounds R]]
                                  [--paper_voxel_size 0.1] [--paper_lidar BEAMSxAZIMUTH]
                                  [--pipeline] [--default-run]

Each configuration runs in its own subprocess so that peak memory (max RSS) is its own. The
state is replicated on the mesh as the training loop holds it (the step compiles once).

Always reported: the **useful FLOPs** of a step (real pairs and valid rows only, no padding:
every sparse conv's forward, input gradient and weight gradient, the linear layers) and the
**MFU** = useful FLOP/s / dense float32 matmul FLOP/s measured in the same process.

``--profile``: a per-module breakdown, per U-Net level (focal convs k3/k5/k7 with their GELU,
residual convs, down/up, linear layers, BatchNorm+ReLU/LayerNorm, optimizer update; forward
and backward), every layer jitted alone on the real rulebooks and capacities (read off the
parameter tree), plus the step's own program cut into forward / forward+backward / whole step
(the three timed in turns, 3 rounds).

``--official DIR``: the authors' ``Semantic`` network built from the user's copy of their
repository (``DIR/model/backbone.py``; never copied into this project), paper configuration,
trained one step at a time (AdamW, one frame) on the same voxels, with ``--torch_threads``
torch threads (their spconv CPU path is deterministic with 1). The CPU-only patches are
applied at import time (stand-ins in ``sys.modules``, spconv's stream getter, the positional
embedding's device); their files are not edited. Needs torch and spconv (``spconv`` extra).
With ``--rounds R`` (R > 1) the two paper-config steps are interleaved: both networks stay warm
in their own processes and take turns, ``--steps`` steps each per round, and the reported ratio
is the median of the R rounds' ratios, so a shared machine's drift hits both sides alike.

``--paper_lidar BEAMSxAZIMUTH`` (e.g. ``32x1500`` with ``--paper_voxel_size 0.05``: 32,541
voxels, bench_memory's "30k" frame) gives the paper configuration (ours and the authors') the
frames of a spinning LiDAR with that many beams and azimuth steps instead of the default one.

The pieces live elsewhere: FLOP counting, tile utilisation and the per-layer profile in
``sfpnet_jax.train.step_profile``; the benchmark frame, the authors' network, the interleaved
rounds and the default run in ``scripts/harness/``; the default run's plot in
``scripts/plot_default_run.py``.

Target kept here, not in a unit test: ``python -m experiments.train`` (no arguments) finishes
in at most 15 minutes on a 2-core CPU (``--default-run`` measures it).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
if str(REPO / "scripts") not in sys.path:
    sys.path.insert(0, str(REPO / "scripts"))

from harness.rounds import interleaved_rounds, serve_rounds  # noqa: E402


def step_bench(which: str, steps: int, voxel_size: float, batch: int, dtype: str = "float32",
               profile: bool = False, serve: bool = False, lidar=None) -> dict:
    """Runs inside a subprocess: time the training step of one configuration (state replicated
    on the mesh, as the training loop holds it, so the step compiles once)."""
    import jax
    import numpy as np

    from harness.frames import first_device, paper_frame_batch
    from sfpnet_jax.model.sfpnet import Switches, count_params
    from sfpnet_jax.train import make_optimizer
    from sfpnet_jax.train.parallel import make_mesh, replicate, shard_batch
    from sfpnet_jax.train.state import create_train_state
    from sfpnet_jax.train.step import create_model, make_train_step
    from sfpnet_jax.train.step_profile import (dense_matmul_flops, device_peak_mb, in_situ_split,
                                               profile_layers, profile_optimizer, profile_table,
                                               step_layers, tile_utilization, trace_categories,
                                               useful_flops)

    config, info, model_cfg, frames, fv, host, t_host = paper_frame_batch(
        which, voxel_size, batch, dtype, lidar if which == "paper" else None)
    opt_cfg = config.optimizer.copy_and_resolve_references()
    opt_cfg.total_steps = 1000
    opt_cfg.clip_grad_norm = None
    optimizer, schedule = make_optimizer(opt_cfg)
    mesh = make_mesh(1)
    model = create_model(model_cfg)
    state = replicate(jax.device_get(create_train_state(model_cfg, optimizer, 0)), mesh)
    step = make_train_step(model, optimizer, schedule, config.loss, info.ignore_label, mesh)
    dev = shard_batch(host, mesh)
    key = replicate(jax.random.PRNGKey(0), mesh)
    sw = replicate(Switches.full(model_cfg.focal_level), mesh)
    t0 = time.perf_counter()
    state, m = step(state, dev, key, sw)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0

    def run_steps(n: int) -> list[float]:
        nonlocal state, m
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            state, m = step(state, dev, key, sw)
            jax.block_until_ready(m)
            out.append(time.perf_counter() - t0)
        return out

    rounds = serve_rounds(run_steps, steps) if serve else [run_steps(steps)]
    times = [t for r in rounds for t in r]
    med = float(np.median(times))
    dense = dense_matmul_flops()
    host0 = first_device(host)                          # this device's slice
    params = jax.device_get(state.params)
    layers = step_layers(model_cfg, params, host0)
    flops = useful_flops(layers)
    out = {
        "config": which, "dtype": dtype, "params": count_params(model_cfg), "frames_per_step": batch,
        "points_per_frame": float(np.mean([len(f.points) for f in frames])),
        "voxels_per_frame": float(np.mean([len(v.coords) for v in fv])), "voxel_size": float(config.voxel_size),
        "first_step_s (compile+run)": compile_s, "step_s_median": med, "step_s_all": times,
        "step_s_rounds": rounds,
        "frames_per_s": batch / med,
        "host_prep_s_per_frame": t_host, "host_frames_per_s_per_core": 1.0 / t_host,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "device": str(jax.local_devices()[0].device_kind), "device_peak_mb": device_peak_mb(),
        "loss": float(np.asarray(m["loss"])),
        "useful_gflop": flops["total"] / 1e9, "useful_gflop_parts": {k: v / 1e9 for k, v in flops.items()},
        "dense_matmul_gflops": dense / 1e9, "mfu": flops["total"] / med / dense,
        "tile_utilization": tile_utilization(host0),
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),
    }
    if profile:
        out["in_situ"], state = in_situ_split(model, model_cfg, config, info, mesh, step, state, dev, key, sw)
        out["trace"] = trace_categories(lambda s: step(s, dev, key, sw)[1], state)
    del state
    if profile:
        timed = profile_layers(layers, host0, model_cfg)
        opt_s = profile_optimizer(optimizer, params)
        prof = profile_table(timed, opt_s, med, dense)
        prof["in_situ"] = out.pop("in_situ")
        prof["trace"] = out.pop("trace")
        out["profile"] = prof
        out["profile_layers"] = [{k: v for k, v in r.items()} for r in timed]
    return out


def pipeline_bench(num_batches: int) -> dict:
    """Frames/s of the default config's grain pipeline (workers included)."""
    from experiments import common
    from sfpnet_jax.data import pipeline as input_pipeline

    config = common.load_config("synthetic")
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    ds = common.make_dataset(config, "train")
    it = input_pipeline.train_batches(ds, config, model_cfg, 1, 0)
    next(it)
    t0 = time.perf_counter()
    for _ in range(num_batches):
        next(it)
    dt = time.perf_counter() - t0
    it.close()
    return {"pipeline_frames_per_s": num_batches * config.batch_size / dt, "workers": int(config.num_workers)}


def print_profile(prof: dict, flops: dict, dense_flops: float, step_s: float) -> None:
    """The per-module profile of one configuration (``--profile``) as a table."""
    print("\nper-module profile (each layer jitted alone on the real shapes; ms per step, "
          "summed over the layers of a group; backward = fwd+bwd - fwd)")
    print(f"{'level':>5s} {'group':12s} {'layers':>6s} {'fwd ms':>8s} {'bwd ms':>8s} {'bwd/fwd':>7s} "
          f"{'GFLOP':>7s} {'MFU':>6s}")
    for r in prof["rows"]:
        ratio = r["bwd_ms"] / r["fwd_ms"] if r["fwd_ms"] > 0 else float("nan")
        print(f"{r['level']:5d} {r['group']:12s} {r['layers']:6d} {r['fwd_ms']:8.1f} {r['bwd_ms']:8.1f} "
              f"{ratio:7.2f} {r['gflop']:7.1f} {r['mfu']:6.1%}")
    by_level = {}
    for r in prof["rows"]:
        by_level.setdefault(r["level"], [0.0, 0.0, 0.0])
        by_level[r["level"]][0] += r["fwd_ms"]
        by_level[r["level"]][1] += r["bwd_ms"]
        by_level[r["level"]][2] += r["gflop"]
    for lvl, (f, b, g) in by_level.items():
        print(f"{lvl:5d} {'(level)':12s} {'':6s} {f:8.1f} {b:8.1f} {b / max(f, 1e-9):7.2f} {g:7.1f}")
    print(f"modules fwd {prof['modules_fwd_s'] * 1e3:.0f} ms + bwd {prof['modules_bwd_s'] * 1e3:.0f} ms "
          f"+ optimizer update {prof['optimizer_s'] * 1e3:.0f} ms = {prof['sum_s'] * 1e3:.0f} ms; "
          f"measured step {step_s * 1e3:.0f} ms (unaccounted {prof['unaccounted_s'] * 1e3:.0f} ms: loss, "
          "residual adds, concatenations, copies, fusion differences)")
    if "in_situ" in prof:
        s = prof["in_situ"]
        print(f"in the step's own program: forward {s['forward_s']:.2f} s, backward {s['backward_s']:.2f} s, "
              f"optimizer update and the rest {s['update_s']:.2f} s (step {s['step_s']:.2f} s; "
              f"{len(s['rounds']['step_s'])} interleaved rounds)")
    if "trace" in prof:
        print("XLA:CPU thunk time of one traced step by op kind (loops include their bodies, so rows overlap):")
        for t in prof["trace"]:
            print(f"  {t['ms']:9.1f} ms  x{t['count']:6d}  {t['op']}")
    print(f"useful FLOP per step: {flops['total'] / 1e9:.1f} GFLOP (forward {flops['forward'] / 1e9:.1f}, "
          f"dx {flops['dx'] / 1e9:.1f}, dW {flops['dw'] / 1e9:.1f}); dense f32 matmul {dense_flops / 1e9:.0f} "
          f"GFLOP/s; MFU {flops['total'] / step_s / dense_flops:.1%}")


def build_parser() -> argparse.ArgumentParser:
    """The command's flags (``--_official``, ``--_child``, ``--_serve``: the child modes)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="default,paper")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1, help="frames per step")
    ap.add_argument("--paper_voxel_size", type=float, default=0.1)
    ap.add_argument("--paper_lidar", default=None, metavar="BEAMSxAZIMUTH",
                    help="the paper config's frames from this spinning LiDAR (e.g. 32x1500)")
    ap.add_argument("--pipeline", action="store_true", help="also measure the input pipeline")
    ap.add_argument("--default-run", action="store_true", help="also run the default training end to end")
    ap.add_argument("--default-run-plot", default=None, help="learning-curve PNG of --default-run")
    ap.add_argument("--default-run-workdir", default=None, help="keep --default-run's workdir here")
    ap.add_argument("--plot-from", default=None, metavar="JSON",
                    help="only redraw --default-run-plot from the 'default_run' of a saved --json")
    ap.add_argument("--dtype", default="float32", help="compute dtype: float32 or bfloat16")
    ap.add_argument("--profile", action="store_true",
                    help="per-module time breakdown of the step (per level, forward/backward)")
    ap.add_argument("--official", default=None, metavar="DIR",
                    help="also time the authors' network from DIR (their repository: model/backbone.py) "
                         "on the same voxels; needs torch and spconv (the 'spconv' extra)")
    ap.add_argument("--torch_threads", type=int, default=1,
                    help="torch threads for --official (spconv's CPU path is deterministic with 1)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="with --official: ours and theirs (the paper config), warm, take turns for "
                         "this many rounds of --steps steps, and the ratio is the median of the rounds' "
                         "ratios (robust to a shared machine's drift)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--_official", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_serve", action="store_true", help=argparse.SUPPRESS)
    return ap


def run_configs(args, configs: list[str], interleave: bool) -> tuple[list[dict], dict | None, list | None]:
    """Every configuration's step in its own child process (the paper config interleaved with
    the authors' network when ``interleave``); returns the results, the authors' result of the
    interleaved rounds and their per-round ratios (None without them)."""
    def child_cmd(which: str) -> list[str]:
        cmd = [sys.executable, __file__, "--_child", which, "--steps", str(args.steps), "--batch", str(args.batch),
               "--paper_voxel_size", str(args.paper_voxel_size), "--dtype", args.dtype]
        cmd += ["--paper_lidar", args.paper_lidar] if args.paper_lidar else []
        return cmd + (["--profile"] if args.profile else [])

    results, off, round_ratios = [], None, None
    for which in configs:
        if interleave and which == "paper":
            try:
                ours, off, round_ratios = interleaved_rounds(child_cmd("paper"), official_cmd(args), args.rounds)
                results.append(ours)
            except RuntimeError as e:
                print(e, file=sys.stderr)
                results.append({"config": which, "error": str(e)[-500:]})
            continue
        cmd = child_cmd(which)
        res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=dict(os.environ))
        if res.returncode != 0:
            print(res.stderr[-2000:], file=sys.stderr)
            results.append({"config": which, "error": res.stderr[-500:]})
            continue
        results.append(json.loads(res.stdout.split("RESULT")[-1]))
    return results, off, round_ratios


def official_cmd(args) -> list[str]:
    """The child command timing the authors' network (``--_official``)."""
    return [sys.executable, __file__, "--_official", str(args.official), "--steps", str(args.steps),
            "--paper_voxel_size", str(args.paper_voxel_size), "--torch_threads", str(args.torch_threads)] + (
                ["--paper_lidar", args.paper_lidar] if args.paper_lidar else [])


def print_steps(results: list[dict], dtype: str) -> None:
    """The table of the configurations' steps, their FLOPs and (``--profile``) their profiles."""
    print(f"compute dtype: {dtype}; GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES')} (both networks; "
          "sfpnet_jax.cli.use_huge_pages, SFPNET_HUGE_PAGES=0 to run without)")
    print(f"{'config':8s} {'params':>12s} {'voxels':>8s} {'step s':>8s} {'frames/s':>9s} {'compile s':>10s} "
          f"{'peak MB':>9s} {'host s/frame':>12s} {'GFLOP':>7s} {'MFU':>6s}")
    for r in results:
        if "error" in r:
            print(f"{r['config']:8s} ERROR")
            continue
        print(f"{r['config']:8s} {r['params']:12,d} {r['voxels_per_frame']:8.0f} {r['step_s_median']:8.2f} "
              f"{r['frames_per_s']:9.2f} {r['first_step_s (compile+run)']:10.1f} {r['peak_rss_mb']:9.0f} "
              f"{r['host_prep_s_per_frame']:12.2f} {r['useful_gflop']:7.1f} {r['mfu']:6.1%}")
    for r in results:
        if "error" in r:
            continue
        print(f"{r['config']}: useful FLOP per step {r['useful_gflop']:.1f} GFLOP (real pairs only: convs "
              f"forward + dx + dW, linear layers); dense f32 matmul {r['dense_matmul_gflops']:.0f} GFLOP/s "
              f"in the same run; MFU {r['mfu']:.1%}; steps {', '.join(f'{t:.2f}' for t in r['step_s_all'])} s")
        if r.get("device_peak_mb") is not None:
            print(f"{r['config']}: on {r['device']}, peak device memory {r['device_peak_mb']:.0f} MB")
        if "profile" in r:
            print_profile(r["profile"], {k: v * 1e9 for k, v in r["useful_gflop_parts"].items()},
                          r["dense_matmul_gflops"] * 1e9, r["step_s_median"])


def report_official(out: dict, off: dict, results: list[dict], round_ratios: list | None, args) -> None:
    """Print the authors' step and the paper config's ratio to it; record them in ``out``."""
    import numpy as np

    out["official"] = off
    print(f"authors' network ({args.official}; torch {off['torch']}, spconv {off['spconv']}, "
          f"{off['torch_threads']} torch thread(s)): {off['params']:,d} params, {off['voxels_per_frame']:.0f} "
          f"voxels, train step {off['step_s_median']:.2f} s median (steps "
          f"{', '.join(f'{t:.2f}' for t in off['step_s_all'])}), peak {off['peak_rss_mb']:.0f} MB")
    for r in results:
        if r.get("config") == "paper" and "step_s_median" in r:
            ratio = r["step_s_median"] / off["step_s_median"]
            out["paper_over_official"] = ratio
            print(f"paper config: ours {r['step_s_median']:.2f} s / theirs {off['step_s_median']:.2f} s "
                  f"= {ratio:.2f}x (target <= 0.5x)")
            if round_ratios:
                out["paper_over_official_rounds"] = round_ratios
                out["paper_over_official_median_of_rounds"] = float(np.median(round_ratios))
                print(f"interleaved, {len(round_ratios)} rounds of {args.steps} steps each: ratio per "
                      f"round {', '.join(f'{x:.2f}' for x in round_ratios)}; median "
                      f"{np.median(round_ratios):.2f}x")


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.plot_from:
        if not args.default_run_plot:
            ap.error("--plot-from needs --default-run-plot PNG")
        from plot_default_run import plot_from_json

        plot_from_json(args.plot_from, args.default_run_plot)
        return 0
    if args._official:
        from harness.frames import lidar_of
        from harness.official import official_bench

        print("RESULT" + json.dumps(official_bench(args._official, args.steps, args.paper_voxel_size,
                                                   args.torch_threads, args._serve,
                                                   lidar_of(args.paper_lidar))), flush=True)
        return 0
    if args._child:
        from harness.frames import lidar_of

        print("RESULT" + json.dumps(step_bench(args._child, args.steps, args.paper_voxel_size, args.batch,
                                               args.dtype, args.profile, args._serve,
                                               lidar_of(args.paper_lidar))), flush=True)
        return 0
    if args.rounds < 1:
        ap.error("--rounds must be >= 1")
    configs = [c for c in args.configs.split(",") if c]
    interleave = bool(args.official) and args.rounds > 1
    if interleave and "paper" not in configs:
        ap.error("--rounds > 1 interleaves the paper config with --official: add paper to --configs")
    if interleave and args.profile:
        ap.error("--rounds > 1 and --profile do not combine (the profile would run between rounds)")

    results, off, round_ratios = run_configs(args, configs, interleave)
    print_steps(results, args.dtype)
    out = {"steps": results}
    if args.official and not interleave:
        res = subprocess.run(official_cmd(args), cwd=REPO, capture_output=True, text=True, env=dict(os.environ))
        if res.returncode != 0:
            print(res.stderr[-3000:], file=sys.stderr)
            out["official"] = {"error": res.stderr[-1000:]}
        else:
            off = json.loads(res.stdout.split("RESULT")[-1])
    if off is not None:
        report_official(out, off, results, round_ratios, args)
    if args.pipeline:
        out["pipeline"] = pipeline_bench(10)
        print(f"input pipeline (default config): {out['pipeline']['pipeline_frames_per_s']:.2f} frames/s "
              f"with {out['pipeline']['workers']} workers")
    if args.default_run:
        from harness.default_run import TARGET_MIOU, TARGET_S, default_run

        dr = out["default_run"] = default_run(args.default_run_workdir, args.default_run_plot)
        if dr.get("per_class_iou"):
            print("\n".join(f"  {n:14s} {100 * (v or 0):5.1f}" for n, v in dr["per_class_iou"].items()))
        print(f"default run: {dr['default_run_wall_s']:.0f} s, val mIoU {dr.get('default_run_val_miou')}, "
              f"every class > 0: {dr.get('every_class_nonzero')}; target (<= {TARGET_S} s, mIoU >= "
              f"{100 * TARGET_MIOU:.0f}, every class > 0): {dr['meets_target']}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run, use_huge_pages

    use_huge_pages()
    sys.exit(run(main))

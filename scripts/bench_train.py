"""Training throughput benchmark: step time, frames/s and peak memory of the jitted training
step (paper configuration and the small default) on a standard simulated frame, the input
pipeline's frames/s, and optionally the embedded default run end to end.

    python scripts/bench_train.py [--configs paper,default] [--steps 5] [--json PATH]
                                  [--pipeline] [--default-run]

Each configuration runs in its own subprocess so that peak memory (max RSS) is its own.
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
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]


def step_bench(which: str, steps: int, voxel_size: float, batch: int, dtype: str = "float32") -> dict:
    """Runs inside a subprocess: time the training step of one configuration."""
    import jax
    import numpy as np

    from experiments import common
    from sfpnet_jax.data import pipeline as input_pipeline
    from sfpnet_jax.data import simulate_frame
    from sfpnet_jax.model.sfpnet import Switches, count_params
    from sfpnet_jax.train import make_optimizer
    from sfpnet_jax.train.parallel import make_mesh, shard_batch
    from sfpnet_jax.train.state import create_train_state
    from sfpnet_jax.train.step import create_model, make_train_step

    config = common.load_config("synthetic")
    if which == "paper":
        config.model = common.load_config("pandaset").model      # the paper configuration
        config.voxel_size = voxel_size
    config.compute_dtype = dtype
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    frames = [simulate_frame("spinning", seed=s) for s in range(batch)]
    vox = input_pipeline.Voxelizer(float(config.voxel_size), True)
    aug = input_pipeline.Augment.from_config(config.augment)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    fv = [vox(f, aug(f.points, rng), rng) for f in frames]
    config.batch_size = batch
    pack = input_pipeline.packer(config, model_cfg, 1, False, info.ignore_label)
    host = pack(fv)
    t_host = (time.perf_counter() - t0) / batch
    opt_cfg = config.optimizer.copy_and_resolve_references()
    opt_cfg.total_steps = 1000
    opt_cfg.clip_grad_norm = None
    optimizer, schedule = make_optimizer(opt_cfg)
    mesh = make_mesh(1)
    model = create_model(model_cfg)
    state = create_train_state(model_cfg, optimizer, 0)
    step = make_train_step(model, optimizer, schedule, config.loss, info.ignore_label, mesh)
    dev = shard_batch(host, mesh)
    key = jax.random.PRNGKey(0)
    sw = Switches.full(model_cfg.focal_level)
    t0 = time.perf_counter()
    state, m = step(state, dev, key, sw)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        state, m = step(state, dev, key, sw)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    return {
        "config": which, "dtype": dtype, "params": count_params(model_cfg), "frames_per_step": batch,
        "points_per_frame": float(np.mean([len(f.points) for f in frames])),
        "voxels_per_frame": float(np.mean([len(v.coords) for v in fv])), "voxel_size": float(config.voxel_size),
        "first_step_s (compile+run)": compile_s, "step_s_median": med, "frames_per_s": batch / med,
        "host_prep_s_per_frame": t_host, "host_frames_per_s_per_core": 1.0 / t_host,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "loss": float(m["loss"]),
    }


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


def default_run() -> dict:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "experiments.train", f"--workdir={d}/run"], cwd=REPO,
                             capture_output=True, text=True)
        wall = time.perf_counter() - t0
        miou = None
        for line in res.stdout.splitlines():
            if line.startswith("final val mIoU"):
                miou = float(line.split(":")[1])
        return {"default_run_wall_s": wall, "default_run_val_miou": miou, "returncode": res.returncode,
                "target_s": 900, "meets_target": wall <= 900 and res.returncode == 0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="default,paper")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1, help="frames per step")
    ap.add_argument("--paper_voxel_size", type=float, default=0.1)
    ap.add_argument("--pipeline", action="store_true", help="also measure the input pipeline")
    ap.add_argument("--default-run", action="store_true", help="also run the default training end to end")
    ap.add_argument("--dtype", default="float32", help="compute dtype: float32 or bfloat16")
    ap.add_argument("--json", default=None)
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._child:
        print("RESULT" + json.dumps(step_bench(args._child, args.steps, args.paper_voxel_size, args.batch,
                                               args.dtype)))
        return 0
    results = []
    for which in args.configs.split(","):
        cmd = [sys.executable, __file__, "--_child", which, "--steps", str(args.steps), "--batch", str(args.batch),
               "--paper_voxel_size", str(args.paper_voxel_size), "--dtype", args.dtype]
        res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=dict(os.environ))
        if res.returncode != 0:
            print(res.stderr[-2000:], file=sys.stderr)
            results.append({"config": which, "error": res.stderr[-500:]})
            continue
        results.append(json.loads(res.stdout.split("RESULT")[-1]))
    print(f"compute dtype: {args.dtype}")
    print(f"{'config':8s} {'params':>12s} {'voxels':>8s} {'step s':>8s} {'frames/s':>9s} {'compile s':>10s} "
          f"{'peak MB':>9s} {'host s/frame':>12s}")
    for r in results:
        if "error" in r:
            print(f"{r['config']:8s} ERROR")
            continue
        print(f"{r['config']:8s} {r['params']:12,d} {r['voxels_per_frame']:8.0f} {r['step_s_median']:8.2f} "
              f"{r['frames_per_s']:9.2f} {r['first_step_s (compile+run)']:10.1f} {r['peak_rss_mb']:9.0f} "
              f"{r['host_prep_s_per_frame']:12.2f}")
    out = {"steps": results}
    if args.pipeline:
        out["pipeline"] = pipeline_bench(10)
        print(f"input pipeline (default config): {out['pipeline']['pipeline_frames_per_s']:.2f} frames/s "
              f"with {out['pipeline']['workers']} workers")
    if args.default_run:
        out["default_run"] = default_run()
        print(f"default run: {out['default_run']['default_run_wall_s']:.0f} s, val mIoU "
              f"{out['default_run']['default_run_val_miou']}, target <= 900 s: {out['default_run']['meets_target']}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

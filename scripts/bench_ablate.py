"""Cost of the vmapped ablation run against running the variants one after another.

    python scripts/bench_ablate.py [--steps 8] [--seeds 1] [--model synthetic|tiny] [--out JSON]

Each mode runs in its own subprocess (so peak RSS is per mode): the same pre-built, shape-
stabilised batches (data loading excluded), the same number of steps per entry.

* ``vmapped``: all entries (4 variants x seeds) in one ``make_train_step(vmapped=True)``, split
  over ``--entry_shards`` devices as ``python -m experiments.ablate`` does (default: the same
  rule, one CPU device per core on a CPU host; ``--entry_shards 1``: one device).
* ``sequential``: one ``make_train_step(vmapped=False)``; the entries run one after another,
  each for the same steps. The switches are data, so the program compiles once and is reused:
  this is the *best case* for sequential runs. Separate processes (the usual way to run an
  ablation) would compile once per entry; ``sequential_separate_est_s`` adds that.

Reported per mode: compile (first step) seconds, steady-state seconds per step (per entry for
sequential), total, peak RSS (``ru_maxrss``) and RSS before the first step. Prints the ratios
and writes JSON.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import pathlib
import resource
import subprocess
import sys
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench_config(model: str):
    from experiments import common

    c = common.load_config("synthetic")
    if model == "tiny":
        c.model.m = 8
        c.model.layers = (8, 12, 16)
        c.model.block_reps = 1
        c.model.unet_layers = (1, 2, 3)
        c.model.focal_r = c.model.focal_th = c.model.focal_h = ((3, 1, 1, 1),)
    c.dataset_kwargs.num_frames = 20
    c.num_workers = 0
    return c


def child(mode: str, steps: int, seeds: int, model: str, entry_shards: int | None = None) -> dict:
    import jax
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from experiments import common, variants
    from sfpnet_jax.data import pipeline as input_pipeline
    from sfpnet_jax.sparse.batch import ShapeStabilizer
    from sfpnet_jax.train import variants as stacking
    from sfpnet_jax.train.loop import StepCache
    from sfpnet_jax.train.parallel import default_entry_shards, make_mesh, shard_batch, shard_entries

    entries = variants.entries_for(variants.ABLATIONS, list(range(seeds)))
    shards = 1
    if mode == "vmapped":
        shards = default_entry_shards(len(entries)) if entry_shards is None else entry_shards
    config = bench_config(model)
    config.num_train_steps = steps
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    ds = common.make_dataset(config, "train")
    mesh = make_mesh(shards, entry_shards=shards)
    rep = NamedSharding(mesh, P())
    stab = ShapeStabilizer(info.ignore_label)
    raw = input_pipeline.train_batches(ds, config, model_cfg, 1, 0)
    batches = [shard_batch(b, mesh) for b in itertools.islice(stab.stabilized(raw, warmup=steps), steps)]
    raw.close()
    cache = StepCache()
    optimizer, _, step = cache.get(config, model_cfg, steps, mesh, info.ignore_label, vmapped=(mode == "vmapped"))
    rng = jax.random.PRNGKey(1)
    t = time.perf_counter()
    init = jax.device_get(stacking.create_stacked_state(model_cfg, optimizer, [e.seed for e in entries]))
    init_s = time.perf_counter() - t
    rss0 = rss_mb()
    out = {"mode": mode, "entries": len(entries), "steps": steps, "model": model, "init_s": init_s,
           "shapes": stab.num_shapes, "voxels_per_batch": int(batches[0].valid.sum()),
           "entry_shards": shards, "devices": [str(d) for d in mesh.devices.flat]}

    def run(state, switches):
        if mode == "vmapped":
            state, switches = shard_entries((state, switches), mesh)
        else:
            state, switches = jax.device_put((state, switches), rep)
        times = []
        for b in batches:
            t0 = time.perf_counter()
            state, m = step(state, b, rng, switches)
            jax.block_until_ready(m)
            times.append(time.perf_counter() - t0)
        return times

    t = time.perf_counter()
    if mode == "vmapped":
        times = run(init, stacking.stacked_switches(entries, model_cfg.focal_level))
        out.update(compile_s=times[0], steady_step_s=sum(times[1:]) / max(1, len(times) - 1))
    else:
        per = [run(stacking.index(init, i), e.variant.switches(model_cfg.focal_level)) for i, e in enumerate(entries)]
        steady = [x for ts in per for x in ts[1:]] + [ts[0] for ts in per[1:]]
        out.update(compile_s=per[0][0] - (sum(steady) / len(steady)),
                   steady_step_s=sum(steady) / len(steady))
    out["train_s"] = time.perf_counter() - t
    out["rss_before_mb"] = rss0
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--model", choices=("synthetic", "tiny"), default="synthetic")
    ap.add_argument("--entry_shards", type=int, default=None,
                    help="devices the vmapped entries are split over (default: as experiments.ablate)")
    ap.add_argument("--out", default="runs/bench_ablate.json")
    ap.add_argument("--mode", choices=("vmapped", "sequential"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.mode:
        print("RESULT " + json.dumps(child(args.mode, args.steps, args.seeds, args.model, args.entry_shards)),
              flush=True)
        return 0
    res = {}
    # the vmapped step on one device too, so the split's own gain is measured in the same run
    runs = [("vmapped", args.entry_shards), ("vmapped_one_device", 1), ("sequential", None)]
    if args.entry_shards == 1:
        runs = [runs[0], runs[2]]
    for name, shards in runs:
        mode = "vmapped" if name.startswith("vmapped") else "sequential"
        cmd = [sys.executable, __file__, "--mode", mode, "--steps", str(args.steps), "--seeds", str(args.seeds),
               "--model", args.model] + ([] if shards is None else ["--entry_shards", str(shards)])
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
        lines = [l for l in p.stdout.splitlines() if l.startswith("RESULT ")]
        if p.returncode or not lines:
            print(p.stdout[-3000:], p.stderr[-3000:], file=sys.stderr)
            return 1
        res[name] = json.loads(lines[-1][len("RESULT "):])
        r = res[name]
        print(f"{name:>18}: {r['entries']} entries x {r['steps']} steps on {r['entry_shards']} device(s): "
              f"train {r['train_s']:.1f} s (compile {r['compile_s']:.1f} s, steady {r['steady_step_s']:.2f} s/step), "
              f"peak RSS {r['peak_rss_mb']:.0f} MB (before training {r['rss_before_mb']:.0f} MB)", flush=True)
    v, s = res["vmapped"], res["sequential"]
    n = v["entries"]
    res["ratios"] = {
        "train_time_vmapped_over_sequential": v["train_s"] / s["train_s"],
        "steady_step_vmapped_over_sequential_total": v["steady_step_s"] / (n * s["steady_step_s"]),
        "compile_vmapped_over_sequential": v["compile_s"] / s["compile_s"],
        "peak_rss_vmapped_over_sequential": v["peak_rss_mb"] / s["peak_rss_mb"],
        "peak_rss_above_start_vmapped_over_sequential":
            (v["peak_rss_mb"] - v["rss_before_mb"]) / max(1e-9, s["peak_rss_mb"] - s["rss_before_mb"]),
    }
    if "vmapped_one_device" in res:
        o = res["vmapped_one_device"]
        res["ratios"]["steady_step_vmapped_one_device_over_sequential_total"] = (
            o["steady_step_s"] / (n * s["steady_step_s"]))
        res["ratios"]["peak_rss_vmapped_one_device_over_sequential"] = o["peak_rss_mb"] / s["peak_rss_mb"]
    res["sequential_separate_est_s"] = s["train_s"] + (n - 1) * s["compile_s"]
    res["ratios"]["train_time_vmapped_over_separate_processes_est"] = v["train_s"] / res["sequential_separate_est_s"]
    res["cpu_count"] = os.cpu_count()
    res["loadavg_at_end"] = os.getloadavg()
    for k, x in res["ratios"].items():
        print(f"{k}: {x:.2f}")
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run, use_huge_pages

    use_huge_pages()
    sys.exit(run(main))

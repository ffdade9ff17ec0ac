#!/usr/bin/env python
"""Benchmark of the sparse engine on one LiDAR-like frame (CPU or accelerator).

Times, on one spinning-LiDAR frame voxelized at 0.1 m:

* host table build: ``tables.subm_rulebooks`` for k = 3, 5, 7, and (``host_build`` in the JSON)
  a whole ``build_batch`` with the paper config's kernels at 0.1 m and 0.2 m, per level and total;
* submanifold convolution forward + backward (gradients for input and weights) for
  k = 3, 5, 7 at C = 32, 64, 128 (C_in = C_out = C), jitted, median of ``--repeats`` runs after
  warm-up, with achieved GFLOP/s (2 * pairs * C_in * C_out per pass, 3 passes, pairs counting
  the centre tap) and its ratio to a dense float32 matmul measured in the same run;
* where ``torch`` and ``spconv`` import: spconv ``SubMConv3d`` (bias=False) on the same voxels,
  1 and 2 torch threads, fwd+bwd, with indices built once and reused (and once including the
  index build); its output is checked against ours on the same weights.

Matmul precision is JAX's default (on CPU float32 matmuls are exact float32 either way).

    python scripts/bench_sparse.py --json bench.json --channels 32,64,128 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))      # harness/

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from sfpnet_jax.sparse import ops, tables  # noqa: E402
from sfpnet_jax.sparse.voxelize import voxelize  # noqa: E402


# --------------------------------------------------------------------------------------------
# Frame


def _box_hits(orig, dirs, lo, hi):
    """Ray/axis-aligned-box entry distance (inf where missed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t0 = (lo - orig) * inv
        t1 = (hi - orig) * inv
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    ok = (tmax >= tmin) & (tmin > 0.5)
    return np.where(ok, tmin, np.inf)


def fallback_frame(seed: int = 0, beams: int = 32, azimuths: int = 1200) -> np.ndarray:
    """A 32-beam spinning scan of a street: ground, two building facades, parked boxes."""
    rng = np.random.default_rng(seed)
    elev = np.deg2rad(np.linspace(-25.0, 12.0, beams))
    az = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)
    el, a = np.meshgrid(elev, az, indexing="ij")
    el = el + rng.normal(0, 1e-3, el.shape)
    a = a + rng.normal(0, 1e-3, a.shape)
    dirs = np.stack([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)], -1).reshape(-1, 3)
    orig = np.array([0.0, 0.0, 1.73])
    t = np.full(dirs.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -orig[2] / dirs[:, 2]                                  # ground z = 0
        t = np.where((tg > 0) & np.isfinite(tg), np.minimum(t, tg), t)
        for y in (-9.0, 11.0):                                      # facades
            tw = (y - orig[1]) / dirs[:, 1]
            t = np.where((tw > 0) & np.isfinite(tw), np.minimum(t, tw), t)
    boxes = []
    for x in np.arange(-40, 40, 7.0):                               # parked cars
        for y in (-6.5, 7.5):
            if rng.random() < 0.6:
                c = np.array([x + rng.uniform(-1, 1), y + rng.uniform(-0.3, 0.3), 0.0])
                boxes.append((c + [-2.2, -0.9, 0.0], c + [2.2, 0.9, 1.5]))
    for x in np.arange(-45, 45, 11.0):                              # poles / trees
        boxes.append((np.array([x, -7.9, 0.0]), np.array([x + 0.3, -7.6, 5.0])))
    for lo, hi in boxes:
        t = np.minimum(t, _box_hits(orig, dirs, lo, hi))
    keep = np.isfinite(t) & (t < 60.0)
    t = t[keep] * (1 + rng.normal(0, 0.002, keep.sum()))
    pts = orig + dirs[keep] * t[:, None]
    inten = rng.uniform(0, 1, (pts.shape[0], 1))
    return np.concatenate([pts, inten], 1).astype(np.float32)


def make_frame(seed: int = 0) -> tuple[np.ndarray, str]:
    try:
        from sfpnet_jax.data import simulate_frame
        fr = simulate_frame("spinning", seed=seed)
        return np.asarray(fr.points), f"sfpnet_jax.data.simulate_frame('spinning', seed={seed})"
    except Exception:  # noqa: BLE001 - the simulator is optional
        return fallback_frame(seed), "built-in fallback (32-beam street scan)"


# --------------------------------------------------------------------------------------------
# Timing helpers


def _median_ms(fn, repeats: int, warmup: int = 2) -> tuple[float, list[float]]:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts), ts


def dense_matmul_gflops(repeats: int, n: int = 2048) -> float:
    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n), np.float32))
    f = jax.jit(lambda a: a @ a)
    ms, _ = _median_ms(lambda: f(a).block_until_ready(), repeats)
    return 2 * n**3 / (ms * 1e-3) / 1e9


def host_build(points: np.ndarray, voxel_sizes=(0.1, 0.2), repeats: int = 5) -> dict:
    """Host table build of a whole batch (``build_batch`` with the paper config's kernels per
    level: 3^3 everywhere plus the focal 3^3/5^3/7^3), per level and in total, median ms."""
    from sfpnet_jax.model.config import PAPER_CONFIG
    from sfpnet_jax.sparse.batch import FrameVoxels, build_batch

    kernels = PAPER_CONFIG.kernels_per_level()
    out = {}
    for vs in voxel_sizes:
        v = voxelize(points, vs)
        frame = FrameVoxels(v.coords, v.feats)
        total = _median_ms(lambda: build_batch([frame], kernels), repeats, warmup=1)[0]
        c = np.concatenate([np.zeros((v.coords.shape[0], 1), np.int64), v.coords], 1)
        c = c[np.lexsort((c[:, 3], c[:, 2], c[:, 1], c[:, 0]))]
        levels = []
        for li, specs in enumerate(kernels):
            n = c.shape[0]
            sub = _median_ms(lambda: tables.subm_rulebooks(c, specs), repeats, warmup=1)[0]
            row = dict(level=li, voxels=int(n), kernels=[s.name for s in specs],
                       subm_rulebooks_ms=round(sub, 2))
            if li + 1 < len(kernels):
                row["downsample_ms"] = round(_median_ms(lambda: tables.downsample(c), repeats, 1)[0], 2)
                nc, parent, kidx = tables.downsample(c)
                row["down_rulebook_ms"] = round(_median_ms(
                    lambda: tables.down_rulebook(parent, kidx, n, nc.shape[0]), repeats, 1)[0], 2)
                c = nc.astype(np.int64)
            levels.append(row)
        out[f"{vs:g}m"] = dict(voxels=int(v.coords.shape[0]), build_batch_ms=round(total, 1),
                               levels=levels)
    return out


# --------------------------------------------------------------------------------------------
# spconv


def _spconv():
    """torch and ``spconv.pytorch`` with spconv's CPU stream patch applied, or None where they
    do not import."""
    try:
        import torch
        import spconv.pytorch as spconv
        from spconv.pytorch import cppcore  # noqa: F401
    except Exception:  # noqa: BLE001
        return None
    from harness.official import patch_spconv_cpu_stream

    patch_spconv_cpu_stream()
    return torch, spconv


def bench_spconv(sp, coords, feats, w_ours, k, g, repeats, threads):
    torch, spconv = sp
    torch.set_num_threads(threads)
    K, C, D = w_ours.shape
    conv = spconv.SubMConv3d(C, D, k, bias=False, indice_key=f"subm{k}")
    # ours weight[kidx] = [C_in, C_out]; spconv weight [C_out, k0, k1, k2, C_in]
    w_sp = np.asarray(w_ours).reshape(k, k, k, C, D).transpose(4, 0, 1, 2, 3)
    with torch.no_grad():
        conv.weight.copy_(torch.from_numpy(np.ascontiguousarray(w_sp)))
    idx = torch.from_numpy(np.concatenate([np.zeros((coords.shape[0], 1), np.int32), coords], 1))
    shape = (coords.max(0) + 1).tolist()
    feat_t = torch.from_numpy(np.asarray(feats))
    g_t = torch.from_numpy(np.asarray(g))

    def run(indice_dict):
        f = feat_t.clone().requires_grad_(True)
        st = spconv.SparseConvTensor(f, idx, shape, 1, indice_dict=indice_dict)
        out = conv(st)
        out.features.backward(g_t)
        return out.features.detach().numpy().copy(), f.grad.numpy().copy(), conv.weight.grad

    base = spconv.SparseConvTensor(feat_t, idx, shape, 1)
    with torch.no_grad():
        conv(base)                               # fills base.indice_dict[f"subm{k}"]
    shared = base.indice_dict

    def reuse():
        conv.weight.grad = None
        run(shared)

    def rebuild():
        conv.weight.grad = None
        run(None)

    ms_reuse, _ = _median_ms(reuse, repeats)
    ms_build, _ = _median_ms(rebuild, repeats)
    conv.weight.grad = None
    y1, dx1, _ = run(shared)
    conv.weight.grad = None
    y2, dx2, dw2 = run(shared)
    dw2 = dw2.numpy().reshape(D, K, C).transpose(1, 2, 0)  # -> [K, C_in, C_out] (ours)
    return dict(ms=ms_reuse, ms_with_index=ms_build, y=y2, dx=dx2, dw=dw2,
                run_to_run=float(np.abs(y1 - y2).max()), run_to_run_dx=float(np.abs(dx1 - dx2).max()))


# --------------------------------------------------------------------------------------------


def bench(argv=None) -> dict:
    """Run the benchmark (command-line arguments ``argv``); returns the result written by ``--json``."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", default=None)
    ap.add_argument("--channels", default="32,64,128")
    ap.add_argument("--kernels", default="3,5,7")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--impl", default="auto", choices=["auto", "scan", "flat"])
    ap.add_argument("--tile", type=int, default=tables.DEFAULT_TILE)
    ap.add_argument("--no-spconv", action="store_true")
    ap.add_argument("--quick", action="store_true",
                    help="C=32 only, 3 repeats, spconv 1 thread only (2t fields repeat the 1t run)")
    args = ap.parse_args(argv)
    channels = [int(c) for c in args.channels.split(",")]
    kernels = [int(k) for k in args.kernels.split(",")]
    repeats = max(args.repeats, 5)
    if args.quick:
        channels, repeats = [32], 3

    points, source = make_frame(0)
    vox = voxelize(points, 0.1)
    coords3 = vox.coords - vox.coords.min(0)
    coords = np.concatenate([np.zeros((coords3.shape[0], 1), np.int32), coords3], 1).astype(np.int32)
    n = coords.shape[0]
    specs = [tables.KernelSpec.cubic(k) for k in kernels]

    def build():
        return tables.subm_rulebooks(coords, specs, args.tile)

    hb = host_build(points, repeats=3 if args.quick else 5)
    for key, r in hb.items():
        lv = "  ".join(f"L{x['level']} {x['voxels']}v {x['subm_rulebooks_ms']:.1f}"
                       + (f"+{x['downsample_ms'] + x['down_rulebook_ms']:.1f}" if "downsample_ms" in x else "")
                       for x in r["levels"])
        print(f"host build_batch (PAPER_CONFIG kernels) @ {key}: {r['voxels']} voxels, "
              f"{r['build_batch_ms']:.1f} ms total | per level subm_rulebooks+down ms: {lv}", flush=True)

    t0 = time.perf_counter()
    rbs = build()
    build_ms = [(time.perf_counter() - t0) * 1e3]
    for _ in range(2):
        t0 = time.perf_counter()
        build()
        build_ms.append((time.perf_counter() - t0) * 1e3)
    build_ms = statistics.median(build_ms)

    dense = dense_matmul_gflops(repeats)
    sp = None if args.no_spconv else _spconv()
    print(f"frame: {source}: {points.shape[0]} points -> {n} voxels @ 0.1 m; "
          f"backend {jax.default_backend()}, impl {args.impl}, tile {args.tile}, "
          f"default matmul precision; dense f32 matmul {dense:.0f} GFLOP/s")
    print(f"host rulebooks k{kernels} (subm_rulebooks): {build_ms:.1f} ms")

    rng = np.random.default_rng(1)
    rows = []
    for c in channels:
        for spec in specs:
            k = spec.size[0]
            K = spec.volume
            hrb = rbs[spec]
            rb = ops.Rulebook(in_rows=jnp.asarray(hrb.in_rows), out_rows=jnp.asarray(hrb.out_rows),
                              kernel=jnp.asarray(hrb.kernel))
            pairs = hrb.num_pairs + n
            x = jnp.asarray(rng.standard_normal((n, c), np.float32))
            w = jnp.asarray(rng.standard_normal((K, c, c), np.float32) / np.sqrt(K * c))
            g = jnp.asarray(rng.standard_normal((n, c), np.float32))

            @jax.jit
            def fwd_bwd(x, w, g, rb=rb, spec=spec):
                y, vjp = jax.vjp(lambda x, w: ops.subm_conv(x, w, rb, spec, impl=args.impl), x, w)
                dx, dw = vjp(g)
                return y, dx, dw

            fwd = jax.jit(lambda x, w, rb=rb, spec=spec:
                          ops.subm_conv(x, w, rb, spec, impl=args.impl))
            ms, _ = _median_ms(lambda: jax.block_until_ready(fwd_bwd(x, w, g)), repeats)
            ms_fwd, _ = _median_ms(lambda: fwd(x, w).block_until_ready(), repeats)
            gflops = 3 * 2 * pairs * c * c / (ms * 1e-3) / 1e9
            row = dict(k=k, channels=c, voxels=n, pairs=pairs, tiles=hrb.num_tiles,
                       median_ms=round(ms, 2), fwd_ms=round(ms_fwd, 2), gflops=round(gflops, 1),
                       ratio_to_dense=round(gflops / dense, 3))
            if sp is not None:
                y, dx, dw = (np.asarray(a) for a in fwd_bwd(x, w, g))
                r1 = bench_spconv(sp, coords3, x, w, k, g, repeats, 1)
                # --quick: spconv's 2-thread run is skipped (it dominated the quick run's time)
                r2 = r1 if args.quick else bench_spconv(sp, coords3, x, w, k, g, repeats, 2)
                row.update(
                    spconv_1t_ms=round(r1["ms"], 2), spconv_2t_ms=round(r2["ms"], 2),
                    spconv_1t_with_index_ms=round(r1["ms_with_index"], 2),
                    spconv_2t_with_index_ms=round(r2["ms_with_index"], 2),
                    ratio_vs_spconv_1t=round(ms / r1["ms"], 3),
                    ratio_vs_spconv_2t=round(ms / r2["ms"], 3),
                    max_err_y_vs_spconv_1t=float(np.abs(y - r1["y"]).max()),
                    max_err_dx_vs_spconv_1t=float(np.abs(dx - r1["dx"]).max()),
                    max_err_dw_vs_spconv_1t=float(np.abs(dw - r1["dw"]).max()),
                    rel_err_dw_vs_spconv_1t=float(np.abs(dw - r1["dw"]).max() / np.abs(r1["dw"]).max()),
                    max_err_y_vs_spconv_2t=float(np.abs(y - r2["y"]).max()),
                    spconv_1t_run_to_run=r1["run_to_run"], spconv_2t_run_to_run=r2["run_to_run"],
                    spconv_2t_run_to_run_dx=r2["run_to_run_dx"])
            rows.append(row)
            line = (f"k{k} C{c:<4d} pairs {pairs:>8d}  ours {ms:7.1f} ms (fwd {ms_fwd:6.1f})"
                    f"  {gflops:6.1f} GFLOP/s ({gflops / dense:5.1%} of dense)")
            if sp is not None:
                line += (f" | spconv 1t {row['spconv_1t_ms']:7.1f} ({row['spconv_1t_with_index_ms']:.1f} w/ idx)"
                         f" 2t {row['spconv_2t_ms']:7.1f} ({row['spconv_2t_with_index_ms']:.1f})"
                         f" | ours/sp1t {row['ratio_vs_spconv_1t']:.2f} ours/sp2t {row['ratio_vs_spconv_2t']:.2f}"
                         f" | err vs 1t {row['max_err_y_vs_spconv_1t']:.1e}"
                         f" dx {row['max_err_dx_vs_spconv_1t']:.1e} dw(rel) {row['rel_err_dw_vs_spconv_1t']:.1e};"
                         f" 2t run-to-run {row['spconv_2t_run_to_run']:.1e} (1t {row['spconv_1t_run_to_run']:.0e})")
            print(line, flush=True)

    result = dict(frame=source, quick=bool(args.quick), points=int(points.shape[0]), voxels=n,
                  backend=jax.default_backend(), impl=args.impl, tile=args.tile, precision="default",
                  dense_gflops=round(dense, 1),
                  table_build_ms=round(build_ms, 1), host_build=hb, repeats=repeats, cases=rows,
                  env=dict(LD_PRELOAD=os.environ.get("LD_PRELOAD", ""),
                           XLA_FLAGS=os.environ.get("XLA_FLAGS", "")))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return result


def main(argv=None) -> None:
    bench(argv)


if __name__ == "__main__":
    from sfpnet_jax.cli import run, use_huge_pages

    use_huge_pages()
    sys.exit(run(main))

"""Training throughput benchmark: step time, frames/s and peak memory of the jitted training
step (paper configuration and the small default) on a standard simulated frame, the input
pipeline's frames/s, and optionally the embedded default run end to end.

    python scripts/bench_train.py [--configs paper,default] [--steps 5] [--json PATH]
                                  [--profile] [--official DIR [--torch_threads 1] [--rounds R]]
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


def _import_train():
    """The step and mesh helpers (library modules; older trees kept them in experiments.train)."""
    try:
        from sfpnet_jax.train.parallel import make_mesh, replicate, shard_batch
        from sfpnet_jax.train.state import create_train_state
        from sfpnet_jax.train.step import create_model, make_train_step
    except ImportError:  # pragma: no cover - before the move
        from experiments.train import (create_model, create_train_state, make_mesh, make_train_step,
                                       replicate, shard_batch)
    return make_mesh, replicate, shard_batch, create_train_state, create_model, make_train_step


def dense_matmul_flops(repeats: int = 5, n: int = 2048) -> float:
    """Dense float32 matmul FLOP/s of this machine, measured now (the MFU denominator)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n), np.float32))
    f = jax.jit(lambda a: a @ a)
    return 2 * n**3 / _time(f, a, repeats=repeats)


def device_peak_mb() -> float | None:
    """Peak memory in use on the first device so far, in MB, where the backend counts it
    (GPU/TPU; None on CPU, whose peak is the process's RSS)."""
    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def paper_frame_batch(which: str, voxel_size: float, batch: int, dtype: str, lidar=None):
    """Config, model config, voxelized frames and the packed host batch of the benchmark
    (``lidar``: a simulator ``LidarSpec`` for the frames instead of the default spinning one)."""
    import numpy as np

    from experiments import common
    from sfpnet_jax.data import pipeline as input_pipeline
    from sfpnet_jax.data import simulate_frame

    config = common.load_config("synthetic")
    if which == "paper":
        config.model = common.load_config("pandaset").model      # the paper configuration
        config.voxel_size = voxel_size
    config.compute_dtype = dtype
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    frames = [simulate_frame("spinning" if lidar is None else lidar, seed=s) for s in range(batch)]
    vox = input_pipeline.Voxelizer(float(config.voxel_size), True)
    aug = input_pipeline.Augment.from_config(config.augment)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    fv = [vox(f, aug(f.points, rng), rng) for f in frames]
    config.batch_size = batch
    pack = input_pipeline.packer(config, model_cfg, 1, False, info.ignore_label)
    host = pack(fv)
    t_host = (time.perf_counter() - t0) / batch
    return config, info, model_cfg, frames, fv, host, t_host


def step_bench(which: str, steps: int, voxel_size: float, batch: int, dtype: str = "float32",
               profile: bool = False, serve: bool = False) -> dict:
    """Runs inside a subprocess: time the training step of one configuration (state replicated
    on the mesh, as the training loop holds it, so the step compiles once)."""
    import jax
    import numpy as np

    from sfpnet_jax.model.sfpnet import Switches, count_params
    from sfpnet_jax.train import make_optimizer

    make_mesh, replicate, shard_batch, create_train_state, create_model, make_train_step = _import_train()
    config, info, model_cfg, frames, fv, host, t_host = paper_frame_batch(which, voxel_size, batch, dtype)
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

    rounds = _serve_rounds(run_steps, steps) if serve else [run_steps(steps)]
    times = [t for r in rounds for t in r]
    med = float(np.median(times))
    dense = dense_matmul_flops()
    host0 = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], host)   # this device's slice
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


def in_situ_split(model, model_cfg, config, info, mesh, step, state, dev, key, sw,
                  rounds: int = 3) -> tuple[dict, object]:
    """The step's own program cut in three, on the loop's state and batch: the forward pass
    alone, forward + backward (loss and gradients, no update), and the whole step. The three
    take turns, one call each per round, so that the machine's drift falls on all three alike
    (timed one after the other, a drifting machine made the difference of two medians
    meaningless); each part is the median over the rounds, ``backward_s`` and ``update_s`` the
    medians of the rounds' differences (forward + backward - forward, step - forward + backward). Returns the split and the state after the steps
    (``step`` donates its input)."""
    import jax
    import numpy as np
    from jax.sharding import PartitionSpec as P

    from sfpnet_jax.train.step import make_grad_step

    def forward(state, batch, rng, switches):
        b = jax.tree_util.tree_map(lambda x: x[0], batch)
        logits, _ = model.apply({"params": state.params, "batch_stats": state.batch_stats}, b, switches,
                                train=True, rngs={"dropout": rng}, mutable=["batch_stats"])
        return logits.sum()

    fwd = jax.jit(jax.shard_map(forward, mesh=mesh, in_specs=(P(), P(mesh.axis_names[0]), P(), P()),
                                out_specs=P(), check_vma=False))
    grad = make_grad_step(model, config.loss, info.ignore_label, mesh)

    def timed(fn):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        return time.perf_counter() - t0, out

    jax.block_until_ready((fwd(state, dev, key, sw), grad(state, dev, key, sw).loss))   # compile + warm-up
    t_f, t_g, t_s = [], [], []
    for _ in range(rounds):
        t_f.append(timed(lambda: fwd(state, dev, key, sw))[0])
        t_g.append(timed(lambda: grad(state, dev, key, sw).loss)[0])
        t, (state, _) = timed(lambda: step(state, dev, key, sw))
        t_s.append(t)
    med = lambda xs: float(np.median(xs))  # noqa: E731
    split = {"forward_s": med(t_f), "forward_backward_s": med(t_g), "backward_s": med(np.subtract(t_g, t_f)),
             "step_s": med(t_s), "update_s": med(np.subtract(t_s, t_g)),
             "rounds": {"forward_s": t_f, "forward_backward_s": t_g, "step_s": t_s}}
    return split, state


def trace_categories(fn, *args, top: int = 16) -> list[dict]:
    """One call of ``fn`` under the JAX profiler; XLA:CPU thunk time summed by HLO op category
    (name without its number). Nested thunks (a while loop's body) also count inside their loop,
    so the rows overlap; they say which kinds of op the time is in, not a partition."""
    import collections
    import glob
    import re
    import tempfile

    import jax

    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            jax.block_until_ready(fn(*args))
        data = jax.profiler.ProfileData.from_file(glob.glob(f"{d}/**/*.xplane.pb", recursive=True)[0])
        tot, cnt = collections.Counter(), collections.Counter()
        for plane in data.planes:
            for line in plane.lines:
                if "XLAEigen" not in line.name:
                    continue
                for ev in line.events:
                    if ev.name.startswith(("ThunkExecutor", "SlinkyThreadPool")):
                        continue
                    c = re.sub(r"[._]\d+$", "", ev.name)
                    tot[c] += ev.duration_ns
                    cnt[c] += 1
    return [dict(op=k, ms=v / 1e6, count=cnt[k]) for k, v in tot.most_common(top)]


def tile_utilization(host) -> dict:
    """Real pairs / tile slots of every rulebook (slots = the padded tiles the step runs)."""
    import numpy as np

    out = {}
    for li, lv in enumerate(host.levels):
        cap = lv.capacity
        for name, rb in [(s.name, rb) for s, rb in lv.rulebooks.items()] + [("down", lv.down)]:
            if rb is None:
                continue
            i = np.asarray(rb.in_rows)
            real = int((i < cap).sum())
            out[f"level{li + 1}/{name}"] = dict(pairs=real, tiles=int(i.shape[0]),
                                                utilization=real / max(i.size, 1))
    return out


# --------------------------------------------------------------------------------------------
# Profile: useful FLOPs and per-module times of the training step


def _spec_by_name(level, name: str):
    """The kernel of a level's rulebooks whose ``KernelSpec.name`` is ``name``."""
    return next(spec for spec in level.rulebooks if spec.name == name)


def _kernel_rulebook(level, volume: int, focal_specs):
    """The rulebook name of a submanifold kernel of ``volume`` taps at a level."""
    for spec in focal_specs:
        if spec.volume == volume:
            return spec.name
    return {27: "k3"}[volume]


def step_layers(model_cfg, params, host) -> list[dict]:
    """Every conv / linear / normalisation of the training step, read off the parameter tree
    (one record per parameterised layer; level = nesting depth of ``u``).

    Fields: level, group (table column), kind (subm/pointwise/down/up/dense/bn/ln), rows (the
    layer's valid rows), cap (its padded rows), cin, cout, volume, rulebook, pairs (real
    pairs incl. the centre for submanifold convs), flops (forward; dx and dW cost the same).
    """
    import numpy as np
    from flax.traverse_util import flatten_dict

    flat = flatten_dict(params)
    levels = host.levels
    n_valid = [int(np.asarray(lv.valid).sum()) for lv in levels]
    caps = [lv.capacity for lv in levels]

    def real_pairs(lvl, name):
        rb = levels[lvl].rulebooks[_spec_by_name(levels[lvl], name)]
        return int((np.asarray(rb.out_rows) < caps[lvl]).sum())

    out = []
    for path, leaf in flat.items():
        names = [str(p) for p in path]
        if names[-1] not in ("kernel", "scale"):
            continue
        lvl = names.count("u")
        owner = names[-2]
        rec = dict(path="/".join(names[:-1]), level=lvl, rows=n_valid[lvl], cap=caps[lvl])
        if names[-1] == "scale":                       # BatchNorm or LayerNorm
            c = leaf.shape[0]
            is_ln = owner in ("ln", "norm1", "norm2")
            if owner == "bn" and names[-3] == "deconv":    # UpPath normalises the coarse level
                rec.update(level=lvl + 1, rows=n_valid[lvl + 1], cap=caps[lvl + 1])
            rec.update(group="norm/act", kind="ln" if is_ln else "bn", cin=c, cout=c, flops=0)
            out.append(rec)
            continue
        shape = leaf.shape
        if owner == "dense":                            # nn.Dense inside our Dense wrapper
            cin, cout = shape
            rec.update(group="linear", kind="dense", cin=cin, cout=cout,
                       flops=2 * rec["rows"] * cin * cout)
            if names[-2:] == ["dense", "kernel"] and "fc1" in names:
                rec["gelu"] = cout                      # the MLP's GELU on the hidden layer
        elif owner in ("conv", "deconv") and shape[0] == 8:
            k, cin, cout = shape
            fine = lvl
            kind = "down" if owner == "conv" else "up"
            rec.update(group=kind, kind=kind, cin=cin, cout=cout, volume=8, rulebook="down",
                       rows=n_valid[fine], cap=caps[fine], pairs=n_valid[fine],
                       coarse_cap=caps[fine + 1], flops=2 * n_valid[fine] * cin * cout)
        else:
            k, cin, cout = shape
            if k == 1:
                grp = "linear" if owner == "h" else "residual k3"
                rec.update(group=grp, kind="pointwise", cin=cin, cout=cout, volume=1,
                           flops=2 * rec["rows"] * cin * cout)
            else:
                focal = model_cfg.focal_kernels(lvl) if model_cfg.has_sfp_block(lvl) else ()
                rb = _kernel_rulebook(lvl, k, focal)
                pairs = real_pairs(lvl, rb) + n_valid[lvl]
                is_focal = owner == "ctx"
                grp = f"focal {rb}" if is_focal else "residual k3"
                rec.update(group=grp, kind="subm", cin=cin, cout=cout, volume=k, rulebook=rb,
                           pairs=pairs, bias=is_focal, flops=2 * pairs * cin * cout,
                           input_layer=names[0] == "input_conv")
        out.append(rec)
    return out


def useful_flops(layers) -> dict:
    """Forward, input-gradient and weight-gradient FLOPs on real pairs/rows only (the input
    conv's input gradient is not needed and not counted)."""
    fwd = sum(r["flops"] for r in layers)
    dx = sum(r["flops"] for r in layers if not r.get("input_layer"))
    return {"forward": fwd, "dx": dx, "dw": fwd, "total": fwd + dx + fwd}


def _time(fn, *args, repeats: int) -> float:
    import jax
    import numpy as np

    jax.block_until_ready(fn(*args))                   # compile + warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def profile_layers(layers, host, model_cfg, repeats: int = 3) -> list[dict]:
    """Time every distinct layer of ``layers`` in isolation (jitted, on the real rulebooks and
    capacities): forward, and forward + backward (``vjp``); backward = difference."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sfpnet_jax.sparse import ops
    from sfpnet_jax.sparse.nn import masked_moments

    dev_levels = [jax.tree_util.tree_map(jnp.asarray, lv) for lv in host.levels]
    rng = np.random.default_rng(0)
    cache: dict = {}

    def rand(*shape):
        return jnp.asarray(rng.standard_normal(shape, np.float32) * 0.1)

    def make(r):
        lv = dev_levels[r["level"]]
        kind, cin, cout, cap = r["kind"], r["cin"], r["cout"], r["cap"]
        valid = lv.valid
        if kind == "subm":
            spec = _spec_by_name(lv, r["rulebook"])
            rb = lv.rulebooks[spec]
            bias = rand(cout) if r.get("bias") else None
            extra = (lambda y: jax.nn.gelu(y, approximate=False)) if r.get("bias") else (lambda y: y)
            fn = lambda x, w: extra(ops.subm_conv(x, w, rb, spec, bias))
            return fn, (rand(cap, cin), rand(r["volume"], cin, cout))
        if kind == "pointwise":
            return (lambda x, w: ops.pointwise_conv(x, w)), (rand(cap, cin), rand(cin, cout))
        if kind == "dense":
            act = (lambda y: jax.nn.gelu(y, approximate=False)) if r.get("gelu") else (lambda y: y)
            return (lambda x, w: act(x @ w)), (rand(cap, cin), rand(cin, cout))
        if kind == "down":
            rb = lv.down
            return (lambda x, w: ops.down_conv(x, w, rb, r["coarse_cap"])), (rand(cap, cin), rand(8, cin, cout))
        if kind == "up":
            rb = lv.down
            return (lambda x, w: ops.up_conv(x, w, rb, cap)), (rand(r["coarse_cap"], cin), rand(8, cin, cout))
        if kind == "bn":
            def fn(x, s):
                mean, var, _ = masked_moments(x, valid)
                return jax.nn.relu(ops.batch_norm(x, mean, var, s, s, 1e-4))
            return fn, (rand(cap, cin), rand(cin))
        if kind == "ln":
            return (lambda x, s: ops.layer_norm(x, s, s)), (rand(cap, cin), rand(cin))
        raise ValueError(kind)

    out = []
    for r in layers:
        key = (r["level"], r["kind"], r["cin"], r["cout"], r.get("rulebook"), r.get("bias"), r.get("gelu"))
        if key not in cache:
            fn, args = make(r)
            fwd = jax.jit(fn)

            def fwd_bwd(*a, fn=fn):
                # y is returned too: a layer whose backward does not need its output (a conv
                # without an activation) would otherwise lose its forward to dead-code
                # elimination, and "backward" would come out as backward minus forward.
                y, vjp = jax.vjp(fn, *a)
                return y, vjp(jnp.ones_like(y))

            t_f = _time(fwd, *args, repeats=repeats)
            t_fb = _time(jax.jit(fwd_bwd), *args, repeats=repeats)
            cache[key] = (t_f, max(t_fb - t_f, 0.0))
        t_f, t_b = cache[key]
        out.append(dict(r, fwd_s=t_f, bwd_s=t_b))
    return out


def profile_optimizer(optimizer, params, repeats: int = 3) -> float:
    """AdamW update + apply + gradient norm + the finite guard of the step, in isolation."""
    import jax
    import jax.numpy as jnp
    import optax

    opt_state = optimizer.init(params)
    grads = jax.tree_util.tree_map(lambda p: jnp.full_like(p, 1e-3), params)

    @jax.jit
    def update(params, grads, opt_state):
        updates, new_opt = optimizer.update(grads, opt_state, params)
        new_params = optax.apply_updates(params, updates)
        finite = jnp.isfinite(optax.tree.norm(grads))
        keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)
        return keep(new_params, params), keep(new_opt, opt_state)

    return _time(update, params, grads, opt_state, repeats=repeats)


GROUPS = ("focal k3", "focal k5", "focal k7", "residual k3", "down", "up", "linear", "norm/act")


def profile_table(timed, opt_s: float, step_s: float, dense_flops: float) -> dict:
    """Aggregate per level and group: forward / backward seconds and useful GFLOP."""
    levels = sorted({r["level"] for r in timed})
    rows = []
    for lvl in levels:
        for g in GROUPS:
            sel = [r for r in timed if r["level"] == lvl and r["group"] == g]
            if not sel:
                continue
            f = sum(r["fwd_s"] for r in sel)
            b = sum(r["bwd_s"] for r in sel)
            fl = sum(r["flops"] for r in sel)
            fl_all = sum(3 * r["flops"] - (r["flops"] if r.get("input_layer") else 0) for r in sel)
            rows.append(dict(level=lvl + 1, group=g, layers=len(sel), fwd_ms=1e3 * f, bwd_ms=1e3 * b,
                             gflop=fl_all / 1e9, fwd_gflop=fl / 1e9,
                             mfu=(fl_all / max(f + b, 1e-12)) / dense_flops))
    total_f = sum(r["fwd_s"] for r in timed)
    total_b = sum(r["bwd_s"] for r in timed)
    return dict(rows=rows, modules_fwd_s=total_f, modules_bwd_s=total_b, optimizer_s=opt_s,
                sum_s=total_f + total_b + opt_s, step_s=step_s,
                unaccounted_s=step_s - (total_f + total_b + opt_s))


def print_profile(prof: dict, flops: dict, dense_flops: float, step_s: float) -> None:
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


# --------------------------------------------------------------------------------------------
# The authors' network (their code, from the user's copy; never part of this project)


# Interleaved rounds (``--rounds``): the two networks' step times drift with the load of a shared
# machine (measured here: our paper step 7.45-10.52 s within four minutes), so ours and theirs
# run in two warm child processes that take turns, ``--steps`` steps each per round, and each
# round's ratio compares steps measured minutes apart at most. Protocol on the children's stdin / stdout:
# the child prints READY after its warm-up step, runs one round per RUN line (printing
# TIMES <json list>) and returns its result at DONE.


def _serve_rounds(run_steps, steps: int) -> list[list[float]]:
    """In a child: answer RUN lines with a round of ``steps`` timed steps until DONE."""
    rounds = []
    print("READY", flush=True)
    for line in sys.stdin:
        if line.strip() == "DONE":
            break
        times = run_steps(steps)
        rounds.append(times)
        print("TIMES " + json.dumps(times), flush=True)
    return rounds


class _Child:
    """A warm benchmark child process serving rounds (see :func:`_serve_rounds`)."""

    def __init__(self, cmd: list[str], name: str):
        self.name = name
        self.err = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(cmd + ["--_serve"], cwd=REPO, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.err, text=True,
                                     env=dict(os.environ))

    def _expect(self, tag: str) -> str:
        for line in self.proc.stdout:
            if line.startswith(tag):
                return line[len(tag):].strip()
        self.proc.wait()
        self.err.seek(0)
        raise RuntimeError(f"{self.name} benchmark child exited (code {self.proc.returncode}) "
                           f"before {tag!r}:\n{self.err.read()[-3000:]}")

    def ready(self) -> None:
        self._expect("READY")

    def round(self) -> list[float]:
        self.proc.stdin.write("RUN\n")
        self.proc.stdin.flush()
        return json.loads(self._expect("TIMES"))

    def result(self) -> dict:
        self.proc.stdin.write("DONE\n")
        self.proc.stdin.flush()
        out = json.loads(self._expect("RESULT"))
        self.proc.wait()
        return out


def interleaved_rounds(ours_cmd: list[str], theirs_cmd: list[str], rounds: int) -> tuple[dict, dict, list]:
    """Ours and theirs, warm, taking turns for ``rounds`` rounds; returns both results and the
    per-round ratios (median of our round over median of theirs)."""
    import numpy as np

    ours, theirs = _Child(ours_cmd, "sfpnet-jax"), _Child(theirs_cmd, "authors'")
    try:
        ours.ready()
        theirs.ready()
        ratios = []
        for r in range(rounds):
            a, b = ours.round(), theirs.round()
            ratios.append(float(np.median(a) / np.median(b)))
            print(f"round {r + 1}/{rounds}: ours {', '.join(f'{t:.2f}' for t in a)} s | theirs "
                  f"{', '.join(f'{t:.2f}' for t in b)} s | ratio {ratios[-1]:.2f}x", flush=True)
        return ours.result(), theirs.result(), ratios
    finally:
        for c in (ours, theirs):
            if c.proc.poll() is None:
                c.proc.kill()


def _patch_official_imports() -> None:
    """Make the authors' code import and run on a CPU-only torch, without editing their files:
    a ``scatter_mean`` stand-in for ``torch_scatter`` (no CPU wheel here), ``timm``'s DropPath
    (the only thing they use from it), and spconv's CUDA stream getter on the CPU path."""
    import types

    import torch

    if "torch_scatter" not in sys.modules:
        def scatter_mean(src, index, dim=0):
            n = int(index.max()) + 1 if index.numel() else 0
            out = torch.zeros((n,) + src.shape[1:], dtype=src.dtype).index_add_(dim, index, src)
            cnt = torch.zeros(n, dtype=src.dtype).index_add_(0, index, torch.ones_like(index, dtype=src.dtype))
            return out / cnt.clamp(min=1).view(-1, *([1] * (src.dim() - 1)))

        sys.modules["torch_scatter"] = types.SimpleNamespace(scatter_mean=scatter_mean)
    try:
        import timm.models.layers  # noqa: F401
    except ImportError:
        class DropPath(torch.nn.Module):
            def __init__(self, drop_prob=0.0):
                super().__init__()
                self.drop_prob = float(drop_prob)

            def forward(self, x):
                if self.drop_prob == 0.0 or not self.training:
                    return x
                keep = 1.0 - self.drop_prob
                mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
                return x * mask / keep

        layers = types.ModuleType("timm.models.layers")
        layers.DropPath = DropPath
        models = types.ModuleType("timm.models")
        models.layers = layers
        timm = types.ModuleType("timm")
        timm.models = models
        sys.modules.update({"timm": timm, "timm.models": models, "timm.models.layers": layers})
    from spconv.pytorch import cppcore
    import spconv.pytorch.ops as spops

    cppcore.get_current_stream = lambda: 0
    spops.get_current_stream = lambda: 0


def official_bench(official_dir: str, steps: int, voxel_size: float, threads: int,
                   serve: bool = False, lidar=None) -> dict:
    """Runs inside a subprocess: the authors' ``Semantic`` network, paper configuration, one
    frame (the same voxels as ours), AdamW; median train step after warm-up."""
    import numpy as np
    import torch

    _patch_official_imports()
    sys.path.insert(0, str(pathlib.Path(official_dir).resolve()))
    from model import backbone                                  # the user's copy of their code
    import spconv.pytorch as spconv

    orig_pe = backbone.Cosine_aug.forward

    def cpu_pe(self, xyz):
        # theirs moves a tensor to xyz.get_device(), which is -1 for a CPU tensor
        if xyz.get_device() < 0:
            xyz = xyz.view_as(xyz)
            xyz.get_device = lambda: "cpu"
        return orig_pe(self, xyz)

    backbone.Cosine_aug.forward = cpu_pe
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    config, info, mc, frames, fv, host, _ = paper_frame_batch("paper", voxel_size, 1, "float32", lidar)
    host0 = _first_device(host)
    lv = host0.levels[0]
    n = int(np.asarray(lv.valid).sum())
    coords = np.asarray(lv.coords)[:n].astype(np.int64)
    coords[:, 1:] -= coords[:, 1:].min(0)
    feats = np.asarray(host0.feats)[:n]
    labels = np.asarray(host0.labels)[:n].astype(np.int64)
    net = backbone.Semantic(
        input_c=mc.input_c, m=mc.m, classes=mc.classes, block_reps=mc.block_reps, layers=list(mc.layers),
        focal_r=[list(x) for x in mc.focal_r], focal_th=[list(x) for x in mc.focal_th],
        focal_h=[list(x) for x in mc.focal_h], drop_path_rate=mc.drop_path_rate,
        unet_layers=list(mc.unet_layers))
    net.train()
    opt_cfg = config.optimizer
    opt = torch.optim.AdamW(net.parameters(), lr=float(opt_cfg.lr), weight_decay=float(opt_cfg.weight_decay))
    idx = torch.from_numpy(coords.astype(np.int32))
    shape = (coords[:, 1:].max(0) + 1).tolist()
    f_t = torch.from_numpy(feats)
    xyz = torch.from_numpy(feats[:, :3].copy())
    batch_ids = torch.zeros(n, dtype=torch.long)
    y = torch.from_numpy(labels)
    loss_fn = torch.nn.CrossEntropyLoss(ignore_index=int(info.ignore_label))

    def step():
        opt.zero_grad(set_to_none=True)
        st = spconv.SparseConvTensor(f_t, idx, shape, 1)
        loss = loss_fn(net(st, xyz, batch_ids), y)
        loss.backward()
        opt.step()
        return loss.item()

    t0 = time.perf_counter()
    loss = step()
    first = time.perf_counter() - t0

    def run_steps(k: int) -> list[float]:
        nonlocal loss
        out = []
        for _ in range(k):
            t0 = time.perf_counter()
            loss = step()
            out.append(time.perf_counter() - t0)
        return out

    rounds = _serve_rounds(run_steps, steps) if serve else [run_steps(steps)]
    times = [t for r in rounds for t in r]
    return {"config": "official", "torch_threads": threads, "torch": torch.__version__,
            "spconv": __import__("spconv").__version__, "voxels_per_frame": float(n),
            "params": sum(p.numel() for p in net.parameters()), "first_step_s": first,
            "step_s_median": float(np.median(times)), "step_s_all": times, "step_s_rounds": rounds,
            "loss": loss,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),
            "loss_fn": "cross-entropy (theirs trains with their own loss; the loss is negligible in time)"}


def _first_device(host):
    import jax
    import numpy as np

    return jax.tree_util.tree_map(lambda x: np.asarray(x)[0], host)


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


def default_run(workdir: str | None = None, plot: str | None = None) -> dict:
    """``python -m experiments.train`` as a newcomer runs it: fresh data and XLA caches (data
    generation and every compilation count), then the per-class IoU of its final checkpoint
    (``experiments.evaluate``, not timed) and the learning curve from ``metrics.jsonl``."""
    from sfpnet_jax.train import read_jsonl

    tmp = pathlib.Path(tempfile.mkdtemp(prefix="sfpnet_default_run_"))
    wd = pathlib.Path(workdir) if workdir else tmp / "run"
    env = dict(os.environ, SFPNET_JAX_CACHE_DIR=str(tmp / "data"), SFPNET_JAX_XLA_CACHE=str(tmp / "xla"))
    launched = time.time()
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "experiments.train", f"--workdir={wd}"], cwd=REPO,
                         capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        print(res.stderr[-3000:], file=sys.stderr)
        return {"default_run_wall_s": wall, "returncode": res.returncode, "meets_target": False}
    records = read_jsonl(str(wd / "metrics.jsonl"))
    loss = [(r["time"] - launched, r["train/loss"]) for r in records if "train/loss" in r]
    val = [(r["time"] - launched, r["step"], r["val/miou"]) for r in records if "val/miou" in r]
    ev_json = wd / "eval_final.json"
    subprocess.run([sys.executable, "-m", "experiments.evaluate", f"--workdir={wd}", f"--out={ev_json}"],
                   cwd=REPO, capture_output=True, text=True, env=env, check=True)
    ev = json.loads(ev_json.read_text())
    per_class = {n: ev["iou"][n] for n in ev["iou"]} if isinstance(ev.get("iou"), dict) else ev.get("iou")
    ious = list(per_class.values()) if isinstance(per_class, dict) else list(per_class or [])
    miou = ev.get("miou")
    out = {"default_run_wall_s": wall, "default_run_val_miou": miou, "per_class_iou": per_class,
           "every_class_nonzero": bool(ious) and all((v or 0) > 0 for v in ious),
           "val_curve": val, "loss_curve": loss, "returncode": res.returncode,
           "target_s": 900, "target_miou": 0.5}
    out["meets_target"] = bool(wall <= 900 and miou is not None and miou >= 0.5 and out["every_class_nonzero"])
    if plot:
        plot_default_run(out, plot)
    return out


def plot_default_run(out: dict, path: str) -> None:
    """The learning curve of a :func:`default_run` result: train loss and val mIoU against
    wall time (``--default-run-plot``; ``--plot-from JSON`` redraws it from a saved result)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loss, val = out["loss_curve"], out["val_curve"]
    wall, miou = out["default_run_wall_s"], out["default_run_val_miou"]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot([t / 60 for t, _ in loss], [v for _, v in loss], color="tab:blue", lw=1)
    ax.set_xlabel("wall time (min, data generation and compilation included)")
    ax.set_ylabel("train loss (focal)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot([t / 60 for t, _, _ in val], [100 * v for _, _, v in val], "o-", color="tab:red")
    ax2.set_ylabel("val mIoU (%)", color="tab:red")
    ax2.axhline(50, color="tab:red", ls=":", lw=0.8)
    ax.set_title(f"python -m experiments.train: {wall / 60:.1f} min, val mIoU {100 * (miou or 0):.1f}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="default,paper")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1, help="frames per step")
    ap.add_argument("--paper_voxel_size", type=float, default=0.1)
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
    args = ap.parse_args(argv)
    if args.plot_from:
        if not args.default_run_plot:
            ap.error("--plot-from needs --default-run-plot PNG")
        plot_default_run(json.loads(pathlib.Path(args.plot_from).read_text())["default_run"],
                         args.default_run_plot)
        return 0
    if args._official:
        print("RESULT" + json.dumps(official_bench(args._official, args.steps, args.paper_voxel_size,
                                                   args.torch_threads, args._serve)), flush=True)
        return 0
    if args._child:
        print("RESULT" + json.dumps(step_bench(args._child, args.steps, args.paper_voxel_size, args.batch,
                                               args.dtype, args.profile, args._serve)), flush=True)
        return 0
    if args.rounds < 1:
        ap.error("--rounds must be >= 1")
    configs = [c for c in args.configs.split(",") if c]
    interleave = bool(args.official) and args.rounds > 1
    if interleave and "paper" not in configs:
        ap.error("--rounds > 1 interleaves the paper config with --official: add paper to --configs")
    if interleave and args.profile:
        ap.error("--rounds > 1 and --profile do not combine (the profile would run between rounds)")

    def child_cmd(which: str) -> list[str]:
        cmd = [sys.executable, __file__, "--_child", which, "--steps", str(args.steps), "--batch", str(args.batch),
               "--paper_voxel_size", str(args.paper_voxel_size), "--dtype", args.dtype]
        return cmd + (["--profile"] if args.profile else [])

    official_cmd = [sys.executable, __file__, "--_official", str(args.official), "--steps", str(args.steps),
                    "--paper_voxel_size", str(args.paper_voxel_size), "--torch_threads", str(args.torch_threads)]
    results, off, round_ratios = [], None, None
    for which in configs:
        if interleave and which == "paper":
            try:
                ours, off, round_ratios = interleaved_rounds(child_cmd("paper"), official_cmd, args.rounds)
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
    print(f"compute dtype: {args.dtype}; GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES')} (both networks; "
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
    out = {"steps": results}
    if args.official and not interleave:
        res = subprocess.run(official_cmd, cwd=REPO, capture_output=True, text=True, env=dict(os.environ))
        if res.returncode != 0:
            print(res.stderr[-3000:], file=sys.stderr)
            out["official"] = {"error": res.stderr[-1000:]}
        else:
            off = json.loads(res.stdout.split("RESULT")[-1])
    if off is not None:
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
                    import numpy as np

                    out["paper_over_official_rounds"] = round_ratios
                    out["paper_over_official_median_of_rounds"] = float(np.median(round_ratios))
                    print(f"interleaved, {len(round_ratios)} rounds of {args.steps} steps each: ratio per "
                          f"round {', '.join(f'{x:.2f}' for x in round_ratios)}; median "
                          f"{np.median(round_ratios):.2f}x")
    if args.pipeline:
        out["pipeline"] = pipeline_bench(10)
        print(f"input pipeline (default config): {out['pipeline']['pipeline_frames_per_s']:.2f} frames/s "
              f"with {out['pipeline']['workers']} workers")
    if args.default_run:
        dr = out["default_run"] = default_run(args.default_run_workdir, args.default_run_plot)
        if dr.get("per_class_iou"):
            print("\n".join(f"  {n:14s} {100 * (v or 0):5.1f}" for n, v in dr["per_class_iou"].items()))
        print(f"default run: {dr['default_run_wall_s']:.0f} s, val mIoU {dr.get('default_run_val_miou')}, "
              f"every class > 0: {dr.get('every_class_nonzero')}; target (<= 900 s, mIoU >= 0.5, every "
              f"class > 0): {dr['meets_target']}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run, use_huge_pages

    use_huge_pages()
    sys.exit(run(main))

"""What the training step costs and where its time goes: useful FLOPs, rulebook tile
utilisation, every layer timed alone, and the step's own program cut in three.

* :func:`step_layers` lists every conv / linear / normalisation of the step, read off the
  parameter tree and sized on a real batch (valid rows, real rulebook pairs, channels);
  :func:`useful_flops` sums their FLOPs on real pairs and valid rows only (no padding:
  forward, input gradient, weight gradient), the numerator of the MFU;
  :func:`dense_matmul_flops` measures its denominator on this machine.
* :func:`tile_utilization`: real pairs over the padded tile slots the step runs, per rulebook.
* :func:`profile_layers` and :func:`profile_optimizer` time every distinct layer and the
  optimizer update jitted alone on the real rulebooks and capacities; :func:`profile_table`
  aggregates them per U-Net level and module group (:data:`GROUPS`).
* :func:`in_situ_split` (forward / forward+backward / whole step, interleaved rounds) and
  :func:`trace_categories` (XLA:CPU thunk time by op kind) look inside the compiled step itself.

``scripts/bench_train.py`` reports these; they are library functions so that they can be
tested and used on any configuration and batch.
"""

from __future__ import annotations

import collections
import glob
import re
import tempfile
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax.traverse_util import flatten_dict
from jax.sharding import PartitionSpec as P

from sfpnet_jax.model import structure
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.sparse import ops
from sfpnet_jax.sparse.batch import Level, SparseBatch
from sfpnet_jax.sparse.nn import masked_moments
from sfpnet_jax.sparse.tables import KernelSpec
from sfpnet_jax.train.step import CHECK_VMA, make_grad_step

__all__ = ["GROUPS", "dense_matmul_flops", "device_peak_mb", "in_situ_split", "median_time",
           "profile_layers", "profile_optimizer", "profile_table", "step_layers", "tile_utilization",
           "saved_activation_bytes", "trace_categories", "useful_flops"]

# The module groups of :func:`profile_table`, in table order (``step_layers``' ``group`` field).
GROUPS = ("focal k3", "focal k5", "focal k7", "residual k3", "down", "up", "linear", "norm/act")


def median_time(fn: Callable, *args, repeats: int) -> float:
    """Median seconds of ``repeats`` calls of ``fn(*args)`` (results blocked on), after one
    call for compilation and warm-up."""
    jax.block_until_ready(fn(*args))                   # compile + warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def dense_matmul_flops(repeats: int = 5, n: int = 2048) -> float:
    """Dense float32 matmul FLOP/s of this machine, measured now (the MFU denominator)."""
    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n), np.float32))
    f = jax.jit(lambda a: a @ a)
    return 2 * n**3 / median_time(f, a, repeats=repeats)


def device_peak_mb() -> float | None:
    """Peak memory in use on the first device so far, in MB, where the backend counts it
    (GPU/TPU; None on CPU, whose peak is the process's RSS)."""
    stats = jax.local_devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def saved_activation_bytes(model, params: Any, stats: Any, batch: SparseBatch,
                           switches) -> tuple[int, int, int]:
    """What reverse-mode autodiff keeps for the backward pass of ``model``'s training forward
    (``jax._src.ad_checkpoint.saved_residuals``, traced only: arrays or shape structs both do):
    ``(activation bytes, bytes of saved values that are the inputs themselves, number of saved
    values)``. Independent of
    how a backend schedules the program, so it shows what rematerialisation changes."""
    from jax._src.ad_checkpoint import saved_residuals  # noqa: PLC0415

    def forward(params, stats, batch):
        logits, _ = model.apply({"params": params, "batch_stats": stats}, batch, switches,
                                train=True, rngs={"dropout": jax.random.PRNGKey(0)},
                                mutable=["batch_stats"])
        return logits.sum()

    res = saved_residuals(forward, params, stats, batch)
    size = lambda a: int(np.prod(a.shape)) * a.dtype.itemsize
    inputs = sum(size(a) for a, src in res if src.startswith("from the argument"))
    return sum(size(a) for a, _ in res) - inputs, inputs, len(res)


def tile_utilization(batch: SparseBatch) -> dict[str, dict]:
    """Real pairs / tile slots of every rulebook (slots = the padded tiles the step runs), keyed
    ``level<i>/<kernel name>`` and ``level<i>/down`` (levels counted from 1)."""
    out = {}
    for li, lv in enumerate(batch.levels):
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
# Useful FLOPs and per-module times of the training step


def _spec_by_name(level: Level, name: str) -> KernelSpec:
    """The kernel of a level's rulebooks whose ``KernelSpec.name`` is ``name``."""
    return next(spec for spec in level.rulebooks if spec.name == name)


def _kernel_rulebook(level: int, volume: int, focal_specs: Sequence[KernelSpec]) -> str:
    """The rulebook name of a submanifold kernel of ``volume`` taps at a level."""
    for spec in focal_specs:
        if spec.volume == volume:
            return spec.name
    return {27: "k3"}[volume]


def step_layers(model_cfg: SFPNetConfig, params: Any, batch: SparseBatch) -> list[dict]:
    """Every conv / linear / normalisation of the training step, read off the parameter tree
    (one record per parameterised layer, identified by :func:`sfpnet_jax.model.structure.parse`;
    level = its 0-based U-Net level) and sized on ``batch`` (one device's batch, NumPy or device
    arrays).

    Fields: level, group (table column), kind (subm/pointwise/down/up/dense/bn/ln), rows (the
    layer's valid rows), cap (its padded rows), cin, cout, volume, rulebook, pairs (real
    pairs incl. the centre for submanifold convs), flops (forward; dx and dW cost the same).
    """
    flat = flatten_dict(params)
    levels = batch.levels
    n_valid = [int(np.asarray(lv.valid).sum()) for lv in levels]
    caps = [lv.capacity for lv in levels]

    def real_pairs(lvl, name):
        rb = levels[lvl].rulebooks[_spec_by_name(levels[lvl], name)]
        return int((np.asarray(rb.out_rows) < caps[lvl]).sum())

    out = []
    for path, leaf in flat.items():
        v = structure.parse(path, "params")            # what this variable is, by meaning
        if v.leaf not in ("kernel", "scale"):
            continue
        lvl = v.level
        rec = dict(path="/".join(v.path[:-1]), level=lvl, rows=n_valid[lvl], cap=caps[lvl])
        if v.kind in ("bn", "ln"):
            c = leaf.shape[0]
            lv = v.input_level                          # UpPath's BatchNorm normalises the coarse level
            rec.update(level=lv, rows=n_valid[lv], cap=caps[lv])
            rec.update(group="norm/act", kind=v.kind, cin=c, cout=c, flops=0)
            out.append(rec)
            continue
        shape = leaf.shape
        if v.kind == "dense":
            cin, cout = shape
            rec.update(group="linear", kind="dense", cin=cin, cout=cout,
                       flops=2 * rec["rows"] * cin * cout)
            if v.layer == "fc1":
                rec["gelu"] = cout                      # the MLP's GELU on the hidden layer
        elif v.kind in ("down", "up"):                  # stride-2 kernel 2: one pair per fine voxel
            k, cin, cout = shape
            fine = lvl
            rec.update(group=v.kind, kind=v.kind, cin=cin, cout=cout, volume=8, rulebook="down",
                       rows=n_valid[fine], cap=caps[fine], pairs=n_valid[fine],
                       coarse_cap=caps[fine + 1], flops=2 * n_valid[fine] * cin * cout)
        else:                                           # submanifold conv
            k, cin, cout = shape
            if v.kernel_size(model_cfg) == (1, 1, 1):
                grp = "linear" if v.layer == "h" else "residual k3"
                rec.update(group=grp, kind="pointwise", cin=cin, cout=cout, volume=1,
                           flops=2 * rec["rows"] * cin * cout)
            else:
                focal = model_cfg.focal_kernels(lvl) if model_cfg.has_sfp_block(lvl) else ()
                rb = _kernel_rulebook(lvl, k, focal)
                pairs = real_pairs(lvl, rb) + n_valid[lvl]
                is_focal = v.layer == "ctx"
                grp = f"focal {rb}" if is_focal else "residual k3"
                rec.update(group=grp, kind="subm", cin=cin, cout=cout, volume=k, rulebook=rb,
                           pairs=pairs, bias=is_focal, flops=2 * pairs * cin * cout,
                           input_layer=v.module == structure.INPUT_CONV)
        out.append(rec)
    return out


def useful_flops(layers: Sequence[dict]) -> dict[str, int]:
    """Forward, input-gradient and weight-gradient FLOPs on real pairs/rows only (the input
    conv's input gradient is not needed and not counted)."""
    fwd = sum(r["flops"] for r in layers)
    dx = sum(r["flops"] for r in layers if not r.get("input_layer"))
    return {"forward": fwd, "dx": dx, "dw": fwd, "total": fwd + dx + fwd}


def profile_layers(layers: Sequence[dict], batch: SparseBatch, model_cfg: SFPNetConfig,
                   repeats: int = 3) -> list[dict]:
    """Time every distinct layer of ``layers`` (:func:`step_layers`) in isolation (jitted, on
    the real rulebooks and capacities of ``batch``): forward, and forward + backward (``vjp``);
    backward = difference. Returns the records with ``fwd_s`` and ``bwd_s`` added."""
    dev_levels = [jax.tree_util.tree_map(jnp.asarray, lv) for lv in batch.levels]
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

            t_f = median_time(fwd, *args, repeats=repeats)
            t_fb = median_time(jax.jit(fwd_bwd), *args, repeats=repeats)
            cache[key] = (t_f, max(t_fb - t_f, 0.0))
        t_f, t_b = cache[key]
        out.append(dict(r, fwd_s=t_f, bwd_s=t_b))
    return out


def profile_optimizer(optimizer: optax.GradientTransformation, params: Any, repeats: int = 3) -> float:
    """AdamW update + apply + gradient norm + the finite guard of the step, in isolation."""
    opt_state = optimizer.init(params)
    grads = jax.tree_util.tree_map(lambda p: jnp.full_like(p, 1e-3), params)

    @jax.jit
    def update(params, grads, opt_state):
        updates, new_opt = optimizer.update(grads, opt_state, params)
        new_params = optax.apply_updates(params, updates)
        finite = jnp.isfinite(optax.tree.norm(grads))
        keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)
        return keep(new_params, params), keep(new_opt, opt_state)

    return median_time(update, params, grads, opt_state, repeats=repeats)


def profile_table(timed: Sequence[dict], opt_s: float, step_s: float, dense_flops: float) -> dict:
    """Aggregate :func:`profile_layers`' records per level and group: forward / backward
    seconds and useful GFLOP; with the optimizer's time, their sum against the step's."""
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


# --------------------------------------------------------------------------------------------
# Inside the step's own program


def in_situ_split(model, model_cfg: SFPNetConfig, config, info, mesh, step: Callable, state, dev, key,
                  sw, rounds: int = 3) -> tuple[dict, Any]:
    """The step's own program cut in three, on the loop's state and batch: the forward pass
    alone, forward + backward (loss and gradients, no update), and the whole step. The three
    take turns, one call each per round, so that the machine's drift falls on all three alike
    (timed one after the other, a drifting machine made the difference of two medians
    meaningless); each part is the median over the rounds, ``backward_s`` and ``update_s`` the
    medians of the rounds' differences (forward + backward - forward, step - forward + backward).
    ``config`` supplies ``loss``, ``info`` the ``ignore_label``. Returns the split and the state
    after the steps (``step`` donates its input)."""
    def forward(state, batch, rng, switches):
        b = jax.tree_util.tree_map(lambda x: x[0], batch)
        logits, _ = model.apply({"params": state.params, "batch_stats": state.batch_stats}, b, switches,
                                train=True, rngs={"dropout": rng}, mutable=["batch_stats"])
        return jax.lax.psum(logits.sum(), mesh.axis_names[0])     # one value for P(): summed over devices

    fwd = jax.jit(jax.shard_map(forward, mesh=mesh, in_specs=(P(), P(mesh.axis_names[0]), P(), P()),
                                out_specs=P(), check_vma=CHECK_VMA))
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


def trace_categories(fn: Callable, *args, top: int = 16) -> list[dict]:
    """One call of ``fn`` under the JAX profiler; XLA:CPU thunk time summed by HLO op category
    (name without its number). Nested thunks (a while loop's body) also count inside their loop,
    so the rows overlap; they say which kinds of op the time is in, not a partition."""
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

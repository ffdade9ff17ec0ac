"""Compile the training step, the eval forward and exported programs for an accelerator target
on this machine, without the accelerator, and report what its compiler says.

Per program: argument / output / aliased / temporary bytes (XLA's buffer assignment for the
target), whether the peak fits the target's memory, kernels launched and while-loop iterations
per execution on GPU targets (:mod:`sfpnet_jax.aot.hlo`), the compile time, and on TPU targets
the compiler's cost analysis (FLOPs, bytes accessed) with the roofline lower bound on the
execution time, ``max(FLOPs / peak, bytes / bandwidth)``.

The step is built as training builds it (:func:`sfpnet_jax.train.step.make_train_step` on a
mesh of the target's compile-only device), so its ``auto`` runtime choices are the target's.
"""

from __future__ import annotations

import json
import pathlib
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from sfpnet_jax.aot.hlo import count_launches
from sfpnet_jax.aot.targets import Target, compile_only_devices, get_target

__all__ = ["compile_report", "train_step_report", "eval_forward_report", "export_reports",
           "target_mesh", "largest_batch", "train_step_on_device", "table_builder_report"]


def target_mesh(target: str | Target) -> Mesh:
    """A one-device ``[data, entries]`` mesh over the target's compile-only chip (the training
    loop's mesh axes)."""
    from sfpnet_jax.train.parallel import AXIS, ENTRY_AXIS

    name = target if isinstance(target, str) else target.name
    return Mesh(np.asarray(compile_only_devices(name)).reshape(1, 1), (AXIS, ENTRY_AXIS))


def _abstract(tree, sharding):
    """``tree``'s leaves as ``ShapeDtypeStruct``s placed by ``sharding`` (nothing allocated)."""
    def one(x):
        dtype = x.dtype if hasattr(x, "dtype") else jnp.asarray(x).dtype
        return jax.ShapeDtypeStruct(np.shape(x), dtype, sharding=sharding)

    return jax.tree_util.tree_map(one, tree)


def compile_report(fn: Callable, args: Sequence, target: str | Target) -> dict:
    """Lower and compile the jitted ``fn`` on ``args`` (``ShapeDtypeStruct``s placed on the
    target's device) and read the compiled program's memory, launches and cost."""
    target = get_target(target) if isinstance(target, str) else target
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    ma = compiled.memory_analysis()
    out: dict[str, Any] = {"target": target.name, "platform": target.platform,
                           "lower_s": t1 - t0, "compile_s": t2 - t1}
    for name in ("argument", "output", "alias", "temp"):
        out[f"{name}_bytes"] = int(getattr(ma, f"{name}_size_in_bytes"))
    out["peak_bytes"] = out["argument_bytes"] + out["output_bytes"] - out["alias_bytes"] + out["temp_bytes"]
    out["memory_bytes"] = target.memory_bytes
    out["fits"] = out["peak_bytes"] <= target.memory_bytes
    if target.platform == "cuda":
        out.update({f"hlo_{k}": v for k, v in count_launches(compiled.as_text()).as_dict().items()})
        out["kernels"] = out.pop("hlo_kernels")
        out["loop_iterations"] = out.pop("hlo_loop_iterations")
    cost = _cost(compiled)
    if cost:
        flops, accessed = cost.get("flops"), cost.get("bytes accessed")
        out["cost_flops"], out["cost_bytes_accessed"] = flops, accessed
        if flops is not None and accessed is not None:
            out["roofline_s"] = max(flops / target.peak_flops_bf16, accessed / target.bandwidth_bytes_s)
            out["roofline_memory_s"] = accessed / target.bandwidth_bytes_s
    return out


def _cost(compiled) -> dict | None:
    try:
        cost = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - XLA:GPU gives none for compile-only devices
        return None
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    return dict(cost) if cost else None


def train_step_report(target: str, model_cfg, optimizer, schedule, loss_cfg, ignore_label: int,
                      host_batch, capacities=None) -> dict:
    """The training step of ``model_cfg`` (as :func:`make_train_step` builds it) on a host
    batch's shapes (``[1, ...]`` leading device axis, as the input pipeline packs it),
    compiled for ``target``. ``capacities``: the step that builds its tables
    (``config.tables="device"``; ``host_batch`` is then a ``VoxelBatch``)."""
    from sfpnet_jax.model.sfpnet import Switches
    from sfpnet_jax.train.parallel import AXIS
    from sfpnet_jax.train.state import create_train_state
    from sfpnet_jax.train.step import create_model, for_mesh, make_train_step

    mesh = target_mesh(target)
    model = create_model(model_cfg)
    step = make_train_step(model, optimizer, schedule, loss_cfg, int(ignore_label), mesh,
                           capacities=capacities)
    state = jax.eval_shape(lambda: create_train_state(model_cfg, optimizer, 0))
    rep, data = NamedSharding(mesh, P()), NamedSharding(mesh, P(AXIS))
    args = (_abstract(state, rep), _abstract(host_batch, data),
            _abstract(jax.random.PRNGKey(0), rep), _abstract(Switches.full(model_cfg.focal_level), rep))
    out = compile_report(step, args, target)
    resolved = for_mesh(model, mesh).cfg
    out.update(program="train_step", conv_impl=resolved.conv_impl, conv_chunk_bytes=resolved.conv_chunk_bytes,
               compute_dtype=model_cfg.compute_dtype, remat=model_cfg.remat,
               matmul_precision=resolved.resolved_matmul_precision,
               tables="host" if capacities is None else "device",
               rows=int(np.asarray(host_batch.valid).size),
               voxels=int(np.asarray(host_batch.valid).sum()),
               frames=int(np.asarray(host_batch.frame_valid).sum()) if hasattr(host_batch, "frame_valid") else None)
    return out


def eval_forward_report(target: str, model_cfg, batch) -> dict:
    """The eval forward (``SFPNet.apply``, train=False) on one device's batch shapes, compiled
    for ``target``."""
    from sfpnet_jax.model.sfpnet import SFPNet
    from sfpnet_jax.train.state import init_variables

    devices = compile_only_devices(target)
    cfg = model_cfg.for_devices(devices)
    model = SFPNet(cfg)
    variables = jax.eval_shape(lambda: init_variables(model_cfg, 0))
    sharding = jax.sharding.SingleDeviceSharding(devices[0])
    out = compile_report(jax.jit(model.apply), (_abstract(variables, sharding), _abstract(batch, sharding)),
                         target)
    out.update(program="eval_forward", conv_impl=cfg.conv_impl, conv_chunk_bytes=cfg.conv_chunk_bytes,
               compute_dtype=cfg.compute_dtype, matmul_precision=cfg.resolved_matmul_precision,
               rows=int(np.asarray(batch.levels[0].valid).size))
    return out


def table_builder_report(target: str, capacities, num_frames: int = 1) -> dict:
    """The device table builder (:func:`sfpnet_jax.sparse.device_tables.build_levels`: every
    level's voxels, rulebooks and stride-2 maps from padded level-0 voxels) compiled for
    ``target`` at fixed ``capacities``."""
    from sfpnet_jax.sparse import device_tables

    devices = compile_only_devices(target)
    sharding = jax.sharding.SingleDeviceSharding(devices[0])
    cap0 = capacities.voxels[0]
    args = (jax.ShapeDtypeStruct((cap0, 4), jnp.int32, sharding=sharding),
            jax.ShapeDtypeStruct((cap0,), jnp.bool_, sharding=sharding))
    fn = jax.jit(lambda c, v: device_tables.build_levels(c, v, capacities, num_frames))
    out = compile_report(fn, args, target)
    out.update(program="table_builder", rows=cap0,
               tiles=sum(t for lv in capacities.subm_tiles for _, t in lv) + sum(capacities.down_tiles))
    return out


def export_reports(target: str, export_dir: str | pathlib.Path) -> list[dict]:
    """Every bucket program of an export folder (``jax.export``), compiled for ``target``; a
    bucket whose program holds no lowering for the target's platform is reported as such."""
    from jax import export as jax_export

    root = pathlib.Path(export_dir)
    meta = json.loads((root / "meta.json").read_text())
    devices = compile_only_devices(target)
    platform = get_target(target).platform
    sharding = jax.sharding.SingleDeviceSharding(devices[0])
    reports = []
    for bucket in meta["buckets"]:
        file = root / bucket["file"]
        exp = jax_export.deserialize(bytearray(file.read_bytes()))
        row = {"program": f"export:{bucket['name']}", "target": target, "platform": platform,
               "exported_platforms": list(exp.platforms)}
        if platform not in exp.platforms:
            row["error"] = f"{file.name} holds no {platform} lowering (exported for {', '.join(exp.platforms)})"
            reports.append(row)
            continue
        args = [jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding) for a in exp.in_avals]
        row.update(compile_report(jax.jit(exp.call), args, target))
        reports.append(row)
    return reports


def largest_batch(rows: Sequence[dict], memory_bytes: int) -> dict | None:
    """From train-step reports of one frame size at two or more frames per step, the peak's
    linear fit in the frames per step and the largest batch whose peak fits ``memory_bytes``."""
    pts = sorted({(int(r["frames_per_step"]), int(r["peak_bytes"])) for r in rows})
    if len(pts) < 2:
        return None
    (b0, p0), (b1, p1) = pts[0], pts[-1]
    slope = (p1 - p0) / (b1 - b0)
    base = p0 - slope * b0
    largest = int((memory_bytes - base) // slope) if slope > 0 else None
    return {"base_bytes": base, "bytes_per_frame": slope, "largest_batch": largest}


def train_step_on_device(model_cfg, optimizer, schedule, loss_cfg, ignore_label: int, host_batch,
                         *, steps: int = 5) -> dict:
    """The same training step compiled for and run on this process's first device (a lent
    GPU, say): the compiler's memory analysis and kernel count of the program it runs (as
    :func:`train_step_report` predicts them without the device), the median step time after a
    warm-up and the device's peak memory (``memory_stats()['peak_bytes_in_use']``)."""
    from sfpnet_jax.model.sfpnet import Switches
    from sfpnet_jax.sparse.devices import canonical_platform
    from sfpnet_jax.train.parallel import make_mesh, replicate, shard_batch
    from sfpnet_jax.train.state import create_train_state
    from sfpnet_jax.train.step import create_model, for_mesh, make_train_step

    mesh = make_mesh(1)
    device = mesh.devices.flat[0]
    model = create_model(model_cfg)
    step = make_train_step(model, optimizer, schedule, loss_cfg, int(ignore_label), mesh)
    state = create_train_state(model_cfg, optimizer, 0)
    args = [state, shard_batch(host_batch, mesh), replicate(jax.random.PRNGKey(0), mesh),
            replicate(Switches.full(model_cfg.focal_level), mesh)]
    t0 = time.perf_counter()
    compiled = step.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    ma = compiled.memory_analysis()
    out: dict[str, Any] = {"program": "train_step", "device": str(device.device_kind),
                           "platform": canonical_platform(device), "compile_s": compile_s}
    for name in ("argument", "output", "alias", "temp"):
        out[f"{name}_bytes"] = int(getattr(ma, f"{name}_size_in_bytes"))
    out["peak_bytes"] = out["argument_bytes"] + out["output_bytes"] - out["alias_bytes"] + out["temp_bytes"]
    if out["platform"] == "cuda":
        lc = count_launches(compiled.as_text())
        out["kernels"], out["loop_iterations"] = lc.kernels, lc.loop_iterations
    times = []
    state = args[0]
    for i in range(steps + 1):
        t0 = time.perf_counter()
        state, metrics = compiled(state, *args[1:])
        jax.block_until_ready(metrics)
        if i:
            times.append(time.perf_counter() - t0)
    out["step_s_median"] = float(np.median(times)) if times else None
    try:
        stats = device.memory_stats() or {}
    except Exception:  # noqa: BLE001 - CPUs report none
        stats = {}
    out["device_peak_bytes"] = stats.get("peak_bytes_in_use")
    resolved = for_mesh(model, mesh).cfg
    out.update(conv_impl=resolved.conv_impl, conv_chunk_bytes=resolved.conv_chunk_bytes,
               compute_dtype=model_cfg.compute_dtype, remat=model_cfg.remat)
    return out

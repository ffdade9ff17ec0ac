"""Export a trained SFPNet as ``jax.export`` programs, one per capacity bucket, with a
``meta.json`` that lets :class:`~sfpnet_jax.deploy.runtime.Segmenter` run it without the model
code.

The exported function is eval-mode inference with the weights as its leading arguments::

    (*weights, feats, xyz, counts, rulebooks..., point_voxel) -> (voxel logits [V0, K] float32,
                                                                  point labels [P_cap] int32)

(inputs: :mod:`sfpnet_jax.deploy.host`; ``weights``: the leaves of ``{"params", "batch_stats"}``
in ``jax.tree_util`` order, stored once in ``weights.npz`` for all buckets). Weights as
arguments rather than constants keep each program small (kilobytes instead of the model's size),
so that the runtime's start (lowering the call wrapper, the compile-cache key and the cached
executable, all proportional to the module) stays short. The point labels are
``argmax(softmax(logits)[point_voxel])``, exactly what :class:`~sfpnet_jax.train.evaluator.Evaluator`
computes for one vote; padding points get label 0.

The engine's convolutions are lowered per platform (:data:`DEFAULT_IMPL`): the ``scan`` form on
CPU (faster there), the ``flat`` form (gather, batched matmul, scatter-add: no loops) on CUDA,
both in one program (``lax.platform_dependent``); ``impl=`` overrides.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import json
import pathlib
import os
import platform
import shutil
import subprocess
import sys
import time
import uuid
from typing import Any, Callable, Iterator, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sfpnet_jax.deploy.host import (TABLES, Bucket, BucketRatios, Layout, Prepared, buckets_from_ratios,
                                    default_capacities, input_names, make_buckets)
from sfpnet_jax.deploy.runtime import (AOT_DIR, FORMAT, FORMAT_VERSION, META_FILE, WEIGHTS_FILE,
                                       ExportError, file_sha256)
from sfpnet_jax.errors import UserInputError
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, Switches
from sfpnet_jax.sparse import ops
from sfpnet_jax.sparse.batch import Level, SparseBatch
from sfpnet_jax.sparse.ops import Rulebook


__all__ = ["FORMAT", "FORMAT_VERSION", "META_FILE", "WEIGHTS_FILE", "layout_of", "conv_impl",
           "inference_fn", "weights_of", "batch_from_inputs", "export_bucket", "export_model",
           "input_specs"]


@dataclasses.dataclass(frozen=True)
class Grid:
    """The voxel grid an export from points voxelizes on (``meta.json``'s ``voxel_size`` and
    ``point_range``: the host voxelizer's arguments)."""

    voxel_size: float
    point_range: tuple[float, ...] | None = None


def output_names(tables: str) -> list[str]:
    """The program's outputs, by name (ONNX graphs)."""
    return ["voxel_logits", "point_labels"] + {"host": [], "device": ["needs"],
                                               "points": ["needs", "point_voxel"]}[tables]


def output_specs(tables: str) -> list[str]:
    """The program's outputs with shapes and dtypes (``meta.json``)."""
    return ["voxel_logits [V0, K] float32", "point_labels [P] int32"] + {
        "host": [], "device": ["needs [L + R + 2] int32"],
        "points": ["needs [L + R + 2] int32", "point_voxel [P] int32"]}[tables]


def layout_of(cfg: SFPNetConfig, tile: int) -> Layout:
    """The input layout of ``cfg``'s exported program."""
    return Layout(kernels=tuple(tuple(sorted(k)) for k in cfg.kernels_per_level()), tile=int(tile),
                  input_c=int(cfg.input_c))


_IMPLS = ops.IMPLS           # every lowering (grouped too), one list with the engine's


@contextlib.contextmanager
def conv_impl(impl: str) -> Iterator[None]:
    """Trace the engine's convolutions with lowering ``impl`` (``flat``: no loops, the export
    default; ``scan``: the CPU training default; ``chunked``/``accelerator``; ``auto``).

    Convolutions traced with ``impl="auto"`` (the default of the model's layers) read
    ``$SFPNET_CONV_IMPL`` (:func:`sfpnet_jax.sparse.ops.resolve_impl`), set here while tracing."""
    if impl not in _IMPLS:
        raise UserInputError(f"conv lowering must be one of {', '.join(_IMPLS)}, got {impl!r}")
    env = getattr(ops, "ENV_IMPL", "SFPNET_CONV_IMPL")
    old = os.environ.get(env)
    if impl != "auto":
        os.environ[env] = impl
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(env, None)
        else:
            os.environ[env] = old


def with_conv_impl(cfg: SFPNetConfig, impl: str) -> SFPNetConfig:
    """``cfg`` with its ``conv_impl`` field set to ``impl`` where the config has one."""
    if "conv_impl" in {f.name for f in dataclasses.fields(cfg)}:
        return cfg.replace(conv_impl=impl)
    return cfg


def batch_from_inputs(layout: Layout, bucket: Bucket, inputs: Sequence) -> SparseBatch:
    """The one-frame :class:`SparseBatch` that the positional inputs (:func:`host.pack` order)
    describe, with ``bucket``'s capacities (static)."""
    feats, xyz, counts = inputs[0], inputs[1], inputs[2]
    flat = list(inputs[3:-1])
    levels = []
    for li, specs in enumerate(layout.kernels):
        rbs = {}
        for s in specs:
            rbs[s] = Rulebook(*flat[:3])
            flat = flat[3:]
        down = None
        if li + 1 < layout.num_levels:
            down = Rulebook(*flat[:3])
            flat = flat[3:]
        cap = bucket.voxels[li]
        valid = jnp.arange(cap, dtype=jnp.int32) < counts[li]
        levels.append(Level(coords=jnp.zeros((cap, 4), jnp.int32), valid=valid,
                            sample_id=jnp.where(valid, 0, 1).astype(jnp.int32), rulebooks=rbs,
                            down=down))
    return SparseBatch(feats=feats, labels=None, levels=tuple(levels), xyz=xyz,
                       point_voxel=inputs[-1], num_frames=1)


def weights_of(variables: Mapping[str, Any]) -> tuple[list[str], list[np.ndarray], Any]:
    """The inference weights (``params`` and ``batch_stats``) as ``(names, arrays, treedef)``:
    the leaves in ``jax.tree_util`` order, named by their key path (``params/...``)."""
    tree = {k: v for k, v in variables.items() if k in ("params", "batch_stats")}
    leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    names = ["/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path) for path, _ in leaves]
    return names, [np.asarray(x) for _, x in leaves], treedef


def _eval_outputs(cfg: SFPNetConfig):
    """``(variables, batch) -> (voxel logits, point labels)``: eval-mode inference."""
    model = SFPNet(cfg)
    switches = Switches.full(cfg.focal_level)

    def outputs(variables, batch):
        logits = model.apply(variables, batch, switches, train=False)
        probs = jax.nn.softmax(logits.astype(jnp.float32), -1)
        # as the evaluator: padding points index the row past the end (probability 0)
        point_probs = jnp.take(probs, batch.point_voxel, axis=0, mode="fill", fill_value=0.0)
        return logits, jnp.argmax(point_probs, -1).astype(jnp.int32)

    return outputs


def _join_voxelizer(vox_model, model, vox_names: Sequence[str]):
    """One ONNX model from points: ``vox_model`` (a float64 graph, proto) in front of
    ``model`` (onnx_ir, which takes ``vox_names``). The voxelizer's float input becomes float32
    (a Cast to float64 inside, exact) and its float outputs are cast to float32 (the rounding
    the jax program's voxelizer ends with)."""
    import onnx  # noqa: PLC0415
    import onnx_ir as ir  # noqa: PLC0415

    g = vox_model.graph
    f32, f64 = onnx.TensorProto.FLOAT, onnx.TensorProto.DOUBLE

    def narrowed(values, cast):
        """Each float64 graph value of ``values`` made float32: the nodes use ``<name>__f64``
        instead, and ``cast(name, wide)`` is the Cast node between the two."""
        casts = []
        for v in values:
            if v.type.tensor_type.elem_type != f64:
                continue
            wide = f"{v.name}__f64"
            for node in g.node:
                node.input[:] = [wide if x == v.name else x for x in node.input]
                node.output[:] = [wide if x == v.name else x for x in node.output]
            casts.append(cast(v.name, wide))
            v.type.tensor_type.elem_type = f32
        return casts

    head = narrowed(g.input, lambda name, wide: onnx.helper.make_node("Cast", [name], [wide], to=f64))
    tail = narrowed(g.output, lambda name, wide: onnx.helper.make_node("Cast", [wide], [name], to=f32))
    nodes = head + list(g.node) + tail
    del g.node[:]
    g.node.extend(nodes)
    # its intermediate values renamed apart from the main graph's (jax2onnx names both alike)
    vox_model = onnx.compose.add_prefix(vox_model, "voxelize__", rename_inputs=False,
                                        rename_outputs=False)
    main = ir.serde.serialize_model(model)
    joined = onnx.compose.merge_models(vox_model, main, io_map=[(n, n) for n in vox_names])
    return ir.serde.deserialize_model(joined)


def _apply_fn(cfg: SFPNetConfig, layout: Layout, bucket: Bucket, tables: str = "host",
              grid: "Grid | None" = None):
    """``(variables, *inputs) -> (voxel logits, point labels[, needs[, point_voxel]])``:
    eval-mode inference (``tables="device"``: the tables are built inside,
    :func:`_device_batch`; ``"points"``: the points are voxelized inside too, on ``grid``)."""
    outputs = _eval_outputs(cfg)

    if tables == "device":
        def infer_device(variables, *inputs):
            batch, needs, order = _device_batch(layout, bucket, inputs)
            logits, labels = outputs(variables, batch)
            # back to the input (voxelizer's) row order, which the host's inverse indexes
            logits = jnp.zeros_like(logits).at[order].set(logits, unique_indices=True)
            return logits, labels, needs

        return infer_device

    if tables == "points":
        voxelize_part = _voxelize_part(bucket, grid)
        tables_part = _from_voxels_part(layout, bucket, outputs)

        def infer_points(variables, points, num_points):
            return tables_part(variables, *voxelize_part(points, num_points))

        return infer_points

    def infer(variables, *inputs):
        return outputs(variables, batch_from_inputs(layout, bucket, inputs))

    return infer


VOXELIZED = ("coords", "num_voxels", "feats", "xyz", "point_voxel", "frame_voxels", "in_range")
"""The outputs of an export from points' first part (:func:`_voxelize_part`): the inputs of
the device-tables program, the frame's own voxel count and the range flag."""


def _voxelize_part(bucket: Bucket, grid: "Grid | None"):
    """``(points, num_points) -> VOXELIZED``: the device voxelizer at ``bucket``'s level-0
    capacity (float64 inside: :mod:`sfpnet_jax.sparse.device_voxelize`)."""
    if grid is None:
        raise UserInputError("an export from points needs the voxel grid (voxel_size, point_range)")

    def voxelize_part(points, num_points):
        from sfpnet_jax.sparse.device_voxelize import voxelize_on_device  # noqa: PLC0415

        cap0 = bucket.voxels[0]
        vox = voxelize_on_device(points, num_points, capacity=cap0, voxel_size=grid.voxel_size,
                                 point_range=grid.point_range)
        return (vox.coords, jnp.minimum(vox.num_voxels, cap0), vox.feats, vox.xyz, vox.inverse,
                vox.num_voxels, vox.in_range.astype(jnp.int32))

    return voxelize_part


def _from_voxels_part(layout: Layout, bucket: Bucket, outputs):
    """``(variables, *VOXELIZED) -> (logits, labels, needs, point_voxel)``: the device-tables
    inference of the voxelized frame, ``needs`` with the frame's own level-0 count (the tables
    saw at most the capacity) and the voxelizer's range flag in the extent flag."""
    extent = layout.num_levels + len(layout.rulebook_names())

    def tables_part(variables, coords, num_voxels, feats, xyz, point_voxel, frame_voxels, in_range):
        batch, needs, order = _device_batch(layout, bucket, (coords, num_voxels, feats, xyz, point_voxel))
        logits, labels = outputs(variables, batch)
        logits = jnp.zeros_like(logits).at[order].set(logits, unique_indices=True)
        needs = needs.at[0].set(frame_voxels)
        needs = needs.at[extent].set(needs[extent] * in_range)
        # a value of its own (+ 0), not the input itself: an ONNX graph cannot give one value
        # both an input's and an output's name
        return logits, labels, needs, point_voxel + jnp.int32(0)

    return tables_part


def _device_batch(layout: Layout, bucket: Bucket, inputs: Sequence):
    """The :class:`SparseBatch` of a device-tables program's inputs (``coords, num_voxels,
    feats, xyz, point_voxel``: :func:`host.pack_voxels`), its tables built at ``bucket``'s
    capacities: ``(batch, needs, order)``."""
    from sfpnet_jax.sparse import device_tables

    coords, num_voxels, feats, xyz, point_voxel = inputs
    caps = device_tables.capacities_for(layout.kernels, bucket.voxels, bucket.tiles, layout.tile)
    cap0 = bucket.voxels[0]
    valid = jnp.arange(cap0, dtype=jnp.int32) < num_voxels
    coords = jnp.concatenate([jnp.zeros((cap0, 1), jnp.int32), coords], axis=1)
    batch, report, order = device_tables.assemble_batch(coords, valid, feats, xyz, None, point_voxel,
                                                        None, None, capacities=caps, num_frames=1)
    return batch, device_tables.report_vector(report), order


def inference_fn(cfg: SFPNetConfig, variables: Mapping[str, Any], layout: Layout, bucket: Bucket
                 ) -> Callable[..., tuple[jax.Array, jax.Array]]:
    """Eval-mode inference of ``bucket``'s inputs with ``variables`` closed over (constants):
    ``(*inputs) -> (voxel logits [V0, K] float32, point labels [P] int32)``. Not what the ONNX
    export converts (:func:`export_onnx` traces :func:`weighted_inference_fn`: jax2onnx
    materialises broadcasts of constants at their full shape)."""
    apply = _apply_fn(cfg, layout, bucket)
    variables = {k: jax.tree_util.tree_map(jnp.asarray, v) for k, v in variables.items()
                 if k in ("params", "batch_stats")}
    return lambda *inputs: apply(variables, *inputs)


def weighted_inference_fn(cfg: SFPNetConfig, treedef: Any, layout: Layout, bucket: Bucket,
                          tables: str = "host", grid: "Grid | None" = None
                          ) -> Callable[..., tuple[jax.Array, ...]]:
    """Eval-mode inference with the weights as leading arguments (the exported form):
    ``(*weights, *inputs)``, ``weights`` the leaves of :func:`weights_of` (``treedef``)."""
    apply = _apply_fn(cfg, layout, bucket, tables, grid)
    n = treedef.num_leaves

    def infer(*args):
        return apply(jax.tree_util.tree_unflatten(treedef, args[:n]), *args[n:])

    return infer


def input_specs(layout: Layout, bucket: Bucket, tables: str = "host") -> list[jax.ShapeDtypeStruct]:
    """Shapes and dtypes of ``bucket``'s positional inputs."""
    i32, f32 = jnp.int32, jnp.float32
    if tables == "device":
        cap0 = bucket.voxels[0]
        return [jax.ShapeDtypeStruct((cap0, 3), i32), jax.ShapeDtypeStruct((), i32),
                jax.ShapeDtypeStruct((cap0, layout.input_c), f32), jax.ShapeDtypeStruct((cap0, 3), f32),
                jax.ShapeDtypeStruct((bucket.points,), i32)]
    if tables == "points":
        return [jax.ShapeDtypeStruct((bucket.points, layout.input_c), f32), jax.ShapeDtypeStruct((), i32)]
    specs = [jax.ShapeDtypeStruct((bucket.voxels[0], layout.input_c), f32),
             jax.ShapeDtypeStruct((bucket.voxels[0], 3), f32),
             jax.ShapeDtypeStruct((layout.num_levels,), i32)]
    for t in bucket.tiles:
        specs += [jax.ShapeDtypeStruct((t, layout.tile), i32),
                  jax.ShapeDtypeStruct((t, layout.tile), i32), jax.ShapeDtypeStruct((t,), i32)]
    return specs + [jax.ShapeDtypeStruct((bucket.points,), i32)]


DEFAULT_IMPL = {"cpu": "scan", "cuda": "flat"}
"""Lowering per platform: ``scan`` on CPU (measured 3.9x faster than ``flat`` for the exported
program on the 2-core CPU, docs/deploy.md), ``flat`` (no loops) on CUDA."""


def _program(cfg, treedef, layout, bucket, platforms: Sequence[str], impls: Mapping[str, str],
             tables: str = "host", grid: "Grid | None" = None):
    def branch(p: str):
        fn = weighted_inference_fn(with_conv_impl(cfg, impls[p]), treedef, layout, bucket, tables, grid)

        def run(*inputs):
            with conv_impl(impls[p]):          # tracing happens inside this call
                return fn(*inputs)
        return run

    if len({impls[p] for p in platforms}) == 1:
        return jax.jit(branch(platforms[0]))
    branches = {p: branch(p) for p in platforms}
    return jax.jit(lambda *inputs: jax.lax.platform_dependent(*inputs, **branches))


def export_bucket(cfg: SFPNetConfig, variables: Mapping[str, Any], layout: Layout, bucket: Bucket,
                  *, platforms: Sequence[str] = ("cpu", "cuda"),
                  impl: str | Mapping[str, str] | None = None,
                  tables: str = "host", grid: "Grid | None" = None) -> tuple[bytes, tuple[str, ...]]:
    """``(serialized jax.export program, platforms it holds)`` for one bucket; the program
    takes the weights (:func:`weights_of` of ``variables``: only their shapes and dtypes are
    used) as its leading arguments.

    ``impl``: the conv lowering, one for all platforms or per platform (default
    :data:`DEFAULT_IMPL`; with different lowerings the program picks its branch by platform,
    ``lax.platform_dependent``). The program holds every platform of ``platforms`` or none: a
    platform whose lowering fails is an :class:`ExportError` naming it and the cause (never a
    program silently without it); ask for ``platforms=("cpu",)`` for a CPU-only program.

    ``tables``: ``host`` (the program takes the rulebooks), ``device`` (it takes padded voxels
    and builds them) or ``points`` (it takes padded raw points and voxelizes them on ``grid``
    first): :mod:`sfpnet_jax.deploy.host`."""
    if tables not in TABLES:
        raise UserInputError(f"tables must be one of {', '.join(TABLES)}, got {tables!r}")
    platforms = tuple(str(p).lower() for p in platforms)
    if not platforms:
        raise UserInputError("platforms: at least one platform to lower for (cpu, cuda, rocm, tpu)")
    impl = DEFAULT_IMPL if impl is None else impl
    impls = {p: impl for p in platforms} if isinstance(impl, str) else {p: impl.get(p, "flat") for p in platforms}
    bad = sorted({v for v in impls.values() if v not in _IMPLS})
    if bad:
        raise UserInputError(f"conv lowering must be one of {', '.join(_IMPLS)}, got {bad[0]!r}")
    _, arrays, treedef = weights_of(variables)
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in arrays] + input_specs(layout, bucket, tables)

    def lower(plats: tuple[str, ...]):
        return jax.export.export(_program(cfg, treedef, layout, bucket, plats, impls, tables, grid),
                                 platforms=plats)(*specs)

    try:
        exp = lower(platforms)
    except Exception as e:  # noqa: BLE001  (which platform failed: each one lowered alone)
        failed, cause = ", ".join(platforms), e
        if len(platforms) > 1:
            for p in platforms:
                try:
                    lower((p,))
                except Exception as e_p:  # noqa: BLE001
                    failed, cause = p, e_p
                    break
        if failed == "cpu":
            raise                     # the CPU lowering is the reference: a bug, not a platform
        hint = ("" if platforms == ("cpu",) else
                "; for a CPU-only export ask for it: --platforms=cpu (platforms=('cpu',))")
        raise ExportError(f"bucket {bucket.name}: lowering for {failed} failed ({type(cause).__name__}: "
                          f"{str(cause).strip()[:400]}){hint}") from e
    return bytes(exp.serialize()), tuple(exp.platforms)


ONNX_EXTERNAL_THRESHOLD = 1024
"""Initializers of at least this many bytes are stored in the bucket's external data file
(``bucket_<i>.onnx.data``): every weight tensor but biases and norms of tiny models."""

ONNX_FILL_MIN_BYTES = 1024
"""Constants of at least this many bytes that jax2onnx materialised from a broadcast (every
element equal, or one slice repeated along some axes) are turned back into
``ConstantOfShape`` / ``Expand`` nodes (:func:`constants_as_ops`)."""


def _bits(a: np.ndarray) -> np.ndarray:
    """``a``'s elements as unsigned integers of their width (NaN- and signed-zero-exact
    comparisons)."""
    return a.view(np.dtype(f"u{a.dtype.itemsize}")) if a.dtype.kind in "fc" else a


def broadcast_core(a: np.ndarray) -> np.ndarray:
    """The smallest array that broadcasts (``np.broadcast_to``) to exactly ``a``: ``a`` with
    every axis along which all slices are equal reduced to length 1."""
    core = a
    for axis in range(a.ndim):
        if core.shape[axis] > 1:
            bits = _bits(core)
            first = np.take(bits, [0], axis=axis)
            if np.array_equal(bits, np.broadcast_to(first, bits.shape)):
                core = np.take(core, [0], axis=axis)
    return core


def constants_as_ops(model, *, keep: set[str], min_bytes: int = ONNX_FILL_MIN_BYTES) -> dict:
    """Replace the large initializers of ``model`` (an ``onnx_ir.Model``) that are broadcasts
    of something much smaller with the op computing them: ``ConstantOfShape`` (one value) or
    ``Expand`` of the core (:func:`broadcast_core`). ``keep``: names never replaced (the
    weights). Returns ``{"replaced": n, "bytes": saved}``.

    jax2onnx 0.17 lowers ``broadcast_in_dim`` of a constant operand (``jnp.zeros``/``full``
    of a capacity-sized shape, the zero operand of every scatter-add, a fill value) by
    materialising the whole static-shape result as an initializer
    (``plugins/jax/lax/broadcast_in_dim.py: _maybe_inline_constant_broadcast``); this undoes
    that, bit-exactly."""
    import onnx_ir as ir  # noqa: PLC0415  (the onnx extra)

    graph = model.graph
    first = next(iter(graph), None)
    replaced, saved = 0, 0
    for name, value in list(graph.initializers.items()):
        if name in keep or value.const_value is None or value.const_value.nbytes < min_bytes:
            continue
        if any(value is o for o in graph.outputs):
            continue
        arr = value.const_value.numpy()
        core = broadcast_core(arr)
        if core.nbytes * 4 > arr.nbytes:
            continue
        shape = ir.tensor(np.asarray(arr.shape, np.int64), name=f"{name}_shape")
        shape_v = ir.Value(name=f"{name}_shape", shape=ir.Shape([arr.ndim]), type=ir.TensorType(ir.DataType.INT64),
                           const_value=shape)
        graph.register_initializer(shape_v)
        if core.size == 1:
            node = ir.node("ConstantOfShape", [shape_v], attributes={"value": ir.tensor(core.reshape(1))})
        else:
            core_v = ir.Value(name=f"{name}_core", shape=ir.Shape(core.shape), type=value.type,
                              const_value=ir.tensor(np.ascontiguousarray(core), name=f"{name}_core"))
            graph.register_initializer(core_v)
            node = ir.node("Expand", [core_v, shape_v])
        out = node.outputs[0]
        out.shape, out.type = value.shape, value.type
        ir.convenience.replace_all_uses_with(value, out)
        graph.initializers.pop(name)
        out.name = name
        if first is None:
            graph.append(node)
        else:
            graph.insert_before(first, node)
        replaced += 1
        saved += arr.nbytes - core.nbytes
    return {"replaced": replaced, "bytes": int(saved)}


def initializer_stats(model) -> dict:
    """``{"count": n, "bytes": total}`` of ``model``'s initializers (an ``onnx_ir.Model`` or an
    ``onnx.ModelProto``), and the largest ones (name, shape, bytes)."""
    if hasattr(model, "graph") and hasattr(model.graph, "initializers"):
        sizes = [(n, list(v.const_value.shape), int(v.const_value.nbytes))
                 for n, v in model.graph.initializers.items() if v.const_value is not None]
    else:
        import onnx.numpy_helper  # noqa: PLC0415

        sizes = [(t.name, list(t.dims), int(onnx.numpy_helper.to_array(t).nbytes)) for t in model.graph.initializer]
    sizes.sort(key=lambda s: -s[2])
    return {"count": len(sizes), "bytes": sum(s[2] for s in sizes), "largest": sizes[:5]}


ONNX_DATA_SUFFIX = ".data"
"""The external data of ``bucket_<i>.onnx`` is ``bucket_<i>.onnx.data`` (jax2onnx's own name)."""


def export_onnx(cfg: SFPNetConfig, variables: Mapping[str, Any], layout: Layout, bucket: Bucket,
                path: str | pathlib.Path, *, impl: str = "flat",
                external_threshold: int = ONNX_EXTERNAL_THRESHOLD, tables: str = "host",
                grid: "Grid | None" = None) -> dict:
    """Write the same inference as an ONNX model (jax2onnx; ``flat`` lowering: no loops) to
    ``path``, its initializers of ``external_threshold`` bytes or more (the weights) to
    ``path + ".data"`` (ONNX external data: no model size meets protobuf's 2 GiB cap); returns
    ``{"file", "bytes", "data_file", "data_bytes", "initializers", "external", "filled",
    "before"}`` (the files' names and sizes; the initializers' count and bytes written and
    before :func:`constants_as_ops`; how many were turned into ops).

    The weights enter the traced function as arguments (as in the jax program), so jax2onnx
    sees them as graph inputs, never as constants: it cannot materialise what is computed from
    them (``broadcast_in_dim`` of a constant operand becomes a constant of the result's full
    static shape in jax2onnx 0.17, e.g. a BatchNorm mean broadcast to ``[capacity, C]``); the
    inputs are then made the model's initializers. The broadcasts of literals (``jnp.zeros``,
    fills) that it still materialises are turned back into ops (:func:`constants_as_ops`).
    The function is traced to a jaxpr first and jax2onnx converts that jaxpr's primitives
    (gather, scatter-add, dot_general, ...): its own ``jnp.take`` override does not accept the
    ``fill_value`` that the model's per-frame pooling and the point gather use.

    Any failure of the exporter (tracing, jax2onnx, the passes, serialization, onnx's checker)
    is an :class:`ExportError` naming the format and the bucket."""
    try:
        import jax2onnx  # noqa: PLC0415  (optional extra: pip install 'sfpnet-jax[onnx]')
        import onnx  # noqa: PLC0415
        import onnx_ir as ir  # noqa: PLC0415  (a dependency of jax2onnx)
    except ImportError:
        raise UserInputError("--format=onnx needs jax2onnx (pip install 'sfpnet-jax[onnx]')") from None
    path = pathlib.Path(path)
    data = path.with_name(path.name + ONNX_DATA_SUFFIX)
    names, arrays, treedef = weights_of(variables)
    w_names = [f"w{i:04d}" for i in range(len(arrays))]      # as weights.npz's keys
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in arrays] + input_specs(layout, bucket, tables)
    from jax.extend import core as jcore  # noqa: PLC0415

    eval_jaxpr = getattr(jcore, "eval_jaxpr", None) or jax.core.eval_jaxpr
    try:
        from sfpnet_jax.sparse import device_tables  # noqa: PLC0415

        in_names = w_names + onnx_input_names(layout, tables)
        if tables == "points":
            # two graphs joined: jax2onnx converts a program in float32 or in float64, not one
            # that mixes them, and the voxel grid is float64 (sparse.device_voxelize)
            point_specs = specs[len(arrays):]
            vox_fn = _voxelize_part(bucket, grid)
            vox_closed = jax.make_jaxpr(vox_fn)(*point_specs)
            vox_names = [f"voxelized_{n}" for n in VOXELIZED]
            vox_model = jax2onnx.to_onnx(
                lambda *xs: tuple(eval_jaxpr(vox_closed.jaxpr, vox_closed.consts, *xs)), point_specs,
                model_name="sfpnet_voxelize", return_mode="proto", enable_double_precision=True,
                input_names=onnx_input_names(layout, tables), output_names=vox_names)
            apply = _from_voxels_part(layout, bucket, _eval_outputs(with_conv_impl(cfg, impl)))
            n = treedef.num_leaves

            def fn(*args):
                return apply(jax.tree_util.tree_unflatten(treedef, args[:n]), *args[n:])

            specs = specs[:len(arrays)] + [jax.ShapeDtypeStruct(o.shape, o.dtype)
                                           for o in vox_closed.out_avals]
            in_names = w_names + vox_names
        else:
            fn = weighted_inference_fn(with_conv_impl(cfg, impl), treedef, layout, bucket, tables, grid)
        # one form of the tables' binary searches (jax2onnx has no platform_index): the loop
        with conv_impl(impl), device_tables.search_form("loop"):
            closed = jax.make_jaxpr(fn)(*specs)

        def replay(*xs):
            return tuple(eval_jaxpr(closed.jaxpr, closed.consts, *xs))

        model = jax2onnx.to_onnx(replay, specs, model_name="sfpnet", return_mode="ir",
                                 input_names=in_names, output_names=output_names(tables))
        by_name = dict(zip(w_names, arrays))
        graph = model.graph
        for v in [v for v in graph.inputs if v.name in by_name]:
            graph.inputs.remove(v)
            v.const_value = ir.tensor(by_name[v.name], name=v.name)
            graph.register_initializer(v)
        before = initializer_stats(model)
        filled = constants_as_ops(model, keep=set(w_names))
        after = initializer_stats(model)
        if tables == "points":
            model = _join_voxelizer(vox_model, model, vox_names)
        ir.save(model, path, external_data=data.name, size_threshold_bytes=external_threshold)
        onnx.checker.check_model(str(path))
    except Exception as e:  # noqa: BLE001  (jax2onnx / onnx / protobuf errors)
        for f in (path, data):
            f.unlink(missing_ok=True)
        raise ExportError(f"--format=onnx: bucket {bucket.name}: the ONNX export failed "
                          f"({type(e).__name__}: {str(e).strip()[:300]}); export --format=jax "
                          "alone, or see docs/deploy.md (ONNX)") from e
    external = sum(1 for v in graph.initializers.values()
                   if v.const_value is not None and v.const_value.nbytes >= external_threshold)
    return {"file": path.name, "bytes": path.stat().st_size,
            "data_file": data.name if data.exists() else None,
            "data_bytes": data.stat().st_size if data.exists() else 0,
            "initializers": {k: after[k] for k in ("count", "bytes")}, "external": external,
            "before": {k: before[k] for k in ("count", "bytes")}, "filled": filled}


def _storable(a: np.ndarray) -> np.ndarray:
    """``a`` as NumPy writes it: dtypes outside NumPy's own (bfloat16) as same-width unsigned
    integers (the runtime views them back as the program's argument dtype)."""
    if a.dtype.kind in "biuf":
        return a
    return a.view(np.dtype(f"u{a.dtype.itemsize}"))


def onnx_input_names(layout: Layout, tables: str = "host") -> list[str]:
    """ONNX input names (``/`` is replaced by ``_``)."""
    return [n.replace("/", "_") for n in input_names(layout, tables)]


def _versions() -> dict:
    import flax  # noqa: PLC0415  (export side only)
    import jaxlib  # noqa: PLC0415

    try:
        from importlib.metadata import version
        pkg = version("sfpnet-jax")
    except Exception:  # noqa: BLE001
        pkg = "unknown"
    return {"sfpnet_jax": pkg, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "flax": flax.__version__, "numpy": np.__version__, "python": platform.python_version()}


def export_model(out: str | pathlib.Path, cfg: SFPNetConfig, variables: Mapping[str, Any], *,
                 scanned: Sequence[Prepared], voxel_size: float,
                 point_range: Sequence[float] | None, class_names: Sequence[str],
                 tile: int, capacities: Sequence[int] | None = None,
                 platforms: Sequence[str] = ("cpu", "cuda"),
                 impl: str | Mapping[str, str] | None = None, formats: Sequence[str] = ("jax",),
                 ignore_label: int = 255, label_maps: Mapping[str, Any] | None = None,
                 source: str = "", dataset: str = "", scan_note: str = "",
                 model_config: Mapping[str, Any] | None = None, precompile: bool = False,
                 ratios: BucketRatios | None = None, tables: str = "host", log=print) -> dict:
    """Export ``variables`` to ``out``: ``bucket_<i>.jaxexport`` per bucket, the weights they
    share (``weights.npz``, :func:`weights_of`) and ``meta.json``.

    ``scanned``: host tables of frames that size the buckets (:func:`host.make_buckets`);
    ``capacities``: level-0 capacities (default: :func:`host.default_capacities` of the scan);
    ``ratios``: size the buckets' other dimensions from these (:class:`host.BucketRatios`,
    with ``capacities``) instead of the scan: ``scanned`` may then be empty (no frames read);
    ``formats``: ``jax`` always, ``onnx`` adds ``bucket_<i>.onnx`` (:func:`export_onnx`);
    ``precompile``: compile every bucket for this machine in a fresh runtime process
    (``Segmenter.warmup(save=True)``), saving the executables under ``out/aot`` (a later start
    on the same kind of machine and JAX version loads them: no compile, no lowering) and filling
    ``out/xla_cache`` (JAX's persistent compilation cache, the fallback);
    ``tables``: ``device`` builds the neighbour tables inside each program (the runtime only
    voxelizes and pads), ``points`` voxelizes inside it too (the runtime only checks and pads;
    the grid is ``voxel_size`` and ``point_range``), ``host`` takes them as inputs
    (:mod:`sfpnet_jax.deploy.host`).

    Everything is written into a temporary sibling folder (``.<out>.partial-*``) that is renamed
    to ``out`` at the end, so an export that fails or is interrupted leaves no folder that looks
    complete, and an earlier export at ``out`` stays intact until the new one is whole (``out``
    must be missing, empty or an export folder: it is replaced as a whole).
    Returns the meta dict written."""
    if len(class_names) != cfg.classes:
        raise UserInputError(f"{len(class_names)} class names for a model with {cfg.classes} classes")
    if ratios is not None and not capacities:
        raise UserInputError("bucket ratios need the level-0 capacities (--capacities)")
    if tables not in TABLES:
        raise UserInputError(f"tables must be one of {', '.join(TABLES)}, got {tables!r}")
    if ratios is None and not scanned:
        raise UserInputError("no frames to size the capacity buckets from (give --capacities and "
                             "--bucket_ratios to export without reading any)")
    layout = layout_of(cfg, tile)
    out = pathlib.Path(out)
    _check_target(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # a sibling (same file system: the final rename is atomic); mkdir, not mkdtemp, so that the
    # folder gets the umask's permissions rather than 0700
    work = out.with_name(f".{out.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    work.mkdir()
    try:
        meta = _write_export(work, out, cfg, variables, layout, scanned=scanned,
                             voxel_size=voxel_size, point_range=point_range,
                             class_names=class_names, capacities=capacities, platforms=platforms,
                             impl=impl, formats=formats, ignore_label=ignore_label,
                             label_maps=label_maps, source=source, dataset=dataset,
                             scan_note=scan_note, model_config=model_config,
                             precompile=precompile, ratios=ratios, tables=tables, log=log)
        _replace_folder(work, out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return meta


def _check_target(out: pathlib.Path) -> None:
    """:class:`UserInputError` unless ``out`` is missing, an empty folder or an export folder
    (what :func:`export_model` may replace as a whole)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise UserInputError(f"{out}: exists and is not a folder; choose another output folder")
    if any(out.iterdir()) and not (out / META_FILE).is_file():
        raise UserInputError(f"{out}: a non-empty folder that is not an export (no {META_FILE}); "
                             "the export replaces its output folder as a whole: choose a new one "
                             "or empty it")


def _replace_folder(work: pathlib.Path, out: pathlib.Path) -> None:
    """Move the finished export ``work`` to ``out``: renamed into place, an earlier folder at
    ``out`` renamed aside first (and put back if the rename fails) and then deleted."""
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
    try:
        work.rename(out)
    except BaseException:
        if old is not None:
            old.rename(out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _write_export(work: pathlib.Path, out: pathlib.Path, cfg: SFPNetConfig,
                  variables: Mapping[str, Any], layout: Layout, *, scanned: Sequence[Prepared],
                  voxel_size: float, point_range: Sequence[float] | None,
                  class_names: Sequence[str], capacities: Sequence[int] | None,
                  platforms: Sequence[str], impl: str | Mapping[str, str] | None,
                  formats: Sequence[str], ignore_label: int, label_maps: Mapping[str, Any] | None,
                  source: str, dataset: str, scan_note: str,
                  model_config: Mapping[str, Any] | None, precompile: bool,
                  ratios: BucketRatios | None, tables: str, log) -> dict:
    """The files of :func:`export_model`, written into ``work`` (named as ``out`` in the log)."""
    rule = "given by --capacities"
    if not capacities:
        capacities = default_capacities([p.voxels[0] for p in scanned])
        rule = ("level-0 capacities: the median and 1.15x the maximum of the scanned frames' "
                "voxel counts, rounded up to 256 (merged when within 20%)")
    if ratios is not None:
        buckets = buckets_from_ratios(capacities, ratios, layout)
        other = (f"coarser levels' voxels, each rulebook's tiles and the points: the capacity times "
                 f"the given ratios {ratios.to_json()} (no frames read)")
    else:
        buckets = make_buckets(scanned, capacities, layout)
        other = ("coarser levels' voxels, each rulebook's tiles and the points: the capacity times "
                 "the largest per-voxel ratio among the scanned frames of at least half the "
                 "capacity (+5% on tiles)")
    scan_stats = None
    if scanned:
        scan_stats = {"min": int(min(p.voxels[0] for p in scanned)),
                      "median": float(np.median([p.voxels[0] for p in scanned])),
                      "max": int(max(p.voxels[0] for p in scanned))}
    names, arrays, _ = weights_of(variables)
    keys = [f"w{i:04d}" for i in range(len(arrays))]
    with open(work / WEIGHTS_FILE, "wb") as f:    # uncompressed: read back with one np.load
        np.savez(f, **{k: _storable(a) for k, a in zip(keys, arrays)})
    weights = {"file": WEIGHTS_FILE, "bytes": (work / WEIGHTS_FILE).stat().st_size,
               "sha256": file_sha256(work / WEIGHTS_FILE),
               "arrays": len(arrays), "keys": keys, "names": names,
               "shapes": [list(a.shape) for a in arrays], "dtypes": [str(a.dtype) for a in arrays]}
    log(f"wrote {len(arrays)} weight arrays -> {out / WEIGHTS_FILE} ({weights['bytes'] / 2**20:.1f} MiB)")
    entries = []
    grid = Grid(float(voxel_size), tuple(float(x) for x in point_range) if point_range else None)
    for i, b in enumerate(buckets):
        data, plats = export_bucket(cfg, variables, layout, b, platforms=platforms, impl=impl,
                                    tables=tables, grid=grid)
        name = f"bucket_{i}.jaxexport"
        (work / name).write_bytes(data)
        entries.append({**b.to_json(), "file": name, "platforms": list(plats), "bytes": len(data),
                        "sha256": hashlib.sha256(data).hexdigest()})
        if "onnx" in formats:
            t0 = time.perf_counter()
            o = export_onnx(cfg, variables, layout, b, work / f"bucket_{i}.onnx", tables=tables,
                            grid=grid)
            entries[-1].update(onnx_file=o["file"], onnx_bytes=o["bytes"],
                               onnx_sha256=file_sha256(work / o["file"]))
            if o["data_file"]:
                entries[-1].update(onnx_data_file=o["data_file"], onnx_data_bytes=o["data_bytes"],
                                   onnx_data_sha256=file_sha256(work / o["data_file"]))
            entries[-1]["onnx_initializers"] = {**o["initializers"], "external": o["external"]}
            log(f"exported bucket {b.name} as ONNX in {time.perf_counter() - t0:.0f} s -> "
                f"{out / o['file']} ({o['bytes'] / 2**20:.1f} MiB) + external data {o['data_file']} "
                f"({o['data_bytes'] / 2**20:.1f} MiB; {o['initializers']['count']} initializers, "
                f"{o['initializers']['bytes'] / 2**20:.1f} MiB; {o['filled']['replaced']} broadcast "
                f"constants ({o['filled']['bytes'] / 2**20:.1f} MiB) kept as ops)")
        log(f"exported bucket {b.name}: {b.voxels[0]} voxels, {b.points} points -> {out / name} "
            f"({len(data) / 2**20:.1f} MiB, platforms {', '.join(plats)})")
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "dataset": dataset, "class_names": list(class_names), "ignore_label": int(ignore_label),
        "label_maps": dict(label_maps or {}), "voxel_size": float(voxel_size),
        "point_range": [float(x) for x in point_range] if point_range else None,
        "input_channels": int(cfg.input_c), "num_classes": int(cfg.classes),
        "layout": layout.to_json(), "tables": tables, "input_names": input_names(layout, tables),
        "conv_impl": impl if isinstance(impl, str) else dict(impl or DEFAULT_IMPL),
        "platforms": [str(p).lower() for p in platforms],
        "formats": list(formats), "onnx_inputs": onnx_input_names(layout, tables) if "onnx" in formats else None,
        "weights": weights, "buckets": entries,
        "bucket_rule": {"capacities": rule,
                        "other_dimensions": other,
                        "matching": "a frame runs in the smallest bucket that holds all its "
                        "dimensions; one that fits none is an error (never truncated)",
                        "scan": scan_note, "scanned_frames": len(scanned),
                        "scanned_level0_voxels": scan_stats},
        "outputs": output_specs(tables),
        "model_config": dict(model_config or dataclasses.asdict(cfg)),
        "source": source, "versions": _versions(),
    }
    (work / META_FILE).write_text(json.dumps(meta, indent=1))
    if precompile:
        code = ("import sys; from sfpnet_jax.deploy import Segmenter; "
                "print(Segmenter.load(sys.argv[1], compile_cache=True).warmup(save=True))")
        # the export folder's own cache (not one the calling process configured)
        env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
        r = subprocess.run([sys.executable, "-c", code, str(work)], capture_output=True, text=True,
                           env=env)
        if r.returncode:
            raise RuntimeError(f"precompiling {out} failed:\n{r.stderr[-3000:]}")
        saved = sorted((work / AOT_DIR).glob("*.xla"))
        log(f"compiled {len(buckets)} bucket(s) in {float(r.stdout.split()[-1]):.1f} s: "
            f"{len(saved)} executable(s) saved under {out / AOT_DIR}, cache {out / 'xla_cache'}"
            + (f"\n{r.stderr.strip()[-1000:]}" if len(saved) < len(buckets) else ""))
        meta = json.loads((work / META_FILE).read_text())     # + the executables' digests
    return meta


"""Accelerator choices without an accelerator: platform names, per-device lowering and chunk
choices, the kernel-launch count of XLA:GPU programs, and (slow, in a venv with the compiler
plugins) deviceless compiles of the default model's train step and an export bucket for an
H100 and a TPU v5e."""

import os
import subprocess
import sys
import textwrap
import types

import pytest

from sfpnet_jax.aot.hlo import count_launches
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.sparse import devices as dev


def _device(platform, kind="", version=""):
    return types.SimpleNamespace(platform=platform, device_kind=kind,
                                 client=types.SimpleNamespace(platform_version=version),
                                 memory_stats=lambda: None)


H100 = _device("gpu", "NVIDIA H100 80GB HBM3", "cuda 12080")
V5E = _device("tpu", "TPU v5 lite")
CPU = _device("cpu", "cpu")


def test_canonical_platform_names():
    assert dev.canonical_platform(H100) == "cuda"
    assert dev.canonical_platform(_device("gpu", "AMD Instinct MI300X", "rocm 6.2")) == "rocm"
    assert dev.canonical_platform(V5E) == "tpu"
    assert dev.canonical_platform(CPU) == "cpu"


def test_lowering_and_chunk_bound_come_from_the_devices(monkeypatch):
    monkeypatch.delenv("SFPNET_CONV_IMPL", raising=False)
    assert dev.conv_impl_for([CPU]) == "scan" and dev.conv_impl_for([H100]) == "chunked"
    assert dev.chunk_bytes_for([CPU]) == dev.CPU_CHUNK_BYTES
    assert dev.chunk_bytes_for([H100]) == int(84_942_979_072 * dev.ACCELERATOR_CHUNK_FRACTION)
    assert dev.chunk_bytes_for([V5E]) == int((16 << 30) * dev.ACCELERATOR_CHUNK_FRACTION)
    # an unknown accelerator without memory_stats keeps the CPU bound; one that reports it uses it
    assert dev.chunk_bytes_for([_device("gpu", "Some GPU")]) == dev.CPU_CHUNK_BYTES
    reporting = _device("gpu", "Some GPU")
    reporting.memory_stats = lambda: {"bytes_limit": 32 << 30}
    assert dev.chunk_bytes_for([reporting]) == int((32 << 30) * dev.ACCELERATOR_CHUNK_FRACTION)
    cfg = SFPNetConfig()
    assert cfg.for_devices([H100]).conv_impl == "chunked"
    assert cfg.for_devices([CPU]).conv_impl == "scan"
    assert cfg.for_devices([H100]).conv_chunk_bytes == dev.chunk_bytes_for([H100])
    # explicit values win; the environment variable keeps deciding an auto lowering
    assert cfg.replace(conv_chunk_bytes=1 << 20).for_devices([H100]).conv_chunk_bytes == 1 << 20
    assert cfg.replace(conv_impl="flat").for_devices([H100]).conv_impl == "flat"
    monkeypatch.setenv("SFPNET_CONV_IMPL", "flat")
    assert cfg.for_devices([H100]).conv_impl == "auto"


def test_matmul_precision_field():
    assert SFPNetConfig().resolved_matmul_precision == "highest"
    assert SFPNetConfig(compute_dtype="bfloat16").resolved_matmul_precision == "default"
    assert SFPNetConfig(matmul_precision="high").resolved_matmul_precision == "high"
    from sfpnet_jax.errors import UserInputError

    with pytest.raises(UserInputError, match="matmul_precision"):
        SFPNetConfig(matmul_precision="tf32")


HLO = textwrap.dedent("""\
    HloModule m, is_scheduled=true

    %fused_a (p: f32[4]) -> f32[4] {
      %p = f32[4]{0} parameter(0)
      ROOT %n = f32[4]{0} negate(%p)
    }

    %inner_body (t: (s32[], f32[4])) -> (s32[], f32[4]) {
      %t = (s32[], f32[4]{0}) parameter(0)
      %a = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_a
      %g = f32[4]{0} custom-call(%a), custom_call_target="__cublas$gemm"
      ROOT %r = (s32[], f32[4]{0}) tuple(%i, %g)
    }

    %inner_cond (t: (s32[], f32[4])) -> pred[] {
      %t = (s32[], f32[4]{0}) parameter(0)
      ROOT %c = pred[] fusion(%t), kind=kLoop, calls=%fused_a
    }

    %outer_body (t: (s32[], f32[4])) -> (s32[], f32[4]) {
      %t = (s32[], f32[4]{0}) parameter(0)
      %w = (s32[], f32[4]{0}) while(%t), condition=%inner_cond, body=%inner_body, backend_config={"known_trip_count":{"n":"3"}}
      ROOT %f = (s32[], f32[4]{0}) fusion(%w), kind=kLoop, calls=%fused_a
    }

    %outer_cond (t: (s32[], f32[4])) -> pred[] {
      %t = (s32[], f32[4]{0}) parameter(0)
      ROOT %c = pred[] fusion(%t), kind=kLoop, calls=%fused_a
    }

    %branch_small (p: f32[4]) -> f32[4] {
      %p = f32[4]{0} parameter(0)
      ROOT %f = f32[4]{0} fusion(%p), kind=kLoop, calls=%fused_a
    }

    %branch_big (p: f32[4]) -> f32[4] {
      %p = f32[4]{0} parameter(0)
      %f1 = f32[4]{0} fusion(%p), kind=kLoop, calls=%fused_a
      ROOT %f2 = f32[4]{0} fusion(%f1), kind=kLoop, calls=%fused_a
    }

    ENTRY %main (x: f32[4]) -> f32[4] {
      %x = f32[4]{0} parameter(0)
      %e = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_a
      %w = (s32[], f32[4]{0}) while(%t0), condition=%outer_cond, body=%outer_body, backend_config={"known_trip_count":{"n":"5"}}
      %u = (s32[], f32[4]{0}) while(%t1), condition=%outer_cond, body=%branch_small
      ROOT %c = f32[4]{0} conditional(%p, %e, %e), branch_computations={%branch_small, %branch_big}
    }
    """)


def test_count_launches_by_hand():
    # entry: 1 fusion + conditional's larger branch (2)
    # outer loop x5: body = inner loop (3 x (fusion + gemm) + 4 conds = 10) + 1 fusion = 11;
    #   condition 6 times: 6  -> 55 + 6 = 61
    # unknown-trip loop counted once: body 1 + condition 2 = 3
    got = count_launches(HLO)
    assert got.kernels == 1 + 2 + 61 + 3, got
    assert got.loop_iterations == 5 + 5 * 3 + 1, got
    assert got.while_loops == 3 and got.unknown_trip_loops == 1, got


# --- deviceless compiles (slow; need jax[cuda12] and libtpu in the running environment) ------

def _have(dist: str) -> bool:
    import importlib.metadata

    try:
        importlib.metadata.version(dist)
        return True
    except importlib.metadata.PackageNotFoundError:
        return False


def _require(module: str, extra: str):
    """``module`` is the distribution that brings the compiler plugin."""
    if not _have(module):
        if os.environ.get("SFPNET_REQUIRE_AOT") == "1":
            pytest.fail(f"SFPNET_REQUIRE_AOT=1 but {module} is not installed (pip install '.[{extra}]')")
        pytest.skip(f"needs the {extra} extra ({module}) to compile without the device")


_AOT_SCRIPT = textwrap.dedent("""\
    import json, sys, tempfile
    import jax
    import numpy as np
    from experiments import common
    from sfpnet_jax.aot import compile as aot
    from sfpnet_jax.data import pipeline as input_pipeline
    from sfpnet_jax.data import simulate_frame
    from sfpnet_jax.deploy import export as ex, host
    from sfpnet_jax.train import make_optimizer
    from sfpnet_jax.train.config import optimizer_config
    from sfpnet_jax.train.state import init_variables

    target, platform, size = sys.argv[1], sys.argv[2], sys.argv[3]
    config = common.load_config("synthetic")
    config.batch_size = 2
    if size == "small":             # three U-Net levels instead of five (a shorter TPU compile)
        config.model.layers, config.model.unet_layers = (16, 24, 32), (1, 2, 3)
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    frames = [simulate_frame("spinning", seed=s) for s in range(2)]
    vox = input_pipeline.Voxelizer(float(config.voxel_size), True)
    rng = np.random.default_rng(0)
    batch = input_pipeline.packer(config, model_cfg, 1, False, info.ignore_label)(
        [vox(f, f.points, rng) for f in frames])
    optimizer, schedule = make_optimizer(optimizer_config(config, 100))
    step = aot.train_step_report(target, model_cfg, optimizer, schedule, config.loss,
                                 info.ignore_label, batch)
    layout = ex.layout_of(model_cfg, int(config.tile))
    prep = host.prepare(frames[0].points, layout, voxel_size=float(config.voxel_size), point_range=None)
    forms = ("host", "points") if platform == "cuda" else ("host",)
    buckets = {}
    for tables in forms:
        out = tempfile.mkdtemp()
        ex.export_model(out, model_cfg, init_variables(model_cfg, 0), scanned=[prep],
                        voxel_size=float(config.voxel_size), point_range=None,
                        class_names=[str(i) for i in range(model_cfg.classes)], tile=int(config.tile),
                        capacities=[prep.voxels[0] + 256], platforms=("cpu", platform), tables=tables,
                        log=lambda *_: None)
        buckets[tables] = aot.export_reports(target, out)
    result = {"step": step, "buckets": buckets["host"], "points_buckets": buckets.get("points")}
    if platform == "cuda":           # the step that builds its tables (config.tables: auto on GPUs)
        from sfpnet_jax.sparse import device_tables
        vbatch = input_pipeline.packer(config, model_cfg, 1, False, info.ignore_label, tables="device")(
            [vox(f, f.points, np.random.default_rng(0)) for f in frames])
        caps = device_tables.TableCapacities.of_batch(jax.tree_util.tree_map(lambda x: x[0], batch))
        result["device_step"] = aot.train_step_report(target, model_cfg, optimizer, schedule, config.loss,
                                                      info.ignore_label, vbatch, capacities=caps)
    print("RESULT " + json.dumps(result, default=str))
    """)


def _deviceless(target: str, platform: str, size: str = "default") -> dict:
    import json
    import pathlib

    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_SKIP_CUDA_CONSTRAINTS_CHECK="1")
    root = pathlib.Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", _AOT_SCRIPT, target, platform, size], cwd=root,
                          env=env, capture_output=True, text=True, timeout=2400)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-4000:]
    return json.loads(lines[-1][len("RESULT "):])


@pytest.mark.slow
def test_default_train_step_and_export_compile_for_h100():
    _require("jax-cuda12-plugin", "cuda12")
    res = _deviceless("h100-80gb", "cuda")
    step = res["step"]
    assert step["platform"] == "cuda" and step["conv_impl"] == "chunked", step
    assert step["fits"] and 0 < step["peak_bytes"] < 4e9, step
    # one chunk per conv on an 80 GB device: no loop trips; a few thousand kernels at most
    assert step["loop_iterations"] == 0 and 0 < step["kernels"] < 4000, step
    (bucket,) = res["buckets"]
    assert "error" not in bucket and bucket["fits"] and bucket["kernels"] > 0, bucket
    # the export from points (voxelization and tables inside) and the step that builds its
    # tables: no loops either (the binary searches unrolled), a few hundred kernels more
    (points,) = res["points_buckets"]
    assert "error" not in points and points["fits"] and points["loop_iterations"] == 0, points
    assert bucket["kernels"] < points["kernels"] < bucket["kernels"] + 1000, (bucket, points)
    dstep = res["device_step"]
    assert dstep["tables"] == "device" and dstep["fits"] and dstep["loop_iterations"] == 0, dstep
    assert step["kernels"] < dstep["kernels"] < step["kernels"] + 1000, (step, dstep)


@pytest.mark.slow
def test_train_step_and_export_compile_for_tpu_v5e():
    """A three-level SFPNet (the default model's widths and blocks): XLA:TPU took 1,675 s for
    the default model's train step here on a loaded machine, too long for CI."""
    _require("libtpu", "tpu")
    res = _deviceless("tpu-v5e", "tpu", "small")
    step = res["step"]
    assert step["platform"] == "tpu" and step["conv_impl"] == "chunked", step
    assert step["fits"] and step["cost_flops"] > 0 and step["roofline_s"] > 0, step
    (bucket,) = res["buckets"]
    assert "error" not in bucket and bucket["fits"], bucket


_TABLES_SCRIPT = textwrap.dedent("""\
    import json, sys
    import numpy as np
    from sfpnet_jax.aot import compile as aot
    from sfpnet_jax.data import simulate_frame
    from sfpnet_jax.model.config import PAPER_CONFIG
    from sfpnet_jax.sparse import device_tables, voxelize
    from sfpnet_jax.sparse.batch import FrameVoxels, build_batch

    v = voxelize(simulate_frame("spinning", seed=0).points, voxel_size=0.2)
    host = build_batch([FrameVoxels(v.coords, v.feats)], PAPER_CONFIG.kernels_per_level())
    caps = device_tables.TableCapacities.of_batch(host)
    print("RESULT " + json.dumps(aot.table_builder_report(sys.argv[1], caps), default=str))
    """)


@pytest.mark.slow
def test_device_table_builder_compiles_for_h100_without_loops():
    """The device table builder (paper kernels, a 32-beam frame at 0.2 m) for an H100: its
    binary searches unrolled (no while loops) and a few hundred kernels (363 at 30k voxels)."""
    import json
    import pathlib

    _require("jax-cuda12-plugin", "cuda12")
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_SKIP_CUDA_CONSTRAINTS_CHECK="1")
    root = pathlib.Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", _TABLES_SCRIPT, "h100-80gb"], cwd=root, env=env,
                          capture_output=True, text=True, timeout=2400)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-4000:]
    rep = json.loads(lines[-1][len("RESULT "):])
    assert rep["platform"] == "cuda" and rep["fits"] and rep["temp_bytes"] > 0, rep
    assert rep["loop_iterations"] == 0 and 0 < rep["kernels"] < 600, rep

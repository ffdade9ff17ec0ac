"""Training with the neighbour tables built inside the step (``config.tables="device"``): the
pipeline sends padded voxels, the step builds the tables, a batch that overflows the step's
capacities is run again at grown ones, and the run equals one with host tables."""

import chex
import jax
import numpy as np
import pytest

from sfpnet_jax.data import pipeline as input_pipeline
from sfpnet_jax.errors import ConfigError
from sfpnet_jax.sparse import device_tables
from sfpnet_jax.sparse.batch import VoxelBatch, build_voxel_batch
from sfpnet_jax.train import config as config_lib
from sfpnet_jax.train import loop, read_jsonl
from sfpnet_jax.train.jit_cache import JitCache
from sfpnet_jax.train.parallel import make_mesh, place, shard_batch
from sfpnet_jax.train.state import create_train_state
from sfpnet_jax.model.sfpnet import Switches
from tests.conftest import shared_dir
from tests.test_train import tiny_config


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """The synthetic set's cache folder (tests/test_train.py's, shared by the workers)."""
    return str(shared_dir(tmp_path_factory, "synthetic_cache", lambda p: p.mkdir()))


def test_auto_keeps_host_tables_on_the_cpu_and_names_bad_choices(cache):
    cfg = tiny_config(cache)
    assert cfg.tables == "auto"
    assert config_lib.tables_for(cfg, jax.devices()) == "host"          # this CPU
    cfg.tables = "gpu"
    with pytest.raises(ConfigError, match="tables='gpu'"):
        config_lib.tables_for(cfg, jax.devices())


@pytest.mark.slow      # two training runs (~100 s cold on 2 busy cores); CI runs it with the slow tests
def test_device_tables_run_equals_host_tables_run(cache, tmp_path):
    """Three steps with each: the same losses and parameters (the batches' tables are the
    host's, array for array; only the padded capacities may differ, which moves float sums by
    rounding at most)."""
    runs = {}
    for tables in ("host", "device"):
        cfg = tiny_config(cache, tables=tables, num_train_steps=3)
        res = loop.train_and_evaluate(cfg, tmp_path / tables, quiet=True, validate=False, checkpoint=False)
        losses = {r["step"]: r["train/loss"] for r in read_jsonl(tmp_path / tables / "metrics.jsonl")
                  if "train/loss" in r}
        runs[tables] = (res, losses)
    (rh, lh), (rd, ld) = runs["host"], runs["device"]
    assert rd.steps == rh.steps == 3 and sorted(ld) == sorted(lh) == [1, 2, 3]
    for s in lh:
        assert ld[s] == pytest.approx(lh[s], rel=1e-6), s
    chex.assert_trees_all_close(rd.state.params, rh.state.params, rtol=1e-5, atol=1e-7)


def _one_batch(cache):
    cfg = tiny_config(cache, tables="device")
    info = config_lib.dataset_info(cfg)
    model_cfg = config_lib.model_config(cfg, info)
    it = input_pipeline.train_batches(config_lib.make_dataset(cfg, cfg.train_split), cfg, model_cfg, 1, 0,
                                      tables="device")
    batch = next(it)
    it.close()
    return cfg, info, model_cfg, batch


@pytest.mark.slow      # two train-step compiles (~60 s cold on 2 busy cores); CI runs it with the slow tests
def test_overflowing_batch_runs_again_at_grown_capacities(cache):
    """Capacities too small for the batch: the step reports it without touching the state,
    the loop grows them to the batch's counts and runs it again; the result is the step at
    capacities that fit from the start."""
    cfg, info, model_cfg, host_batch = _one_batch(cache)
    assert isinstance(host_batch, VoxelBatch)
    mesh = make_mesh(1)
    batch = shard_batch(host_batch, mesh)
    kernels = model_cfg.kernels_per_level()
    policy = input_pipeline.policy_from_config(cfg)
    fitting = loop.DeviceTables(kernels, int(cfg.tile), policy, mesh)
    caps = fitting.fit(batch)
    # the counting program's capacities are those of the host builder's batch (the same frames)
    nl = len(caps.voxels)
    small = loop.DeviceTables(kernels, int(cfg.tile), policy, mesh, saved={
        "voxels": list(caps.voxels[:1]) + [max(1, v // 4) for v in caps.voxels[1:]],
        "tiles": [max(1, t // 4) for t in device_tables.capacity_vector(caps)[nl:]], "tile": caps.tile})
    steps = JitCache()
    rng = jax.random.PRNGKey(1)
    switches = Switches.full(model_cfg.focal_level)
    out = {}
    for name, tables in (("fitting", fitting), ("small", small)):
        optimizer = config_lib.make_optimizer_for(cfg, 4)[0]
        state = place(create_train_state(model_cfg, optimizer, 0), mesh, False)
        out[name] = loop._device_tables_step(steps, cfg, model_cfg, 4, mesh, info.ignore_label, False, None,
                                             tables, state, batch, rng, switches)
    assert fitting.regrown == 0 and small.regrown == 1
    assert small.capacities == fitting.capacities
    (sf, mf), (ss, ms) = out["fitting"], out["small"]
    assert int(ss.step) == int(sf.step) == 1
    assert float(ms["loss"]) == float(mf["loss"])
    chex.assert_trees_all_equal(jax.device_get(ss.params), jax.device_get(sf.params))
    assert not any(k.startswith("tables_") for k in ms)


def test_voxel_batch_holds_the_frames_voxels_unsorted(cache):
    """What the workers send: every frame's voxels in order, padded to the policy's capacity."""
    from sfpnet_jax.sparse.batch import FrameVoxels

    rng = np.random.default_rng(0)
    frames = [FrameVoxels(coords=rng.integers(0, 50, (n, 3)), feats=rng.normal(size=(n, 4)).astype(np.float32),
                          labels=rng.integers(0, 3, n).astype(np.int32), inverse=np.arange(n), name=f"f{i}")
              for i, n in enumerate((40, 25))]
    vb = build_voxel_batch(frames, num_frames=3, ignore_label=9, with_points=True)
    assert vb.capacity >= 65 and vb.valid.sum() == 65 and vb.num_frames == 3
    np.testing.assert_array_equal(vb.coords[:40, 0], 0)
    np.testing.assert_array_equal(vb.coords[40:65, 0], 1)
    np.testing.assert_array_equal(vb.coords[40:65, 1:], frames[1].coords)
    assert (vb.labels[65:] == 9).all() and (vb.point_rows[:40] == np.arange(40)).all()
    assert (vb.point_rows[40:65] == 40 + np.arange(25)).all() and (vb.point_rows[65:] == vb.capacity).all()


@pytest.mark.slow      # three training runs (~2-3 min on 2 cores); CI runs it with the slow tests
def test_device_tables_run_resumes_exactly(cache, tmp_path):
    """Killed after step 2 and run again: the same losses and parameters, bit for bit, as the
    uninterrupted run (the capacities are saved with each checkpoint)."""
    cfg = tiny_config(cache, tables="device")
    full, part = tmp_path / "full", tmp_path / "part"
    rf = loop.train_and_evaluate(cfg, full, quiet=True, validate=False)
    loop.train_and_evaluate(cfg, part, stop_after=2, quiet=True, validate=False)
    rp = loop.train_and_evaluate(cfg, part, quiet=True, validate=False)
    assert rp.resumed_from == 2 and rp.steps == rf.steps == 4
    a = {r["step"]: r["train/loss"] for r in read_jsonl(full / "metrics.jsonl") if "train/loss" in r}
    b = {r["step"]: r["train/loss"] for r in read_jsonl(part / "metrics.jsonl") if "train/loss" in r}
    assert a == b and sorted(a) == [1, 2, 3, 4]
    chex.assert_trees_all_equal(rp.state.params, rf.state.params)


TWO_DEVICE_SCRIPT = r"""
import json, sys
import jax, numpy as np
jax.config.update("jax_default_matmul_precision", "highest")
sys.path.insert(0, {repo!r})
from tests.test_train import tiny_config
from sfpnet_jax.data import pipeline as input_pipeline
from sfpnet_jax.model.sfpnet import Switches
from sfpnet_jax.sparse import device_tables
from sfpnet_jax.train import config as config_lib, loop
from sfpnet_jax.train.jit_cache import JitCache
from sfpnet_jax.train.parallel import make_mesh, place, shard_batch
from sfpnet_jax.train.state import create_train_state

# Adam's eps 1e-4 (as the 1-vs-2-device test): a gradient that is zero up to rounding then moves
# its parameter by ~lr * rounding / eps, not by a full lr step of either sign.
cfg = tiny_config({cache!r}, tables="device", **{{"optimizer.eps": 1e-4}})
info = config_lib.dataset_info(cfg)
mcfg = config_lib.model_config(cfg, info)
ds = config_lib.make_dataset(cfg, cfg.train_split)
mesh = make_mesh(2)


def first_batch(tables):
    it = input_pipeline.train_batches(ds, cfg, mcfg, 2, 0, tables=tables)
    batch = next(it)
    it.close()
    return shard_batch(batch, mesh)


voxels, host_batch = first_batch("device"), first_batch("host")
kernels, policy = mcfg.kernels_per_level(), input_pipeline.policy_from_config(cfg)
optimizer = config_lib.make_optimizer_for(cfg, 4)[0]
fresh = lambda: place(create_train_state(mcfg, optimizer, 0), mesh, False)
steps, rng, switches = JitCache(), jax.random.PRNGKey(1), Switches.full(mcfg.focal_level)

fitting = loop.DeviceTables(kernels, int(cfg.tile), policy, mesh)
caps = fitting.fit(voxels)
nl = len(caps.voxels)
small = loop.DeviceTables(kernels, int(cfg.tile), policy, mesh, saved={{
    "voxels": list(caps.voxels[:1]) + [max(1, v // 4) for v in caps.voxels[1:]],
    "tiles": [max(1, t // 4) for t in device_tables.capacity_vector(caps)[nl:]], "tile": caps.tile}})
out = {{}}
for name, tables in (("fitting", fitting), ("small", small)):
    state, metrics = loop._device_tables_step(steps, cfg, mcfg, 4, mesh, info.ignore_label, False, None, tables,
                                              fresh(), voxels, rng, switches)
    out[name] = (state, metrics)
_, _, host_step = loop.train_step_of(steps, cfg, mcfg, 4, mesh, info.ignore_label, vmapped=False)
out["host"] = host_step(fresh(), host_batch, rng, switches)

leaves = lambda s: [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get((s.params, s.batch_stats)))]
(sf, mf), (ss, ms), (sh, mh) = out["fitting"], out["small"], out["host"]
res = dict(devices=int(mesh.devices.size), regrown=[fitting.regrown, small.regrown],
           same_caps=small.capacities == fitting.capacities, steps=[int(sf.step), int(ss.step), int(sh.step)],
           loss=[float(mf["loss"]), float(ms["loss"]), float(mh["loss"])],
           rerun_bits=all(np.array_equal(a, b) for a, b in zip(leaves(ss), leaves(sf))),
           host_max_abs=max(float(np.abs(a - b).max()) for a, b in zip(leaves(sf), leaves(sh))),
           host_rel_l2=max(float(np.linalg.norm(a - b) / (np.linalg.norm(b) + 1e-30))
                           for a, b in zip(leaves(sf), leaves(sh))))
print("RESULT" + json.dumps(res))
"""


@pytest.mark.slow      # a 2-device subprocess compiling three train steps (~2-3 min on 2 cores)
def test_two_devices_rerun_together_and_equal_host_tables(cache):
    """On a 2-device mesh (each device its own frame and its own tables): an overflowing batch
    is run again on both devices at grown capacities and equals, bit for bit, the step at
    capacities that fit from the start; that step equals the host-tables step on the same
    frames to rounding (the padded capacities differ, which moves float sums only)."""
    import json
    import os
    import pathlib
    import subprocess
    import sys

    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    repo = pathlib.Path(__file__).resolve().parents[1]
    code = TWO_DEVICE_SCRIPT.format(repo=str(repo), cache=cache)
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    res = json.loads(done.stdout.split("RESULT")[-1])
    assert res["devices"] == 2 and res["regrown"] == [0, 1] and res["same_caps"], res
    assert res["steps"] == [1, 1, 1], res
    assert res["rerun_bits"] and res["loss"][0] == res["loss"][1], res
    assert res["loss"][0] == pytest.approx(res["loss"][2], rel=1e-6), res
    # after one AdamW step at eps 1e-4: rounding of ~1e-7 in a gradient moves a parameter by
    # ~lr * 1e-7 / eps = 3e-6 at most; measured 1.45e-7 (manual check, same frames and recipe)
    assert res["host_max_abs"] < 1e-5, res

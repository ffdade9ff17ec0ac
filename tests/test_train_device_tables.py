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

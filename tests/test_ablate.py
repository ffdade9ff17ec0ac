"""The vmapped ablation run equals separate runs: slice i of variants x seeds trained together
(``make_train_step(..., vmapped=True)``) matches variant i trained alone (``vmapped=False``)
from the same seed on the same batches, and the vmapped evaluation matches the plain one."""

import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from experiments import common, variants
from sfpnet_jax.data import pipeline as input_pipeline
from sfpnet_jax.train import variants as stacking
from sfpnet_jax.train.evaluator import Evaluator, predict_frames
from sfpnet_jax.train.loop import StepCache
from sfpnet_jax.train.parallel import make_mesh, shard_batch
from sfpnet_jax.train.state import create_train_state
from sfpnet_jax.sparse.batch import ShapeStabilizer

STEPS = 3


def tiny_config():
    c = common.load_config("synthetic")
    c.model.m = 8
    c.model.layers = (8, 12, 16)
    c.model.block_reps = 1
    c.model.unet_layers = (1, 2, 3)
    c.model.focal_r = ((3, 1, 1, 1),)
    c.model.focal_th = ((3, 1, 1, 1),)
    c.model.focal_h = ((3, 1, 1, 1),)
    c.dataset_kwargs.num_frames = 6
    c.num_workers = 0
    c.batch_size = 1
    c.num_train_steps = 10
    c.shape_warmup_batches = STEPS
    # Adam divides by sqrt(v) + eps: with the default eps 1e-8 a parameter whose gradient is
    # ~0 moves by +-lr on float round-off alone (vmapped and plain reductions differ in order).
    # A larger eps keeps the update a smooth function of the gradient, so states compare tightly.
    c.optimizer.eps = 1e-4
    # the recipe this comparison's tolerances were set with (the default run's own recipe may
    # change: a larger lr or class weights scale the round-off that a few steps amplify)
    c.optimizer.lr = 2e-3
    c.loss.class_weight_power = 0.5
    return c


# All four variants; seeds alternate so that distinct initialisations are covered too.
ENTRIES = [variants.Entry(v, s) for v, s in zip(variants.ABLATIONS, (0, 1, 0, 1))]


@pytest.fixture(scope="module")
def setup():
    config = tiny_config()
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    ds = common.make_dataset(config, "train")
    mesh = make_mesh(1)
    stab = ShapeStabilizer(info.ignore_label)
    raw = input_pipeline.train_batches(ds, config, model_cfg, 1, 0)
    batches = [shard_batch(b, mesh) for b in itertools.islice(stab.stabilized(raw, warmup=STEPS), STEPS)]
    raw.close()
    cache = StepCache()
    optimizer, _, _ = cache.get(config, model_cfg, 10, mesh, info.ignore_label, vmapped=True)
    init = jax.device_get(stacking.create_stacked_state(model_cfg, optimizer, [e.seed for e in ENTRIES]))
    return config, info, model_cfg, mesh, batches, cache, init


def _run(step, state, batches, rng, switches, mesh):
    # Replicated inputs from the start: an uncommitted first state would compile the step twice.
    state, switches = jax.device_put((state, switches), NamedSharding(mesh, P()))
    metrics = []
    for b in batches:
        state, m = step(state, b, rng, switches)
        metrics.append(jax.device_get(m))
    return jax.device_get(state), metrics


def _close(a, b, what):
    """Per tensor in L2 (as the training-mode parity check): after a few steps a
    pre-ReLU value within rounding of zero may take the other side of the kink in one of the two
    programs, which moves a few elements of a kernel by ~3e-5 while the tensor agrees."""
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        assert x.shape == y.shape, f"{what}: {jax.tree_util.keystr(path)}"
        err = np.linalg.norm(x - y)
        # rtol 2e-4 and atol 2e-5 per element, as L2 over the tensor
        assert err <= 2e-4 * np.linalg.norm(y) + 2e-5 * np.sqrt(y.size), (
            f"{what}: {jax.tree_util.keystr(path)}: L2 error {err:.3g}, max {np.abs(x - y).max():.3g}")


@pytest.mark.slow      # the vmapped run and four separate runs, each compiled: ~2-4 min on 2 cores
def test_vmapped_training_equals_separate_runs(setup):
    config, info, model_cfg, mesh, batches, cache, init = setup
    t0 = time.perf_counter()
    _, _, vstep = cache.get(config, model_cfg, 10, mesh, info.ignore_label, vmapped=True)
    _, _, pstep = cache.get(config, model_cfg, 10, mesh, info.ignore_label, vmapped=False)
    rng = jax.random.PRNGKey(1)
    # Seeds give different initial parameters; equal seeds give equal ones.
    leaf = lambda t, i: np.asarray(jax.tree_util.tree_leaves(stacking.index(t.params, i))[0])
    assert not np.allclose(leaf(init, 0), leaf(init, 1))
    np.testing.assert_array_equal(leaf(init, 0), leaf(init, 2))
    t1 = time.perf_counter()

    vstate, vmetrics = _run(vstep, init, batches, rng,
                            stacking.stacked_switches(ENTRIES, model_cfg.focal_level), mesh)
    t2 = time.perf_counter()
    for i, e in enumerate(ENTRIES):
        state_i = jax.tree_util.tree_map(jnp.asarray, stacking.index(init, i))
        pstate, pmetrics = _run(pstep, state_i, batches, rng, e.variant.switches(model_cfg.focal_level), mesh)
        for k, atol in (("loss", 1e-5), ("grad_norm", 1e-5), ("train_acc", 2e-3)):
            # train_acc counts argmax hits: a few near-tied voxels may flip (2e-3 ~ 25 voxels).
            np.testing.assert_allclose([float(m[k][i]) for m in vmetrics], [float(m[k]) for m in pmetrics],
                                       rtol=2e-4, atol=atol, err_msg=f"{e.name} {k}")
        assert all(float(m["finite"][i]) == 1.0 for m in vmetrics)
        _close(stacking.index(vstate, i), pstate, e.name)
        assert int(vstate.step[i]) == STEPS
    t3 = time.perf_counter()
    # The variants really differ (the switches act): losses after the first step are distinct.
    losses = np.array([m["loss"] for m in vmetrics])
    assert np.ptp(losses[-1]) > 1e-6
    print(f"init {t1 - t0:.1f} s, vmapped {t2 - t1:.1f} s, separate {t3 - t2:.1f} s")


def test_create_stacked_state_matches_create_train_state(setup):
    """Slice i of the vmapped init is ``create_train_state(seed_i)`` (one more compile)."""
    config, info, model_cfg, mesh, batches, cache, init = setup
    optimizer, _, _ = cache.get(config, model_cfg, 10, mesh, info.ignore_label, vmapped=True)
    single = jax.device_get(create_train_state(model_cfg, optimizer, ENTRIES[1].seed))
    _close(stacking.index(init, 1), single, "init seed 1")


@pytest.mark.slow
def test_vmapped_evaluation_equals_plain(setup):
    """``predict_frames(vmapped=True)`` slice i == ``predict_frames`` of entry i alone (2 compiles)."""
    config, info, model_cfg, mesh, batches, cache, init = setup
    val = common.make_dataset(config, "val")
    variables = {"params": init.params, "batch_stats": init.batch_stats}
    switches = stacking.stacked_switches(ENTRIES, model_cfg.focal_level)
    stacked = dict(predict_frames(config, model_cfg, variables, val, max_frames=1, mesh=mesh,
                                  switches=switches, vmapped=True))
    assert list(stacked) == [0]
    for i, e in enumerate(ENTRIES[:2]):
        alone = dict(predict_frames(config, model_cfg, stacking.index(variables, i), val, max_frames=1, mesh=mesh,
                                    switches=e.variant.switches(model_cfg.focal_level)))
        assert stacked[0].shape[1:] == alone[0].shape == (len(val[0].labels), info.num_classes)
        np.testing.assert_allclose(stacked[0][i], alone[0], rtol=1e-4, atol=1e-6, err_msg=e.name)
    metrics = Evaluator(config, model_cfg, mesh, vmapped=True).evaluate(
        variables, val, switches=switches, max_frames=1)
    assert len(metrics) == len(ENTRIES) and all(0.0 <= m["miou"] <= 1.0 for m in metrics)


@pytest.mark.slow          # a stacked (vmapped) step and a plain one compiled: ~110 s cold on 2 cores
def test_stacked_entries_draw_their_own_drop_masks(setup):
    """Each entry of a stacked run draws its own drop-path masks (the step folds the entry's
    index into the key), as independent runs would; entry 0 draws those of the model trained
    alone. Two entries with equal weights, switches and batch differ only by their masks."""
    config, info, _, mesh, batches, cache, _ = setup
    model_cfg = common.model_config(config, info).replace(drop_path_rate=0.5)
    same = [variants.Entry(variants.ABLATIONS[0], 0)] * 2
    optimizer, _, vstep = cache.get(config, model_cfg, 10, mesh, info.ignore_label, vmapped=True)
    _, _, pstep = cache.get(config, model_cfg, 10, mesh, info.ignore_label, vmapped=False)
    init = jax.device_get(stacking.create_stacked_state(model_cfg, optimizer, [e.seed for e in same]))
    rng = jax.random.PRNGKey(1)
    _, vm = _run(vstep, init, batches[:1], rng, stacking.stacked_switches(same, model_cfg.focal_level), mesh)
    state_0 = jax.tree_util.tree_map(jnp.asarray, stacking.index(init, 0))
    _, pm = _run(pstep, state_0, batches[:1], rng, same[0].variant.switches(model_cfg.focal_level), mesh)
    # With one key for all entries (before #38) the two entries were equal to the last bit. Their
    # own masks move the loss by 3e-4 and the gradient norm by 5e-3 of themselves at this
    # (initial) state; entry 0 and the model alone agree to rounding (loss: equal, gradient
    # norm: 1.6e-5; the vmapped and plain programs reduce in another order).
    for k, rtol in (("loss", 1e-5), ("grad_norm", 2e-4)):
        v = np.asarray(vm[0][k], np.float64)
        assert abs(v[0] - v[1]) > 3e-5 * abs(v[0]), (k, v)
        np.testing.assert_allclose(v[0], float(pm[0][k]), rtol=rtol, err_msg=k)

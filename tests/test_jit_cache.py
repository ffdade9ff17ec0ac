"""The process's cache of jitted steps: a run that reuses a cached train and evaluation step
gives bit-identical results to one that builds its own, and a config that differs in anything
the steps trace gets steps of its own."""

import copy

import jax
import numpy as np
import pytest

from sfpnet_jax.train import config as train_config
from sfpnet_jax.train import jit_cache, loop, step
from sfpnet_jax.train.evaluator import Evaluator
from sfpnet_jax.train.jit_cache import JitCache
from sfpnet_jax.train.parallel import make_mesh
from tests.conftest import shared_dir
from tests.test_train import set_fields, tiny_config


@pytest.fixture(scope="module")
def data_cache(tmp_path_factory):
    """The synthetic set's cache folder (the one tests/test_train.py uses)."""
    return str(shared_dir(tmp_path_factory, "synthetic_cache", lambda p: p.mkdir()))


def _leaves(result):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves((result.state.params, result.state.batch_stats,
                                                              result.state.opt_state))]


@pytest.mark.slow      # two short training runs (~50 s on 2 cores); CI runs it with the slow tests
def test_reused_steps_give_bit_identical_runs(data_cache, tmp_path):
    """The first run builds its steps (as every run did before the cache), the second reuses
    them: the same states, losses and validation, bit for bit. The settings are those of
    tests/test_train.py's runs (the compilation cache has their programs)."""
    cfg = tiny_config(data_cache)
    jc = JitCache()                       # a cache of this test's own: the first run builds
    first = loop.train_and_evaluate(cfg, tmp_path / "a", quiet=True, checkpoint=False, steps=jc)
    assert (jc.misses, jc.hits) == (2, 0)            # built: the train step, the eval steps
    again = loop.train_and_evaluate(cfg, tmp_path / "b", quiet=True, checkpoint=False, steps=jc)
    assert (jc.misses, jc.hits) == (2, 2)            # reused both
    assert again.steps == first.steps == 4
    a, b = _leaves(first), _leaves(again)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(again.final_loss, first.final_loss)
    assert first.val["frames"] == again.val["frames"] == 1
    np.testing.assert_array_equal(again.val["confusion"], first.val["confusion"])


def _step_of(jc, cfg, num_steps=4, mesh=None, ignore_label=255, vmapped=False, loss_cfg=None):
    mcfg = train_config.model_config(cfg)
    return loop.train_step_of(jc, cfg, mcfg, num_steps, mesh or make_mesh(1), ignore_label, vmapped,
                              loss_cfg)[2]


def _changed(cfg, **over):
    return set_fields(copy.deepcopy(cfg), **over)


def test_a_config_that_traces_differently_builds_its_own_step(tmp_path, monkeypatch):
    cfg = tiny_config(str(tmp_path))
    jc = JitCache(maxsize=None)
    base = _step_of(jc, cfg)
    assert _step_of(jc, copy.deepcopy(cfg)) is base                 # an equal config: the same step
    assert _step_of(jc, _changed(cfg, eval_max_frames=3, log_every_steps=5)) is base   # not traced
    different = {
        "learning rate": lambda: _step_of(jc, _changed(cfg, **{"optimizer.lr": 1e-4})),
        "weight decay": lambda: _step_of(jc, _changed(cfg, **{"optimizer.weight_decay": 0.5})),
        "schedule length": lambda: _step_of(jc, cfg, num_steps=5),
        "focal gamma": lambda: _step_of(jc, _changed(cfg, **{"loss.gamma": 1.5})),
        "class weights": lambda: _step_of(jc, cfg, loss_cfg=_changed(cfg, **{
            "loss.class_weights": (1.0,) * train_config.dataset_info(cfg).num_classes}).loss),
        "model width": lambda: _step_of(jc, _changed(cfg, **{"model.block_reps": 2})),
        "compute dtype": lambda: _step_of(jc, _changed(cfg, compute_dtype="bfloat16")),
        "ignored label": lambda: _step_of(jc, cfg, ignore_label=0),
        "vmapped": lambda: _step_of(jc, cfg, vmapped=True),
        "mesh": lambda: _step_of(jc, cfg, mesh=jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("other",))),
    }
    seen = {id(base)}
    for what, build in different.items():
        got = build()
        assert id(got) not in seen, what
        seen.add(id(got))
        assert build() is got, what                                   # and is reused itself
    # what the trace reads from the process
    monkeypatch.setenv("SFPNET_CONV_IMPL", "flat")
    assert _step_of(jc, cfg) is not base
    monkeypatch.delenv("SFPNET_CONV_IMPL")
    monkeypatch.setattr(step, "CHECK_VMA", not step.CHECK_VMA)
    assert _step_of(jc, cfg) is not base
    monkeypatch.undo()
    assert _step_of(jc, cfg) is base


def test_evaluators_share_steps_only_when_they_trace_the_same(tmp_path):
    cfg = tiny_config(str(tmp_path))
    mcfg = train_config.model_config(cfg)
    jc = JitCache(maxsize=None)
    mesh = make_mesh(1)
    a = Evaluator(cfg, mcfg, mesh, steps=jc)
    assert Evaluator(copy.deepcopy(cfg), mcfg, make_mesh(1), steps=jc)._steps is a._steps
    others = [Evaluator(cfg, train_config.model_config(_changed(cfg, **{"model.block_reps": 2})), mesh, steps=jc),
              Evaluator(cfg, mcfg, mesh, ignore_label=0, steps=jc),
              Evaluator(cfg, mcfg, mesh, vmapped=True, steps=jc)]
    assert len({id(e._steps) for e in [a, *others]}) == 4
    assert Evaluator(cfg, mcfg)._steps is Evaluator(cfg, mcfg)._steps        # the process's cache


def test_cache_keeps_the_most_recently_used():
    c = JitCache(maxsize=2)
    built = []
    get = lambda k: c.get_or_build(k, lambda: built.append(k) or object())
    x = get("x")
    get("y")
    assert get("x") is x                  # used again: now the newest
    get("z")                              # drops y, the least recently used
    assert get("x") is x and len(c) == 2
    get("y")
    assert built == ["x", "y", "z", "y"]
    assert jit_cache.SHARED.maxsize == jit_cache.DEFAULT_MAXSIZE


# The padded shapes of tiny_config's 4-step run: its short read-ahead (2 batches) lets the
# shapes grow once (measured; the data and its order are seeded).
TINY_RUN_SHAPES = 2


@pytest.mark.slow      # a whole training run (~35 s cold); fast: the evaluator's compile-once test
def test_a_run_compiles_its_train_step_once_per_padded_shape(data_cache, tmp_path, monkeypatch):
    """The step takes the state as its own outputs hold it: the first call's state (made on one
    device) is relabelled with the mesh's sharding, so the second call does not compile the step
    again (it did: 30-40 s of every run's start). The step's loss function is traced at most once
    per padded shape (chex.assert_max_traces fails the run at the trace after that), and the jitted
    step holds one compilation per shape."""
    import chex

    make = step.make_loss_and_grads
    monkeypatch.setattr(step, "make_loss_and_grads",
                        lambda *a, **k: chex.assert_max_traces(make(*a, **k), n=TINY_RUN_SHAPES))
    chex.clear_trace_counter()
    cfg = tiny_config(data_cache)
    jc = JitCache()
    run = loop.train_and_evaluate(cfg, tmp_path / "once", quiet=True, checkpoint=False, validate=False, steps=jc)
    (train_step,) = [v[2] for k, v in jc._entries.items() if "train_step" in str(k)]
    assert run.steps == 4 and run.compiled_shapes == TINY_RUN_SHAPES
    assert train_step._cache_size() == run.compiled_shapes

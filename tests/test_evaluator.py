"""The on-device evaluator: its confusion matrix (TTA votes summed, reduced on device) equals
one computed on the host from its per-point predictions, and repeated validations reuse one
compiled step."""

import jax
import numpy as np
import pytest

from sfpnet_jax.train import config as train_config
from sfpnet_jax.train.evaluator import Evaluator
from sfpnet_jax.train.jit_cache import JitCache
from sfpnet_jax.train.metrics import confusion_matrix_np
from sfpnet_jax.train.state import init_variables
from tests.test_train import tiny_config


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    cfg = tiny_config(str(tmp_path_factory.mktemp("cache")))
    info = train_config.dataset_info(cfg)
    mcfg = train_config.model_config(cfg, info)
    ds = train_config.make_dataset(cfg, "train")       # the split with more than one frame
    assert len(ds) >= 3
    return cfg, info, mcfg, ds, init_variables(mcfg, 0)


def test_device_confusion_equals_host_confusion_of_per_point_predictions(setup):
    cfg, info, mcfg, ds, variables = setup
    ev = Evaluator(cfg, mcfg)
    n = 3                               # batch_size 2: a full batch and a short one
    conf, frames = ev.confusion(variables, ds, votes=2, max_frames=n)
    host = np.zeros_like(conf)
    seen = []
    for i, probs in ev.predict(variables, ds, votes=2, max_frames=n):
        labels = ds[i].labels
        assert probs.shape == (len(labels), info.num_classes)
        host += confusion_matrix_np(probs.argmax(-1), labels, info.num_classes, info.ignore_label)
        seen.append(i)
    assert frames == n and sorted(seen) == list(range(n))
    assert conf.dtype == np.int64 and conf.shape == (info.num_classes, info.num_classes)
    np.testing.assert_array_equal(conf, host)
    labelled = sum(int((ds[i].labels != info.ignore_label).sum()) for i in range(n))
    assert int(conf.sum()) == labelled
    assert len(np.unique(host.argmax(1))) >= 1 and np.trace(conf) > 0


def test_eval_step_compiles_once_across_validations(setup):
    cfg, info, mcfg, ds, variables = setup
    ev = Evaluator(cfg, mcfg, steps=JitCache())       # steps of its own: none traced before
    first = ev.evaluate(variables, ds, max_frames=2)
    other = jax.tree_util.tree_map(lambda x: x * 1.01, variables)     # "after more training"
    ev.evaluate(other, ds, max_frames=2)
    again = ev.evaluate(variables, ds, max_frames=2)
    assert ev.num_traces == 1
    np.testing.assert_array_equal(first["confusion"], again["confusion"])
    assert first["frames"] == 2 and 0.0 <= first["miou"] <= 1.0

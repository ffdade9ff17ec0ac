"""A stacked run split over the mesh's ``entries`` axis computes what each device's share
computes alone: on two CPU devices, entries 0-1 train on device 0 and 2-3 on device 1, and the
result equals a one-device stacked run of entries 0-1 and one of 2-3 (the same computation per
device: equal to float32 rounding, measured ~1e-3 of the tolerance; the partitioned program is
compiled on its own, so it is not bit for bit). Slow: a split run killed and resumed from its
checkpoint equals the straight run bit for bit, and its split evaluation gives the confusion
matrices of each half evaluated on one device. Runs in a subprocess with two CPU devices."""

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO

STEP_SCRIPT = r"""
import json, sys
import jax, numpy as np
jax.config.update("jax_default_matmul_precision", "highest")
sys.path.insert(0, {repo!r})
import tests.conftest
from tests.test_ablate import ENTRIES, tiny_config
import itertools
from experiments import common
from sfpnet_jax.data import pipeline as input_pipeline
from sfpnet_jax.sparse.batch import ShapeStabilizer
from sfpnet_jax.train import variants as stacking
from sfpnet_jax.train.loop import StepCache
from sfpnet_jax.train.parallel import (default_entry_shards, fetch, make_mesh, make_stacked_mesh, shard_batch,
                                       shard_entries)

assert jax.device_count() == 2
config = tiny_config()
info = common.dataset_info(config)
model_cfg = common.model_config(config, info)
ds = common.make_dataset(config, "train")
stab = ShapeStabilizer(info.ignore_label)
raw = input_pipeline.train_batches(ds, config, model_cfg, 1, 0)
host = list(itertools.islice(stab.stabilized(raw, warmup=2), 2))
raw.close()
cache = StepCache()
split, one = make_mesh(2, entry_shards=2), make_mesh(1)
assert dict(split.shape) == {{"data": 1, "entries": 2}}
optimizer = cache.get(config, model_cfg, 10, one, info.ignore_label, vmapped=True)[0]
init = jax.device_get(stacking.create_stacked_state(model_cfg, optimizer, [e.seed for e in ENTRIES]))
rng = jax.random.PRNGKey(1)

def train(mesh, entries, state):
    step = cache.get(config, model_cfg, 10, mesh, info.ignore_label, vmapped=True)[2]
    state, switches = shard_entries((state, stacking.stacked_switches(entries, model_cfg.focal_level)), mesh)
    metrics = []
    for b in host:
        state, m = step(state, shard_batch(b, mesh), rng, switches)
        metrics.append(fetch(m))
    return fetch(state), metrics

whole, whole_m = train(split, ENTRIES, init)
assert whole.params["input_conv"]["kernel"].shape[0] == 4
out = {{"state_err": [], "state_equal": [], "loss_err": []}}
for half in (slice(0, 2), slice(2, 4)):
    part = jax.tree_util.tree_map(lambda x: x[half], init)
    alone, alone_m = train(one, ENTRIES[half], part)
    got = jax.tree_util.tree_map(lambda x: x[half], whole)
    # per tensor: L2 error over (rtol 2e-4 x L2 norm + atol 2e-5 x sqrt(size)), as test_ablate
    out["state_err"].append(max(
        float(np.linalg.norm(np.float64(a) - b) / (2e-4 * np.linalg.norm(np.float64(b)) + 2e-5 * np.sqrt(b.size)))
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(alone))))
    out["state_equal"].append(all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(got),
                                                                      jax.tree_util.tree_leaves(alone))))
    out["loss_err"].append(max(float(np.abs(w["loss"][half] - a["loss"]).max()) for w, a in zip(whole_m, alone_m)))
out["losses_differ"] = float(np.ptp(whole_m[-1]["loss"]))
out["default_shards"] = [default_entry_shards(n) for n in (1, 2, 3, 4, 8)]
out["stacked_mesh"] = dict(make_stacked_mesh(4).shape)
print("RESULT" + json.dumps(out))
"""


def _run(script: str, timeout: int = 900) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu",      # conftest's XLA flags kept
               XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                         timeout=timeout, cwd=REPO)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.split("RESULT")[-1])


@pytest.mark.slow      # a 2-device subprocess compiling split and unsplit stacked steps: ~2-3 min
def test_split_entries_equal_each_share_alone():
    out = _run(STEP_SCRIPT.format(repo=str(REPO)))
    assert max(out["state_err"]) <= 1.0, out
    assert max(out["loss_err"]) <= 1e-5, out
    assert out["losses_differ"] > 1e-6            # the four entries really are different runs
    # one device per core where the entry count allows (this machine's cores, capped at the 2
    # devices the subprocess has)
    cores = len(os.sched_getaffinity(0))
    expect = [max(d for d in range(1, min(2, cores, n) + 1) if n % d == 0) for n in (1, 2, 3, 4, 8)]
    assert out["default_shards"] == expect
    assert out["stacked_mesh"] == ({"data": 1, "entries": 2} if cores >= 2 else {"data": 2, "entries": 1})


LOOP_SCRIPT = r"""
import json, sys
import jax, numpy as np
jax.config.update("jax_default_matmul_precision", "highest")
sys.path.insert(0, {repo!r})
import tests.conftest
from tests.test_ablate import ENTRIES, tiny_config
from sfpnet_jax.train import loop
from sfpnet_jax.train.parallel import make_mesh

config = tiny_config()
config.num_train_steps = 3
config.checkpoint_every_steps = 1
mesh = make_mesh(2, entry_shards=2)
straight = loop.train_and_evaluate(config, {straight!r}, entries=ENTRIES, mesh=mesh, quiet=True,
                                   validate=False)
loop.train_and_evaluate(config, {part!r}, entries=ENTRIES, mesh=mesh, quiet=True, validate=False,
                        stop_after=2)                                     # "killed" after step 2
resumed = loop.train_and_evaluate(config, {part!r}, entries=ENTRIES, mesh=mesh, quiet=True,
                                  validate=False)
same = all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(straight.state),
                                               jax.tree_util.tree_leaves(resumed.state)))
# the split evaluation of the trained stack == each half evaluated on one device
from experiments import common
from sfpnet_jax.train import variants as stacking
from sfpnet_jax.train.evaluator import Evaluator
info = common.dataset_info(config)
model_cfg = common.model_config(config, info)
val = common.make_dataset(config, "val")
variables = {{"params": straight.state.params, "batch_stats": straight.state.batch_stats}}
conf, _ = Evaluator(config, model_cfg, mesh, vmapped=True).confusion(
    variables, val, switches=stacking.stacked_switches(ENTRIES, model_cfg.focal_level), max_frames=1)
one = Evaluator(config, model_cfg, make_mesh(1), vmapped=True)
conf_equal = []
for half in (slice(0, 2), slice(2, 4)):
    c, _ = one.confusion(jax.tree_util.tree_map(lambda x: x[half], variables), val,
                         switches=stacking.stacked_switches(ENTRIES[half], model_cfg.focal_level), max_frames=1)
    conf_equal.append(bool(np.array_equal(conf[half], c)) and int(c.sum()) > 0)
print("RESULT" + json.dumps(dict(same=same, resumed_from=resumed.resumed_from, steps=resumed.steps,
                                 loss=np.asarray(resumed.final_loss).tolist(), conf_equal=conf_equal)))
"""


@pytest.mark.slow
def test_split_entries_resume_exactly(tmp_path):
    out = _run(LOOP_SCRIPT.format(repo=str(REPO), straight=str(tmp_path / "straight"),
                                  part=str(tmp_path / "part")))
    assert out["resumed_from"] == 2 and out["steps"] == 3
    assert out["same"], out
    assert out["conf_equal"] == [True, True], out

"""Two JAX processes on localhost (jax.distributed + gloo CPU collectives): the data-parallel
training step over both processes' devices equals the single-device step on the same global
batch."""

import json
import os
import pathlib
import socket
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, sys
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.config.update("jax_default_matmul_precision", "highest")
pid, port, cache, out = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=pid)
import numpy as np
from jax.sharding import Mesh
sys.path.insert(0, {repo!r})
from tests.test_train import tiny_config
from experiments import common
from sfpnet_jax.data import pipeline as input_pipeline
from sfpnet_jax.model.sfpnet import Switches
from sfpnet_jax.train import make_optimizer
from sfpnet_jax.train import parallel, state as train_state, step as train_step
from sfpnet_jax.train.config import optimizer_config

cfg = tiny_config(cache)
info = common.dataset_info(cfg)
mcfg = common.model_config(cfg, info)
ds = common.make_dataset(cfg, "train")
opt_cfg = optimizer_config(cfg, 10)
# Adam's eps as in test_ablate: with eps 1e-8, gradients that are zero up to rounding (the SFP
# blocks' fc2 biases, whose shift the next BatchNorm removes: ~1e-9, different in the last bits
# on 1 and 2 devices) become lr-sized steps of random sign; a larger eps keeps the update a
# smooth function of the gradient, so the states compare tightly.
opt_cfg.eps = 1e-4
optimizer, schedule = make_optimizer(opt_cfg)

def run(mesh):
    ndev = mesh.devices.size
    model = train_step.create_model(mcfg)
    state = parallel.replicate(parallel.fetch(train_state.create_train_state(mcfg, optimizer, 0)), mesh)
    step = train_step.make_train_step(model, optimizer, schedule, cfg.loss, info.ignore_label, mesh)
    batch = next(input_pipeline.train_batches(ds, cfg, mcfg, ndev, 0))
    state, metrics = step(state, parallel.shard_batch(batch, mesh), jax.random.PRNGKey(0), Switches.full(3))
    m = parallel.fetch(metrics)
    leaves = [np.ravel(x) for x in jax.tree_util.tree_leaves(parallel.fetch(state.params))]
    return float(m["loss"]), np.concatenate(leaves)

loss2, p2 = run(parallel.make_mesh())                      # both processes' devices
res = dict(processes=jax.process_count(), devices=jax.device_count(), loss2=loss2)
if pid == 0:
    loss1, p1 = run(Mesh(np.asarray(jax.local_devices()[:1]), (parallel.AXIS,)))   # one device, same global batch
    res.update(loss1=loss1, max_param_diff=float(np.abs(p1 - p2).max()), param_scale=float(np.abs(p1).max()))
json.dump(res, open(out, "w"))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow      # two processes plus a one-device run, each compiling its step: ~2-3 min
def test_two_processes_equal_one_device(tmp_path):
    cache = str(tmp_path / "cache")
    # generate the synthetic set once, before the two processes read it
    subprocess.run([sys.executable, "-c", f"import sys; sys.path.insert(0, {str(REPO)!r}); "
                    f"from tests.test_train import tiny_config; from experiments import common; "
                    f"common.make_dataset(tiny_config({cache!r}), 'train')"], check=True, timeout=300)
    script = tmp_path / "worker.py"
    script.write_text(SCRIPT.replace("{repo!r}", repr(str(REPO))))
    port = str(free_port())
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, str(script), str(i), port, cache, str(tmp_path / f"out{i}.json")],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    errs = []
    for p in procs:
        try:
            _, err = p.communicate(timeout=900)
        except subprocess.TimeoutExpired:
            p.kill()
            pytest.fail("a worker process timed out")
        errs.append(err)
    for p, err in zip(procs, errs):
        assert p.returncode == 0, err[-3000:]
    r0 = json.loads((tmp_path / "out0.json").read_text())
    r1 = json.loads((tmp_path / "out1.json").read_text())
    assert r0["processes"] == 2 and r0["devices"] == 2
    assert r0["loss2"] == pytest.approx(r1["loss2"], rel=1e-6)
    assert r0["loss2"] == pytest.approx(r0["loss1"], rel=1e-5)
    # One AdamW step moves parameters by ~lr (2e-3); Adam's g / sqrt(v) amplifies float
    # summation-order differences of near-zero gradients, so compare at 5% of the step size.
    assert r0["max_param_diff"] <= 1e-4

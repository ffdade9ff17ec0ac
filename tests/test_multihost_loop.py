"""The whole training loop over two JAX processes on localhost (jax.distributed + gloo CPU
collectives, one CPU device each): per-process input, agreed shapes, coordinated orbax
checkpoints and a validation. One process is SIGKILLed after the first checkpoint, both are
rerun, and the final parameters, the validation mIoU and the logged losses equal those of an
uninterrupted two-process run exactly, and those of an uninterrupted one-process run on one
device with the same global batch within the spread measured between them (ONE_VS_TWO)."""

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]

WORKER = r"""
import json, os, signal, sys, time
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.config.update("jax_default_matmul_precision", "highest")
pid, nproc, port, cache, workdir, out, die_after = sys.argv[1:8]
pid, nproc, die_after = int(pid), int(nproc), int(die_after)
if nproc > 1:
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=nproc, process_id=pid)
    from jax.experimental import multihost_utils
    # gloo sets up its context at the first collective and gives up after 30 s: set it up now,
    # while the processes are in step (a shared CPU can put one far behind the other later)
    multihost_utils.sync_global_devices("start")
import numpy as np
sys.path.insert(0, REPO)
from tests.test_multihost_loop import loop_config
from sfpnet_jax.train import checkpoint, loop, parallel

if die_after:
    # this process dies (SIGKILL, no cleanup) once checkpoint `die_after` is on disk
    save = checkpoint.CheckpointManager.save
    def save_then_die(self, step, *a, **k):
        r = save(self, step, *a, **k)
        if step == die_after:
            self.wait_until_finished()
            final = os.path.join(self.directory, str(step))
            for _ in range(600):
                if os.path.isdir(final):
                    break
                time.sleep(0.1)
            os.kill(os.getpid(), signal.SIGKILL)
        return r
    checkpoint.CheckpointManager.save = save_then_die

res = loop.train_and_evaluate(loop_config(cache), workdir)
assert jax.process_count() == nproc and jax.device_count() == nproc
if pid == 0:
    flat = jax.tree_util.tree_flatten_with_path({"params": res.state.params, "stats": res.state.batch_stats})[0]
    np.savez(out + ".npz", **{"/".join(str(k.key) for k in path): np.asarray(x) for path, x in flat})
    json.dump(dict(miou=res.val["miou"], resumed_from=res.resumed_from, steps=res.steps,
                   shapes=res.compiled_shapes), open(out, "w"))
""".replace("REPO", repr(str(REPO)))


def loop_config(cache: str):
    from tests.test_train import tiny_config

    # The optimizer as every run has it (AdamW, eps 1e-8): nothing changed for the test.
    return tiny_config(cache, **{"optimizer.clip_grad_norm": None, "eval_max_frames": 2, "seed": SEED})


# The model seed (config.seed): see the measured spread at ONE_VS_TWO.
SEED = 0

# One process vs two. Measured as one process on one vs two CPU devices (the same sharded
# programs; XLA_FLAGS=--xla_force_host_platform_device_count=2; at seed 0 the two-process run of
# this test gave the same numbers), this config, model seeds 0 / 1 / 2:
# * the worst tensor, relative L2: 0.027 / 0.105 / 0.118, always a LayerNorm or BatchNorm bias
#   (norm ~0.015, started at zero, so its value is a few Adam steps, and a step of either sign on
#   a rounding-level gradient is a large part of it; its largest element differs by 3e-4 /
#   1.2e-3 / 1.7e-3, under one step at lr 3e-3);
# * the logged losses, relative: 1.1e-5 / 9.6e-5 / 2.0e-5; the validation mIoU (1.5-2.3 % after
#   4 steps), absolute: 1.5e-4 / 5.2e-5 / 2.2e-6.
# The bounds are 3x the largest of these; and no element may differ by more than AdamW can move
# it in the run (adam_max_move, twice).
ONE_VS_TWO = dict(tensor_rel_l2=0.36, loss_rel=3e-4, miou_abs=5e-4)


def adam_max_move(cfg) -> float:
    """The most AdamW can move one parameter over the run, whatever its gradients: at step t
    the update is lr_t * m_hat / (sqrt(v_hat) + eps) (+ the decay, lr_t * wd * |p|, |p| < 1
    here), and by Cauchy-Schwarz |m_hat| / sqrt(v_hat) <= sqrt(sum_i a_i^2 / b_i) with a_i, b_i
    the bias-corrected weights of gradient i in m_hat and v_hat."""
    from sfpnet_jax.train import make_optimizer
    from sfpnet_jax.train.config import optimizer_config

    o = optimizer_config(cfg, cfg.num_train_steps)
    _, schedule = make_optimizer(o)
    total = 0.0
    for t in range(1, cfg.num_train_steps + 1):
        a = np.array([(1 - o.b1) * o.b1 ** (t - i) for i in range(1, t + 1)]) / (1 - o.b1 ** t)
        b = np.array([(1 - o.b2) * o.b2 ** (t - i) for i in range(1, t + 1)]) / (1 - o.b2 ** t)
        total += float(schedule(t - 1)) * (np.sqrt(np.sum(a * a / b)) + o.weight_decay)
    return total


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(script, tmp_path, cache, workdir, nproc, tag, die=(0, 0)):
    port = str(free_port())
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    procs = []
    for i in range(nproc):
        # output to files: a full pipe would block a worker
        log = [open(tmp_path / f"{tag}{i}.{n}", "w") for n in ("out", "err")]
        p = subprocess.Popen([sys.executable, str(script), str(i), str(nproc), port, cache, str(workdir),
                              str(tmp_path / f"{tag}{i}.json"), str(die[i] if i < len(die) else 0)],
                             env=env, stdout=log[0], stderr=log[1], text=True)
        p.logs = [f.name for f in log]
        for f in log:
            f.close()
        procs.append(p)
    return procs


def _output(p):
    return tuple(pathlib.Path(f).read_text() for f in p.logs)


def _finish(procs, timeout=600):
    outs = []
    for p in procs:
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail("a worker process timed out")
        outs.append((p.returncode, *_output(p)))
    return outs


@pytest.mark.slow      # ~10 min on 2 shared, loaded cores (three runs, each compiling its steps)
def test_two_processes_killed_and_rerun_equal_one_process(tmp_path):
    cache = str(tmp_path / "cache")
    # the synthetic splits are generated once, before the processes read them
    subprocess.run([sys.executable, "-c", f"import sys; sys.path.insert(0, {str(REPO)!r}); "
                    f"from tests.test_multihost_loop import loop_config; from experiments import common; "
                    f"c = loop_config({cache!r}); common.make_dataset(c, 'train'); common.make_dataset(c, 'val')"],
                   check=True, timeout=300)
    script = tmp_path / "worker.py"
    script.write_text(WORKER)

    # the reference: one process, one device, the same global batch
    (rc, _, err), = _finish(_start(script, tmp_path, cache, tmp_path / "one", 1, "one"))
    assert rc == 0, err[-3000:]

    # two processes uninterrupted: what the killed-and-rerun pair must equal exactly
    for rc, _, err in _finish(_start(script, tmp_path, cache, tmp_path / "twofull", 2, "twofull")):
        assert rc == 0, err[-3000:]

    # two processes; process 1 is SIGKILLed right after checkpoint 2 (of 4 steps)
    two = tmp_path / "two"
    procs = _start(script, tmp_path, cache, two, 2, "killed", die=(0, 2))
    try:
        procs[1].wait(timeout=600)
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail("process 1 did not reach its first checkpoint")
    assert procs[1].returncode == -signal.SIGKILL, _output(procs[1])[1][-3000:]
    # the survivor blocks in (or fails at) its next collective; a launcher would end it
    try:
        procs[0].wait(timeout=15)
    except subprocess.TimeoutExpired:
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait()
    assert (two / "checkpoints" / "2").is_dir() and not (two / "checkpoints" / "4").exists()

    # the same command again on both processes: resumes from step 2 and finishes
    outs = _finish(_start(script, tmp_path, cache, two, 2, "rerun"))
    for rc, _, err in outs:
        assert rc == 0, err[-3000:]
    # progress and messages from process 0 only
    assert f"resumed training from {two}/checkpoints/2" in outs[0][1]
    printed = [ln for ln in outs[1][1].splitlines() if ln.strip() and not ln.startswith("[Gloo]")]
    assert printed == [], printed

    one = json.loads((tmp_path / "one0.json").read_text())
    rerun = json.loads((tmp_path / "rerun0.json").read_text())
    full = json.loads((tmp_path / "twofull0.json").read_text())
    # Exact resume: killed after step 2 and rerun, the two processes end where the uninterrupted
    # pair ends, bit for bit (same programs, shapes, batches and summation order; no tolerance,
    # so no knife edge can hide or fake a difference).
    assert full["resumed_from"] is None and full["steps"] == 4 and full["miou"] == rerun["miou"]
    a, b = np.load(tmp_path / "rerun0.json.npz"), np.load(tmp_path / "twofull0.json.npz")
    assert a.files == b.files
    for k in b.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert one["resumed_from"] is None and rerun["resumed_from"] == 2
    assert one["steps"] == rerun["steps"] == 4
    # Equal training on 1 and 2 processes: two devices sum in another order than one (and pad to
    # other shapes), and AdamW (eps 1e-8, as every run) turns gradients that are at rounding
    # level into steps of up to lr of either sign, so the runs differ by more than rounding, but
    # by a spread that is measured, not a knife edge: see ONE_VS_TWO for the measurement and the
    # bounds (each 3x the largest difference measured over three model seeds).
    assert rerun["miou"] == pytest.approx(one["miou"], abs=ONE_VS_TWO["miou_abs"])
    a, b = np.load(tmp_path / "rerun0.json.npz"), np.load(tmp_path / "one0.json.npz")
    assert sorted(a.files) == sorted(b.files)
    move = 2 * adam_max_move(loop_config(cache))        # no correct run can part by more, per element
    for k in b.files:
        d = np.abs(a[k] - b[k])
        assert d.max() <= move or k.startswith("stats/"), (k, d.max(), move)
        assert np.linalg.norm(a[k] - b[k]) <= ONE_VS_TWO["tensor_rel_l2"] * np.linalg.norm(b[k]), \
            (k, float(np.linalg.norm(a[k] - b[k]) / np.linalg.norm(b[k])))

    # the logs: written once (process 0), every step's loss as in the one-process run
    from sfpnet_jax.train import read_jsonl

    la = {r["step"]: r["train/loss"] for r in read_jsonl(two / "metrics.jsonl") if "train/loss" in r}
    lb = {r["step"]: r["train/loss"] for r in read_jsonl(tmp_path / "one" / "metrics.jsonl") if "train/loss" in r}
    lf = {r["step"]: r["train/loss"] for r in read_jsonl(tmp_path / "twofull" / "metrics.jsonl")
          if "train/loss" in r}
    assert sorted(la) == sorted(lb) == [1, 2, 3, 4]
    assert la == lf                                      # exact resume: the logs too
    for s in lb:
        assert la[s] == pytest.approx(lb[s], rel=ONE_VS_TWO["loss_rel"]), s
    vals = [r for r in read_jsonl(two / "metrics.jsonl") if "val/miou" in r]
    assert [r["step"] for r in vals] == [4]

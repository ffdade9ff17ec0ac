"""The whole training loop over two JAX processes on localhost (jax.distributed + gloo CPU
collectives, one CPU device each): per-process input, agreed shapes, coordinated orbax
checkpoints and a validation. One process is SIGKILLed after the first checkpoint, both are
rerun, and the final parameters, the validation mIoU and the logged losses equal those of an
uninterrupted two-process run exactly, and those of an uninterrupted one-process run on one
device with the same global batch to rounding."""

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
    leaves = jax.tree_util.tree_leaves((res.state.params, res.state.batch_stats))
    np.savez(out + ".npz", *[np.asarray(x) for x in leaves])
    json.dump(dict(miou=res.val["miou"], resumed_from=res.resumed_from, steps=res.steps,
                   shapes=res.compiled_shapes), open(out, "w"))
""".replace("REPO", repr(str(REPO)))


def loop_config(cache: str):
    from tests.test_train import tiny_config

    # Adam's eps 1e-4 as in test_ablate / test_multihost: with eps 1e-8, gradients that are zero
    # up to rounding (~1e-9, different in the last bits on 1 and 2 devices) become lr-sized steps
    # of random sign.
    return tiny_config(cache, **{"optimizer.eps": 1e-4, "optimizer.clip_grad_norm": None,
                                 "eval_max_frames": 2})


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
    # Two devices sum in another order than one (and pad to other shapes), so the runs agree to
    # float rounding, which Adam amplifies where it is largest: its first steps move each
    # weight by about lr * g / |g|, so a weight whose gradient is at rounding level moves by
    # +-lr either way. Measured over the 4 steps: 1.1e-4 relative L2 on the worst tensor, and
    # (the model is at 2 % mIoU, its predictions near ties) 4e-5 absolute on the validation
    # mIoU, while the logged losses agree to 1.1e-7 (checked below at 1e-4). The bounds below
    # keep a 2x / 25x margin on the measured differences. (They stay sensitive to rounding: in
    # this model one BatchNorm output feeding a ReLU sits ~2e-7 from zero after step 1, and a
    # summation order that flips it moves the step-2 gradient by ~1e-3.)
    assert rerun["miou"] == pytest.approx(one["miou"], abs=1e-3)
    a, b = np.load(tmp_path / "rerun0.json.npz"), np.load(tmp_path / "one0.json.npz")
    assert len(a.files) == len(b.files)
    # Per tensor, relative L2 2e-4 with an absolute floor of 1e-5: a few tensors stay near zero
    # (a 12-channel vector of norm 1e-2 here) and differ by ~2e-6 (1e-3 of one Adam step).
    for k in b.files:
        assert np.linalg.norm(a[k] - b[k]) <= 2e-4 * np.linalg.norm(b[k]) + 1e-5, (k, np.abs(a[k] - b[k]).max())

    # the logs: written once (process 0), every step's loss as in the one-process run
    from sfpnet_jax.train import read_jsonl

    la = {r["step"]: r["train/loss"] for r in read_jsonl(two / "metrics.jsonl") if "train/loss" in r}
    lb = {r["step"]: r["train/loss"] for r in read_jsonl(tmp_path / "one" / "metrics.jsonl") if "train/loss" in r}
    lf = {r["step"]: r["train/loss"] for r in read_jsonl(tmp_path / "twofull" / "metrics.jsonl")
          if "train/loss" in r}
    assert sorted(la) == sorted(lb) == [1, 2, 3, 4]
    assert la == lf                                      # exact resume: the logs too
    for s in lb:
        assert la[s] == pytest.approx(lb[s], rel=1e-4), s
    vals = [r for r in read_jsonl(two / "metrics.jsonl") if "val/miou" in r]
    assert [r["step"] for r in vals] == [4]

"""Ctrl-C and SIGTERM stop a training run cleanly: exit code 130, no traceback, no leaked
shared memory or semaphores from grain's worker processes, and the last checkpoint restores
(the run resumes from it); a run that ends normally leaves nothing behind either."""

import contextlib
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import shared_dir

REPO = pathlib.Path(__file__).resolve().parents[1]
STOP_TIMEOUT_S = 300          # the interrupted commands' stop watchdog (SFPNET_STOP_TIMEOUT_S)


def _train_command(workdir: pathlib.Path) -> list[str]:
    over = {"dataset_kwargs.num_frames": 6, "voxel_size": 0.4,
            "model.m": 8, "model.layers": "(8, 12, 16)", "model.block_reps": 1, "model.unet_layers": "(1, 2, 3)",
            "model.drop_path_rate": 0.0, "batch_size": 2, "num_train_steps": 100_000, "num_workers": 2,
            "checkpoint_every_steps": 2, "log_every_steps": 1, "shape_warmup_batches": 2,
            "eval_every_epochs": 100_000}
    return [sys.executable, "-m", "experiments.train", f"--workdir={workdir}"] + [
        f"--config.{k}={v}" for k, v in over.items()]


def _interrupt(cmd: list[str], sig: signal.Signals, whole_group: bool, workdir: pathlib.Path,
               cache: pathlib.Path, after_step: int) -> subprocess.CompletedProcess:
    # A stop that hangs is printed, not just timed out: the command's own watchdog prints every
    # thread's stack and exits (SFPNET_STOP_TIMEOUT_S, sfpnet_jax.interrupt); should that fail
    # too, SIGABRT makes Python's faulthandler print them.
    env = dict(os.environ, SFPNET_JAX_CACHE_DIR=str(cache), PYTHONUNBUFFERED="1", PYTHONFAULTHANDLER="1",
               SFPNET_STOP_TIMEOUT_S=str(STOP_TIMEOUT_S),
               JAX_COMPILATION_CACHE_DIR=str(REPO / ".pytest_cache" / "xla"))
    p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    deadline = time.monotonic() + 600
    while not (workdir / "checkpoints" / str(after_step)).is_dir():       # training is under way
        assert p.poll() is None, p.communicate()
        assert time.monotonic() < deadline, "training did not reach its checkpoint"
        time.sleep(0.5)
    time.sleep(1.0)
    if whole_group:
        os.killpg(p.pid, sig)              # a terminal's Ctrl-C reaches every process of the group
    else:
        p.send_signal(sig)                 # a scheduler's or kill's SIGTERM: the parent alone
    try:
        # a stop requested during an XLA compilation is served when it returns (cold, on 2 busy
        # cores: a minute)
        out, err = p.communicate(timeout=STOP_TIMEOUT_S + 90)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGABRT)
        out, err = p.communicate(timeout=60)
        pytest.fail(f"the run did not stop within {STOP_TIMEOUT_S + 90} s of {sig.name}; its threads:\n"
                    f"{err[-12000:]}")
    return subprocess.CompletedProcess(cmd, p.returncode, out, err)


def test_a_dropped_interrupt_is_silent_and_raised_again():
    """The interrupt that Python drops inside a ``__del__`` (as in JAX's GC callback, seen in CI)
    prints nothing and is raised again by ``check``; other dropped exceptions still print."""
    script = """
import signal
from sfpnet_jax import interrupt
interrupt.install()
class Dropped:
    def __del__(self):
        interrupt.handler(signal.SIGTERM, None)
class Other:
    def __del__(self):
        raise ValueError("another unraisable error")
x = Dropped(); del x
try:
    interrupt.check()
except KeyboardInterrupt as e:
    print("raised again:", e)
y = Other(); del y
"""
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "raised again: signal 15" in done.stdout
    assert "signal 15" not in done.stderr and done.stderr.count("Exception ignored") == 1, done.stderr
    assert "ValueError: another unraisable error" in done.stderr


def test_a_stop_that_hangs_prints_every_thread_and_exits():
    """The stop watchdog: a stop requested while the main thread waits inside ``deferred`` for
    something that never comes (a batch from a stuck worker) ends the process after the stop
    timeout with exit code 1, and the stacks on stderr show where it waited."""
    script = """
import os, signal, threading, time
from sfpnet_jax import interrupt
interrupt.install(2.0)
def wait_for_a_batch_that_never_comes():
    threading.Event().wait()
with interrupt.deferred():
    os.kill(os.getpid(), signal.SIGINT)      # recorded, not raised: the section goes on
    time.sleep(0.5)
    print("still waiting", flush=True)
    wait_for_a_batch_that_never_comes()
print("not reached", flush=True)
"""
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    took = time.monotonic() - t0
    assert done.returncode == 1, (done.returncode, done.stderr)
    assert done.stdout == "still waiting\n", done.stdout
    assert "Timeout (0:00:02)!" in done.stderr and "wait_for_a_batch_that_never_comes" in done.stderr, done.stderr
    assert 2.0 <= took < 60, took


WRAPPED_SCRIPT = r"""
import dataclasses, os, signal, sys, time
import jax, jax.numpy as jnp
from sfpnet_jax.cli import app_run

@dataclasses.dataclass(frozen=True)
class Key:                            # a pytree dict key: JAX's C++ sorts the keys with __lt__
    n: int
    def __lt__(self, other):
        if not getattr(Key, "sent", False):
            Key.sent = True
            os.kill(os.getpid(), signal.SIGINT)   # the handler runs inside this comparison
            time.sleep(0.2)
        return self.n < other.n

def main(argv):
    jax.jit(lambda d: d[Key(1)] + d[Key(2)])({Key(2): jnp.ones(2), Key(1): jnp.ones(2)})
    print("not stopped", flush=True)

app_run(main)
"""


def test_an_interrupt_that_a_library_wraps_still_stops_cleanly():
    """A Ctrl-C whose interrupt JAX turns into ``ValueError: Comparator raised exception while
    sorting pytree dictionary keys`` (it landed in the ``__lt__`` of a pytree's dict key, as in
    a CI run of the interrupt test) stops the command as the interrupt it is: exit 130, the
    clean-stop line, no traceback."""
    done = subprocess.run([sys.executable, "-c", WRAPPED_SCRIPT], cwd=REPO, capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert done.returncode == 130, done.stderr[-3000:]
    assert "interrupted: stopped cleanly" in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert "not stopped" not in done.stdout


def test_caused_by_signal_follows_the_chain():
    import jax
    import jax.numpy as jnp

    from sfpnet_jax import interrupt

    class Key:
        def __init__(self, n):
            self.n = n

        def __hash__(self):
            return self.n

        def __eq__(self, other):
            return self.n == other.n

        def __lt__(self, other):
            interrupt.handler(signal.SIGINT, None)          # raises SignalInterrupt
            return self.n < other.n

    try:
        assert not interrupt.caused_by_signal(ValueError("no request yet"))
        with pytest.raises(ValueError, match="Comparator raised exception") as info:
            jax.tree_util.tree_leaves({Key(2): jnp.ones(1), Key(1): jnp.ones(1)})
        assert interrupt.caused_by_signal(info.value)       # JAX's error, raised from the interrupt
        assert not interrupt.caused_by_signal(ValueError("unrelated"))
        try:
            try:
                interrupt.check()
            except KeyboardInterrupt as e:
                raise RuntimeError("while handling") from e
        except RuntimeError as e:
            assert interrupt.caused_by_signal(e)
    finally:
        interrupt.reset()
    assert not interrupt.caused_by_signal(info.value)       # no stop requested any more


@pytest.mark.parametrize("value,message", [("soon", "is not a number of seconds"), ("-1", "must be a finite"),
                                           ("inf", "must be a finite")])
def test_stop_timeout_from_the_environment(value, message):
    from sfpnet_jax import interrupt

    assert interrupt.stop_timeout_from_env({}) == interrupt.STOP_TIMEOUT_S
    assert interrupt.stop_timeout_from_env({"SFPNET_STOP_TIMEOUT_S": "0"}) == 0.0
    assert interrupt.stop_timeout_from_env({"SFPNET_STOP_TIMEOUT_S": " 42.5 "}) == 42.5
    with pytest.raises(ValueError, match=f"SFPNET_STOP_TIMEOUT_S='{value}' {message}"):
        interrupt.stop_timeout_from_env({"SFPNET_STOP_TIMEOUT_S": value})


SERVED_IN_PIPELINE_SCRIPT = r"""
import gc, os, signal, sys
from multiprocessing.synchronize import SemLock
sys.path.insert(0, {repo!r})
from tests.test_train import tiny_config
from sfpnet_jax import interrupt
from sfpnet_jax.data import pipeline
from sfpnet_jax.train import config as train_config

if __name__ == "__main__":
    interrupt.install(0)
    cfg = tiny_config({cache!r}, num_workers=2)
    batches = pipeline.train_batches(train_config.make_dataset(cfg, "train"), cfg,
                                     train_config.model_config(cfg), 1, 0)
    next(batches)
    try:
        with interrupt.deferred():                   # the training loop's section
            os.kill(os.getpid(), signal.SIGINT)      # recorded; served as the pipeline hands over
            next(batches)
    except KeyboardInterrupt:
        # the interrupt (and its traceback) still alive, as when the command's handler exits;
        # a semaphore with a name is one that only its finalizer unlinks
        print("ALIVE", sum(isinstance(o, SemLock) and o._semlock.name is not None for o in gc.get_objects()),
              flush=True)
"""


def test_a_stop_served_in_the_pipeline_releases_its_semaphores(tmp_path):
    """A stop requested while the training loop waits for a batch is raised inside the input
    pipeline's generator. Its closed grain iterator (queues and events: named semaphores) is
    released and collected there, not kept alive by the interrupt's traceback until the command
    exits without running finalizers (50 "leaked semaphore objects" in CI's interrupt test)."""
    script = tmp_path / "served.py"
    script.write_text(SERVED_IN_PIPELINE_SCRIPT.format(repo=str(REPO), cache=str(tmp_path / "cache")))
    done = subprocess.run([sys.executable, str(script)], cwd=REPO, capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert done.returncode == 0, done.stderr[-3000:]
    assert "ALIVE 0\n" in done.stdout, (done.stdout, done.stderr[-3000:])
    assert "leaked" not in done.stderr, done.stderr[-3000:]


HELD_BY_THE_INTERRUPT_SCRIPT = r"""
import multiprocessing, os, signal, time
from sfpnet_jax.cli import app_run

def main(argv):
    event = multiprocessing.get_context("spawn").Event()    # 5 named semaphores, held by this frame
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(30)

if __name__ == "__main__":
    app_run(main)
"""


def test_the_interrupted_exit_releases_what_the_stopped_frames_held(tmp_path):
    """The command's exit after a stop (``os._exit``, no finalizers) first lets go of the
    interrupt's traceback and collects: a multiprocessing object held by a stopped frame unlinks
    its semaphores, and the resource tracker has nothing to report."""
    script = tmp_path / "held.py"
    script.write_text(HELD_BY_THE_INTERRUPT_SCRIPT)
    done = subprocess.run([sys.executable, str(script)], cwd=REPO, capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert done.returncode == 130, done.stderr[-3000:]
    assert "interrupted: stopped cleanly" in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert "leaked" not in done.stderr, done.stderr


@pytest.mark.slow
def test_ctrl_c_and_sigterm_stop_training_cleanly(tmp_path):
    from experiments import common

    workdir, cache = tmp_path / "run", tmp_path / "cache"
    cmd = _train_command(workdir)
    first = _interrupt(cmd, signal.SIGINT, True, workdir, cache, after_step=2)
    for done in (first,):
        assert done.returncode == 130, done.stderr[-20000:]      # the watchdog's stacks, if it fired
        assert "Traceback" not in done.stderr, done.stderr[-3000:]
        assert "interrupted: stopped cleanly" in done.stderr
    steps = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps, "no checkpoint survived"
    common.load_variables(workdir=str(workdir))             # the newest checkpoint restores

    second = _interrupt(cmd, signal.SIGTERM, False, workdir, cache, after_step=steps[-1] + 2)
    assert f"resumed training from {workdir}/checkpoints/{steps[-1]}" in second.stdout
    assert second.returncode == 130, second.stderr[-20000:]
    assert "Traceback" not in second.stderr, second.stderr[-3000:]
    assert not list(workdir.glob("checkpoints/*.damaged"))
    common.load_variables(workdir=str(workdir))
    for done in (first, second):                          # grain's workers left nothing behind
        assert "leaked" not in done.stderr, done.stderr[-3000:]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """tests/test_train.py's ``full_run`` (the same session folder: built once per session)."""
    from tests import test_train

    data = str(shared_dir(tmp_path_factory, "synthetic_cache", lambda p: p.mkdir()))
    return shared_dir(tmp_path_factory, "full_run", lambda p: test_train.build_full_run(data, p))


@pytest.mark.slow      # a training command in a subprocess (~60 s); CI runs it with the slow tests
@pytest.mark.slow      # uses full_run (a whole training run); CI runs it with the slow tests
def test_normal_exit_leaves_no_shared_memory(full_run, tmp_path):
    """A short run with worker processes (training and validation) exits with nothing left to
    Python's resource tracker, and its checkpoint restores. It is tests/test_train.py's run
    (``full_run``) with workers, at the tests' matmul precision: the same programs, which the
    compilation cache has once ``full_run`` is built."""
    from experiments import common

    workdir = tmp_path / "run"
    over = {"dataset_kwargs.num_frames": 6, "voxel_size": 0.4, "model.m": 8, "model.layers": "(8, 12, 16)",
            "model.block_reps": 1, "model.unet_layers": "(1, 2, 3)", "model.drop_path_rate": 0.0,
            "batch_size": 2, "num_train_steps": 4, "num_workers": 2, "checkpoint_every_steps": 2,
            "log_every_steps": 1, "eval_every_epochs": 100, "eval_max_frames": 1, "shape_warmup_batches": 2}
    cmd = [sys.executable, "-m", "experiments.train", f"--workdir={workdir}"] + [
        f"--config.{k}={v}" for k, v in over.items()]
    env = dict(os.environ, SFPNET_JAX_CACHE_DIR=str(tmp_path / "cache"), JAX_DEFAULT_MATMUL_PRECISION="highest")
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "final val mIoU" in done.stdout                   # it validated (with workers too)
    assert "leaked" not in done.stderr, done.stderr[-3000:]
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    common.load_variables(workdir=str(workdir))
    steps = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == sorted(int(p.name) for p in (full_run / "checkpoints").iterdir() if p.name.isdigit())


ORPHAN_SCRIPT = r"""
import multiprocessing as mp, sys, threading, time
sys.path.insert(0, {repo!r})
from tests.test_train import tiny_config
from sfpnet_jax.data import pipeline
from sfpnet_jax.train import config as train_config


def workers():
    return [p.pid for p in mp.active_children() if "prefetch" in p.name]


if __name__ == "__main__":
    cfg = tiny_config({cache!r}, num_workers=2)
    batches = pipeline.train_batches(train_config.make_dataset(cfg, "train"), cfg, train_config.model_config(cfg),
                                     1, 0)
    if {starting!r}:            # the parent dies while its workers are still starting (importing JAX)
        threading.Thread(target=lambda: next(batches), daemon=True).start()
        while len(workers()) < 2:
            time.sleep(0.01)
    else:                       # the parent dies with its workers at work
        next(batches)
    print("WORKERS", *workers(), flush=True)
    time.sleep(600)
"""


@pytest.mark.parametrize("starting", [False, True], ids=["working", "starting"])
def test_workers_end_when_their_parent_is_killed(tmp_path, starting):
    """A parent killed with SIGKILL (it can stop nothing) leaves no worker running on, whether
    its workers were at work or still starting (a worker that set itself up after its parent had
    gone once took the new parent for its own and ran on for ever)."""
    script = tmp_path / "orphan.py"
    script.write_text(ORPHAN_SCRIPT.format(repo=str(REPO), cache=str(tmp_path / "cache"), starting=starting))
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                         text=True)
    alive: list[int] = []
    try:
        line = p.stdout.readline()
        assert line.startswith("WORKERS"), line
        pids = [int(x) for x in line.split()[1:]]
        assert len(pids) == 2
        p.kill()
        p.wait(timeout=60)
        # 90 s: on 2 cores busy with the rest of the suite, a starting worker takes seconds to import JAX
        deadline = time.monotonic() + 90
        alive = list(pids)
        while alive and time.monotonic() < deadline:
            time.sleep(0.2)
            alive = [pid for pid in pids if _running(pid)]
        assert not alive, f"workers {alive} outlived their parent"
    finally:
        if p.poll() is None:
            p.kill()
        for pid in alive:                # the orphans of a failed run: never leave them behind
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"        # a zombie has ended
    except FileNotFoundError:
        return False

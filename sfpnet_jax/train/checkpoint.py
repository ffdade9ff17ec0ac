"""Checkpointing on top of ``orbax.checkpoint`` (>= 0.11.14, tested with 0.11.36).

:class:`CheckpointManager` wraps one ``orbax.checkpoint.CheckpointManager`` over
``<workdir>/checkpoints/<step>/`` and configures it with orbax's own options:

* **retention**: ``CheckpointManagerOptions(preservation_policy=AnyPreservationPolicy(
  [LatestN(n=max_to_keep), BestN(n=1, get_metric_fn=..., keep_checkpoints_without_metrics=False)]))``
  (orbax's replacement for the deprecated ``max_to_keep``/``keep_checkpoints_without_metrics``
  fields): the last ``max_to_keep`` checkpoints AND the best one by a validation metric (default
  ``miou``, higher is better). ``best_fn``/``best_mode`` are set too, so orbax writes each step's
  metrics next to it and "best" survives restarts. Orbax decides from the saved metrics, so with
  the same (globally reduced) metrics every process keeps the same steps.
* **async save** (``enable_async_checkpointing``): :meth:`CheckpointManager.save` returns once
  device arrays are copied off the device; errors surface at the next save /
  :meth:`CheckpointManager.wait_until_finished` / :meth:`CheckpointManager.close`.
* **atomicity**: orbax writes a step into ``<step>.orbax-checkpoint-tmp`` and renames it after
  everything (incl. a commit marker) is written; tmp folders are never listed as steps and
  ``cleanup_tmp_directories=True`` removes leftovers of a crashed save when a manager is opened.
* **multi-process**: every process calls :meth:`save`/:meth:`restore` with the same global
  ``jax.Array`` tree; orbax writes each shard once (one copy on disk, the small JSON ``meta`` by
  the primary process) and synchronises the processes around the commit.

Each step holds two items: ``state`` (any pytree of arrays and Python scalars, saved with
``StandardSave``) and ``meta`` (a small JSON dict: epoch, step, ...).

**Restore** goes straight into the shardings of an abstract target: give ``target_like`` as a
pytree of ``jax.ShapeDtypeStruct(shape, dtype, sharding=...)`` (e.g. :func:`abstract_like`
of the live state, or ``jax.eval_shape`` output with shardings) and each process reads only
its shards; concrete ``jax.Array`` leaves stand for their own sharding. A struct without a
sharding is restored replicated over all devices (never pinned to one device).

**Damaged checkpoints**: :meth:`restore` without a step tries the newest step first; if it does
not read back (a truncated or missing file) but an older one does, the damaged step is named in
one warning line, renamed to ``<step>.damaged`` (kept for inspection, never deleted; orbax no
longer lists it, so retention and later saves at that step are unaffected) and the newest good
step is returned. When no step reads back, the newest step's error is raised unchanged (a config
that does not match the checkpoints fails every step alike and renames nothing). The decision is
taken from every process's result, so all processes agree.

**Transient read errors** are not damage: an ``OSError`` (EIO, ETIMEDOUT, ESTALE... on a network
filesystem; found anywhere in the exception's cause chain) other than a missing file is retried
``read_retries`` times with a short doubling back-off (``retry_backoff_s``, 0.5 s: at most 3.5 s
in all by default) and then raised, on every process, leaving every step where it is. A missing
file (``FileNotFoundError``), a truncated file or a metadata file that does not parse is damage.
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import json
import logging
import math
import os
import pathlib
import sys
import time
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.train.jsonsafe import jsonable

__all__ = ["CheckpointManager", "TransientReadError", "abstract_like", "save_pytree", "load_pytree",
           "save_converted", "load_converted", "transient_os_error"]

_TMP_SUFFIX = ".orbax-checkpoint-tmp"
DAMAGED_SUFFIX = ".damaged"
log = logging.getLogger(__name__)


def _metric_value(metrics: Mapping[str, Any] | None, *, name: str, mode: str) -> float:
    """Ranking value of a checkpoint; missing / NaN counts as the worst."""
    worst = -math.inf if mode == "max" else math.inf
    if not metrics:
        return worst
    v = metrics.get(name)
    if v is None:
        return worst
    v = float(v)
    return worst if math.isnan(v) else v


def _clean_metrics(metrics: Mapping[str, Any]) -> dict[str, float | None]:
    """The scalar metrics (only those are tracked with the checkpoint) as JSON floats
    (NaN / inf -> None)."""
    return jsonable({k: np.asarray(v, np.float64).reshape(()) for k, v in metrics.items() if np.size(v) == 1})


def _replicated() -> jax.sharding.Sharding:
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("all",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def abstract_like(tree: Any, sharding: jax.sharding.Sharding | None = None) -> Any:
    """The restore target of ``tree``: ``jax.ShapeDtypeStruct`` leaves with ``sharding`` (default:
    each jax.Array's own sharding; replicated over all devices for host arrays). Python scalars
    stay as they are."""
    def leaf(x: Any) -> Any:
        if isinstance(x, (jax.Array, np.ndarray, np.generic, jax.ShapeDtypeStruct)):
            s = sharding or getattr(x, "sharding", None) or _replicated()
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s)
        return x

    return jax.tree.map(leaf, tree)


def _with_sharding(tree: Any) -> Any:
    """``ShapeDtypeStruct`` leaves without a sharding -> replicated over all devices."""
    rep = None

    def fix(x: Any) -> Any:
        nonlocal rep
        if isinstance(x, jax.ShapeDtypeStruct) and getattr(x, "sharding", None) is None:
            rep = rep or _replicated()
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep)
        return x

    return jax.tree.map(fix, tree)


def _all_processes_ok(ok: bool) -> bool:
    """``ok`` on every process (identical answer everywhere)."""
    if jax.process_count() == 1:
        return ok
    return bool(np.min(multihost_utils.process_allgather(np.int32(ok))))


def _worst_outcome(code: int) -> int:
    """The largest of every process's outcome code (0 read, 1 damaged, 2 transient failure)."""
    if jax.process_count() == 1:
        return code
    return int(np.max(multihost_utils.process_allgather(np.int32(code))))


# OSErrors that say the file is not there (or is not a file): damage, not a transient fault
_MISSING = (errno.ENOENT, errno.ENOTDIR, errno.EISDIR)


def transient_os_error(e: BaseException) -> OSError | None:
    """The ``OSError`` in ``e``'s cause/context chain that is worth retrying (an I/O error,
    time-out, stale handle...), or ``None``: no OSError, or a missing file (damage)."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError):
            return None if isinstance(e, FileNotFoundError) or e.errno in _MISSING else e
        e = e.__cause__ or e.__context__
    return None


class TransientReadError(RuntimeError):
    """Another process could not read a checkpoint step (a transient I/O error persisted)."""


def _first_line(e: BaseException) -> str:
    text = (str(e) or type(e).__name__).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"[:300]


class CheckpointManager:
    """Last-N + best-by-metric checkpoints of a training state (see module doc).

    Args:
      workdir: experiment directory; checkpoints go to ``<workdir>/<subdir>``.
      max_to_keep: number of most recent checkpoints kept (``>= 1``).
      best_metric: metric name ranked for the extra "best" checkpoint
        (``None``: keep only the last ``max_to_keep``).
      best_mode: ``'max'`` (e.g. mIoU) or ``'min'`` (e.g. loss).
      async_save: write in a background thread (see module doc).
      save_interval_steps: orbax only saves at multiples of this (unless
        ``force=True``).
      cleanup_tmp: delete tmp dirs of interrupted saves (orbax's ``cleanup_tmp_directories``:
        started on open, done before the first save); ``removed_tmp_dirs`` names those found.
      read_retries: retries of a restore that failed with a transient ``OSError``.
      retry_backoff_s: the first retry's wait; each further one waits twice as long.
    """

    def __init__(
        self,
        workdir: str | os.PathLike[str],
        *,
        max_to_keep: int = 3,
        best_metric: str | None = "miou",
        best_mode: str = "max",
        async_save: bool = True,
        save_interval_steps: int = 1,
        subdir: str = "checkpoints",
        cleanup_tmp: bool = True,
        read_retries: int = 3,
        retry_backoff_s: float = 0.5,
    ) -> None:
        if max_to_keep < 1:
            raise ValueError(f"max_to_keep must be >= 1, got {max_to_keep}")
        if best_mode not in ("max", "min"):
            raise ValueError(f"best_mode must be 'max' or 'min', got {best_mode!r}")
        self.directory = os.path.abspath(os.path.join(os.fspath(workdir), subdir))
        self.best_metric = best_metric
        self.read_retries = int(read_retries)
        self.retry_backoff_s = float(retry_backoff_s)
        self.removed_tmp_dirs = (sorted(n for n in os.listdir(self.directory) if _TMP_SUFFIX in n)
                                 if cleanup_tmp and os.path.isdir(self.directory) else [])
        policies: list[Any] = [ocp.checkpoint_managers.LatestN(n=max_to_keep)]
        best_fn = None
        if best_metric is not None:
            best_fn = functools.partial(_metric_value, name=best_metric, mode=best_mode)
            policies.append(ocp.checkpoint_managers.BestN(
                get_metric_fn=best_fn, reverse=(best_mode == "min"), n=1,
                keep_checkpoints_without_metrics=False))
        options = ocp.CheckpointManagerOptions(
            save_interval_steps=save_interval_steps,
            best_fn=best_fn,  # orbax writes each step's metrics and answers best_step()
            best_mode=best_mode,
            preservation_policy=ocp.checkpoint_managers.AnyPreservationPolicy(policies),
            enable_async_checkpointing=async_save,
            cleanup_tmp_directories=cleanup_tmp,
            create=True,
        )
        # orbax starts removing tmp folders on open and finishes before the first save
        self._mngr = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

    # -- queries -----------------------------------------------------------
    def latest_step(self) -> int | None:
        """Most recent finished step, or ``None``."""
        return self._mngr.latest_step()

    def best_step(self) -> int | None:
        """Step with the best ``best_metric`` among kept checkpoints, or ``None``."""
        if self.best_metric is None:
            return None
        if not any((self.metrics(s) or {}).get(self.best_metric) is not None for s in self.all_steps()):
            return None
        return self._mngr.best_step()

    def all_steps(self) -> list[int]:
        """Sorted list of kept steps."""
        return sorted(self._mngr.all_steps())

    def metrics(self, step: int) -> dict[str, Any] | None:
        """Metrics stored with ``step`` (``None`` if saved without)."""
        m = self._mngr.metrics(step)
        return dict(m) if m else None

    def step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(int(step)))

    # -- save / restore ----------------------------------------------------
    def save(
        self,
        step: int,
        state: Any,
        *,
        meta: Mapping[str, Any] | None = None,
        metrics: Mapping[str, Any] | None = None,
        force: bool = False,
    ) -> bool:
        """Save ``state`` (+ JSON ``meta``, + scalar ``metrics`` for ranking).

        Every process calls it with the same global arrays. Returns whether a checkpoint was
        written (orbax skips steps that are not a multiple of ``save_interval_steps`` or not
        newer than the latest, unless ``force``). Retention is applied after the save; a step
        without metrics (saved with an empty dict, so orbax has metrics to track) is protected
        by ``LatestN`` only.
        """
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            meta=ocp.args.JsonSave(jsonable(dict(meta or {}))),
        )
        clean = {} if metrics is None else _clean_metrics(metrics)
        return bool(self._mngr.save(int(step), args=args, metrics=clean, force=force))

    def _restore_once(self, step: int, target_like: Any) -> tuple[Any, dict[str, Any]]:
        state_args = (ocp.args.StandardRestore(_with_sharding(target_like)) if target_like is not None
                      else ocp.args.StandardRestore())
        out = self._mngr.restore(
            int(step), args=ocp.args.Composite(state=state_args, meta=ocp.args.JsonRestore()))
        return out["state"], dict(out["meta"] or {})

    def _restore_step(self, step: int, target_like: Any) -> tuple[Any, dict[str, Any]]:
        """One step, retrying transient ``OSError`` s (bounded back-off), then raising them."""
        for attempt in range(self.read_retries + 1):
            try:
                return self._restore_once(step, target_like)
            except Exception as e:  # noqa: BLE001 -- classified below, re-raised unless transient
                io_error = transient_os_error(e)
                if io_error is None or attempt == self.read_retries:
                    raise
                wait = self.retry_backoff_s * 2 ** attempt
                print(f"warning: reading checkpoint {self.step_dir(step)} failed ({_first_line(io_error)}); "
                      f"retry {attempt + 1}/{self.read_retries} in {wait:.1f} s", file=sys.stderr, flush=True)
                time.sleep(wait)
        raise AssertionError("unreachable")

    def restore(self, step: int | None = None, target_like: Any = None) -> tuple[Any, dict[str, Any]]:
        """Restore ``(state, meta)`` of ``step``, or of the newest step that reads back.

        ``target_like``: a pytree with the structure of the saved state whose leaves are
        ``jax.ShapeDtypeStruct`` (with ``sharding``), arrays or Python scalars; the result then
        has the same structure (namedtuples of optax states included), dtypes and, for jax
        leaves, shardings, read directly into those shardings. Without it the raw saved tree
        (dicts / lists, jax arrays) is returned.

        With ``step=None`` a damaged newest step is set aside (see module doc); a transient
        ``OSError`` is retried and then raised with every step left in place. Raises
        ``FileNotFoundError`` if there is no checkpoint.
        """
        if step is not None:
            return self._restore_step(int(step), target_like)
        steps = sorted(self._mngr.all_steps(), reverse=True)
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        failed: list[tuple[int, BaseException]] = []
        for s in steps:
            try:
                result, err = self._restore_step(s, target_like), None
            except Exception as e:  # noqa: BLE001 -- a damaged step raises whatever its reader does
                result, err = None, e
            transient = err is not None and transient_os_error(err) is not None
            outcome = _worst_outcome(0 if err is None else 2 if transient else 1)
            if outcome == 2:              # an I/O fault, here or on another process: nothing moves
                if transient:
                    raise err
                raise TransientReadError(f"checkpoint {self.step_dir(s)} could not be read on another "
                                         "process (a transient I/O error); no step was set aside")
            if outcome == 1:
                failed.append((s, err or RuntimeError("does not read back on another process")))
                continue
            for bad, e in failed:
                self._set_aside(bad, e, s)
            if failed:
                self._mngr.reload()
            return result
        raise failed[0][1]

    def _set_aside(self, step: int, error: BaseException, good: int) -> None:
        """Rename a damaged step folder to ``<step>.damaged`` (primary process) and say so."""
        src = self.step_dir(step)
        dst = src + DAMAGED_SUFFIX
        n = 1
        while os.path.exists(dst):
            n += 1
            dst = f"{src}{DAMAGED_SUFFIX}{n}"
        if jax.process_index() == 0:
            os.rename(src, dst)
            print(f"warning: checkpoint {src} does not read back ({_first_line(error)}); "
                  f"kept as {os.path.basename(dst)}, resuming from step {good}",
                  file=sys.stderr, flush=True)
        if jax.process_count() > 1:
            multihost_utils.sync_global_devices(f"sfpnet_jax_ckpt_set_aside_{step}")

    def restore_meta(self, step: int | None = None) -> dict[str, Any]:
        """Only the JSON ``meta`` of ``step`` (default: latest)."""
        if step is None:
            step = self.latest_step()
            if step is None:
                raise FileNotFoundError(f"no checkpoint in {self.directory}")
        out = self._mngr.restore(int(step), args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return dict(out["meta"] or {})

    # -- lifecycle ---------------------------------------------------------
    def wait_until_finished(self) -> None:
        """Block until an in-flight async save is fully committed."""
        self._mngr.wait_until_finished()

    def close(self) -> None:
        """Wait for pending saves and release resources."""
        self._mngr.wait_until_finished()
        self._mngr.close()

    def __enter__(self) -> "CheckpointManager":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def save_pytree(path: str | os.PathLike[str], tree: Any, *, overwrite: bool = False) -> None:
    """Save one standalone pytree checkpoint (e.g. converted official weights).

    Blocking and atomic (tmp dir + rename, as above).  ``overwrite`` replaces
    an existing checkpoint at ``path``.
    """
    path = os.path.abspath(os.fspath(path))
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(path, tree, force=overwrite)
        ckptr.wait_until_finished()


def load_pytree(path: str | os.PathLike[str], like: Any = None) -> Any:
    """Load a pytree saved by :func:`save_pytree`.

    ``like`` (arrays or ``jax.ShapeDtypeStruct``) fixes structure / dtypes /
    shardings of the result (structs without a sharding: replicated over all devices);
    ``None`` returns the raw saved tree.
    """
    path = os.path.abspath(os.fspath(path))
    with ocp.StandardCheckpointer() as ckptr:
        if like is None:
            return ckptr.restore(path)
        return ckptr.restore(path, _with_sharding(like))


CONVERTED_CONFIG = "config.json"
CONVERTED_VARIABLES = "variables"


def save_converted(out_dir: str | os.PathLike[str], cfg: SFPNetConfig, variables: Mapping[str, Any],
                   *, overwrite: bool = False) -> pathlib.Path:
    """Write model variables (e.g. the authors' weights converted by
    :func:`sfpnet_jax.official.convert.convert_state_dict`) as a standalone checkpoint folder:
    ``out_dir/variables`` (:func:`save_pytree`) next to the model config
    (``out_dir/config.json``). Returns ``out_dir``."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_pytree(out / CONVERTED_VARIABLES, jax.tree_util.tree_map(np.asarray, variables), overwrite=overwrite)
    (out / CONVERTED_CONFIG).write_text(json.dumps(dataclasses.asdict(cfg), indent=1))
    return out


def load_converted(path: str | os.PathLike[str]) -> tuple[SFPNetConfig, Any]:
    """``(config, variables)`` of a folder written by :func:`save_converted`."""
    path = pathlib.Path(path)
    if not (path / CONVERTED_CONFIG).exists():
        raise FileNotFoundError(f"{path} is not a converted checkpoint (no {CONVERTED_CONFIG})")
    cfg = SFPNetConfig.from_official(json.loads((path / CONVERTED_CONFIG).read_text()))
    return cfg, load_pytree(path / CONVERTED_VARIABLES)

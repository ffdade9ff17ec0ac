"""Tests for sfpnet_jax.train.checkpoint."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sfpnet_jax.train.checkpoint import CheckpointManager, load_pytree, save_pytree


def _state(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    params = {
        "conv": {"kernel": jnp.asarray(rng.normal(size=(27, 4, 8)), jnp.float32)},
        "head": {"w": jnp.asarray(rng.normal(size=(8, 3)), jnp.bfloat16),
                 "b": jnp.zeros((3,), jnp.float32)},
    }
    tx = optax.adam(1e-3)
    opt_state = tx.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    _, opt_state = tx.update(grads, opt_state, params)
    return {
        "params": params,
        "opt_state": opt_state,
        "step": jnp.asarray(seed, jnp.int32),
        "epoch": seed,  # Python int leaf
        "rng": jax.random.key_data(jax.random.key(seed)),
        "host": np.arange(4, dtype=np.int64) + seed,
    }


def _assert_same(a, b) -> None:
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert type(x) is type(y) or (isinstance(x, jax.Array) and isinstance(y, jax.Array))
        if hasattr(x, "dtype"):
            assert x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x, np.float64), np.asarray(y, np.float64))


def _list_dir(mngr: CheckpointManager) -> list[str]:
    return sorted(os.listdir(mngr.directory))


def test_keeps_last_n_plus_best(tmp_path) -> None:
    with CheckpointManager(tmp_path, max_to_keep=2, async_save=False) as mngr:
        state = _state()
        plan = [(1, 0.30), (2, 0.55), (3, None), (4, 0.40), (5, 0.20), (6, None), (7, 0.50)]
        for step, miou in plan:
            metrics = None if miou is None else {"miou": miou, "loss": 1.0}
            assert mngr.save(step, state, meta={"epoch": step}, metrics=metrics)
        assert mngr.all_steps() == [2, 6, 7]  # last two + best (0.55 at step 2)
        assert mngr.best_step() == 2
        assert mngr.latest_step() == 7
        assert mngr.metrics(2)["miou"] == pytest.approx(0.55)
        assert mngr.metrics(6) is None
        # A new best replaces the old one.
        mngr.save(8, state, metrics={"miou": 0.9})
        mngr.save(9, state)
        assert mngr.all_steps() == [8, 9]
        assert mngr.best_step() == 8
        assert [d for d in _list_dir(mngr) if d.isdigit()] == ["8", "9"]


def test_best_mode_min_and_nan_metric(tmp_path) -> None:
    with CheckpointManager(tmp_path, max_to_keep=1, best_metric="loss", best_mode="min",
                           async_save=False) as mngr:
        s = {"x": np.zeros(2)}
        mngr.save(1, s, metrics={"loss": 0.5})
        mngr.save(2, s, metrics={"loss": 0.1})
        mngr.save(3, s, metrics={"loss": float("nan")})  # NaN never wins
        mngr.save(4, s, metrics={"loss": 0.3})
        assert mngr.all_steps() == [2, 4]
        assert mngr.best_step() == 2


def test_restore_roundtrip_structure_and_dtypes(tmp_path) -> None:
    state = _state(3)
    meta = {"epoch": 3, "iterator": {"pos": 1234, "seed": 7}, "note": "ok", "lst": [1, 2]}
    with CheckpointManager(tmp_path, async_save=True) as mngr:
        mngr.save(10, state, meta=meta, metrics={"miou": np.float32(0.5)})
        mngr.wait_until_finished()
        restored, rmeta = mngr.restore(target_like=_state(0))
        _assert_same(restored, state)
        assert isinstance(restored["opt_state"][0], optax.ScaleByAdamState)
        assert restored["params"]["head"]["w"].dtype == jnp.bfloat16
        assert isinstance(restored["epoch"], int) and restored["epoch"] == 3
        assert isinstance(restored["host"], np.ndarray)
        assert rmeta == meta
        assert mngr.restore_meta() == meta
        # Abstract target (no sharding) works too.
        abstract = jax.eval_shape(lambda: _state(0))
        r2, _ = mngr.restore(10, target_like=abstract)
        assert int(r2["epoch"]) == 3
        np.testing.assert_array_equal(r2["params"]["conv"]["kernel"], state["params"]["conv"]["kernel"])
        assert r2["params"]["head"]["w"].dtype == jnp.bfloat16
        # Without a target: raw tree with the same leaves.
        raw, _ = mngr.restore(10)
        np.testing.assert_array_equal(raw["params"]["head"]["b"], state["params"]["head"]["b"])


def test_resume_latest_and_best_survives_reopen(tmp_path) -> None:
    with CheckpointManager(tmp_path, max_to_keep=1, async_save=False) as mngr:
        mngr.save(1, _state(1), meta={"epoch": 1}, metrics={"miou": 0.7})
        mngr.save(2, _state(2), meta={"epoch": 2}, metrics={"miou": 0.1})
    with CheckpointManager(tmp_path, max_to_keep=1, async_save=False) as mngr:
        assert mngr.latest_step() == 2
        state, meta = mngr.restore(target_like=_state(0))
        _assert_same(state, _state(2))
        assert meta == {"epoch": 2}
        mngr.save(3, _state(3), metrics={"miou": 0.2})
        assert mngr.all_steps() == [1, 3]
        assert mngr.best_step() == 1


def test_restore_without_checkpoint_raises(tmp_path) -> None:
    with CheckpointManager(tmp_path, async_save=False) as mngr:
        assert mngr.latest_step() is None and mngr.best_step() is None
        with pytest.raises(FileNotFoundError):
            mngr.restore()


@pytest.mark.parametrize("async_save", [False, True])
def test_failure_mid_save_keeps_previous(tmp_path, monkeypatch, async_save: bool) -> None:
    # Simulate a crash after the data is written but before the atomic rename.
    from orbax.checkpoint._src.path import atomicity  # internal, orbax 0.12

    good = _state(1)
    mngr = CheckpointManager(tmp_path, async_save=async_save)
    mngr.save(1, good, meta={"epoch": 1}, metrics={"miou": 0.1})
    mngr.wait_until_finished()

    async def crash(self):
        raise RuntimeError("simulated crash during save")

    monkeypatch.setattr(atomicity.AtomicRenameTemporaryPath, "finalize", crash)
    with pytest.raises(RuntimeError, match="simulated crash"):
        mngr.save(2, _state(2), meta={"epoch": 2}, metrics={"miou": 0.2})
        mngr.wait_until_finished()
    monkeypatch.undo()
    assert any(".orbax-checkpoint-tmp" in d for d in _list_dir(mngr))
    assert mngr.latest_step() == 1
    try:
        mngr.close()
    except RuntimeError:
        pass

    with CheckpointManager(tmp_path, async_save=async_save) as mngr2:
        assert mngr2.removed_tmp_dirs  # leftovers of the crashed save found ...
        assert mngr2.latest_step() == 1
        state, meta = mngr2.restore(target_like=_state(0))
        _assert_same(state, good)
        assert meta == {"epoch": 1}
        assert mngr2.save(2, _state(2), meta={"epoch": 2})
        mngr2.wait_until_finished()
        # ... and deleted by orbax (cleanup_tmp_directories) before its first save
        assert not any(".orbax-checkpoint-tmp" in d for d in _list_dir(mngr2))
        assert mngr2.all_steps() == [1, 2]


def test_dangling_tmp_dir_is_ignored(tmp_path) -> None:
    with CheckpointManager(tmp_path, async_save=False) as mngr:
        mngr.save(5, _state(5))
        junk = os.path.join(mngr.directory, "6.orbax-checkpoint-tmp")
        os.makedirs(os.path.join(junk, "state"))
        with open(os.path.join(junk, "state", "garbage"), "wb") as f:
            f.write(b"\x00partial")
    with CheckpointManager(tmp_path, async_save=False, cleanup_tmp=False) as mngr:
        assert mngr.all_steps() == [5]
        _assert_same(mngr.restore(target_like=_state(0))[0], _state(5))


def test_save_load_pytree(tmp_path) -> None:
    tree = {"a": jnp.arange(6, dtype=jnp.bfloat16).reshape(2, 3), "b": {"c": np.ones(3, np.float32)}}
    path = tmp_path / "weights"
    save_pytree(path, tree)
    out = load_pytree(path, like=tree)
    _assert_same(out, tree)
    raw = load_pytree(path)
    np.testing.assert_array_equal(np.asarray(raw["a"], np.float32), np.arange(6).reshape(2, 3))
    with pytest.raises(Exception):  # noqa: B017 -- orbax's error type is not part of its API
        save_pytree(path, tree)  # exists, no overwrite
    tree2 = jax.tree.map(lambda x: x + 1, tree)
    save_pytree(path, tree2, overwrite=True)
    _assert_same(load_pytree(path, like=tree), tree2)


def _largest_file(folder: str) -> str:
    files = [os.path.join(r, f) for r, _, fs in os.walk(folder) for f in fs]
    return max(files, key=os.path.getsize)


@pytest.mark.parametrize("damage", ["truncate", "remove_metadata"])
def test_damaged_newest_step_falls_back(tmp_path, capfd, damage: str) -> None:
    with CheckpointManager(tmp_path, max_to_keep=3, async_save=False) as mngr:
        mngr.save(1, _state(1), meta={"epoch": 1})
        mngr.save(2, _state(2), meta={"epoch": 2})
        step2 = mngr.step_dir(2)
    if damage == "truncate":
        path = _largest_file(os.path.join(step2, "state"))
        with open(path, "r+b") as f:
            f.truncate(os.path.getsize(path) // 2)
    else:
        os.remove(os.path.join(step2, "state", "_METADATA"))
    capfd.readouterr()
    with CheckpointManager(tmp_path, max_to_keep=3, async_save=False) as mngr:
        assert mngr.latest_step() == 2
        state, meta = mngr.restore(target_like=_state(0))
        _assert_same(state, _state(1))
        assert meta == {"epoch": 1}
        err = capfd.readouterr().err
        warnings = [line for line in err.splitlines() if line.strip()]
        assert len(warnings) == 1 and warnings[0].startswith("warning: checkpoint ") \
            and step2 in warnings[0] and "resuming from step 1" in warnings[0], err
        assert "Traceback" not in err
        # kept (renamed, never deleted) and no longer a step: step 2 can be written again
        assert os.path.isdir(step2 + ".damaged") and not os.path.exists(step2)
        assert mngr.all_steps() == [1]
        assert mngr.save(2, _state(3), meta={"epoch": 3})
        _assert_same(mngr.restore(target_like=_state(0))[0], _state(3))
        assert os.path.isdir(step2 + ".damaged")


def test_every_step_unreadable_raises_and_renames_nothing(tmp_path) -> None:
    with CheckpointManager(tmp_path, async_save=False) as mngr:
        mngr.save(1, {"x": np.zeros(3, np.float32)})
        mngr.save(2, {"x": np.zeros(3, np.float32)})
        with pytest.raises(Exception):  # noqa: B017 -- a target that matches no step (config change)
            mngr.restore(target_like={"x": np.zeros(3, np.float32), "y": np.zeros(2, np.float32)})
        assert mngr.all_steps() == [1, 2]
        assert not any(d.endswith(".damaged") for d in _list_dir(mngr))


def test_restore_into_target_shardings(tmp_path) -> None:
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    from sfpnet_jax.train.checkpoint import abstract_like

    devices = np.asarray(jax.devices())
    mesh = Mesh(devices, ("d",))
    n = len(devices)
    x = jax.device_put(jnp.arange(4 * n * 3, dtype=jnp.float32).reshape(4 * n, 3),
                       NamedSharding(mesh, P("d")))
    w = jax.device_put(jnp.ones((5,), jnp.bfloat16), NamedSharding(mesh, P()))
    tree = {"x": x, "w": w, "epoch": 3}
    with CheckpointManager(tmp_path, async_save=False) as mngr:
        mngr.save(1, tree)
        target = abstract_like(tree)
        assert isinstance(target["x"], jax.ShapeDtypeStruct) and target["x"].sharding == x.sharding
        out, _ = mngr.restore(target_like=target)
        assert out["x"].sharding == x.sharding and out["w"].sharding == w.sharding
        assert out["w"].dtype == jnp.bfloat16 and out["epoch"] == 3
        np.testing.assert_array_equal(np.asarray(out["x"]), np.asarray(x))
        # a struct without a sharding is restored replicated over all devices (not device 0)
        bare, _ = mngr.restore(1, target_like={"x": jax.ShapeDtypeStruct(x.shape, x.dtype),
                                               "w": jax.ShapeDtypeStruct(w.shape, w.dtype), "epoch": 0})
        assert bare["x"].sharding.is_fully_replicated
        assert len(bare["x"].sharding.device_set) == n

"""shard_map's varying-manual-axes check (``check_vma``): every library shard_map passes the one
switch (``train.step.CHECK_VMA``), a forgotten ``psum`` fails to trace under the check, and the
sparse convolution's loop carries are typed for it."""

import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from jax.sharding import PartitionSpec as P

from sfpnet_jax.sparse.ops import vary_like
from sfpnet_jax.train.parallel import AXIS, make_mesh

ROOT = pathlib.Path(__file__).resolve().parents[1] / "sfpnet_jax"


def _sharded(fn, out_specs=P()):
    """``fn`` under shard_map on the training loop's mesh, with the check on."""
    return jax.jit(jax.shard_map(fn, mesh=make_mesh(1), in_specs=(P(AXIS),), out_specs=out_specs,
                                 check_vma=True))


def test_every_library_shard_map_uses_the_check():
    calls = {p: re.findall(r"jax\.shard_map\((.*?)\)\n", p.read_text(), re.S) for p in ROOT.rglob("*.py")}
    calls = {p: c for p, c in calls.items() if c}
    assert calls, "no shard_map found"
    for path, found in calls.items():
        for call in found:
            assert "check_vma=CHECK_VMA" in call, f"{path}: shard_map({call[:80]}...)"


def test_forgotten_psum_fails_to_trace():
    x = jnp.arange(6.0).reshape(1, 6)
    with pytest.raises(ValueError, match="out_specs"):
        _sharded(lambda x: x.sum())(x)            # this device's sum declared replicated
    assert float(_sharded(lambda x: lax.psum(x.sum(), AXIS))(x)) == 15.0


def test_vary_like_types_a_zero_initialised_carry():
    x = jnp.arange(8.0).reshape(1, 4, 2)

    def accumulate(init_cast):
        def fn(x):
            x = x[0]
            acc = jnp.zeros(x.shape[1:], x.dtype)
            acc = vary_like(acc, x) if init_cast else acc
            acc = lax.fori_loop(0, x.shape[0], lambda i, a: a + x[i], acc)
            return lax.psum(acc, AXIS)
        return _sharded(fn)(x)

    with pytest.raises(Exception, match="carry"):
        accumulate(False)
    np.testing.assert_array_equal(accumulate(True), np.asarray(x[0]).sum(0))
    plain = jnp.zeros(3)
    assert vary_like(plain, x) is plain        # outside shard_map nothing varies: unchanged

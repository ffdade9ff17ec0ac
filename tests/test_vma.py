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


BATCHNORM_SCRIPT = r"""
import sys
import flax.linen as nn
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, REPO)
import tests.conftest  # noqa: F401  (the tests' matmul precision)
from jax.sharding import PartitionSpec as P
from sfpnet_jax.sparse.nn import BatchNorm
from sfpnet_jax.sparse.ops import vary_like
from sfpnet_jax.train.parallel import AXIS, make_mesh

assert jax.device_count() == 2

class Net(nn.Module):
    axis: str | None

    @nn.compact
    def __call__(self, x, valid):
        for c in (16, 16, 8):
            x = nn.relu(BatchNorm(axis_name=self.axis)(nn.Dense(c)(x), valid, True))
        return x

rs = np.random.RandomState(0)
x = (3 * rs.standard_normal((2, 257, 5)) + 1).astype(np.float32)
valid = rs.rand(2, 257) < 0.8
variables = Net(None).init(jax.random.PRNGKey(0), x[0], valid[0])
weights = jnp.asarray(rs.standard_normal((257, 8)), jnp.float32)

def grads(variables, x, valid):
    x, valid = x[0], valid[0]
    def loss(params):
        y, new = Net(AXIS).apply({"params": params, "batch_stats": variables["batch_stats"]}, x, valid,
                                 mutable=["batch_stats"])
        return jnp.sum(jnp.where(valid[:, None], jnp.sin(y) * weights, 0.0)), new["batch_stats"]
    (_, stats), g = jax.value_and_grad(loss, has_aux=True)(vary_like(variables["params"], x))
    return jax.lax.psum(g, AXIS), stats

out = {}
for check in (False, True):
    step = jax.jit(jax.shard_map(grads, mesh=make_mesh(2), in_specs=(P(), P(AXIS), P(AXIS)),
                                 out_specs=(P(), P()), check_vma=check))
    out[check] = [np.asarray(a) for a in jax.tree_util.tree_leaves(step(variables, x, valid))]
diff = max(float(np.abs(a - b).max()) for a, b in zip(out[False], out[True]))
print("DIFF", diff, "EQUAL", all(np.array_equal(a, b) for a, b in zip(out[False], out[True])))
"""


def test_batchnorm_gradients_on_two_devices_equal_with_and_without_the_check():
    """BatchNorm's cross-device statistics under the check: the gradients (and running
    statistics) on 2 devices equal those without the check bit for bit, i.e. the backward sums
    the devices' cotangents in the same places (left to JAX's per-use casts they differ in the
    last bits, which a long or sensitive training run turns into visible differences)."""
    import os
    import subprocess
    import sys

    repo = str(ROOT.parent)
    env = dict(os.environ, JAX_PLATFORMS="cpu",      # conftest's XLA flags kept
               XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    r = subprocess.run([sys.executable, "-c", BATCHNORM_SCRIPT.replace("REPO", repr(repo))], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("DIFF")][-1]
    assert line.endswith("EQUAL True"), line

"""The public sparse API: what ``sfpnet_jax.sparse`` exports, its Flax layers, and the error a
batch missing a kernel that the model needs raises."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, dummy_batch


def test_public_api_imports():
    from sfpnet_jax.sparse import (BatchNorm, CapacityPolicy, DownConv3d, FrameVoxels,  # noqa: F401
                                   KernelSpec, LayerNorm, Level, MissingKernelError,
                                   ShapeStabilizer, SparseBatch, SubMConv3d, UpConv3d, Voxels,
                                   build_batch, nn, ops, subm_conv, voxelize)
    import sfpnet_jax.sparse as sparse

    for name in sparse.__all__:
        assert getattr(sparse, name) is not None, name
    assert callable(voxelize) and ops.subm_conv is subm_conv
    # the old module paths keep working
    from sfpnet_jax.sparse.batch import CapacityError, ShapeStabilizer as Old, stack_for_devices  # noqa: F401
    from sfpnet_jax.sparse.voxelize import VoxelizationError  # noqa: F401
    assert Old is ShapeStabilizer


def _points(rng, n=400):
    return np.concatenate([rng.uniform(-4, 4, (n, 3)), rng.uniform(0, 1, (n, 1))], 1).astype(np.float32)


def test_layers_on_a_real_batch():
    """voxelize -> build_batch -> SubMConv3d / BatchNorm / DownConv3d / UpConv3d, end to end."""
    import flax.linen as nn

    from sfpnet_jax.sparse import (BatchNorm, DownConv3d, FrameVoxels, KernelSpec, SubMConv3d,
                                   UpConv3d, build_batch, voxelize)

    k3 = KernelSpec.cubic(3)
    vox = voxelize(_points(np.random.default_rng(0)), 0.5)
    batch = build_batch([FrameVoxels(vox.coords, vox.feats)], [[k3], [k3]])
    batch = jax.tree_util.tree_map(jnp.asarray, batch)

    class Net(nn.Module):
        @nn.compact
        def __call__(self, b, train: bool):
            fine, coarse = b.levels
            x = SubMConv3d(8, k3, use_bias=True)(b.feats, fine)
            x = BatchNorm()(x, fine.valid, train)
            y = DownConv3d(16)(x, fine, coarse)
            y = SubMConv3d(16, k3)(y, coarse)
            return UpConv3d(8)(y, coarse, fine) + x

    variables = Net().init(jax.random.PRNGKey(0), batch, False)
    shapes = jax.tree_util.tree_map(jnp.shape, variables["params"])
    assert shapes["SubMConv3d_0"] == {"kernel": (27, 4, 8), "bias": (8,)}
    assert shapes["DownConv3d_0"] == {"kernel": (8, 8, 16)}
    assert shapes["UpConv3d_0"] == {"kernel": (8, 16, 8)}
    out, _ = Net().apply(variables, batch, True, mutable=["batch_stats"])
    assert out.shape == (batch.levels[0].capacity, 8)
    assert np.isfinite(np.asarray(out)).all()


def test_rulebooks_are_keyed_by_kernel_spec():
    from sfpnet_jax.sparse import FrameVoxels, KernelSpec, MissingKernelError, build_batch

    rng = np.random.default_rng(1)
    coords = np.unique(rng.integers(0, 10, (200, 3)), axis=0)
    k3, k5 = KernelSpec.cubic(3), KernelSpec.cubic(5)
    b = build_batch([FrameVoxels(coords, np.zeros((len(coords), 3), np.float32))], [[k3, k5], [k3]])
    assert set(b.levels[0].rulebooks) == {k3, k5} and set(b.levels[1].rulebooks) == {k3}
    assert b.levels[0].rulebook(k5) is b.levels[0].rulebooks[k5]
    with pytest.raises(MissingKernelError, match="k5"):
        b.levels[1].rulebook(k5)


def test_subm_conv_takes_the_kernel_spec():
    from sfpnet_jax.sparse import KernelSpec, ops

    x = jnp.ones((4, 2))
    w = jnp.ones((27, 2, 3))
    rb = ops.Rulebook(in_rows=jnp.zeros((0, 8), jnp.int32), out_rows=jnp.zeros((0, 8), jnp.int32),
                      kernel=jnp.zeros((0,), jnp.int32))
    np.testing.assert_allclose(ops.subm_conv(x, w, rb, KernelSpec.cubic(3)), 2.0)
    with pytest.raises(TypeError, match="KernelSpec"):
        ops.subm_conv(x, w, rb, 13)
    with pytest.raises(ValueError, match="k5"):
        ops.subm_conv(x, w, rb, KernelSpec.cubic(5))



@pytest.mark.parametrize("bad", ["kernel_len", "out_rows_shape", "rank", "float_rows"])
def test_conv_entries_check_the_rulebook_layout(bad):
    """The conv entry points check the rulebook's layout with chex while tracing: ``in_rows`` and
    ``out_rows`` ``[T, tile]``, ``kernel`` ``[T]``, integers (a malformed one would otherwise be
    gathered from silently: out-of-range rows read as zero)."""
    from sfpnet_jax.sparse import KernelSpec, ops

    x, w = jnp.ones((4, 2)), jnp.ones((27, 2, 3))
    rows = jnp.zeros((2, 8), jnp.int32)
    parts = dict(in_rows=rows, out_rows=rows, kernel=jnp.zeros((2,), jnp.int32))
    parts.update({"kernel_len": dict(kernel=jnp.zeros((3,), jnp.int32)),
                  "out_rows_shape": dict(out_rows=jnp.zeros((2, 4), jnp.int32)),
                  "rank": dict(in_rows=rows.reshape(-1), out_rows=rows.reshape(-1)),
                  "float_rows": dict(in_rows=rows.astype(jnp.float32))}[bad])
    rb = ops.Rulebook(**parts)
    for conv in (lambda: ops.subm_conv(x, w, rb, KernelSpec.cubic(3), impl="scan"),
                 lambda: ops.sparse_conv(x, w, rb, 4, impl="flat"),
                 lambda: jax.jit(lambda x: ops.up_conv(x, w[:8], rb, 4, impl="chunked"))(x)):
        with pytest.raises(AssertionError):
            conv()


def test_batch_missing_a_model_kernel_is_a_clear_error():
    """A batch built without a focal kernel the config needs fails before any conv runs, naming
    the level and the kernel."""
    from sfpnet_jax.sparse import FrameVoxels, MissingKernelError, build_batch

    cfg = SFPNetConfig(m=8, layers=(8, 16), unet_layers=(1,), block_reps=1, classes=3, input_c=4,
                       focal_r=((5, 1, 1),) * 2, focal_th=((5, 1, 1),) * 2, focal_h=((5, 1, 1),) * 2,
                       focal_level=2)
    variables = jax.eval_shape(SFPNet(cfg).init, jax.random.PRNGKey(0), dummy_batch(cfg))
    rng = np.random.default_rng(2)
    coords = np.unique(rng.integers(0, 10, (200, 3)), axis=0)
    frame = FrameVoxels(coords, rng.standard_normal((len(coords), 4)).astype(np.float32))
    kernels = cfg.kernels_per_level()
    missing = kernels[0][-1]
    short = [[s for s in kernels[0] if s != missing]] + kernels[1:]
    batch = build_batch([frame], short)
    with pytest.raises(MissingKernelError, match=rf"level 0 .*{missing.name}"):
        jax.eval_shape(SFPNet(cfg).apply, variables, batch)

"""Initialisation matches the authors' modules (PyTorch / spconv defaults), parameter type by type.

The formulas, from ``torch.nn.Linear.reset_parameters`` and spconv 2.x
``SparseConvolution.reset_parameters`` (``kaiming_uniform_(a=sqrt(5))`` and a bias bound of
``1/sqrt(fan_in)``): every weight and bias is U(-b, b) with b = 1/sqrt(fan_in), where
fan_in = in_features (Linear) or kernel volume x input channels (sparse convs, including the 1x1
``h`` / ``i_branch`` and the 2^3 down/up convs); BatchNorm and LayerNorm start at scale 1, shift 0
(the authors' ``set_bn_init`` and LayerNorm's default).
"""

import math

import jax
import numpy as np
import pytest

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.train.state import init_variables, init_variables_flax

CFG = SFPNetConfig(m=16, layers=(16, 32, 48), block_reps=1, classes=7, input_c=4)


def _by_path(tree) -> dict:
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


@pytest.fixture(scope="module")
def flax_variables():
    """The modules' own initializers (``model.init``, compiled once)."""
    return init_variables_flax(CFG, 3)


@pytest.fixture(scope="module", params=["host", "flax"])
def params(request, flax_variables):
    """Both initialisations: ``init_variables`` (the host draw that ``create_train_state`` uses)
    and the modules' initializers; every formula test runs on each."""
    variables = init_variables(CFG, 3) if request.param == "host" else flax_variables
    return _by_path(variables["params"])


def test_host_draw_has_the_modules_structure_and_is_deterministic(flax_variables):
    host = init_variables(CFG, 3)
    assert jax.tree_util.tree_structure(host) == jax.tree_util.tree_structure(flax_variables)
    for (path, a), b in zip(_by_path(host).items(), _by_path(flax_variables).values()):
        assert a.shape == b.shape and a.dtype == b.dtype, path
    flax_stats = _by_path(flax_variables["batch_stats"])
    assert flax_stats.keys() == _by_path(host["batch_stats"]).keys() and flax_stats
    for path, x in _by_path(host["batch_stats"]).items():
        np.testing.assert_array_equal(x, 0.0 if path.endswith("['mean']") else 1.0, err_msg=path)
        np.testing.assert_array_equal(x, flax_stats[path], err_msg=path)
    again, other = _by_path(init_variables(CFG, 3)["params"]), _by_path(init_variables(CFG, 4)["params"])
    for path, x in _by_path(host["params"]).items():
        np.testing.assert_array_equal(x, again[path], err_msg=path)        # same seed: same values
        if x.size > 1 and x.std() > 0:
            assert not np.array_equal(x, other[path]), path                # another seed: others


NORMS = ("bn", "bn1", "bn2", "ln", "norm1", "norm2")


def expected_bound(path: str, shapes: dict) -> float | None:
    """The PyTorch bound of a parameter (None: a norm parameter, checked separately)."""
    parts = [p.strip("[]'") for p in path.split("][")]
    module, leaf = parts[-2], parts[-1]
    if module in NORMS:
        return None
    if module == "dense":           # nn.Linear: [in, out] kernel, fan_in = in
        kernel = shapes[path.replace("['bias']", "['kernel']")]
        return 1.0 / math.sqrt(kernel[0])
    # sparse convs: [K, C_in, C_out] kernels (subm, down, up), fan_in = K * C_in for both
    kernel = shapes[path.replace("['bias']", "['kernel']")] if leaf == "bias" else shapes[path]
    assert len(kernel) == 3, path
    return 1.0 / math.sqrt(kernel[0] * kernel[1])


def test_every_parameter_follows_the_pytorch_formula(params):
    shapes = {k: v.shape for k, v in params.items()}
    seen = {"dense_kernel": 0, "dense_bias": 0, "conv_kernel": 0, "conv_bias": 0, "norm": 0}
    for path, x in params.items():
        b = expected_bound(path, shapes)
        leaf = "bias" if path.endswith("['bias']") else "scale" if path.endswith("['scale']") else "kernel"
        if b is None:
            np.testing.assert_array_equal(x, 1.0 if leaf == "scale" else 0.0, err_msg=path)
            seen["norm"] += 1
            continue
        kind = ("dense_" if "['dense']" in path else "conv_") + leaf
        seen[kind] += 1
        assert np.abs(x).max() <= b * (1 + 1e-6), f"{path}: |w| exceeds 1/sqrt(fan_in) = {b:.4g}"
        if x.size >= 500:
            # U(-b, b): std b/sqrt(3), max |w| close to b, mean near 0
            std = x.std()
            assert abs(std / (b / math.sqrt(3)) - 1) < 0.1, f"{path}: std {std:.4g} vs {b / math.sqrt(3):.4g}"
            assert np.abs(x).max() > 0.95 * b, path
            assert abs(x.mean()) < 4 * b / math.sqrt(3 * x.size), path
        else:
            assert np.abs(x).max() > 0.2 * b, f"{path}: looks zero-initialised"
    # every type of parameter is present and checked
    assert all(n > 0 for n in seen.values()), seen


def test_sfpm_branch_and_head_scales(params):
    """The numbers that motivated the change: SFPM's f/proj and the head start at 1/sqrt(C)."""
    f = params["['unet']['focalblk']['modulation']['f']['dense']['kernel']"]
    proj_bias = params["['unet']['focalblk']['modulation']['proj']['dense']['bias']"]
    h_bias = params["['unet']['focalblk']['modulation']['h']['bias']"]
    head = params["['linear']['dense']['kernel']"]
    assert abs(f.std() - 1 / math.sqrt(3 * 16)) < 0.1 / math.sqrt(3 * 16)
    assert abs(head.std() - 1 / math.sqrt(3 * 16)) < 0.15 / math.sqrt(3 * 16)
    assert np.abs(proj_bias).max() > 0.05 and np.abs(h_bias).max() > 0.05   # not zero biases


def test_host_draw_is_the_formula_bit_for_bit():
    """The in-place draw gives exactly ``((2u - 1) * b)`` in float32 of the leaf's stream."""
    from sfpnet_jax.train.state import _init_module, _leaf_rng

    leaves = {"kernel": jax.ShapeDtypeStruct((27, 5, 7), np.float32), "bias": jax.ShapeDtypeStruct((7,), np.float32)}
    got = _init_module("/a/conv", leaves, 3)
    bound = np.float32(1.0 / math.sqrt(27 * 5))
    for name, leaf in leaves.items():
        u = _leaf_rng(3, f"/a/conv/{name}").random(leaf.shape, np.float32)
        want = ((2.0 * u - 1.0) * bound).astype(np.float32)
        assert got[name].dtype == np.float32 and got[name].tobytes() == want.tobytes(), name


def _assert_same_bits(a, b):
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


@pytest.mark.parametrize("clip", [None, 1.0])
def test_create_train_state_equals_compiled_optimizer_init(clip):
    """``create_train_state`` makes the optimizer's constant state on the host: the same tree,
    dtypes and bits as ``jax.jit(optimizer.init)`` (with and without gradient clipping)."""
    from sfpnet_jax.train import make_optimizer
    from sfpnet_jax.train.state import create_train_state

    optimizer, _ = make_optimizer({"total_steps": 10, "clip_grad_norm": clip})
    state = create_train_state(CFG, optimizer, 3)
    assert all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(state))        # on the device
    assert np.asarray(state.step).dtype == np.int32 and int(state.step) == 0
    _assert_same_bits(state.params, init_variables(CFG, 3)["params"])
    _assert_same_bits(state.opt_state, jax.jit(optimizer.init)(state.params))


def test_init_opt_state_computes_a_state_that_depends_on_the_parameters():
    """A state computed from the parameters' values is not taken for a constant."""
    import jax.numpy as jnp
    import optax

    from sfpnet_jax.train.state import init_opt_state

    params = {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.ones(3)}
    computed = optax.GradientTransformation(
        lambda p: (jnp.zeros([], jnp.int32), jax.tree_util.tree_map(jnp.ones_like, p),
                   jax.tree_util.tree_map(lambda x: 2 * x, p)), None)
    _assert_same_bits(init_opt_state(computed, params), jax.jit(computed.init)(params))
    constant = optax.GradientTransformation(
        lambda p: (jnp.zeros([], jnp.int32), jax.tree_util.tree_map(jnp.ones_like, p)), None)
    got = init_opt_state(constant, params)
    assert all(isinstance(x, np.ndarray) for x in jax.tree_util.tree_leaves(got))      # made on the host
    _assert_same_bits(got, jax.jit(constant.init)(params))


def _flax_initializers(cfg) -> dict:
    """Every parameter's own initializer as the modules declare it: ``path -> (init_fn,
    init_args)``, recorded from ``Module.param`` while ``model.init`` is traced (shapes only)."""
    import flax.linen as nn

    from sfpnet_jax.model.sfpnet import SFPNet, dummy_batch

    seen, param = {}, nn.Module.param

    def record(self, name, init_fn, *init_args, **init_kwargs):
        path = "".join(f"['{p}']" for p in (*self.path, name))
        seen[path] = (init_fn, init_args, init_kwargs)
        return param(self, name, init_fn, *init_args, **init_kwargs)

    nn.Module.param = record
    try:
        jax.eval_shape(SFPNet(cfg).init, jax.random.PRNGKey(0), dummy_batch(cfg))
    finally:
        nn.Module.param = param
    return seen


def test_every_host_draw_has_the_distribution_of_its_flax_initializer():
    """The host draw (``init_variables``, NumPy streams, no compilation) against the modules' own
    initializers, parameter by parameter: the two use different random streams (the host one is
    NumPy's by design: ``jax.jit(model.init)`` compiles a sampler per parameter), so the check is
    on distributions. Each parameter's Flax initializer (as its module declares it, so a changed
    initializer in a module fails here) is drawn with 64 other keys (4 to 64 for the largest)
    at the parameter's shape;
    constant leaves (norm scale / shift) must be bit-equal, random ones must lie in the range of
    the Flax draws and pass a two-sample Kolmogorov-Smirnov test (p > 1e-4 for each of the ~130
    parameters; the draws are seeded, so the test is deterministic). A host bound off by a factor
    of 1.05 fails it (checked below on the head's kernel)."""
    from scipy import stats

    inits = _flax_initializers(CFG)
    host = _by_path(init_variables(CFG, 3)["params"])
    assert sorted(inits) == sorted(host)                   # every parameter has its initializer
    keys = jax.random.split(jax.random.PRNGKey(11), 64)
    worst, random_leaves, checked_power = 1.0, 0, False

    def ks_p(x, ref):
        return stats.ks_2samp(x.ravel(), ref.ravel()).pvalue

    # The Flax draws depend only on the initializer (its code and closed-over values), its
    # arguments (shape, dtype) and the keys: parameters that share all three (~60 of the ~130)
    # share one draw. A parameter is drawn with 64 keys, or with fewer (at least 4) where 64
    # would pass 2M values (the large focal kernels: 64 x 790k values made the test's KS tests
    # 20 s). All draws are one compiled program (one vmapped sampler per draw).
    def draw_key(fn, args, kwargs):
        key = (getattr(fn, "__code__", fn), tuple(c.cell_contents for c in getattr(fn, "__closure__", None) or ()),
               args, tuple(sorted(kwargs.items())))
        try:
            hash(key)
        except TypeError:                                                          # not memoizable
            key = id(fn), args
        return key

    unique = {}
    for path, x in host.items():
        fn, args, kwargs = inits[path]
        unique.setdefault(draw_key(fn, args, kwargs), (fn, args, kwargs, min(64, max(4, 2**21 // x.size))))
    samplers = [(lambda k, fn=fn, args=args, kwargs=kwargs: fn(k, *args, **kwargs), n)
                for fn, args, kwargs, n in unique.values()]
    drawn = jax.jit(lambda keys: [jax.vmap(f)(keys[:n]) for f, n in samplers])(keys)
    draws = dict(zip(unique, map(np.asarray, drawn)))

    def flax_draws(fn, args, kwargs):
        return draws[draw_key(fn, args, kwargs)]

    for path, x in host.items():
        fn, args, kwargs = inits[path]
        ref = flax_draws(fn, args, kwargs)                                        # [k, *shape]
        assert ref.shape[1:] == x.shape and ref.dtype == x.dtype, path
        if np.all(ref == ref[:1]):                                                # a constant initializer
            np.testing.assert_array_equal(x, ref[0], err_msg=path)
            continue
        random_leaves += 1
        lo, hi = ref.min(), ref.max()
        # slack 1e-4 of the range: the host max may pass the Flax draws' max by the gap at the
        # end of 64 x size draws (measured: 1e-6 of the range); a 5 % wider bound is far outside
        span = 1e-4 * (hi - lo)
        assert lo - span <= x.min() and x.max() <= hi + span, (path, x.min(), x.max(), lo, hi)
        p = ks_p(x, ref)
        worst = min(worst, p)
        assert p > 1e-4, (path, p)
        if path == "['linear']['dense']['kernel']":
            assert ks_p(x * 1.05, ref) < 1e-4 or (x * 1.05).max() > hi + span    # the test has power
            checked_power = True
    assert random_leaves > 50 and checked_power, random_leaves

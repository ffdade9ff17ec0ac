"""Training-mode parity with the authors' model (issue 16): one step of the training loop's own
loss-and-gradient code on ``official-small/train_step.npz`` (drop path off, cross-entropy =
focal loss at gamma 0) gives the authors' loss, training-mode logits, every parameter's gradient
and every BatchNorm running statistic, each within :func:`sfpnet_jax.official.parity.step_tolerances`."""

import numpy as np
import pytest

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.official import parity
from sfpnet_jax.official.convert import official_shapes


@pytest.fixture(scope="module")
def step_fixture(official_small):
    if not (official_small / parity.TRAIN_STEP_FILE).exists():
        pytest.skip(f"{official_small / parity.TRAIN_STEP_FILE} not found (training-mode reference vectors)")
    return parity.train_step_outputs(official_small), parity.load_train_step(official_small), official_small


@pytest.mark.slow      # the authors' model's gradient (~45 s cold); fast: inference parity (test_model)
def test_train_step_matches_official(step_fixture):
    ours, ref, fixture = step_fixture
    checks = parity.compare_train_step(ours, ref)
    bad = [c for c in checks if not c.ok]
    assert not bad, "\n" + "\n".join(map(str, bad))
    # Every parameter's gradient and every BatchNorm statistic of the model is a line.
    cfg = SFPNetConfig.from_official(parity.load_meta(fixture)["config"])
    shapes = official_shapes(cfg)
    n_grad = sum(1 for k in shapes if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    n_stats = sum(1 for k in shapes if k.endswith(("running_mean", "running_var")))
    kinds = [c.kind for c in checks]
    assert (kinds.count("loss"), kinds.count("logits")) == (1, 1)
    assert (kinds.count("grad"), kinds.count("stats")) == (n_grad, n_stats)
    # The absolute floor decides only for the gradients that are zero up to rounding: the SFP
    # blocks' fc2 biases (a BatchNorm follows them); every other tensor is judged relatively.
    zero = {c.name for c in checks if c.note == parity.ZERO_NOTE}
    assert zero and all(n.endswith(".mlp.fc2.bias") for n in zero), zero


@pytest.mark.parametrize("key, scale", [
    ("loss", 1 + 1e-3),
    ("logits", 1 + 1e-3),
    ("grad.unet.u.u.u.u.focalblk.modulation.focal_layers.0.ctx.weight", 1 + 1e-3),
    ("grad.unet.focalblk.mlp.fc2.bias", 1e-5),                  # zero gradient: absolute floor
    ("stats.unet.blocks.block0.conv_branch.0.running_var", 1 + 1e-3),
])
@pytest.mark.slow      # the authors' model's gradient (~45 s cold); fast: inference parity (test_model)
def test_train_step_check_catches_a_perturbation(step_fixture, key, scale):
    """The rule fails a 1e-3 relative change of one tensor, and an absolute 1e-5 (L2) change of a
    zero-up-to-rounding gradient."""
    ours, ref, _ = step_fixture
    bad = dict(ours)
    if key.endswith("fc2.bias"):
        v = np.zeros_like(ref[key])
        v.flat[0] = scale
        bad[key] = ours[key] + v
    else:
        bad[key] = ours[key] * scale
    failed = [c.name for c in parity.compare_train_step(bad, ref) if not c.ok]
    assert failed == [key]


@pytest.mark.slow      # the authors' model's gradient (~45 s cold); fast: inference parity (test_model)
def test_train_step_check_reports_missing_tensors(step_fixture):
    ours, ref, _ = step_fixture
    key = "grad.linear.weight"
    failed = {c.name: c.note for c in parity.compare_train_step({k: v for k, v in ours.items() if k != key}, ref)
              if not c.ok}
    assert failed == {key: "not in this model"}


# ---- one comparison rule for every check kind ---------------------------------------------------

def test_one_rule_for_eval_and_step_checks():
    ref = np.array([3.0, -4.0])
    # max norm (eval mode): err = max |d|, ref = max |ref|
    c = parity.compare("op", "operator", ref + [0.0, 3.9e-4], ref, parity.Tolerance(1e-4))
    assert (c.norm, c.err, c.ref, c.allowed, c.ok) == ("max", pytest.approx(3.9e-4), 4.0, pytest.approx(4e-4), True)
    assert not parity.compare("op", "operator", ref + [0.0, 4.1e-4], ref, parity.Tolerance(1e-4)).ok
    # L2 (training step): ||ref|| = 5
    c = parity.compare("g", "grad", ref + [3e-4, 3.9e-4], ref, parity.Tolerance(1e-4, 1e-6), "l2", "train")
    assert (c.err, c.ref, c.allowed, c.ok, c.note) == (pytest.approx(np.hypot(3e-4, 3.9e-4)), 5.0,
                                                       pytest.approx(5e-4), True, "")
    assert not parity.compare("g", "grad", ref + [3e-4, 4.1e-4], ref, parity.Tolerance(1e-4, 1e-6), "l2").ok
    # a reference that is zero up to rounding is judged on the absolute floor, and says so
    tiny = np.array([1e-9, 0.0])
    c = parity.compare("g", "grad", tiny + 5e-7, tiny, parity.Tolerance(1e-4, 1e-6), "l2", "train")
    assert c.ok and c.note == parity.ZERO_NOTE and c.allowed == 1e-6
    assert not parity.compare("g", "grad", tiny + 1e-6, tiny, parity.Tolerance(1e-4, 1e-6), "l2").ok
    # without a floor an all-zero reference needs an exact zero
    assert not parity.compare("z", "module", [1e-12], [0.0], parity.Tolerance(1e-4)).ok
    assert parity.compare("z", "module", [0.0], [0.0], parity.Tolerance(1e-4)).ok
    bad = parity.compare("s", "module", np.zeros(3), np.zeros(2), parity.Tolerance(1e-4))
    assert not bad.ok and "shape" in bad.note
    tols = parity.step_tolerances(2e-4, 3e-6)
    assert tols["grad"] == parity.Tolerance(2e-4, 3e-6)
    assert all(tols[k] == parity.Tolerance(2e-4) for k in ("loss", "logits", "stats"))

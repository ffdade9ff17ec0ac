"""The authors' checkpoints without their config: architecture inference from a state_dict, the
inverse mapping (our variables -> their names, layouts and shapes), readable mismatch messages,
the dataset check, and the authors' effective focal dilation (always 1) as the default."""

import io
import json

import numpy as np
import pytest

from sfpnet_jax.model.config import PAPER_CONFIG, SFPNetConfig
from sfpnet_jax.model.sfpnet import param_shapes
from sfpnet_jax.official import parity
from sfpnet_jax.official.config import config_differences, infer_config, resolve_config
from sfpnet_jax.official.convert import SHOWN_PER_KIND, convert_state_dict, export_state_dict, official_shapes
from sfpnet_jax.official.state_dict import CheckpointMismatch, read_state_dict
from sfpnet_jax.sparse.tables import KernelSpec


def fake_state_dict(cfg: SFPNetConfig) -> dict[str, np.ndarray]:
    """The authors' key/shape table of ``cfg`` (from our converter's inverse) as zero-stride
    arrays: nothing is allocated, no torch needed."""
    return {k: np.broadcast_to(np.float32(0), s) for k, s in official_shapes(cfg).items()}


def meta_config(fixture) -> SFPNetConfig:
    return SFPNetConfig.from_official(parity.load_meta(fixture)["config"])


# ---- inference -------------------------------------------------------------------------------

def test_infer_config_recovers_the_fixture_config(official_small):
    assert infer_config(read_state_dict(official_small / "state_dict.npz")) == meta_config(official_small)


def test_infer_config_recovers_the_fixture_config_from_the_pth(official_small, official_pth):
    assert infer_config(read_state_dict(official_pth)) == meta_config(official_small)


def test_official_shapes_are_the_authors_state_dict(official_small):
    """The inverse names every entry of the authors' real state_dict with its exact shape."""
    sd = read_state_dict(official_small / "state_dict.npz")
    assert official_shapes(meta_config(official_small)) == {k: v.shape for k, v in sd.items()}


def test_export_inverts_the_converter(official_small):
    sd = read_state_dict(official_small / "state_dict.npz")
    cfg = meta_config(official_small)
    back = export_state_dict(convert_state_dict(sd, cfg), cfg)
    assert set(back) == set(sd)
    for k, v in sd.items():
        if not k.endswith("num_batches_tracked"):
            np.testing.assert_array_equal(back[k], v, err_msg=k)


def test_infer_config_recovers_the_paper_config(official_small):
    table = official_shapes(PAPER_CONFIG)
    assert table["input_conv.0.weight"] == (32, 3, 3, 3, 9)
    assert table["unet.u.u.u.u.focalblk.modulation.focal_layers.2.ctx.weight"] == (256, 7, 7, 7, 256)
    assert table["linear.weight"] == (14, 32)
    trainable = sum(int(np.prod(s)) for k, s in table.items()
                    if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    assert trainable == parity.load_meta(official_small)["n_params_paper_config"] == 107_535_938
    assert infer_config(fake_state_dict(PAPER_CONFIG)) == PAPER_CONFIG
    # DataParallel's prefix changes nothing
    prefixed = {f"module.{k}": v for k, v in fake_state_dict(PAPER_CONFIG).items()}
    assert infer_config(prefixed) == PAPER_CONFIG


@pytest.mark.parametrize("cfg", [
    # nuScenes-like: 4 input channels, 16 classes, one residual block, SFP blocks at 1 and 3 only
    SFPNetConfig(input_c=4, m=16, classes=16, block_reps=1, layers=(16, 24, 40, 48),
                 unet_layers=(1, 3)),
    # two focal levels, anisotropic base kernels per level, MLP ratio 2, no global gate
    SFPNetConfig(input_c=3, m=8, classes=19, block_reps=3, layers=(8, 16, 16), focal_level=2,
                 focal_r=((5, 1, 1), (3, 1, 1), (3, 1, 1)), focal_th=((3, 1, 1), (5, 1, 1), (3, 1, 1)),
                 focal_h=((1, 1, 1), (3, 1, 1), (5, 1, 1)), mlp_ratio=2.0, global_pool=False,
                 unet_layers=(1, 2, 3)),
    # no SFP block at all, 2 levels
    SFPNetConfig(input_c=5, m=8, classes=3, layers=(8, 12), unet_layers=()),
], ids=["sparse-sfp-levels", "two-focal-levels-anisotropic", "no-sfp-blocks"])
def test_infer_config_recovers_other_configs(cfg):
    assert infer_config(fake_state_dict(cfg)) == cfg


def test_infer_config_rejects_what_is_not_an_sfpnet_state_dict():
    with pytest.raises(CheckpointMismatch, match="no 'input_conv.0.weight'"):
        infer_config({"conv1.weight": np.zeros((3, 3))})
    sd = fake_state_dict(SFPNetConfig(m=8, layers=(8, 16), classes=3))
    del sd["unet.u.blocks.block0.conv_branch.2.weight"]
    with pytest.raises(CheckpointMismatch, match="no 'unet.u.blocks.block0.conv_branch.2.weight'"):
        infer_config(sd)


def test_parity_with_the_inferred_config_alone(official_small, official_pth):
    ckpt = official_pth
    cfg = infer_config(read_state_dict(ckpt))
    checks = parity.check_network(official_small, ckpt, cfg=cfg) + [parity.check_param_count(official_small, cfg)]
    bad = [str(c) for c in checks if not c.ok]
    assert not bad, bad
    assert len(checks) >= 11


# ---- explicit configs win, disagreements reported ----------------------------------------------

def test_explicit_settings_win_and_differences_are_named():
    inferred = infer_config(fake_state_dict(PAPER_CONFIG))
    cfg, diffs = resolve_config(inferred, overrides={"classes": 16, "unet_layers": [1, 2]})
    assert (cfg.classes, cfg.unet_layers) == (16, (1, 2))
    assert diffs == ["classes: checkpoint 14, given 16",
                     "unet_layers: checkpoint [1, 2, 3, 4, 5], given [1, 2]"]
    assert resolve_config(inferred, overrides={"compute_dtype": "bfloat16"})[1] == []
    given = PAPER_CONFIG.replace(focal_r=((5, 1, 1, 1),))
    cfg, diffs = resolve_config(inferred, given)
    assert cfg is given
    assert diffs == [f"focal kernels of level {l}: checkpoint [3x3x3, 5x5x5, 7x7x7], given "
                     "[5x3x3, 7x5x5, 9x7x7]" for l in range(1, 6)]


def test_convert_command_uses_the_inferred_config_and_reports_overrides(official_small, tmp_path, capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("convert_official", parity_script("convert_official"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ckpt = official_small / "state_dict.npz"
    assert mod.main(["--checkpoint", str(ckpt), "--out", str(tmp_path / "a")]) == 0
    written = SFPNetConfig.from_official(json.loads((tmp_path / "a" / "config.json").read_text()))
    assert written == meta_config(official_small)
    capsys.readouterr()
    assert mod.main(["--checkpoint", str(ckpt), "--out", str(tmp_path / "b"), "--set", "classes=16"]) == 2
    err = capsys.readouterr().err
    assert "warning: the given config builds another network than the checkpoint's" in err
    assert "classes: checkpoint 14, given 16" in err
    assert "2 shape mismatch(es): linear.weight: checkpoint (14, 8), model expects (16, 8)" in err


def parity_script(name: str):
    import pathlib

    return pathlib.Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"


# ---- the dataset check -------------------------------------------------------------------------

def test_wrong_dataset_is_one_line(official_pth, tmp_path):
    from experiments import evaluate
    from sfpnet_jax.cli import run

    ckpt = official_pth
    err = io.StringIO()
    rc = run(lambda: evaluate.main(["--official", str(ckpt), "--dataset", "nuscenes",
                                    "--data_root", str(tmp_path)]), stderr=err)
    assert rc == 2
    assert err.getvalue() == (f"error: {ckpt}: checkpoint has 14 classes and 3 input channels; "
                              "nuscenes has 16 and 4 (choose the --dataset it was trained on)\n")


def test_official_checkpoint_loads_for_its_dataset_without_a_config(official_small, official_pth):
    from experiments import common

    config = common.load_config("smid")
    assert config.model.m != 8             # the dataset config's widths are the paper's
    _, model_cfg, variables = common.load_variables(
        official=str(official_pth), config=config)
    assert config_differences(meta_config(official_small), model_cfg) == []
    assert variables["params"]["linear"]["dense"]["kernel"].shape == (8, 14)


def test_explicit_model_override_wins_over_the_checkpoint(official_small, capsys):
    from experiments import common

    fv = common.parse_command_line(["--dataset=smid", "--config.model.unet_layers=(1, 2)"],
                                   common.define_model_source_flags, default_config=common.dataset_config_name)
    config = fv.config
    assert common.config_overrides(fv) == {"model.unet_layers": (1, 2)}
    with pytest.raises(CheckpointMismatch, match="78 unknown key"):
        common.load_variables(official=str(official_small / "state_dict.npz"), config=config,
                              explicit_model_fields=["unet_layers"])
    assert "unet_layers: checkpoint [1, 2, 3, 4, 5], given [1, 2]" in capsys.readouterr().err


# ---- readable mismatch messages ------------------------------------------------------------------

def test_mismatch_message_is_short_and_names_the_full_list(official_small, tmp_path):
    sd = read_state_dict(official_small / "state_dict.npz")
    del sd["unet.blocks.block1.conv_branch.5.weight"]
    cfg = meta_config(official_small).replace(unet_layers=(1, 2), classes=16)
    with pytest.raises(CheckpointMismatch) as info:
        convert_state_dict(sd, cfg, report_dir=tmp_path)
    e = info.value
    msg = str(e)
    lines = msg.splitlines()
    assert lines[0] == ("checkpoint does not match the model config: 78 unknown, 1 missing, "
                        f"2 mis-shaped key(s); full list in {e.report}")
    assert "unet_layers: checkpoint [1, 2, 3, 4, 5], given [1, 2]" in lines[1]
    assert "classes: checkpoint 14, given 16" in lines[1]
    assert len(lines) == 5 and len(msg) < 3000
    assert lines[2].count("unet.u.u.") == SHOWN_PER_KIND and "... and 73 more" in lines[2]
    assert ("1 model variable(s) missing from the checkpoint: unet.blocks.block1.conv_branch.5.weight "
            "(ours unet/blocks/block1/conv2/kernel) (8, 3, 3, 3, 8)") in lines[3]
    assert "linear.weight: checkpoint (14, 8), model expects (16, 8)" in lines[4]
    assert e.report.parent == tmp_path
    full = e.report.read_text()
    assert len(e.unknown) == 78
    for entry in e.unknown + e.missing + e.mismatched:
        assert f"  {entry}\n" in full


def test_a_mismatch_against_the_paper_config_is_short(official_small, tmp_path):
    """The new user's case of the issue: the dataset default (paper widths) vs a small checkpoint."""
    sd = read_state_dict(official_small / "state_dict.npz")
    with pytest.raises(CheckpointMismatch) as info:
        convert_state_dict(sd, PAPER_CONFIG, report_dir=tmp_path)
    msg = str(info.value)
    assert len(msg) < 2500 and len(msg.splitlines()) <= 5
    assert "m: checkpoint 8, given 32" in msg
    assert len(info.value.report.read_text()) > 10 * len(msg)


# ---- focal dilation: the authors' effective network by default ------------------------------------

DILATED = dict(focal_r=((3, 2, 2, 2),), focal_th=((3, 2, 3, 1),), focal_h=((3, 1, 2, 2),))
PLAIN = dict(focal_r=((3, 1, 1, 1),), focal_th=((3, 1, 1, 1),), focal_h=((3, 1, 1, 1),))


def test_focal_entries_do_not_dilate_by_default():
    small = dict(m=8, layers=(8, 12, 16))
    a, b = SFPNetConfig(**small, **DILATED), SFPNetConfig(**small, **PLAIN)
    for lvl in range(3):
        assert a.focal_kernels(lvl) == b.focal_kernels(lvl) == (
            KernelSpec((3, 3, 3)), KernelSpec((5, 5, 5)), KernelSpec((7, 7, 7)))
    assert a.kernels_per_level() == b.kernels_per_level()
    assert param_shapes(a) == param_shapes(b)
    assert config_differences(a, b) == []
    assert config_differences(a.replace(unet_layers=(1, 2, 3)), b.replace(unet_layers=(3, 2, 1, 4))) == []
    # the authors' constructor arguments never turn it on
    official = {"input_c": 3, "m": 8, "classes": 14, "block_reps": 2, "layers": [8, 12, 16],
                "focal_r": [[3, 2, 2, 2]] * 3, "focal_th": [[3, 2, 2, 2]] * 3,
                "focal_h": [[3, 2, 2, 2]] * 3, "drop_path_rate": 0.3, "unet_layers": [1, 2, 3]}
    cfg = SFPNetConfig.from_official(official)
    assert not cfg.focal_dilation
    assert all(s.dilation == (1, 1, 1) for s in cfg.focal_kernels(0))


def test_focal_dilation_is_an_explicit_option():
    small = dict(m=8, layers=(8, 12, 16))
    a = SFPNetConfig(**small, **DILATED, focal_dilation=True)
    b = SFPNetConfig(**small, **PLAIN, focal_dilation=True)
    assert [s.dilation for s in a.focal_kernels(0)] == [(2, 2, 1), (2, 3, 2), (2, 1, 2)]
    assert [s.size for s in a.focal_kernels(0)] == [(3, 3, 3), (5, 5, 5), (7, 7, 7)]
    assert a.kernels_per_level() != b.kernels_per_level()
    assert b.kernels_per_level() == SFPNetConfig(**small, **PLAIN).kernels_per_level()
    diffs = config_differences(SFPNetConfig(**small, **DILATED), a)
    assert len(diffs) == 3 and "dil 2x2x1" in diffs[0]


# ---- the key mapping: every key spelled exactly as the authors' module tree --------------------

def test_official_keys_round_trip_through_the_model_structure(official_small):
    from sfpnet_jax.official.convert import official_name, parse_official_key

    sd = read_state_dict(official_small / "state_dict.npz")
    for key in sd:
        v = parse_official_key(key)
        assert (v is None) == key.endswith("num_batches_tracked")
        if v is not None:
            assert official_name(v) == key


@pytest.mark.parametrize("bad", ["linear.0", "linear.weight.extra", "unet.blocks.block0.conv_branch.0.weight.bias",
                                 "unet.focalblk.modulation.focal_layers.0.ctx.0", "unet.blocks.0.conv_branch.0.bias",
                                 "unet.blocks.block00.conv_branch.2.weight", "unet.conv.1.weight",
                                 "input_conv.weight", "unet.focalblk.fc1.weight"])
def test_malformed_keys_are_unknown(official_small, bad, tmp_path):
    """A key that only resembles one of the authors' (a loose reading once loaded ``linear.0``
    as the classifier's bias) is an unknown key."""
    sd = read_state_dict(official_small / "state_dict.npz")
    cfg = meta_config(official_small)
    value = sd["linear.bias"]
    with pytest.raises(CheckpointMismatch, match=r"1 unknown key\(s\): " + bad.replace(".", r"\.")) as info:
        convert_state_dict(dict(sd, **{bad: value}), cfg, report_dir=tmp_path)
    assert info.value.unknown == [f"{bad} {value.shape}"] and not info.value.missing


def test_conversion_needs_only_the_model_and_the_engine():
    """Layering: reading, config inference and conversion import neither the training loop nor
    the data pipeline (the parity module does: it checks the training step)."""
    import subprocess
    import sys

    code = ("import sys, sfpnet_jax.official.convert, sfpnet_jax.model.structure; "
            "print(sorted(m for m in sys.modules if m.startswith(('sfpnet_jax.train', 'sfpnet_jax.data'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"

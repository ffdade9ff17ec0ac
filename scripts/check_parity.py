"""Check this implementation against a folder of reference vectors made with the authors' model.

    python scripts/check_parity.py --fixture ../shared/reference/official-small [--checkpoint FILE.pth]

Loads DIR/state_dict.npz (or --checkpoint, e.g. the module.-prefixed .pth), builds the model
with the config inferred from that checkpoint's keys and shapes (an explicit --config FILE and/or
--set FIELD=VALUE wins; where the config used builds another network than the checkpoint's or
than DIR/meta.json's, that is reported), checks DIR/operators.npz and DIR/network.npz, prints the
maximum absolute and relative error per operator and module and the parameter count, and exits
non-zero on any mismatch.

Where DIR/train_step.npz exists it also checks one training-mode step (the training loop's own
loss-and-gradient step, drop path off, cross-entropy = focal loss at gamma 0, the fixture's
labels): the loss, the training-mode logits, every parameter's gradient (in the authors' names
and layouts) and every BatchNorm running statistic after the step, one line each. Rule per
tensor: relative L2 error <= --step-rtol; a gradient whose reference L2 norm is below
--grad-atol (zero up to rounding) passes when its L2 error is below --grad-atol.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax

from sfpnet_jax import parity
from sfpnet_jax.cli import UsageError
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.official import (config_differences, config_from_json, infer_config,
                                       parse_overrides, read_state_dict, resolve_config)


def resolve(args) -> SFPNetConfig:
    """The checkpoint's inferred config unless --config/--set say otherwise; differences from the
    checkpoint and from meta.json are printed."""
    ckpt = args.checkpoint or args.fixture / "state_dict.npz"
    inferred = infer_config(read_state_dict(ckpt))
    given = config_from_json(args.config) if args.config else None
    cfg, diffs = resolve_config(inferred, given, parse_overrides(args.set or []))
    source = "given" if given is not None or args.set else f"inferred from {ckpt.name}"
    if diffs:
        print("warning: the given config builds another network than the checkpoint's: "
              + "; ".join(diffs), file=sys.stderr)
    meta = parity.load_meta(args.fixture)
    if "config" not in meta:      # the checkpoint alone defines the network
        print(f"config: {source}; meta.json has no config to compare with")
        return cfg
    vs_meta = config_differences(SFPNetConfig.from_official(meta["config"]), cfg, labels=("meta.json", "used"))
    print(f"config: {source}; " + ("same network as meta.json" if not vs_meta else
                                   "differs from meta.json: " + "; ".join(vs_meta)))
    return cfg


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fixture", required=True, type=pathlib.Path)
    ap.add_argument("--checkpoint", type=pathlib.Path, default=None,
                    help="official state_dict (.npz or .pth); default DIR/state_dict.npz")
    ap.add_argument("--config", type=pathlib.Path, default=None,
                    help="JSON with the official constructor arguments (or a meta.json); default: "
                         "inferred from the checkpoint")
    ap.add_argument("--set", nargs="*", help="override config fields, e.g. classes=16")
    ap.add_argument("--rtol", type=float, default=1e-4, help="max error relative to the largest |value|")
    ap.add_argument("--step-rtol", type=float, default=parity.StepTolerance.rtol,
                    help="training-mode step: max relative L2 error per tensor")
    ap.add_argument("--grad-atol", type=float, default=parity.StepTolerance.grad_atol,
                    help="training-mode step: absolute L2 floor for gradients that are zero up to rounding")
    args = ap.parse_args(argv)
    jax.config.update("jax_default_matmul_precision", "highest")
    if not (args.fixture / "meta.json").exists():
        raise UsageError(f"--fixture {args.fixture}: no meta.json (not a reference fixture folder)")
    cfg = resolve(args)
    checks = [parity.check_param_count(args.fixture, cfg)] if "n_params" in parity.load_meta(args.fixture) else []
    if (args.fixture / "operators.npz").exists():
        checks += parity.check_operators(args.fixture, args.rtol)
    if (args.fixture / "network.npz").exists():
        checks += parity.check_network(args.fixture, args.checkpoint, args.rtol, cfg)
    print(f"{'check':32s} {'max abs err':>12s} {'max rel err':>12s}  result")
    for c in checks:
        res = "ok" if c.ok else "MISMATCH"
        print(f"{c.name:32s} {c.max_abs:12.3e} {c.max_rel:12.3e}  {res} {c.note}")
    bad = [c.name for c in checks if not c.ok]
    print(f"\n{len(checks) - len(bad)}/{len(checks)} checks within rtol={args.rtol:g}"
          + (f"; mismatches: {', '.join(bad)}" if bad else ""))
    if (args.fixture / parity.TRAIN_STEP_FILE).exists():
        tol = parity.StepTolerance(rtol=args.step_rtol, grad_atol=args.grad_atol)
        steps = parity.check_train_step(args.fixture, args.checkpoint, cfg, tol)
        print("\n" + parity.format_step_table(steps) + "\n\n" + parity.summarize_step_checks(steps))
        step_bad = [c.name for c in steps if not c.ok]
        print(f"\n{len(steps) - len(step_bad)}/{len(steps)} training-mode checks within "
              f"step-rtol={tol.rtol:g} (zero gradients: grad-atol={tol.grad_atol:g})"
              + (f"; mismatches: {', '.join(step_bad)}" if step_bad else ""))
        bad += step_bad
    return 1 if bad else 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

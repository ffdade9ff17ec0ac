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

from sfpnet_jax.cli import UsageError, parse_overrides
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.official import parity
from sfpnet_jax.official.config import config_differences, config_from_json, infer_config, resolve_config
from sfpnet_jax.official.parity import Check
from sfpnet_jax.official.state_dict import read_state_dict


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


def format_table(checks: list[Check], title: str) -> str:
    """One line per check: its norm, relative and absolute error, reference norm, the allowed
    error and the result."""
    width = max([len(title)] + [len(c.name) for c in checks])
    lines = [f"{title:{width}s} {'norm':>4s} {'rel err':>10s} {'err':>10s} {'|ref|':>10s} "
             f"{'allowed':>10s}  result"]
    for c in checks:
        lines.append(f"{c.name:{width}s} {c.norm:>4s} {c.rel:10.2e} {c.err:10.2e} {c.ref:10.2e} "
                     f"{c.allowed:10.2e}  {'ok' if c.ok else 'MISMATCH'}{' ' + c.note if c.note else ''}")
    return "\n".join(lines)


def summarize(checks: list[Check]) -> str:
    """Per kind: lines, failures and the worst relative error (checks on the absolute floor
    apart, reported on their own)."""
    lines = [f"{'kind':8s} {'lines':>6s} {'failed':>6s} {'worst rel':>10s}  worst line"]
    for kind in dict.fromkeys(c.kind for c in checks):
        cs = [c for c in checks if c.kind == kind]
        rel = [c for c in cs if c.note != parity.ZERO_NOTE] or cs
        worst = max(rel, key=lambda c: c.rel)
        zero = [c for c in cs if c.note == parity.ZERO_NOTE]
        extra = (f"; {len(zero)} zero up to rounding, on the abs floor (max {zero[0].norm} err "
                 f"{max(c.err for c in zero):.1e})" if zero else "")
        lines.append(f"{kind:8s} {len(cs):6d} {sum(not c.ok for c in cs):6d} {worst.rel:10.2e}  "
                     f"{worst.name}{extra}")
    return "\n".join(lines)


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
    ap.add_argument("--step-rtol", type=float, default=parity.STEP_RTOL,
                    help="training-mode step: max relative L2 error per tensor")
    ap.add_argument("--grad-atol", type=float, default=parity.GRAD_ATOL,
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
    print(format_table(checks, "eval-mode check"))
    bad = [c.name for c in checks if not c.ok]
    print(f"\n{len(checks) - len(bad)}/{len(checks)} checks within rtol={args.rtol:g} (max norm; "
          "n_params exact)" + (f"; mismatches: {', '.join(bad)}" if bad else ""))
    if (args.fixture / parity.TRAIN_STEP_FILE).exists():
        tols = parity.step_tolerances(args.step_rtol, args.grad_atol)
        steps = parity.check_train_step(args.fixture, args.checkpoint, cfg, tols)
        print("\n" + format_table(steps, "training-mode check") + "\n\n" + summarize(steps))
        step_bad = [c.name for c in steps if not c.ok]
        print(f"\n{len(steps) - len(step_bad)}/{len(steps)} training-mode checks within "
              f"step-rtol={args.step_rtol:g} (L2; zero gradients: grad-atol={args.grad_atol:g})"
              + (f"; mismatches: {', '.join(step_bad)}" if step_bad else ""))
        bad += step_bad
    return 1 if bad else 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

"""Check this implementation against a folder of reference vectors made with the authors' model.

    python scripts/check_parity.py --fixture ../shared/reference/official-small [--checkpoint FILE.pth]

Builds the model from DIR/meta.json's config, loads DIR/state_dict.npz (or --checkpoint, e.g.
the module.-prefixed .pth), checks DIR/operators.npz and DIR/network.npz, prints the maximum
absolute and relative error per operator and module and the parameter count, and exits non-zero
on any mismatch.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax

from sfpnet_jax import parity


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fixture", required=True, type=pathlib.Path)
    ap.add_argument("--checkpoint", type=pathlib.Path, default=None,
                    help="official state_dict (.npz or .pth); default DIR/state_dict.npz")
    ap.add_argument("--rtol", type=float, default=1e-4, help="max error relative to the largest |value|")
    args = ap.parse_args(argv)
    jax.config.update("jax_default_matmul_precision", "highest")
    if not (args.fixture / "meta.json").exists():
        print(f"error: {args.fixture} has no meta.json (not a reference fixture folder)", file=sys.stderr)
        return 2
    checks = [parity.check_param_count(args.fixture)]
    if (args.fixture / "operators.npz").exists():
        checks += parity.check_operators(args.fixture, args.rtol)
    if (args.fixture / "network.npz").exists():
        checks += parity.check_network(args.fixture, args.checkpoint, args.rtol)
    print(f"{'check':32s} {'max abs err':>12s} {'max rel err':>12s}  result")
    for c in checks:
        res = "ok" if c.ok else "MISMATCH"
        print(f"{c.name:32s} {c.max_abs:12.3e} {c.max_rel:12.3e}  {res} {c.note}")
    bad = [c.name for c in checks if not c.ok]
    print(f"\n{len(checks) - len(bad)}/{len(checks)} checks within rtol={args.rtol:g}"
          + (f"; mismatches: {', '.join(bad)}" if bad else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

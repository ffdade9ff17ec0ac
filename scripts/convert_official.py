"""Convert the authors' SFPNet checkpoint into Flax variables (an orbax checkpoint).

    python scripts/convert_official.py --checkpoint model_best.pth --out converted/
        [--config meta.json] [--set classes=16 ...]

Reads a raw ``state_dict`` saved with ``torch.save`` (keys prefixed ``module.`` by DataParallel;
needs the ``torch`` extra) or an ``.npz`` with the same names. The architecture (widths, levels,
block counts, classes, input channels, focal kernels, SFP-block levels) is inferred from the
checkpoint's keys and shapes; an explicit ``--config`` and/or ``--set`` wins, and where it builds
a different network than the checkpoint's that is reported. Strict: unknown keys, missing keys
and shape mismatches are an error (a summary, the first few of each, the full list in a file).
Writes ``OUT/variables`` (orbax) and ``OUT/config.json``; load them with
``sfpnet_jax.train.checkpoint.load_converted(OUT)``.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from sfpnet_jax.cli import parse_overrides
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import count_params
from sfpnet_jax.official.config import config_from_json, infer_config, resolve_config
from sfpnet_jax.official.convert import convert_state_dict
from sfpnet_jax.official.state_dict import CheckpointMismatch, read_state_dict
from sfpnet_jax.train.checkpoint import save_converted


def resolve(args, state_dict) -> SFPNetConfig:
    """The inferred config, unless ``--config`` / ``--set`` say otherwise (differences reported)."""
    inferred = infer_config(state_dict)
    given = config_from_json(args.config) if args.config else None
    cfg, diffs = resolve_config(inferred, given, parse_overrides(args.set or []))
    if diffs:
        print("warning: the given config builds another network than the checkpoint's (inferred "
              "from its keys and shapes): " + "; ".join(diffs), file=sys.stderr)
    return cfg


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, type=pathlib.Path)
    ap.add_argument("--out", required=True, type=pathlib.Path)
    ap.add_argument("--config", help="JSON with the official constructor arguments (or a meta.json); "
                                     "default: inferred from the checkpoint")
    ap.add_argument("--set", nargs="*", help="override config fields, e.g. classes=16 input_c=4")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    try:
        sd = read_state_dict(args.checkpoint)
        cfg = resolve(args, sd)
        variables = convert_state_dict(sd, cfg)
    except CheckpointMismatch as e:
        print(f"error: {e.with_prefix(f'{args.checkpoint}: ')}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = save_converted(args.out, cfg, variables, overwrite=args.overwrite)
    print(f"converted {args.checkpoint} -> {out} ({count_params(cfg):,} parameters; m={cfg.m}, "
          f"layers={list(cfg.layers)}, classes={cfg.classes}, input_c={cfg.input_c}, "
          f"SFP blocks at levels {list(cfg.unet_layers)})")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

"""Convert the authors' SFPNet checkpoint into Flax variables (an orbax checkpoint).

    python scripts/convert_official.py --checkpoint model_best.pth --out converted/ [--config meta.json | --preset paper] [--set classes=16 ...]

Reads a raw ``state_dict`` saved with ``torch.save`` (keys prefixed ``module.`` by DataParallel;
needs the ``torch`` extra) or an ``.npz`` with the same names. Strict: unknown keys, missing
keys and shape mismatches are an error that lists them. Writes ``OUT/variables`` (orbax) and
``OUT/config.json``; load them with ``sfpnet_jax.model.official.load_converted(OUT)``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from sfpnet_jax.model.config import PAPER_CONFIG, SFPNetConfig
from sfpnet_jax.model.official import CheckpointMismatch, load_official, save_converted
from sfpnet_jax.model.sfpnet import count_params


def parse_config(args) -> SFPNetConfig:
    if args.config:
        d = json.loads(pathlib.Path(args.config).read_text())
        cfg = SFPNetConfig.from_official(d.get("config", d))
    else:
        cfg = PAPER_CONFIG
    for item in args.set or []:
        key, _, value = item.partition("=")
        cfg = cfg.replace(**{key: json.loads(value)})
    return SFPNetConfig.from_official(__import__("dataclasses").asdict(cfg))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, type=pathlib.Path)
    ap.add_argument("--out", required=True, type=pathlib.Path)
    ap.add_argument("--config", help="JSON with the official constructor arguments (or a meta.json)")
    ap.add_argument("--set", nargs="*", help="override config fields, e.g. classes=16 input_c=4")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    cfg = parse_config(args)
    try:
        variables = load_official(args.checkpoint, cfg)
    except (CheckpointMismatch, FileNotFoundError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    out = save_converted(args.out, cfg, variables, overwrite=args.overwrite)
    print(f"converted {args.checkpoint} -> {out} ({count_params(cfg):,} parameters)")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

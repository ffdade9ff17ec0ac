"""Parameter counts of SFPNet per U-Net level and module type, without allocating weights.

    python scripts/model_summary.py                      # the paper configuration
    python scripts/model_summary.py --config meta.json   # any official-style config
    python scripts/model_summary.py --set m=16 "layers=[16,32,64,128,128]"
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys

from flax import traverse_util

from sfpnet_jax.cli import UsageError, parse_overrides
from sfpnet_jax.model import structure
from sfpnet_jax.model.config import PAPER_CONFIG, SFPNetConfig
from sfpnet_jax.model.sfpnet import param_shapes
from sfpnet_jax.official.config import config_from_json

MODULE_TYPES = {structure.INPUT_CONV: "input conv", structure.OUTPUT_LAYER: "head",
                structure.LINEAR: "head", structure.BLOCKS: "residual (encoder)",
                structure.BLOCKS_TAIL: "residual (decoder)", structure.DOWN_PATH: "down (stride-2)",
                structure.UP_PATH: "up (inverse)"}
SFP_PART_NAMES = {structure.SFPM: "SFPM", "mlp": "MLP", "norm": "norms"}


def module_type(v: structure.VariablePath) -> str:
    """The table row of a variable: its module, or, in an SFP block, its part."""
    if v.module == structure.FOCALBLK:
        return "SFP block: " + SFP_PART_NAMES[v.part]
    return MODULE_TYPES[v.module]


def level_of(v: structure.VariablePath) -> str:
    """1-based U-Net level, ``-`` for the input conv and the head."""
    return str(v.unet_level) if v.in_unet else "-"


def summarize(cfg: SFPNetConfig) -> tuple[dict, dict, int]:
    flat = traverse_util.flatten_dict(param_shapes(cfg))
    by_level, by_type = collections.Counter(), collections.Counter()
    for path, s in flat.items():
        v = structure.parse(path, "params")
        n = 1
        for d in s.shape:
            n *= int(d)
        by_level[level_of(v)] += n
        by_type[module_type(v)] += n
    return dict(by_level), dict(by_type), sum(by_level.values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", help="JSON with official constructor arguments (or a meta.json)")
    ap.add_argument("--set", nargs="*", help="override fields, e.g. m=16 'layers=[16,32,48,64,64]'")
    args = ap.parse_args(argv)
    cfg = config_from_json(args.config) if args.config else PAPER_CONFIG
    if args.set:
        overrides = parse_overrides(args.set)
        try:
            cfg = SFPNetConfig.from_official({**dataclasses.asdict(cfg), **overrides})
        except (TypeError, ValueError) as e:
            raise UsageError(f"--set {' '.join(args.set)}: {e}") from None
    by_level, by_type, total = summarize(cfg)
    print(f"SFPNet m={cfg.m} layers={list(cfg.layers)} focal_level={cfg.focal_level} "
          f"classes={cfg.classes} input_c={cfg.input_c} unet_layers={list(cfg.unet_layers)}")
    print(f"\n{'U-Net level':14s} {'parameters':>14s}")
    for k in sorted(by_level, key=lambda x: (x == "-", x)):
        print(f"{('head/input' if k == '-' else k):14s} {by_level[k]:14,d}")
    print(f"\n{'module type':26s} {'parameters':>14s}")
    for k, v in sorted(by_type.items(), key=lambda kv: -kv[1]):
        print(f"{k:26s} {v:14,d}")
    print(f"\n{'total':26s} {total:14,d}")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

"""Parameter counts of SFPNet per U-Net level and module type, without allocating weights.

    python scripts/model_summary.py                      # the paper configuration
    python scripts/model_summary.py --config meta.json   # any official-style config
    python scripts/model_summary.py --set m=16 "layers=[16,32,64,128,128]"
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import pathlib
import sys

from flax import traverse_util

from sfpnet_jax.model.config import PAPER_CONFIG, SFPNetConfig
from sfpnet_jax.model.sfpnet import param_shapes


def module_type(path: tuple[str, ...]) -> str:
    if path[0] in ("input_conv",):
        return "input conv"
    if path[0] in ("output_layer", "linear"):
        return "head"
    for p in path:
        if p == "focalblk":
            sub = path[path.index(p) + 1]
            return "SFP block: " + ("SFPM" if sub == "modulation" else "MLP" if sub.startswith("fc") else "norms")
    last = [p for p in path if p != "u"][1]
    return {"blocks": "residual (encoder)", "blocks_tail": "residual (decoder)",
            "conv": "down (stride-2)", "deconv": "up (inverse)"}.get(last, last)


def level_of(path: tuple[str, ...]) -> str:
    if path[0] != "unet":
        return "-"
    return str(1 + sum(1 for p in path if p == "u"))


def summarize(cfg: SFPNetConfig) -> tuple[dict, dict, int]:
    flat = traverse_util.flatten_dict(param_shapes(cfg))
    by_level, by_type = collections.Counter(), collections.Counter()
    for path, s in flat.items():
        n = 1
        for d in s.shape:
            n *= int(d)
        by_level[level_of(path)] += n
        by_type[module_type(path)] += n
    return dict(by_level), dict(by_type), sum(by_level.values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", help="JSON with official constructor arguments (or a meta.json)")
    ap.add_argument("--set", nargs="*", help="override fields, e.g. m=16 'layers=[16,32,48,64,64]'")
    args = ap.parse_args(argv)
    cfg = PAPER_CONFIG
    if args.config:
        d = json.loads(pathlib.Path(args.config).read_text())
        cfg = SFPNetConfig.from_official(d.get("config", d))
    if args.set:
        d = dataclasses.asdict(cfg)
        for item in args.set:
            k, _, v = item.partition("=")
            d[k] = json.loads(v)
        cfg = SFPNetConfig.from_official(d)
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

"""Evaluate SFPNet per point (through the voxelizer's inverse index), as the authors report,
with optional test-time augmentation (votes average the softmax).

    python -m experiments.evaluate --workdir=W [--checkpoint=PATH | --official=FILE.pth] [--tta=4]
           [--dataset=NAME --data_root=DIR] [--split=val] [--out=JSON]

Prints the per-class IoU table in the layout of the paper's tables and writes JSON. The
evaluation (on device, confusion matrix reduced there) is :mod:`sfpnet_jax.train.evaluator`.
"""

from __future__ import annotations

import json
import pathlib

from absl import flags

from experiments import common
from sfpnet_jax.data import SkipLog
from sfpnet_jax.train.evaluator import evaluate
from sfpnet_jax.train.metrics import metrics_to_json


def define_flags(fv: flags.FlagValues) -> None:
    common.define_model_source_flags(fv)
    flags.DEFINE_string("split", None, "default: the config's val split", flag_values=fv)
    flags.DEFINE_string("out", None, "JSON path (default WORKDIR/eval_<split>_tta<N>.json)", flag_values=fv)


def main(argv=None) -> int:
    args = common.parse_command_line(argv, define_flags, doc=__doc__, default_config=common.dataset_config_name)
    config, model_cfg, variables = common.model_and_config_from_flags(args)
    split = args.split or config.val_split
    dataset = common.make_dataset(config, split)
    result = evaluate(config, model_cfg, variables, dataset, votes=args.tta, max_frames=args.max_frames)
    print(result["table"])
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.workdir or ".") / f"eval_{split}_tta{args.tta}.json"
    payload = metrics_to_json(result, dataset.info.class_names)
    payload.update({"split": split, "votes": args.tta, "frames": result["frames"],
                    "confusion": result["confusion"].tolist(), "dataset": config.dataset,
                    "skipped_frames": [{"path": p, "reason": r} for p, r in result["skipped_frames"]]})
    out.write_text(json.dumps(payload, indent=1))
    print(f"wrote {out}")
    print(SkipLog(result["skipped_frames"]).summary())
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

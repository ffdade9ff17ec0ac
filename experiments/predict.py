"""Per-point predictions for benchmark servers, in each dataset's native submission format.

    python -m experiments.predict --workdir=W [--checkpoint=PATH | --official=FILE.pth]
           --dataset=NAME --data_root=DIR --split=test --out DIR [--tta=4]

* SemanticKITTI / S.MID / synthetic: ``OUT/sequences/NN/predictions/XXXXXX.label`` (uint32 raw
  ids through the inverse learning map).
* nuScenes-lidarseg: ``OUT/lidarseg/<split>/<sample_data token>_lidarseg.bin`` (uint8 class
  index 1..16) and ``OUT/<split>/submission.json`` (the challenge's meta block).
"""

from __future__ import annotations

import json
import pathlib

from absl import flags

import numpy as np

from experiments import common
from sfpnet_jax.train.evaluator import predict_frames


def write_nuscenes(out: pathlib.Path, split: str, frame_id: str, labels: np.ndarray) -> pathlib.Path:
    token = frame_id.split("/")[-1]
    path = out / "lidarseg" / split / f"{token}_lidarseg.bin"
    path.parent.mkdir(parents=True, exist_ok=True)
    (labels.astype(np.uint8) + 1).tofile(path)          # the challenge's 16 classes are 1..16
    return path


def define_flags(fv: flags.FlagValues) -> None:
    common.define_model_source_flags(fv)
    flags.DEFINE_string("split", "test", "the split to predict", flag_values=fv)
    flags.DEFINE_string("out", None, "output folder", required=True, flag_values=fv)


def main(argv=None) -> int:
    args = common.parse_command_line(argv, define_flags, doc=__doc__, default_config=common.dataset_config_name)
    config, model_cfg, variables = common.model_and_config_from_flags(args)
    dataset = common.make_dataset(config, args.split)
    out = pathlib.Path(args.out)
    n = 0
    for i, probs in predict_frames(config, model_cfg, variables, dataset, votes=args.tta,
                                   max_frames=args.max_frames):
        labels = probs.argmax(-1)
        frame_id = dataset.frame_ids[i]
        if config.dataset == "nuscenes":
            write_nuscenes(out, args.split, frame_id, labels)
        else:
            dataset.write_prediction(str(out), frame_id, labels)
        n += 1
    if config.dataset == "nuscenes":
        meta = {"meta": {"use_camera": False, "use_lidar": True, "use_radar": False,
                         "use_map": False, "use_external": False}}
        (out / args.split).mkdir(parents=True, exist_ok=True)
        (out / args.split / "submission.json").write_text(json.dumps(meta, indent=1))
    print(f"wrote predictions for {n} frames under {out}")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

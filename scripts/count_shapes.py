"""How many distinct padded shapes (= XLA compilations of the training step) a dataset produces.

    python scripts/count_shapes.py [--dataset=synthetic] [--data_root=DIR] [--split=train]
                                   [--epochs=1] [--config.field=value ...]

Builds the training batches of the given epochs exactly as training does (augmentation,
voxelization, rulebooks, capacity ladder) and counts distinct shape signatures, raw (each batch
at its own bucket) and after the ShapeStabilizer that training applies.
"""

from __future__ import annotations

import itertools

from absl import flags

from experiments import common
from sfpnet_jax.data import pipeline as input_pipeline
from sfpnet_jax.sparse.batch import ShapeStabilizer, count_shapes


def main(argv=None) -> int:
    def define(fv):
        flags.DEFINE_string("dataset", "synthetic", "selects experiments/configs/<dataset>.py", flag_values=fv)
        flags.DEFINE_string("data_root", None, "the dataset's root folder", flag_values=fv)
        flags.DEFINE_string("split", "train", "the split", flag_values=fv)
        flags.DEFINE_integer("epochs", 1, "epochs of batches", flag_values=fv)

    args = common.parse_command_line(argv, define, doc=__doc__,
                                     default_config=lambda f: common.config_file(f.dataset))
    config = args.config
    if args.data_root:
        config.data_root = args.data_root
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    ds = common.make_dataset(config, args.split)
    steps = args.epochs * input_pipeline.steps_per_epoch(len(ds), config.batch_size)
    raw = list(itertools.islice(input_pipeline.train_batches(ds, config, model_cfg, 1, 0), steps))
    stab = ShapeStabilizer(info.ignore_label)
    stabilized = list(stab.stabilized(raw, warmup=min(int(config.shape_warmup_batches), steps)))
    print(f"{config.dataset} {args.split}: {len(ds)} frames, batch {config.batch_size}, {steps} batches")
    print(f"distinct shapes, each batch at its own capacity bucket: {len(count_shapes(raw))}")
    print(f"distinct shapes after ShapeStabilizer (training):        {len(count_shapes(stabilized))}")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

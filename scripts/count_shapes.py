"""How many distinct padded shapes (= XLA compilations of the training step) a dataset produces.

    python scripts/count_shapes.py [--dataset=synthetic] [--data_root=DIR] [--split=train]
                                   [--epochs=1] [--config.field=value ...]

Builds the training batches of the given epochs exactly as training does (augmentation,
voxelization, rulebooks, capacity ladder) and counts distinct shape signatures, raw (each batch
at its own bucket) and after the ShapeStabilizer that training applies.
"""

from __future__ import annotations

import argparse
import itertools
import sys

from experiments import common, input_pipeline
from sfpnet_jax.sparse.batch import ShapeStabilizer, count_shapes


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    rest, overrides = common.split_config_args(argv)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--data_root", default=None)
    ap.add_argument("--split", default="train")
    ap.add_argument("--epochs", type=int, default=1)
    args = ap.parse_args(rest)
    config = common.load_config(args.dataset)
    common.apply_overrides(config, overrides)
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
    from sfpnet_jax.cli import run

    sys.exit(run(main))

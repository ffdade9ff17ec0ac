"""Evaluate SFPNet per point (through the voxelizer's inverse index), as the authors report,
with optional test-time augmentation (votes average the softmax).

    python -m experiments.evaluate --workdir=W [--checkpoint=PATH | --official=FILE.pth] [--tta=4]
           [--dataset=NAME --data_root=DIR] [--split=val] [--out=JSON]

Prints the per-class IoU table in the layout of the paper's tables and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
from jax.experimental import multihost_utils

from experiments import common, input_pipeline
from sfpnet_jax.model.sfpnet import SFPNet, Switches
from sfpnet_jax.train.metrics import confusion_matrix_np, format_table, metrics_to_json, segmentation_metrics


def predict_frames(config, model_cfg, variables, dataset, *, votes: int = 1, max_frames: int = 0,
                   mesh=None, switches=None, vmapped: bool = False, stabilizer=None):
    """Yield ``(dataset index, per-point class probabilities [(V,) P, K])`` for every frame.

    ``votes`` > 1 runs test-time augmentation: vote v flips by ``v % 4`` plus random rotation
    and xy scaling; probabilities are averaged over votes. ``vmapped``: variables and switches
    carry a leading variant axis (several models at once). ``stabilizer``: a ShapeStabilizer
    kept across calls so that repeated evaluations reuse one compiled program.
    """
    from sfpnet_jax.sparse.batch import ShapeStabilizer

    from sfpnet_jax.train.parallel import make_mesh, shard_batch
    from sfpnet_jax.train.step import make_eval_step

    mesh = mesh or make_mesh()
    ndev = mesh.devices.size
    model = SFPNet(model_cfg)
    step = make_eval_step(model, mesh, vmapped=vmapped)
    switches = switches if switches is not None else Switches.full(model_cfg.focal_level)
    fpd = config.batch_size // ndev
    stabilizer = stabilizer or ShapeStabilizer(dataset.info.ignore_label)
    per_vote = [stabilizer.stabilized(
        input_pipeline.eval_batches(dataset, config, model_cfg, ndev, vote=v, tta=votes > 1,
                                    max_frames=max_frames), warmup=int(config.shape_warmup_batches))
        for v in range(votes)]
    for group in zip(*per_vote):
        acc: dict[int, np.ndarray] = {}
        idx = group[0][1]
        for batch, _ in group:
            out = step(variables, shard_batch(batch, mesh), switches)
            probs = np.asarray(multihost_utils.process_allgather(out, tiled=True))   # [D, (V,) P, K]
            psample = np.asarray(batch.point_sample)
            for d in range(ndev):
                for s in range(fpd):
                    k = d * fpd + s
                    if k >= len(idx):
                        continue
                    rows = psample[d] == s
                    p = probs[d][..., rows, :]
                    acc[idx[k]] = p if idx[k] not in acc else acc[idx[k]] + p
        for i in idx:
            yield i, acc[i] / votes


def evaluate(config, model_cfg, variables, dataset, *, votes: int = 1, max_frames: int = 0,
             mesh=None, quiet: bool = False, stabilizer=None) -> dict:
    """Per-point confusion matrix over the split -> IoU per class, mIoU, mAcc, OA and a table."""
    info = dataset.info
    k = info.num_classes
    conf = np.zeros((k, k), np.int64)
    n = 0
    t0 = time.perf_counter()
    for i, probs in predict_frames(config, model_cfg, variables, dataset, votes=votes,
                                   max_frames=max_frames, mesh=mesh, stabilizer=stabilizer):
        labels = dataset[i].labels
        if labels is None:
            raise SystemExit(f"error: split {dataset.split!r} has no labels to evaluate")
        conf += confusion_matrix_np(probs.argmax(-1), labels, k, info.ignore_label)
        n += 1
    metrics = segmentation_metrics(conf)
    title = f"{info.name} {dataset.split}: {n} frames, {votes} vote(s)"
    metrics["table"] = format_table(metrics, info.class_names, title=title)
    metrics["confusion"] = conf
    metrics["frames"] = n
    metrics["seconds"] = time.perf_counter() - t0
    if not quiet:
        print(metrics["table"])
    return metrics


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    rest, overrides = common.split_config_args(argv)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_model_source_args(ap)
    ap.add_argument("--split", default=None, help="default: the config's val split")
    ap.add_argument("--out", default=None, help="JSON path (default WORKDIR/eval_<split>_tta<N>.json)")
    args = ap.parse_args(rest)
    config, model_cfg, variables = common.model_and_config_from_args(args, overrides)
    split = args.split or config.val_split
    dataset = common.make_dataset(config, split)
    result = evaluate(config, model_cfg, variables, dataset, votes=args.tta, max_frames=args.max_frames)
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.workdir or ".") / f"eval_{split}_tta{args.tta}.json"
    payload = metrics_to_json(result, dataset.info.class_names)
    payload.update({"split": split, "votes": args.tta, "frames": result["frames"],
                    "confusion": result["confusion"].tolist(), "dataset": config.dataset})
    out.write_text(json.dumps(payload, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

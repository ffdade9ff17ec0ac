"""Per-point predictions for benchmark servers, in each dataset's native submission format.

    python -m experiments.predict --workdir=W [--checkpoint=PATH | --official=FILE.pth]
           --dataset=NAME --data_root=DIR --split=test --out DIR [--tta=4]
    python -m experiments.predict --exported=DIR [--dataset=NAME] --data_root=DIR --split=test --out DIR

``--exported``: an export folder (``experiments.export``) run by ``sfpnet_jax.deploy.Segmenter``
(no model code, no checkpoint; the same files; TTA is not supported there). Its saved
executables (``aot/``) are loaded only with ``--trust_executables`` (they are unpickled).

Each reader writes its own layout (``dataset.write_prediction``; docs/datasets.md, "Predictions"):

* SemanticKITTI / S.MID / synthetic: ``OUT/sequences/NN/predictions/XXXXXX.label`` (uint32 raw
  ids through the inverse learning map).
* nuScenes-lidarseg: ``OUT/lidarseg/<split>/<sample_data token>_lidarseg.bin`` (uint8 class
  index 1..16) and ``OUT/<split>/submission.json`` (the challenge's meta block).
* PandaSet: ``OUT/<seq>/predictions/NN.npy`` (uint8 PandaSet class id per row of ``lidar/NN``,
  0 on the other sensor's rows; ``np.load(allow_pickle=False)``).
"""

from __future__ import annotations

import json
import pathlib

from absl import flags

import numpy as np

from experiments import common
from sfpnet_jax.data import BadFrame, SkipLog
from sfpnet_jax.data.nuscenes import write_lidarseg_prediction, write_submission_meta
from sfpnet_jax.errors import UserInputError
from sfpnet_jax.train.evaluator import predict_frames


def write_nuscenes(out: pathlib.Path, split: str, frame_id: str, labels: np.ndarray) -> pathlib.Path:
    """nuScenes' lidarseg file of one frame (the layout of ``NuScenes.write_prediction``)."""
    return pathlib.Path(write_lidarseg_prediction(str(out), split, frame_id, labels))


def define_flags(fv: flags.FlagValues) -> None:
    common.define_model_source_flags(fv)
    flags.DEFINE_string("split", "test", "the split to predict", flag_values=fv)
    flags.DEFINE_string("out", None, "output folder", required=True, flag_values=fv)
    flags.DEFINE_string("exported", None, "an export folder (experiments.export) to predict with, "
                        "instead of --workdir/--checkpoint/--official", flag_values=fv)
    flags.DEFINE_boolean("trust_executables", False, "with --exported: load the folder's saved "
                         "executables (aot/, checked against the sha256s in its meta.json); "
                         "loading one unpickles it, which can run code: only for folders you "
                         "trust (default: the programs only, nothing from the folder runs)",
                         flag_values=fv)


def _default_config(fv: flags.FlagValues) -> str:
    """``--exported`` without ``--dataset``: the dataset its meta.json names."""
    if fv.exported and not fv.dataset:
        try:
            name = json.loads((pathlib.Path(fv.exported) / "meta.json").read_text()).get("dataset")
        except (OSError, ValueError):
            name = None              # Segmenter.load reports the folder's problem
        if name:
            return common.config_file(name)
    return common.dataset_config_name(fv)


def predict_exported(args) -> int:
    """The benchmark files of ``--exported=DIR`` (frames in order, host work overlapped)."""
    from sfpnet_jax.deploy import Segmenter, SkippedFrame

    given = [f"--{k}" for k in ("workdir", "checkpoint", "official") if getattr(args, k)]
    if given:
        raise UserInputError(f"--exported takes the model from the export folder; drop {', '.join(given)}")
    if args.tta != 1:
        raise UserInputError(f"--tta={args.tta}: an exported model predicts one vote (see docs/deploy.md)")
    config = common.experiment_config(args)
    seg = Segmenter.load(args.exported, trust_executables=args.trust_executables)
    info = common.dataset_info(config)
    if len(seg.class_names) != info.num_classes or seg.input_channels != info.num_input_channels:
        raise UserInputError(f"{args.exported}: exported for {len(seg.class_names)} classes and "
                             f"{seg.input_channels} input channels, dataset {config.dataset} has "
                             f"{info.num_classes} and {info.num_input_channels}")
    dataset = common.make_dataset(config, args.split)
    n = len(dataset) if not args.max_frames else min(len(dataset), args.max_frames)
    out = pathlib.Path(args.out)
    skips = SkipLog.of(dataset)      # a frame skipped as bad gets no prediction file
    ids: list[str] = []

    def frames():
        for i in range(n):
            frame = dataset.read(i) if hasattr(dataset, "read") else dataset[i]
            if isinstance(frame, BadFrame):
                skips.add_bad(frame)
                continue
            ids.append(dataset.frame_ids[i])
            yield frame.path or frame.frame_id, frame.points

    # a frame the export cannot take (bad points, larger than its largest bucket) is a bad frame
    # under the dataset's policy: "raise" stops with the error naming it, "skip" skips and reports
    policy = getattr(dataset, "on_bad_frame", "raise")
    written = 0
    for k, labels in enumerate(seg.segment_stream(frames(), on_bad_frame=policy)):
        frame_id = ids[k]
        if isinstance(labels, SkippedFrame):
            skips.add(labels.name, labels.reason)
            continue
        if config.dataset == "nuscenes":
            write_nuscenes(out, args.split, frame_id, labels)
        else:
            dataset.write_prediction(str(out), frame_id, labels)
        written += 1
    if config.dataset == "nuscenes":
        write_nuscenes_meta(out, args.split)
    print(f"wrote predictions for {written} frames under {out} (exported model {args.exported})")
    print(skips.summary())
    return 0


def write_nuscenes_meta(out: pathlib.Path, split: str) -> None:
    """nuScenes' ``submission.json`` (the layout of ``NuScenes.finish_predictions``)."""
    write_submission_meta(str(out), split)


def main(argv=None) -> int:
    args = common.parse_command_line(argv, define_flags, doc=__doc__, default_config=_default_config)
    if args.exported:
        return predict_exported(args)
    if args.trust_executables:
        raise UserInputError("--trust_executables applies to --exported only")
    config, model_cfg, variables = common.model_and_config_from_flags(args)
    dataset = common.make_dataset(config, args.split)
    out = pathlib.Path(args.out)
    n = 0
    skips = SkipLog.of(dataset)      # a frame skipped as bad gets no prediction file
    for i, probs in predict_frames(config, model_cfg, variables, dataset, votes=args.tta,
                                   max_frames=args.max_frames, skips=skips):
        dataset.write_prediction(str(out), dataset.frame_ids[i], probs.argmax(-1))
        n += 1
    dataset.finish_predictions(str(out))
    print(f"wrote predictions for {n} frames under {out}")
    print(skips.summary())
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

"""Export a trained SFPNet for deployment: one ``jax.export`` program per capacity bucket, the
weights they take (``weights.npz``) and a ``meta.json``, loaded by ``sfpnet_jax.deploy.Segmenter``
without the model code; ``--precompile`` (default) adds this machine's compiled executables.

    python -m experiments.export --workdir=W | --checkpoint=DIR | --official=FILE.pth
           [--dataset=NAME --data_root=DIR] --out=DIR [--format=jax[,onnx]] [--capacities=N1,N2]
           [--scan_split=train --scan_frames=64] [--platforms=cpu,cuda]
           [--bucket_ratios=FILE.json|EXPORT_DIR|'{"voxels": [...], ...}'] [--tables=host|device|points]

The buckets are sized from a scan of ``--scan_frames`` frames of ``--scan_split`` (see
docs/deploy.md, "The bucket rule"); ``--capacities`` gives the level-0 voxel capacities
instead of the scan's quantiles; with ``--bucket_ratios`` too (the other dimensions per level-0
voxel, or an earlier export whose largest bucket's ratios are taken) no frame is read and no
``--data_root`` is needed (e.g. the authors' checkpoint without their dataset).
``--format=jax,onnx`` also writes ``bucket_<i>.onnx`` (jax2onnx, the ``flat`` lowering) with its
weights as ONNX external data in ``bucket_<i>.onnx.data`` (no size meets protobuf's 2 GiB cap).
``--tta`` other than 1 is rejected (see docs/deploy.md).
"""

from __future__ import annotations

import json
import pathlib

from absl import flags

from experiments import common
from sfpnet_jax.data import BadFrame, SkipLog
from sfpnet_jax.errors import UserInputError

FORMATS = ("jax", "onnx")
NO_DATA_ROOT = "(none: no frames read)"


def define_flags(fv: flags.FlagValues) -> None:
    common.define_model_source_flags(fv)
    flags.DEFINE_string("out", None, "output folder", required=True, flag_values=fv)
    flags.DEFINE_list("format", ["jax"],
                      "jax (jax.export programs), and onnx (ONNX models beside them, needs the onnx extra)",
                      flag_values=fv)
    flags.DEFINE_list("capacities", [], "level-0 voxel capacities of the buckets (default: from "
                      "the scan)", flag_values=fv)
    flags.DEFINE_string("scan_split", None, "split scanned to size the buckets (default: the "
                        "config's training split)", flag_values=fv)
    flags.DEFINE_integer("scan_frames", 64, "frames scanned (0: all)", flag_values=fv)
    flags.DEFINE_list("platforms", ["cpu", "cuda"], "platforms to lower for (every program holds "
                      "all of them; a platform whose lowering fails is an error: --platforms=cpu "
                      "for a CPU-only export)", flag_values=fv)
    flags.DEFINE_boolean("precompile", True, "compile every bucket for this machine: the "
                         "executables saved under OUT/aot (a later Segmenter start on the same "
                         "kind of machine loads them: no compile, no lowering) and JAX's compile "
                         "cache OUT/xla_cache", flag_values=fv)
    flags.DEFINE_string("bucket_ratios", None, "with --capacities: size the buckets' other "
                        "dimensions from these ratios per level-0 voxel instead of a scan (no frames "
                        "read, no --data_root): a JSON file or inline JSON {\"voxels\": [per level], "
                        "\"tiles\": [per rulebook], \"points\": r}, or an export folder / its "
                        "meta.json (its largest bucket's ratios)", flag_values=fv)
    flags.DEFINE_string("conv_impl", None, "conv lowering for every platform (default: scan on "
                        "CPU, flat on CUDA)", flag_values=fv)
    flags.DEFINE_enum("tables", "host", ["host", "device", "points"], "where the neighbour tables "
                      "are built: host (the runtime builds them in NumPy and passes them in), device "
                      "(inside each program, from padded voxels: the runtime only voxelizes) or points "
                      "(inside each program, which voxelizes the padded raw points too: the runtime "
                      "only pads; for GPUs, docs/deploy.md)", flag_values=fv)


def _capacities(values) -> list[int]:
    try:
        caps = [int(v) for v in values]
    except ValueError:
        raise UserInputError(f"--capacities must be integers, got {','.join(values)}") from None
    if any(c < 1 for c in caps):
        raise UserInputError(f"--capacities must be positive, got {','.join(values)}")
    return caps


def check_flags(args) -> list[int]:
    """Reject what the export does not do (before loading anything); the capacities."""
    bad = [f for f in args.format if f not in FORMATS]
    if bad or not args.format:
        raise UserInputError(f"--format: choose from {', '.join(FORMATS)}, got {','.join(args.format)}")
    if "jax" not in args.format:
        raise UserInputError("--format must include jax (the ONNX models sit beside the jax programs "
                             "and share their meta.json): --format=jax,onnx")
    if args.tta != 1:
        raise UserInputError(f"--tta={args.tta}: test-time augmentation is not part of the exported "
                             "program (each vote is its own random transform and voxelization); "
                             "use experiments.predict with the checkpoint for TTA")
    for p in args.platforms:
        if p not in ("cpu", "cuda", "rocm", "tpu"):
            raise UserInputError(f"--platforms: unknown platform {p!r} (cpu, cuda, rocm, tpu)")
    caps = _capacities(args.capacities)
    if args.bucket_ratios and not caps:
        raise UserInputError("--bucket_ratios needs --capacities (the level-0 capacities they scale)")
    return caps


def _read_ratios(value: str):
    """The JSON of ``--bucket_ratios``: inline, a file, or an export folder's meta.json."""
    text = value.strip()
    if not text.startswith("{"):
        path = pathlib.Path(value)
        if path.is_dir():
            path = path / "meta.json"
        try:
            text = path.read_text()
        except OSError as e:
            raise UserInputError(f"--bucket_ratios={value}: cannot read {path} ({e.strerror})") from None
    try:
        return json.loads(text)
    except ValueError as e:
        raise UserInputError(f"--bucket_ratios={value}: not valid JSON ({e})") from None


def main(argv=None) -> int:
    args = common.parse_command_line(argv, define_flags, doc=__doc__,
                                     default_config=common.dataset_config_name)
    capacities = check_flags(args)
    ratios_json = _read_ratios(args.bucket_ratios) if args.bucket_ratios else None
    if ratios_json is not None and not args.data_root:
        # no frame is read: the config check's "--dataset=NAME needs --data_root" does not apply
        args.data_root = NO_DATA_ROOT
    try:
        config, model_cfg, variables = common.model_and_config_from_flags(args)
    except UserInputError as e:
        if capacities and "needs --data_root" in str(e):
            raise type(e)(f"{e}\n(or, with --capacities, give --bucket_ratios to export without "
                          "reading any frame: see docs/deploy.md, \"The bucket rule\")") from None
        raise
    from sfpnet_jax.deploy import export as ex, host

    info = common.dataset_info(config)
    layout = ex.layout_of(model_cfg, int(config.tile))
    point_range = tuple(config.point_range) or None
    scanned, ratios, dataset = [], None, None
    skips = SkipLog()                # a bad frame (on_bad_frame=skip) sizes no bucket
    if ratios_json is not None:
        ratios = host.BucketRatios.from_json(ratios_json, layout, where=f"--bucket_ratios={args.bucket_ratios}")
        scan_note = "no frames read (--capacities with --bucket_ratios)"
    else:
        split = args.scan_split or config.get("train_split", "train")
        dataset = common.make_dataset(config, split)
        skips = SkipLog.of(dataset)
        n = len(dataset) if not args.scan_frames else min(len(dataset), args.scan_frames)
        if n == 0:
            raise UserInputError(f"split {split!r} has no frames to size the buckets from")
        for i in range(n):
            frame = dataset.read(i) if hasattr(dataset, "read") else dataset[i]
            if isinstance(frame, BadFrame):
                skips.add_bad(frame)
                continue
            scanned.append(host.prepare(frame.points, layout, voxel_size=float(config.voxel_size),
                                        point_range=point_range, where=frame.path or frame.frame_id))
        if not scanned:
            raise UserInputError(f"split {split!r}: every scanned frame is bad ({skips.summary()})")
        scan_note = f"{n} frames of split {split!r}" + (f", {len(skips)} skipped as bad" if skips else "")
    table = getattr(dataset, "label_table", None)
    label_maps = {}
    if table is not None:
        label_maps = {"learning_map": {str(k): v for k, v in table.learning_map.items()},
                      "learning_map_inv": {str(k): v for k, v in table.learning_map_inv.items()}}
    source = args.official or args.checkpoint or args.workdir
    meta = ex.export_model(
        args.out, model_cfg, variables, scanned=scanned, voxel_size=float(config.voxel_size),
        point_range=point_range, class_names=info.class_names, tile=int(config.tile),
        capacities=capacities or None, platforms=args.platforms, impl=args.conv_impl,
        formats=tuple(args.format), precompile=args.precompile, ratios=ratios, tables=args.tables,
        ignore_label=info.ignore_label, label_maps=label_maps, source=str(source),
        dataset=config.dataset, scan_note=scan_note)
    print(f"wrote {len(meta['buckets'])} bucket(s) and meta.json under {args.out}")
    print(skips.summary())
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

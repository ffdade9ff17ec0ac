"""Pictures of what SFPNet learned: focal kernels, SFPM gates, modulator correlation, predictions.

    python -m experiments.visualize WHAT (--workdir=W | --checkpoint=PATH [--checkpoint=PATH2 ...]
           | --official=FILE) [--dataset=NAME --data_root=DIR --split=val --frame=I] --out=DIR
           [--level=L] [--voxel=I | --query_class=NAME] [--crop=METRES] [--steps=latest|all|1,2]
           [--normalize=cell|row|all] [--max_frames=N] [--dpi=100] [--config.field=value ...]

WHAT is one of kernels, gates, correlation, predictions, all. PNGs written under --out:

  kernels_<tag>.png         per checkpoint: channel-averaged |W| of every focal convolution kernel as
                            a voxel cube (rows: U-Net levels with an SFP block, columns: focal
                            levels) and each level's radial profiles. With --workdir, --steps picks
                            the checkpoints (default latest; 'all' draws one grid per saved step).
  gates_bev_level<L>.png    bird's-eye view of the frame, each point coloured by the dominant SFPM
                            gate (argmax over focal levels + global) of its ancestor voxel at U-Net
                            level L (default 1), then one view per gate value.
  gates_hist_level<L>.png   histograms of each gate over the level's voxels, per class, and the mean
                            gate per class.
  correlation_level<L>.png  cosine similarity between one voxel's SFPM modulator h(ctx_all) and every
                            other voxel's at level L (default: the deepest), projected back to the
                            points; the query (--voxel=I at that level, or the voxel with the most
                            points of --query_class, default a car/vehicle-like class) is starred.
  predictions_<split>_<frame>.png  ground truth | prediction | difference (correct grey, wrong red,
                            ignored light), bird's-eye and perspective view, with a class legend.
  label_distribution_<split>.png   points per class over the split (log scale; --max_frames caps
                            the frames read).

Levels are 1-based U-Net levels (as ``unet_layers``). Without --dataset the checkpoint's training
config decides the data (converted and official checkpoints: the synthetic default); the frame is
voxelized as in evaluation (config voxel size, mean features). --crop keeps the points within a
horizontal radius (faster on a CPU).
"""

from __future__ import annotations

import os
import pathlib
import re
import sys
import time

import numpy as np
from absl import flags

from experiments import common
from sfpnet_jax.cli import UsageError

VIEWS = ("kernels", "gates", "correlation", "predictions")


def define_flags(fv: flags.FlagValues) -> None:
    flags.DEFINE_string("workdir", None, "a training workdir", flag_values=fv)
    flags.DEFINE_multi_string("checkpoint", [], "a checkpoint step folder or a converted-checkpoint folder "
                              "(repeatable: one kernel grid each; the other views use the first)", flag_values=fv)
    flags.DEFINE_string("official", None, "the authors' state_dict (.pth or .npz)", flag_values=fv)
    flags.DEFINE_string("steps", "latest", "with --workdir: 'latest', 'all' or comma-separated steps (kernel grids)",
                        flag_values=fv)
    flags.DEFINE_string("dataset", None, "default: the workdir's dataset (else synthetic)", flag_values=fv)
    flags.DEFINE_string("data_root", None, "the dataset's root folder", flag_values=fv)
    flags.DEFINE_string("split", None, "default: the config's val split", flag_values=fv)
    flags.DEFINE_integer("frame", 0, "frame index in the split", flag_values=fv)
    flags.DEFINE_float("crop", 0.0, "keep points within this radius [m] (0: all)", flag_values=fv)
    flags.DEFINE_integer("level", None, "1-based U-Net level of gates (default 1) and correlation (default "
                         "deepest)", flag_values=fv)
    flags.DEFINE_integer("voxel", None, "correlation query: voxel row at the level", flag_values=fv)
    flags.DEFINE_string("query_class", None, "correlation query: a voxel of this class", flag_values=fv)
    flags.DEFINE_enum("normalize", "cell", ("cell", "row", "all"),
                      "kernel colour scale: per kernel, per level or shared", flag_values=fv)
    flags.DEFINE_integer("max_frames", 0, "label distribution: frames read (0: all)", flag_values=fv)
    flags.DEFINE_integer("dpi", 100, "figure resolution", flag_values=fv)
    flags.DEFINE_string("out", None, "output folder", required=True, flag_values=fv)


def _tag(path: str) -> str:
    p = pathlib.Path(path.rstrip("/"))
    name = p.name if not p.name.isdigit() else f"{p.parent.parent.name}_step{p.name}"
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "checkpoint"


def _sources(args):
    """(tag, loader kwargs) of every set of variables to draw kernels for; the first serves the
    other views."""
    if args.official:
        return [(_tag(pathlib.Path(args.official).stem), dict(official=args.official))]
    if args.checkpoint:
        return [(_tag(c), dict(checkpoint=c)) for c in args.checkpoint]
    if args.workdir:
        from sfpnet_jax.train.checkpoint import CheckpointManager

        mgr = CheckpointManager(str(args.workdir), async_save=False)
        saved = list(mgr.all_steps())
        mgr.close()
        if not saved:
            raise UsageError(f"no checkpoint in {args.workdir}/checkpoints")
        if args.steps == "latest":
            steps = [max(saved)]
        elif args.steps == "all":
            steps = saved
        else:
            try:
                steps = [int(s) for s in args.steps.split(",") if s.strip()]
            except ValueError:
                raise UsageError(f"--steps={args.steps!r}: expected latest, all or 1,2,3") from None
            missing = sorted(set(steps) - set(saved))
            if missing:
                raise UsageError(f"--steps: no checkpoint for step(s) {missing}; saved: {saved}")
        # latest step first, so that the other views use it
        steps = sorted(steps, reverse=True)
        return [(f"step{s}", dict(workdir=args.workdir, step=s)) for s in steps]
    raise UsageError("give --workdir, --checkpoint or --official")


def _class_table(info, num_classes: int):
    names = list(info.class_names)
    palette = list(info.palette) if info.palette else []
    if len(names) != num_classes:
        print(f"warning: the model has {num_classes} classes, the dataset {len(names)}; "
              "class names may not match", file=sys.stderr)
        from sfpnet_jax.data import default_palette

        names = (names + [f"class {i}" for i in range(len(names), num_classes)])[:num_classes]
        palette = list(default_palette(names))
    return names, palette


def draw_kernels(model_cfg, variables, out: pathlib.Path, tag: str, *, normalize: str, dpi: int,
                 single: bool) -> str:
    """One kernel grid (``kernels.png``, or ``kernels_<tag>.png`` when drawing several)."""
    from sfpnet_jax import viz

    mags = viz.focal_kernel_magnitudes(variables["params"], model_cfg)
    levels = sorted(mags)
    cubes = [mags[l] for l in levels]
    dil = [[spec.dilation for spec in model_cfg.focal_kernels(l - 1)] for l in levels]
    fig = viz.kernel_grid_figure(cubes, [f"U-Net level {l}" for l in levels],
                                 [f"focal level {j + 1}" for j in range(model_cfg.focal_level)], dil,
                                 title=f"focal kernels, channel-averaged |W|: {tag}", normalize=normalize,
                                 dpi=dpi)
    return viz.save_figure(fig, out / ("kernels.png" if single else f"kernels_{tag}.png"))


def _gate_level(model_cfg, requested: int | None, default: int) -> int:
    from sfpnet_jax import viz

    levels = viz.sfp_levels(model_cfg)
    if not levels:
        raise UsageError("the model has no SFP block (unet_layers is empty)")
    if requested is not None:
        if requested not in levels:
            raise UsageError(f"--level={requested}: U-Net level without an SFP block; "
                             f"levels with one: {levels}")
        return requested
    return default if default in levels else min(levels, key=lambda l: abs(l - default))


def draw_gates(model_cfg, inputs, inter, info, out: pathlib.Path, level: int, *, dpi: int,
               title: str) -> list[str]:
    from sfpnet_jax import viz

    o = viz.sfpm_outputs(inter, level)
    n = viz.num_voxels(inputs.batch, level)
    gates = o["gates"][:n]
    rows = viz.point_rows(inputs, level)
    specs = model_cfg.focal_kernels(level - 1)
    names = viz.gate_names(len(specs), gates.shape[1] > len(specs), [s.name for s in specs])
    class_names, palette = _class_table(info, model_cfg.classes)
    vs = inputs.voxel_size_at(level)
    fig = viz.gates_bev_figure(inputs.points[:, :2], rows, gates, names, dpi=dpi,
                               title=f"SFPM gates at U-Net level {level} ({n} voxels of {vs:g} m): {title}")
    paths = [viz.save_figure(fig, out / f"gates_bev_level{level}.png")]
    vlab = None
    if inputs.labels is not None:
        counts = viz.voxel_label_counts(rows, inputs.labels, n, len(class_names), info.ignore_label)
        vlab = viz.majority_labels(counts, info.ignore_label)
    fig = viz.gates_hist_figure(gates, vlab, names, class_names, palette, ignore_label=info.ignore_label,
                                dpi=dpi, title=f"SFPM gates at U-Net level {level}: {title}")
    paths.append(viz.save_figure(fig, out / f"gates_hist_level{level}.png"))
    return paths


def draw_correlation(model_cfg, inputs, inter, info, out: pathlib.Path, level: int, *, voxel: int | None,
                     query_class: str | None, dpi: int, title: str) -> str:
    from sfpnet_jax import viz

    o = viz.sfpm_outputs(inter, level)
    n = viz.num_voxels(inputs.batch, level)
    feats = o["modulator"][:n]
    rows = viz.point_rows(inputs, level)
    class_names, _ = _class_table(info, model_cfg.classes)
    if voxel is not None:
        if not 0 <= voxel < n:
            raise UsageError(f"--voxel={voxel}: level {level} has {n} voxels")
        q, how = voxel, f"voxel {voxel}"
    else:
        cls = None
        if query_class is not None:
            low = [c.lower() for c in class_names]
            if query_class.lower() not in low:
                raise UsageError(f"--query_class={query_class!r}: classes are {', '.join(class_names)}")
            cls = low.index(query_class.lower())
        else:
            cls = viz.default_query_class(class_names)
        counts = (viz.voxel_label_counts(rows, inputs.labels, n, len(class_names), info.ignore_label)
                  if inputs.labels is not None else np.bincount(rows[rows >= 0], minlength=n)[:, None])
        if cls is not None and inputs.labels is not None and counts[:, cls].max() == 0:
            print(f"warning: no {class_names[cls]} points in the frame; querying the fullest voxel",
                  file=sys.stderr)
        q = viz.pick_query(counts, cls if inputs.labels is not None else None)
        how = (f"voxel {q}, most {class_names[cls]} points" if cls is not None and inputs.labels is not None
               and counts[q, cls] > 0 else f"voxel {q}, most points")
    sim = viz.cosine_similarity(feats, q)
    values = np.where(rows >= 0, sim[np.maximum(rows, 0)], np.nan)
    center = viz.voxel_centers(inputs, level)[q]
    vs = inputs.voxel_size_at(level)
    fig = viz.correlation_figure(
        inputs.points[:, :2], values, center[:2], query_size=vs, dpi=dpi,
        label="cosine similarity of the SFPM modulator h(ctx_all)",
        title=(f"modulator correlation at U-Net level {level} ({n} voxels of {vs:g} m), query {how} at "
               f"({center[0]:.1f}, {center[1]:.1f}, {center[2]:.1f}) m: {title}"))
    return viz.save_figure(fig, out / f"correlation_level{level}.png")


def draw_predictions(model_cfg, inputs, logits, info, out: pathlib.Path, split: str, frame: int, *,
                     dpi: int, title: str) -> str:
    from sfpnet_jax import viz

    class_names, palette = _class_table(info, model_cfg.classes)
    pv = inputs.point_voxel
    pred = np.where(pv >= 0, logits.argmax(1)[np.maximum(pv, 0)], info.ignore_label)
    fig = viz.predictions_figure(inputs.points[:, :3], inputs.labels, pred, class_names, palette,
                                 ignore_label=info.ignore_label, dpi=dpi, title=title)
    return viz.save_figure(fig, out / f"predictions_{split}_{frame}.png")


def draw_label_distribution(dataset, out: pathlib.Path, split: str, *, max_frames: int, dpi: int) -> str | None:
    from sfpnet_jax import viz

    info = dataset.info
    k = info.num_classes
    n = len(dataset) if not max_frames else min(len(dataset), max_frames)
    counts = np.zeros(k, np.int64)
    ignored = 0
    labelled = 0
    for i in range(n):
        lab = dataset[i].labels
        if lab is None:
            continue
        labelled += 1
        ok = (lab >= 0) & (lab < k)
        counts += np.bincount(lab[ok], minlength=k)
        ignored += int((~ok).sum())
    if not labelled:
        print(f"note: split {split!r} has no labels; no label distribution", file=sys.stderr)
        return None
    fig = viz.label_distribution_figure(
        counts, info.class_names, info.palette, ignore_count=ignored, dpi=dpi,
        title=f"{info.name} {split}: points per class over {labelled} frame(s) ({int(counts.sum()):,} labelled)")
    return viz.save_figure(fig, out / f"label_distribution_{split}.png")


def run(argv=None) -> list[str]:
    """The command; returns the paths written."""
    args, rest = common.parse_command_line(argv, define_flags, doc=__doc__, positional=True,
                                           default_config=common.dataset_config_name)
    if len(rest) != 1 or rest[0] not in VIEWS + ("all",):
        raise UsageError(f"expected one view of {', '.join(VIEWS + ('all',))}, got {rest}")
    what = rest[0]
    if args.voxel is not None and args.query_class is not None:
        raise UsageError("give --voxel or --query_class, not both")
    config = common.experiment_config(args)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    views = VIEWS if what == "all" else (what,)
    sources = _sources(args)
    if what not in ("kernels", "all"):
        sources = sources[:1]
    paths: list[str] = []
    first = None                         # the first source serves the frame views
    for tag, kw in sources:
        _, model_cfg, variables = common.load_variables(config=config, **kw)
        if first is None:
            first = (tag, model_cfg, variables)
        if "kernels" in views:
            paths.append(draw_kernels(model_cfg, variables, out, tag, normalize=args.normalize,
                                      dpi=args.dpi, single=len(sources) == 1))
            print(f"wrote {paths[-1]}")
    frame_views = [v for v in views if v != "kernels"]
    if not frame_views:
        return paths
    from sfpnet_jax import viz
    from sfpnet_jax.sparse.batch import CapacityPolicy

    tag, model_cfg, variables = first
    split = args.split or config.val_split
    t0 = time.perf_counter()
    dataset = common.make_dataset(config, split)
    if not 0 <= args.frame < len(dataset):
        raise UsageError(f"--frame={args.frame}: split {split!r} has {len(dataset)} frames")
    frame = dataset[args.frame]
    info = dataset.info
    inputs = viz.prepare_frame(frame.points, frame.labels, model_cfg, float(config.voxel_size),
                               crop=args.crop, point_range=tuple(config.point_range) or None,
                               policy=CapacityPolicy(growth=float(config.capacity_growth)),
                               tile=int(config.tile), ignore_label=info.ignore_label,
                               name=frame.path or frame.frame_id)
    logits, inter = viz.forward(model_cfg, variables, inputs.batch)
    n0 = viz.num_voxels(inputs.batch, 1)
    print(f"{info.name} {split} frame {args.frame} ({frame.frame_id}): {inputs.num_points} points, "
          f"{n0} voxels; forward in {time.perf_counter() - t0:.1f} s")
    crop = f", crop {args.crop:g} m" if args.crop else ""
    title = f"{tag}, {info.name} {split} #{args.frame} {frame.frame_id}{crop}"
    if "gates" in views:
        level = _gate_level(model_cfg, args.level, 1)
        for p in draw_gates(model_cfg, inputs, inter, info, out, level, dpi=args.dpi, title=title):
            paths.append(p)
            print(f"wrote {p}")
    if "correlation" in views:
        level = _gate_level(model_cfg, args.level, model_cfg.num_levels)
        paths.append(draw_correlation(model_cfg, inputs, inter, info, out, level, voxel=args.voxel,
                                      query_class=args.query_class, dpi=args.dpi, title=title))
        print(f"wrote {paths[-1]}")
    if "predictions" in views:
        paths.append(draw_predictions(model_cfg, inputs, logits, info, out, split, args.frame, dpi=args.dpi,
                                      title=f"predictions: {title}"))
        print(f"wrote {paths[-1]}")
        p = draw_label_distribution(dataset, out, split, max_frames=args.max_frames, dpi=args.dpi)
        if p:
            paths.append(p)
            print(f"wrote {p}")
    return paths


def main(argv=None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    run(argv)
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

"""Print statistics of a dataset split and optionally render one frame.

    python -m experiments.inspect_data --dataset=NAME [--data_root=DIR] [--split=train|val|test|all]
        [--voxel_size=V] [--render PATH] [--frame=I] [--max_frames=N]

Prints the number of frames, labelled points, points and voxels per frame
(min / median / max; voxels = distinct floor(xyz / voxel_size) cells) and
the per-class point histogram. ``--render PATH`` writes a bird's-eye-view
PNG of frame ``--frame`` coloured by label. Default dataset: synthetic (no
data root needed; a small set is generated into the cache on first use).
Statistics use at most ``--max_frames`` evenly spaced frames (0 = all). Points with NaN/inf
coordinates or features are counted and listed per frame.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from absl import flags

from sfpnet_jax.cli import UsageError, parse_command
from sfpnet_jax.data import DATASET_NAMES, BadFrame, SkipLog, count_voxels, get_dataset
from sfpnet_jax.data.render import render_bev


def define_flags(fv: flags.FlagValues) -> None:
    flags.DEFINE_string("dataset", "synthetic", f"one of {DATASET_NAMES}", flag_values=fv)
    flags.DEFINE_string("data_root", None, "the dataset's root folder", flag_values=fv)
    flags.DEFINE_string("split", "train", "train | val | test | all (readers may offer more)", flag_values=fv)
    flags.DEFINE_float("voxel_size", None, "default: the dataset's", flag_values=fv)
    flags.DEFINE_string("render", None, "write a BEV PNG of one frame to this path", flag_values=fv)
    flags.DEFINE_integer("frame", 0, "frame index to render", flag_values=fv)
    flags.DEFINE_float("extent", None, "render half-width in metres", flag_values=fv)
    flags.DEFINE_integer("max_frames", 500, "frames used for statistics (0 = all)", flag_values=fv)
    flags.DEFINE_enum("on_bad_frame", "raise", ("raise", "skip"), "what a bad frame does", flag_values=fv)
    # dataset-specific
    flags.DEFINE_string("version", None, "nuScenes version folder (default: detected)", flag_values=fv)
    flags.DEFINE_string("lidar", None, "synthetic: spinning | solid_state | hybrid_solid", flag_values=fv)
    flags.DEFINE_integer("num_frames", 64, "synthetic without data_root: frames", flag_values=fv)
    flags.DEFINE_integer("seed", 0, "synthetic without data_root: seed", flag_values=fv)
    flags.DEFINE_string("scene", "street", "synthetic without data_root: street | industrial | mixed",
                        flag_values=fv)


def parse_args(argv=None) -> flags.FlagValues:
    return parse_command(define_flags, argv, doc=__doc__)


def _summary(v):
    v = np.asarray(v)
    return f"min {v.min():,.0f}  median {np.median(v):,.0f}  max {v.max():,.0f}"


def inspect(ds, voxel_size: float, max_frames: int = 500, out=None) -> dict:
    out = out or sys.stdout
    n = len(ds)
    idx = np.arange(n) if not max_frames or max_frames >= n else np.unique(
        np.linspace(0, n - 1, max_frames).round().astype(int))
    info = ds.info
    hist = np.zeros(info.num_classes, np.int64)
    n_ignore = 0
    pts, vox = [], []
    labelled_frames = 0
    nonfinite: list[tuple[str, int, int]] = []   # (frame path, points with NaN/inf, of them in xyz)
    skips = SkipLog.of(ds)
    # under the dataset's on_bad_frame policy, except that NaN/inf points are counted, not skipped
    read = (lambda i: ds.read(i, finite=False)) if hasattr(ds, "read") else ds.__getitem__
    t0 = time.perf_counter()
    for i in idx:
        f = read(int(i))
        if isinstance(f, BadFrame):
            skips.add_bad(f)
            continue
        pts.append(f.num_points)
        finite = np.isfinite(f.points).all(axis=1)
        if not finite.all():
            nonfinite.append((f.path or f.frame_id, int((~finite).sum()),
                              int((~np.isfinite(f.xyz)).any(axis=1).sum())))
        vox.append(count_voxels(f.xyz[finite], voxel_size))
        if f.labels is not None:
            labelled_frames += 1
            ign = f.labels == info.ignore_label
            n_ignore += int(ign.sum())
            hist += np.bincount(f.labels[~ign], minlength=info.num_classes)
    dt = time.perf_counter() - t0
    p = lambda *a: print(*a, file=out)  # noqa: E731
    p(f"dataset {info.name}  split {ds.split}  lidar {info.lidar_kind}  "
      f"input channels {info.num_input_channels} (xyz{''.join('+' + c for c in info.feature_names)})")
    p(f"frames: {n}" + (f"  (statistics over {len(idx)} evenly spaced frames; --max_frames=0 for all)"
                       if len(idx) < n else ""))
    p(skips.summary())
    if not pts:
        p("no frame reads back")
        return {"frames": n, "frames_used": 0, "skipped": skips.entries}
    p(f"points per frame:  {_summary(pts)}")
    if nonfinite:
        p(f"NaN/inf points: {sum(n for _, n, _ in nonfinite):,} in {len(nonfinite)} of {len(idx)} frames "
          "(voxel counts below leave them out):")
        for fid, n, nxyz in nonfinite[:20]:
            p(f"  {fid}: {n:,} points ({nxyz:,} in xyz)")
        if len(nonfinite) > 20:
            p(f"  ... and {len(nonfinite) - 20} more frames")
    else:
        p("NaN/inf points: none")
    p(f"voxels per frame at {voxel_size:g} m:  {_summary(vox)}")
    total = int(hist.sum())
    if labelled_frames:
        p(f"labelled points: {total:,}  ignored: {n_ignore:,}  "
          f"({100.0 * n_ignore / max(total + n_ignore, 1):.2f}% ignore)")
        p("per-class points:")
        w = max(len(c) for c in info.class_names)
        for c, name in enumerate(info.class_names):
            frac = 100.0 * hist[c] / max(total, 1)
            bar = "#" * int(round(frac / 2))
            p(f"  {c:3d} {name:<{w}} {hist[c]:>13,} {frac:6.2f}% {bar}")
    else:
        p("no labels in this split")
    p(f"({dt:.1f}s, {dt / max(len(idx), 1) * 1e3:.0f} ms/frame)")
    return {
        "frames": n,
        "frames_used": len(idx),
        "points": pts,
        "voxels": vox,
        "class_hist": hist.tolist(),
        "ignored": n_ignore,
        "labelled_points": total,
        "nonfinite": {fid: n for fid, n, _ in nonfinite},
        "skipped": skips.entries,
    }


def build(a):
    kw = {"on_bad_frame": a.on_bad_frame}
    name = a.dataset.lower()
    if name in ("synthetic", "sim"):
        kw.update(lidar=a.lidar)
        if a.data_root is None:
            kw.update(num_frames=a.num_frames, seed=a.seed, scene=a.scene)
    elif a.version and name.startswith("nuscenes"):
        kw["version"] = a.version
    return get_dataset(a.dataset, a.data_root, a.split, **kw)


def main(argv=None) -> int:
    a = parse_args(argv)
    ds = build(a)
    vs = a.voxel_size or ds.info.voxel_size
    inspect(ds, vs, a.max_frames)
    if a.render:
        if not 0 <= a.frame < len(ds):
            raise UsageError(f"--frame={a.frame}: out of range [0, {len(ds)})")
        f = ds[a.frame]
        render_bev(f, ds.info, a.render, extent=a.extent)
        print(f"rendered {f.frame_id} ({f.num_points} points) to {a.render}")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

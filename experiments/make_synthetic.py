"""Write a synthetic LiDAR dataset in the SemanticKITTI layout.

    python -m experiments.make_synthetic --lidar=spinning --frames 64 --out /tmp/synth [--seed 0]

Layout: OUT/sequences/00 (train), 01 (val), 02 (test, with --test_frames),
each with velodyne/NNNNNN.bin (float32 x,y,z,intensity) and
labels/NNNNNN.label (uint32 raw id | instance << 16), plus OUT/synthetic.json
(class table and parameters). Read it back with
``sfpnet_jax.data.get_dataset('synthetic', OUT, split)``.
"""

from __future__ import annotations

import json
import os
import sys
import time

from absl import flags

from sfpnet_jax.cli import parse_command
from sfpnet_jax.data.simulator import LIDARS, SCENES
from sfpnet_jax.data.synthetic import META_NAME, write_synthetic


def define_flags(fv: flags.FlagValues) -> None:
    flags.DEFINE_enum("lidar", "spinning", tuple(LIDARS), "scan pattern", flag_values=fv)
    flags.DEFINE_integer("frames", 64, "labelled frames (train + val)", flag_values=fv)
    flags.DEFINE_string("out", None, "output root (must not exist unless --overwrite)", required=True,
                        flag_values=fv)
    flags.DEFINE_integer("seed", 0, "simulator seed", flag_values=fv)
    flags.DEFINE_enum("scene", "street", SCENES + ("mixed",), "scene kind", flag_values=fv)
    flags.DEFINE_float("val_fraction", 0.2, "fraction of the frames in the val split", flag_values=fv)
    flags.DEFINE_integer("test_frames", 0, "extra labelled frames in sequence 02", flag_values=fv)
    flags.DEFINE_integer("frames_per_scene", 1, "consecutive frames per scene (sensor drives 1 m per frame)",
                         flag_values=fv)
    flags.DEFINE_bool("overwrite", False, "replace an existing output root", flag_values=fv)
    flags.DEFINE_bool("quiet", False, "no progress lines", flag_values=fv)


def parse_args(argv=None) -> flags.FlagValues:
    return parse_command(define_flags, argv, doc=__doc__)


def main(argv=None) -> int:
    a = parse_args(argv)
    t0 = time.perf_counter()
    progress = None if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    out = write_synthetic(a.out, a.lidar, a.frames, a.seed, a.scene, a.val_fraction, a.test_frames,
                          a.frames_per_scene, overwrite=a.overwrite, progress=progress)
    with open(os.path.join(out, META_NAME)) as f:
        meta = json.load(f)
    dt = time.perf_counter() - t0
    n = sum(meta["frames"].values())
    print(f"wrote {n} frames ({meta['frames']}) to {out} in {dt:.1f}s "
          f"({dt / max(n, 1):.3f}s/frame, {meta['stats']['points_per_frame_mean']:.0f} points/frame)")
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

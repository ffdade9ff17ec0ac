"""Write a synthetic LiDAR dataset in the SemanticKITTI layout.

    python -m experiments.make_synthetic --lidar=spinning --frames 64 --out /tmp/synth [--seed 0]

Layout: OUT/sequences/00 (train), 01 (val), 02 (test, with --test_frames),
each with velodyne/NNNNNN.bin (float32 x,y,z,intensity) and
labels/NNNNNN.label (uint32 raw id | instance << 16), plus OUT/synthetic.json
(class table and parameters). Read it back with
``sfpnet_jax.data.get_dataset('synthetic', OUT, split)``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from sfpnet_jax.data.simulator import LIDARS, SCENES
from sfpnet_jax.data.synthetic import META_NAME, write_synthetic


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.make_synthetic", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lidar", choices=tuple(LIDARS), default="spinning", help="scan pattern")
    p.add_argument("--frames", type=int, default=64, help="labelled frames (train + val)")
    p.add_argument("--out", required=True, help="output root (must not exist unless --overwrite)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene", choices=SCENES + ("mixed",), default="street")
    p.add_argument("--val_fraction", type=float, default=0.2)
    p.add_argument("--test_frames", type=int, default=0, help="extra labelled frames in sequence 02")
    p.add_argument("--frames_per_scene", type=int, default=1,
                   help="consecutive frames per scene (sensor drives 1 m per frame)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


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
    from sfpnet_jax.cli import run

    sys.exit(run(main))

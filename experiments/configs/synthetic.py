"""The embedded default: simulated spinning LiDAR street scenes and a small SFPNet that trains on
a 2-core CPU in minutes (same architecture family: 5 levels, 3 focal levels, global pooling).

Recipe for a short run (312 steps; each choice measured on the simulator's val split, seeds 0
and 1, docs/training.md "The default run"):
* the authors' initialisation (PyTorch/spconv defaults; the model's own, not a config choice);
* ``model.input_scale=(0.1, 0.1, 0.5, 8.0)`` (our addition, off in the authors' network): the
  point features x, y, z, intensity multiplied by constants that bring their standard
  deviations on these scans (13, 8, 1.7 m and 0.12) to ~1 before the input convolution. Raw,
  x and y dominate it and the intensity, which is what tells road, sidewalk and terrain apart,
  is ~100x weaker: 70.3 / 59.2 val mIoU (seeds 0 / 1) without it, 76.6 / 76.1 with it;
* AdamW at lr 6e-3 after a 16-step linear warm-up, then poly decay (lr 3e-3 without warm-up:
  58.9 / 60.0 without the input scale);
* focal loss with class-frequency weights ``w_c = (n_c / n_max)^-0.75``
  (``loss.class_weight_power=0.75``): the scene is a long tail (road ~40% of the points, persons
  and signs ~0.1%); with power 0.5 persons and traffic signs stayed at 0 IoU in 312 steps;
* no drop-path (``drop_path_rate=0``): stochastic depth regularises long runs and only slows a
  short one;
* 0.2 m voxels (a 32-beam scan is sparse; 0.1 m doubles the step time), batch 2, 13 epochs of
  48 frames (312 steps; 10 epochs: 70.2 for seed 0); validation every 5 epochs and at the end;
* four epochs (96 batches, about 2 GB of host batches held at the start) read ahead to size the
  padded shapes, so the run compiles its step once: with one epoch read ahead, the augmented
  frames of the next epochs grew the shapes and the step compiled 4 times (at steps 0, 25, 53
  and 78; 2 epochs: 3 times, 3 epochs: twice). The shapes are saved with each checkpoint, so a
  resumed run pads as the uninterrupted one.
The whole run's time and mIoU are in docs/benchmarks.md ("The default run") and come from
``scripts/bench_train.py --default-run``.
"""

from experiments.configs import base


def get_config():
    c = base.get_config()
    c.dataset = "synthetic"
    c.dataset_kwargs.lidar = "spinning"
    c.dataset_kwargs.num_frames = 60
    c.dataset_kwargs.seed = 0
    c.voxel_size = 0.2
    c.model = base.model_config(m=16, layers=(16, 24, 32, 48, 48), block_reps=1, drop_path_rate=0.0,
                                input_scale=(0.1, 0.1, 0.5, 8.0),
                                # small frames: memory is no limit, and remat="norm" adds 13 s
                                # (41 -> 54 s) to the step's compile
                                remat="none")
    c.batch_size = 2
    c.num_epochs = 13
    # Coarser capacity ladder and four epochs read ahead: one compilation of the step.
    c.capacity_growth = 1.5
    c.shape_warmup_batches = 96
    c.optimizer.lr = 6e-3
    c.optimizer.warmup_steps = 16
    c.loss.class_weight_power = 0.75
    c.checkpoint_every_steps = 50
    c.log_every_steps = 5
    c.eval_every_epochs = 5             # validations at epochs 5, 10 and 13: a learning curve
    return c

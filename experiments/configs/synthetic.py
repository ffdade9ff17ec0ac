"""The embedded default: simulated spinning LiDAR street scenes and a small SFPNet that trains on
a 2-core CPU in minutes (same architecture family: 5 levels, 3 focal levels, global pooling).

Recipe for a short run (312 steps; each choice measured on the simulator's val split):
* the authors' initialisation (PyTorch/spconv defaults; the model's own, not a config choice);
* focal loss with class-frequency weights ``w_c = (n_c / n_max)^-0.75``
  (``loss.class_weight_power=0.75``): the scene is a long tail (road ~40% of the points, persons
  and signs ~0.1%); with power 0.5 and 480 steps persons and traffic signs stayed near 0 IoU
  (59.1 val mIoU), with 0.75 and 312 steps every class is learned (60.0; power 1.0: 58.9);
* no drop-path (``drop_path_rate=0``): stochastic depth regularises long runs and only slows a
  short one;
* lr 3e-3 (AdamW, poly decay), 0.2 m voxels (a 32-beam scan is sparse; 0.1 m doubles the step
  time), batch 2, 13 epochs of 48 frames (312 steps); validation every 5 epochs and at the end;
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
    c.model = base.model_config(m=16, layers=(16, 24, 32, 48, 48), block_reps=1, drop_path_rate=0.0)
    c.batch_size = 2
    c.num_epochs = 13
    # Coarser capacity ladder and four epochs read ahead: one compilation of the step.
    c.capacity_growth = 1.5
    c.shape_warmup_batches = 96
    c.optimizer.lr = 3e-3
    c.loss.class_weight_power = 0.75
    c.checkpoint_every_steps = 50
    c.log_every_steps = 5
    c.eval_every_epochs = 5             # validations at epochs 5, 10 and 13: a learning curve
    return c

"""The embedded default: simulated spinning LiDAR street scenes and a small SFPNet that trains on
a 2-core CPU in minutes (same architecture family: 5 levels, 3 focal levels, global pooling).

Recipe tuned for a short run (480 steps; each choice measured on the simulator's val split):
* the authors' initialisation (PyTorch/spconv defaults; the model's own, not a config choice);
* focal loss with inverse-square-root class-frequency weights (``loss.class_weight_power=0.5``):
  the scene is a long tail (road ~40% of the points, persons and signs ~0.1%); unweighted, the
  nine small classes stay at 0 IoU in 240 steps;
* no drop-path (``drop_path_rate=0``): stochastic depth regularises long runs and only slows a
  240-step one;
* lr 2e-3 (AdamW, poly decay), 0.2 m voxels (a 32-beam scan is sparse; 0.1 m doubles the step
  time), batch 2;
* 20 epochs of 48 frames (480 steps): with 10 or 12 the poly schedule decays before the small
  classes are learned (45.7 / 42.6 val mIoU, person and traffic-sign at 0); validation every 5
  epochs (4 points of a learning curve);
* four epochs (96 batches, about 2 GB of host batches held at the start) read ahead to size the
  padded shapes, so the run compiles its step once: with one epoch read ahead, the augmented
  frames of the next epochs grew the shapes and the step compiled 4 times (at steps 0, 25, 53
  and 78; 2 epochs: 3 times, 3 epochs: twice). The shapes are saved with each checkpoint, so a
  resumed run pads as the uninterrupted one.
Measured: val mIoU 27.9 (unweighted, drop-path 0.1) vs 37.7 (this recipe) after 120 steps; the
whole run's time and mIoU are in docs/training.md ("The default run") and come from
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
    c.num_epochs = 20
    # Coarser capacity ladder and four epochs read ahead: one compilation of the step.
    c.capacity_growth = 1.5
    c.shape_warmup_batches = 96
    c.optimizer.lr = 2e-3
    c.loss.class_weight_power = 0.5
    c.checkpoint_every_steps = 50
    c.log_every_steps = 5
    c.eval_every_epochs = 5             # 4 validations in the default run: a learning curve
    return c

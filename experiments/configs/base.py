"""Settings shared by every experiment config (the paper's training recipe).

Paper: AdamW, lr 8e-4, polynomial decay (power 0.9), 70 epochs, batch 8, drop-path 0.3, focal
loss; augmentation = random rotation about z, random flip of x, y or both, xy scaling in
[0.95, 1.05], translation with std 0.1 per axis. Where the paper is silent we chose:
weight decay 0.01 (AdamW's usual default), focal gamma 2.0, no class weights, no warm-up,
no gradient clipping.
"""

import ml_collections

from sfpnet_jax.train.optim import default_optimizer_config


def model_config(**overrides) -> ml_collections.ConfigDict:
    """SFPNet constructor arguments (the paper configuration by default)."""
    m = ml_collections.ConfigDict(dict(
        m=32, layers=(32, 64, 128, 256, 256), block_reps=2, focal_level=3,
        focal_r=((3, 1, 1, 1),), focal_th=((3, 1, 1, 1),), focal_h=((3, 1, 1, 1),),
        unet_layers=(1, 2, 3, 4, 5), drop_path_rate=0.3, global_pool=True,
        # Our deviation, off as in the authors' network (whose focal_r/th/h[1:] only set a
        # padding, so their dilation is always 1): True makes those entries real dilations.
        focal_dilation=False,
        # Our addition, empty (off) as in the authors' network: per-channel factors of the
        # point features before the input convolution (SFPNetConfig.input_scale).
        input_scale=(),
        # Runtime: the backward pass recomputes the normalisation/activation outputs that feed a
        # convolution or linear layer (SFPNetConfig.remat): at the paper's frame sizes the step's
        # CPU memory falls below the authors' at no cost in step time (docs/memory.md).
        remat="norm",
        # Runtime, chosen per machine (SFPNetConfig): float32 matmuls stay float32 on GPUs/TPUs
        # ("auto"; "high" allows TF32 / 3-pass bf16), and the chunk bound of the accelerator
        # conv lowering comes from the devices' memory (0 = auto; bytes to override).
        matmul_precision="auto", conv_chunk_bytes=0))
    m.update(overrides)
    return m


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.dataset = "synthetic"
    c.data_root = ""                     # empty: the dataset's default (synthetic: generated cache)
    # the reader's keyword arguments; on_bad_frame: 'raise' (a bad frame stops the command with
    # its file named) or 'skip' (left out, counted and listed at the end of every command)
    c.dataset_kwargs = ml_collections.ConfigDict(dict(on_bad_frame="raise"))
    c.train_split = "train"
    c.val_split = "val"
    c.voxel_size = 0.1
    c.voxel_max = 0                      # 0: no cap; else keep the N voxels nearest a random point
    c.point_range = ()                   # () or (xmin, ymin, zmin, xmax, ymax, zmax)
    c.model = model_config()
    c.batch_size = 8                     # frames per step (global, over all devices)
    c.num_epochs = 70
    c.num_train_steps = 0                # 0: num_epochs * steps per epoch
    c.seed = 0
    # the optimizer's defaults live in one place (sfpnet_jax.train.optim); here only what a run
    # sets itself: the schedule's length (0: the run's own number of steps) and clipping off
    # as a float (0.0), so that --config.optimizer.clip_grad_norm=1.0 overrides it
    c.optimizer = default_optimizer_config()
    c.optimizer.total_steps = 0
    c.optimizer.clip_grad_norm = 0.0
    # class_weight_power > 0 and no explicit class_weights: w_c = (n_c / max n)^-power from the
    # train split's label counts (0.5: inverse square root of the frequency); 0: unweighted.
    c.loss = ml_collections.ConfigDict(dict(gamma=2.0, class_weights=(), class_weight_power=0.0))
    c.augment = ml_collections.ConfigDict(dict(
        rotate_z=True, flip=True, scale_min=0.95, scale_max=1.05, translate_std=0.1))
    c.compute_dtype = "float32"          # or "bfloat16" (matmuls and activations; params stay fp32)
    c.tile = 256                         # rulebook tile size
    c.capacity_growth = 1.25
    # neighbour tables of the training batches: "host" (NumPy in the data workers), "device"
    # (inside the train step), "auto" (device on GPUs, host on CPUs and TPUs: docs/engine.md)
    c.tables = "auto"
    c.shape_warmup_batches = 8           # batches read ahead to size the padded shapes (fewer compiles)
    c.num_workers = 2                    # grain worker processes (0: in the main process)
    c.prefetch = 2                       # batches buffered per worker
    c.log_every_steps = 10
    c.eval_every_epochs = 1
    c.eval_max_frames = 0                # 0: the whole val split
    c.checkpoint_every_steps = 200
    c.keep_checkpoints = 3
    c.tta_votes = 1                      # votes during training-time validation (evaluate: --tta)
    return c

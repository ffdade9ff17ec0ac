"""The benchmark frame and batch: a simulated spinning-LiDAR frame voxelized and packed as
the training loop packs it, in the default (synthetic) or the paper configuration. Shared by
``bench_train``, ``bench_memory``, ``bench_infer`` and :mod:`harness.official`, so that every
benchmark and the authors' network see the same voxels."""

from __future__ import annotations

import time


def lidar_of(text: str | None):
    """``"64x1900"`` -> the simulator's spinning ``LidarSpec`` with 64 beams and 1900 azimuth
    steps (the ``--paper_lidar`` flag of ``bench_train`` and ``bench_infer``); None or ``""``
    -> None (the default spinning LiDAR, 32 x 1100)."""
    if not text:
        return None
    import dataclasses

    from sfpnet_jax.data.simulator import LIDARS

    beams, _, azimuth = text.lower().partition("x")
    try:
        b, a = int(beams), int(azimuth)
    except ValueError:
        raise SystemExit(f"--paper_lidar: expected BEAMSxAZIMUTH (e.g. 64x1900), got {text!r}") from None
    if b < 1 or a < 1:
        raise SystemExit(f"--paper_lidar: beams and azimuth steps must be >= 1, got {text!r}")
    return dataclasses.replace(LIDARS["spinning"], n_beams=b, n_azimuth=a)


def paper_frame_batch(which: str, voxel_size: float, batch: int, dtype: str, lidar=None):
    """Config, model config, voxelized frames and the packed host batch of the benchmark
    (``lidar``: a simulator ``LidarSpec`` for the frames instead of the default spinning one).

    ``which`` is ``"paper"`` (the PandaSet config's model at ``voxel_size``) or anything else
    for the synthetic config as it is. Returns ``(config, info, model_cfg, frames, voxelized
    frames, host batch, host seconds per frame)``."""
    import numpy as np

    from experiments import common
    from sfpnet_jax.data import pipeline as input_pipeline
    from sfpnet_jax.data import simulate_frame

    config = common.load_config("synthetic")
    if which == "paper":
        config.model = common.load_config("pandaset").model      # the paper configuration
        config.voxel_size = voxel_size
    config.compute_dtype = dtype
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    frames = [simulate_frame("spinning" if lidar is None else lidar, seed=s) for s in range(batch)]
    vox = input_pipeline.Voxelizer(float(config.voxel_size), True)
    aug = input_pipeline.Augment.from_config(config.augment)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    fv = [vox(f, aug(f.points, rng), rng) for f in frames]
    config.batch_size = batch
    pack = input_pipeline.packer(config, model_cfg, 1, False, info.ignore_label)
    host = pack(fv)
    t_host = (time.perf_counter() - t0) / batch
    return config, info, model_cfg, frames, fv, host, t_host


def first_device(host):
    """The first device's slice of a packed host batch (leading device axis dropped)."""
    import jax
    import numpy as np

    return jax.tree_util.tree_map(lambda x: np.asarray(x)[0], host)

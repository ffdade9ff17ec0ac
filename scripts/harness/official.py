"""The authors' network, built from the user's copy of their repository
(``DIR/model/backbone.py``; never copied into this project) and run on a CPU-only torch.

The CPU-only patches are applied at import time (stand-ins in ``sys.modules``, spconv's CUDA
stream getter, the positional embedding's device); their files are not edited. Needs torch
and spconv (the ``spconv`` extra). Used by ``bench_train --official``, ``bench_memory
--official`` and ``bench_infer --official``; ``bench_sparse`` uses :func:`patch_spconv_cpu_stream`
for spconv's ``SubMConv3d`` alone.
"""

from __future__ import annotations

import os
import pathlib
import resource
import sys
import time

from harness.frames import first_device, paper_frame_batch
from harness.rounds import serve_rounds
from harness.rss import reset_hwm, vm_bytes


def patch_spconv_cpu_stream() -> None:
    """spconv's CPU backward asks for a CUDA stream, which CPU-only torch cannot give: its
    stream getters return 0 instead."""
    from spconv.pytorch import cppcore
    import spconv.pytorch.ops as spops

    cppcore.get_current_stream = lambda: 0
    if hasattr(spops, "get_current_stream"):
        spops.get_current_stream = lambda: 0


def patch_official_imports() -> None:
    """Make the authors' code import and run on a CPU-only torch, without editing their files:
    a ``scatter_mean`` stand-in for ``torch_scatter`` (no CPU wheel here), ``timm``'s DropPath
    (the only thing they use from it), and spconv's CUDA stream getter on the CPU path."""
    import types

    import torch

    if "torch_scatter" not in sys.modules:
        def scatter_mean(src, index, dim=0):
            n = int(index.max()) + 1 if index.numel() else 0
            out = torch.zeros((n,) + src.shape[1:], dtype=src.dtype).index_add_(dim, index, src)
            cnt = torch.zeros(n, dtype=src.dtype).index_add_(0, index, torch.ones_like(index, dtype=src.dtype))
            return out / cnt.clamp(min=1).view(-1, *([1] * (src.dim() - 1)))

        sys.modules["torch_scatter"] = types.SimpleNamespace(scatter_mean=scatter_mean)
    try:
        import timm.models.layers  # noqa: F401
    except ImportError:
        class DropPath(torch.nn.Module):
            def __init__(self, drop_prob=0.0):
                super().__init__()
                self.drop_prob = float(drop_prob)

            def forward(self, x):
                if self.drop_prob == 0.0 or not self.training:
                    return x
                keep = 1.0 - self.drop_prob
                mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
                return x * mask / keep

        layers = types.ModuleType("timm.models.layers")
        layers.DropPath = DropPath
        models = types.ModuleType("timm.models")
        models.layers = layers
        timm = types.ModuleType("timm")
        timm.models = models
        sys.modules.update({"timm": timm, "timm.models": models, "timm.models.layers": layers})
    patch_spconv_cpu_stream()


def import_backbone(official_dir: str):
    """The authors' ``model.backbone`` module from ``official_dir`` (their repository), with
    :func:`patch_official_imports` applied first and their positional embedding made to run on
    CPU tensors (:func:`patch_cpu_positional_embedding`)."""
    patch_official_imports()
    sys.path.insert(0, str(pathlib.Path(official_dir).resolve()))
    from model import backbone                                  # the user's copy of their code

    patch_cpu_positional_embedding(backbone)
    return backbone


def patch_cpu_positional_embedding(backbone) -> None:
    """Their ``Cosine_aug.forward`` moves a tensor to ``xyz.get_device()``, which is -1 for a CPU
    tensor: on a CPU tensor it is given a view of ``xyz`` whose ``get_device()`` says ``"cpu"``
    (patched once per module)."""
    orig_pe = backbone.Cosine_aug.forward
    if getattr(orig_pe, "_cpu_patched", False):
        return

    def cpu_pe(self, xyz):
        # theirs moves a tensor to xyz.get_device(), which is -1 for a CPU tensor
        if xyz.get_device() < 0:
            xyz = xyz.view_as(xyz)
            xyz.get_device = lambda: "cpu"
        return orig_pe(self, xyz)

    cpu_pe._cpu_patched = True
    backbone.Cosine_aug.forward = cpu_pe


def build_semantic(backbone, mc):
    """The authors' ``Semantic`` network with the sizes of our model config ``mc``."""
    return backbone.Semantic(
        input_c=mc.input_c, m=mc.m, classes=mc.classes, block_reps=mc.block_reps, layers=list(mc.layers),
        focal_r=[list(x) for x in mc.focal_r], focal_th=[list(x) for x in mc.focal_th],
        focal_h=[list(x) for x in mc.focal_h], drop_path_rate=mc.drop_path_rate,
        unet_layers=list(mc.unet_layers))


def official_bench(official_dir: str, steps: int, voxel_size: float, threads: int,
                   serve: bool = False, lidar=None) -> dict:
    """Runs inside a subprocess: the authors' ``Semantic`` network, paper configuration, one
    frame (the same voxels as ours), AdamW; median train step after warm-up (``serve``: the
    steps come in rounds, :func:`harness.rounds.serve_rounds`).

    Memory as ``bench_memory --run-cpu`` measures ours: ``rss_first_step_hwm_bytes`` is the
    process's peak RSS up to and including the first step, ``rss_steady_hwm_bytes`` the peak over
    the timed steps after VmHWM was reset following the first step (the steady state), and
    ``peak_rss_mb`` (MiB) the larger of the two: the whole run's peak."""
    import numpy as np
    import torch

    backbone = import_backbone(official_dir)
    import spconv.pytorch as spconv

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    config, info, mc, frames, fv, host, _ = paper_frame_batch("paper", voxel_size, 1, "float32", lidar)
    host0 = first_device(host)
    lv = host0.levels[0]
    n = int(np.asarray(lv.valid).sum())
    coords = np.asarray(lv.coords)[:n].astype(np.int64)
    coords[:, 1:] -= coords[:, 1:].min(0)
    feats = np.asarray(host0.feats)[:n]
    labels = np.asarray(host0.labels)[:n].astype(np.int64)
    net = build_semantic(backbone, mc)
    net.train()
    opt_cfg = config.optimizer
    opt = torch.optim.AdamW(net.parameters(), lr=float(opt_cfg.lr), weight_decay=float(opt_cfg.weight_decay))
    idx = torch.from_numpy(coords.astype(np.int32))
    shape = (coords[:, 1:].max(0) + 1).tolist()
    f_t = torch.from_numpy(feats)
    xyz = torch.from_numpy(feats[:, :3].copy())
    batch_ids = torch.zeros(n, dtype=torch.long)
    y = torch.from_numpy(labels)
    loss_fn = torch.nn.CrossEntropyLoss(ignore_index=int(info.ignore_label))

    def step():
        opt.zero_grad(set_to_none=True)
        st = spconv.SparseConvTensor(f_t, idx, shape, 1)
        loss = loss_fn(net(st, xyz, batch_ids), y)
        loss.backward()
        opt.step()
        return loss.item()

    rss_before_first = vm_bytes("VmRSS")
    t0 = time.perf_counter()
    loss = step()
    first = time.perf_counter() - t0
    total_peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    first_hwm = vm_bytes("VmHWM")
    hwm_reset = reset_hwm()

    def run_steps(k: int) -> list[float]:
        nonlocal loss
        out = []
        for _ in range(k):
            t0 = time.perf_counter()
            loss = step()
            out.append(time.perf_counter() - t0)
        return out

    rounds = serve_rounds(run_steps, steps) if serve else [run_steps(steps)]
    times = [t for r in rounds for t in r]
    steady_hwm = vm_bytes("VmHWM") if hwm_reset else None
    return {"config": "official", "torch_threads": threads, "torch": torch.__version__,
            "spconv": __import__("spconv").__version__, "voxels_per_frame": float(n),
            "params": sum(p.numel() for p in net.parameters()), "first_step_s": first,
            "step_s_median": float(np.median(times)), "step_s_all": times, "step_s_rounds": rounds,
            "loss": loss,
            "peak_rss_mb": max(total_peak_mb, (first_hwm or 0) / 2**20, (steady_hwm or 0) / 2**20),
            "rss_before_first_step_bytes": rss_before_first, "rss_first_step_hwm_bytes": first_hwm,
            "hwm_reset": hwm_reset, "rss_steady_hwm_bytes": steady_hwm,
            "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),
            "loss_fn": "cross-entropy (theirs trains with their own loss; the loss is negligible in time)"}

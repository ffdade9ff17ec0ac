"""The default training run end to end (``bench_train.py --default-run``): ``python -m
experiments.train`` as a newcomer runs it, its final checkpoint evaluated, and the result
against the target kept here, not in a unit test (:data:`TARGET_S`, :data:`TARGET_MIOU`, every
class above 0)."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[2]


# The default run's targets: the whole run (generation, compilation, training, validation) in
# 8 minutes on a 2-core CPU, val mIoU >= 70 with every class above 0.
TARGET_S = 480
TARGET_MIOU = 0.70


def default_run(workdir: str | None = None, plot: str | None = None) -> dict:
    """``python -m experiments.train`` as a newcomer runs it: fresh data and XLA caches (data
    generation and every compilation count), then the per-class IoU of its final checkpoint
    (``experiments.evaluate``, not timed) and the learning curve from ``metrics.jsonl``
    (``plot``: drawn to that PNG by ``scripts/plot_default_run.py``)."""
    from sfpnet_jax.train import read_jsonl

    tmp = pathlib.Path(tempfile.mkdtemp(prefix="sfpnet_default_run_"))
    wd = pathlib.Path(workdir) if workdir else tmp / "run"
    env = dict(os.environ, SFPNET_JAX_CACHE_DIR=str(tmp / "data"), SFPNET_JAX_XLA_CACHE=str(tmp / "xla"))
    launched = time.time()
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "experiments.train", f"--workdir={wd}"], cwd=REPO,
                         capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        print(res.stderr[-3000:], file=sys.stderr)
        return {"default_run_wall_s": wall, "returncode": res.returncode, "meets_target": False}
    records = read_jsonl(str(wd / "metrics.jsonl"))
    loss = [(r["time"] - launched, r["train/loss"]) for r in records if "train/loss" in r]
    val = [(r["time"] - launched, r["step"], r["val/miou"]) for r in records if "val/miou" in r]
    ev_json = wd / "eval_final.json"
    subprocess.run([sys.executable, "-m", "experiments.evaluate", f"--workdir={wd}", f"--out={ev_json}"],
                   cwd=REPO, capture_output=True, text=True, env=env, check=True)
    ev = json.loads(ev_json.read_text())
    per_class = {n: ev["iou"][n] for n in ev["iou"]} if isinstance(ev.get("iou"), dict) else ev.get("iou")
    ious = list(per_class.values()) if isinstance(per_class, dict) else list(per_class or [])
    miou = ev.get("miou")
    out = {"default_run_wall_s": wall, "default_run_val_miou": miou, "per_class_iou": per_class,
           "every_class_nonzero": bool(ious) and all((v or 0) > 0 for v in ious),
           "val_curve": val, "loss_curve": loss, "returncode": res.returncode,
           "target_s": TARGET_S, "target_miou": TARGET_MIOU, "stdout_tail": res.stdout[-4000:]}
    out["meets_target"] = bool(wall <= TARGET_S and miou is not None and miou >= TARGET_MIOU
                               and out["every_class_nonzero"])
    if plot:
        from plot_default_run import plot_default_run

        plot_default_run(out, plot)
    return out

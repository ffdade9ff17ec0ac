"""The default run's learning curve: train loss and val mIoU against wall time, from the
``default_run`` result of ``bench_train.py --default-run --json J`` (``docs/default_run.png``
is drawn from ``docs/default_run.json``).

    python scripts/plot_default_run.py JSON PNG

``bench_train.py --default-run --default-run-plot PNG`` draws it right after the run, and
``bench_train.py --plot-from JSON --default-run-plot PNG`` is this command.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from sfpnet_jax.errors import UserInputError


class PlotInputError(UserInputError):
    """The JSON holds no default-run result to draw (printed as ``error: ...``, exit 2)."""


def plot_default_run(out: dict, path: str) -> None:
    """The learning curve of a ``harness.default_run.default_run`` result: train loss and val
    mIoU against wall time, written to the PNG ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loss, val = out["loss_curve"], out["val_curve"]
    wall, miou = out["default_run_wall_s"], out["default_run_val_miou"]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot([t / 60 for t, _ in loss], [v for _, v in loss], color="tab:blue", lw=1)
    ax.set_xlabel("wall time (min, data generation and compilation included)")
    ax.set_ylabel("train loss (focal)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot([t / 60 for t, _, _ in val], [100 * v for _, _, v in val], "o-", color="tab:red")
    ax2.set_ylabel("val mIoU (%)", color="tab:red")
    target = out.get("target_miou")
    if target is not None:                # the run's mIoU target, dotted
        ax2.axhline(100 * target, color="tab:red", ls=":", lw=0.8)
    ax.set_title(f"python -m experiments.train: {wall / 60:.1f} min, val mIoU {100 * (miou or 0):.1f}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_from_json(json_path: str, png: str) -> None:
    """Redraw the plot from the ``default_run`` entry of a saved ``bench_train.py --json``."""
    path = pathlib.Path(json_path)
    if not path.is_file():
        raise PlotInputError(f"{json_path}: no such file (a saved bench_train.py --default-run --json result)")
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise PlotInputError(f"{json_path}: not JSON ({e})") from None
    run = saved.get("default_run") if isinstance(saved, dict) else None
    if not isinstance(run, dict) or "loss_curve" not in run:
        raise PlotInputError(f"{json_path}: no 'default_run' result with a learning curve (written by "
                             "bench_train.py --default-run --json; a failed run has none)")
    plot_default_run(run, png)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("json", help="a saved bench_train.py --default-run --json result")
    ap.add_argument("png", help="the PNG to write")
    args = ap.parse_args(argv)
    plot_from_json(args.json, args.png)
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))

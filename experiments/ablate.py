"""The paper's ablation table, all variants x seeds trained at once in one vmapped program.

    python -m experiments.ablate [--dataset=synthetic] [--data_root=DIR] [--seeds=3] [--workdir=W]
           [--variants=optimal,focal_minus1,no_global_pool,no_sfp] [--tta=1] [--config.field=value ...]
    python -m experiments.ablate --config=experiments/configs/ablate.py:nuscenes --data_root=DIR \
           --config.ablation.seeds=2

The defaults are ``experiments/configs/ablate.py`` (``--dataset=NAME`` without ``--config``
selects ``ablate.py:NAME``); ``--seeds``/``--variants``/``--tta`` are shorthands for
``--config.ablation.*``.

Variants (only :class:`~sfpnet_jax.model.sfpnet.Switches` differ, so they share one compiled
step): ``optimal`` = all focal levels + global pooling; ``focal_minus1`` = one focal level
fewer (the paper: 2 instead of 3); ``no_global_pool``; ``no_sfp`` = no SFP blocks. Each seed s
initialises from ``PRNGKey(config.seed + s)`` (the same for every variant: paired comparison);
all entries see the same batches and dropout key. Checkpoints hold the stacked state in
``W/checkpoints``; rerunning the same command resumes (or, when finished, only evaluates).

The entries can be split over devices (``--entry_shards``): each device trains its share of
the entries on the same batches, with no communication between them. On a CPU host the default
asks JAX for one CPU device per core (one program's loops run on one core; two devices' programs
run on two), which makes the whole stacked step cheaper than the variants' steps one by one.

Writes ``W/ablation.json`` and ``W/ablation.png`` and prints the table in the paper's layout:
variant, mIoU mean +- std over seeds, change against the optimal design (and the paper's).

Defaults for ``--dataset=synthetic`` (``experiments/configs/ablate.py``; so that 12 entries finish on a
shared 2-core CPU in ~10 minutes): a small SFPNet (m=8, 3 U-Net levels of 8/12/16 channels, 1 block per level, 3
focal levels) and ``num_train_steps=30``; any ``--config.*`` given overrides them, e.g. the
synthetic config's own model: ``--config.model.m=16 --config.model.layers='(16,24,32,48,48)'
--config.model.unet_layers='(1,2,3,4,5)'``. ``--config=experiments/configs/ablate.py:synthetic_long``
is that model with the default run's recipe, 240 steps and 2 seeds (8 entries split over two CPU
devices, ~6 s per step, 24.6 min on a 2-core CPU; 37.5 min on one device); its table is in the
README.
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np
from absl import flags

from experiments import common, variants
from sfpnet_jax.cli import UsageError
from sfpnet_jax.data import SkipLog
from sfpnet_jax.train.config import jsonable
from sfpnet_jax.train.evaluator import Evaluator
from sfpnet_jax.train.loop import train_and_evaluate
from sfpnet_jax.train.validate import validate_config
from sfpnet_jax.train.variants import stacked_switches


def format_ablation_table(rows: list[dict], vs: list[variants.Variant], focal_level: int, title: str) -> str:
    """Rows of the paper's ablation table: design | mIoU (mean +- std) | delta | paper deltas."""
    paper_names = [n for n, _ in vs[0].paper] if vs and vs[0].paper else []
    head = ["design", "mIoU (mean ± std)", "Δ"] + [f"paper Δ {n}" for n in paper_names] + ["seeds"]
    body = []
    for v, r in zip(vs, rows):
        paper = dict(v.paper)
        body.append([v.describe(focal_level), f"{r['mean']:.1f} ± {r['std']:.1f}",
                     "-" if v is vs[0] else f"{r['delta']:+.1f}"]
                    + [("-" if v is vs[0] else f"{paper[n]:+.1f}") if n in paper else "?" for n in paper_names]
                    + [" ".join(f"{x:.1f}" for x in r["miou"])])
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    line = lambda cells: "  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w)
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    sep = "-" * len(line(head))
    return "\n".join([title, sep, line(head), sep] + [line(b) for b in body] + [sep])


def plot_ablation(rows: list[dict], vs: list[variants.Variant], focal_level: int, path: pathlib.Path,
                  title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 2, 1)
    x = np.arange(len(rows))
    means = [r["mean"] for r in rows]
    ax.bar(x, means, yerr=[r["std"] for r in rows], capsize=4, color=["C0"] + ["C1"] * (len(rows) - 1))
    for i, r in enumerate(rows):
        ax.scatter(np.full(len(r["miou"]), i), r["miou"], color="k", s=8, zorder=3)
    ax.set_xticks(x, [v.name for v in vs], rotation=20, fontsize=8)
    ax.set_ylabel("val mIoU (%)")
    lo = min(min(r["miou"]) for r in rows)
    ax.set_ylim(max(0.0, lo - 5), max(max(r["miou"]) for r in rows) + 3)
    ax.set_title("mIoU, mean ± std over seeds", fontsize=9)
    ax2 = fig.add_subplot(1, 2, 2)
    names = [n for n, _ in vs[0].paper] if vs[0].paper else []
    w = 0.8 / (1 + len(names))
    ax2.bar(x - 0.4 + w / 2, [r["delta"] for r in rows], w, label="this run")
    for j, n in enumerate(names):
        ax2.bar(x - 0.4 + w / 2 + (j + 1) * w, [dict(v.paper).get(n, np.nan) for v in vs], w, label=f"paper, {n}")
    ax2.axhline(0, color="k", lw=0.8)
    ax2.set_xticks(x, [v.name for v in vs], rotation=20, fontsize=8)
    ax2.set_ylabel("Δ mIoU vs optimal (points)")
    ax2.legend(fontsize=7)
    ax2.set_title("change against the optimal design", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def run_ablation(config, workdir: str | pathlib.Path, *, seeds: int = 3, names: list[str] | None = None,
                 votes: int = 1, quiet: bool = False, stop_after: int | None = None, mesh=None) -> dict:
    """Train + evaluate every variant x seed; returns the JSON payload (also written)."""
    workdir = pathlib.Path(workdir)
    common.save_config(workdir, config)
    vs = [variants.BY_NAME[n] for n in (names or [v.name for v in variants.ABLATIONS])]
    entries = variants.entries_for(vs, list(range(seeds)))
    info = common.dataset_info(config)
    model_cfg = common.model_config(config, info)
    if not quiet:
        where = f" on {mesh.devices.size} devices" if mesh is not None and mesh.devices.size > 1 else ""
        print(f"{len(entries)} entries ({len(vs)} variants x {seeds} seeds) in one vmapped program{where}: "
              + ", ".join(e.name for e in entries), flush=True)
    t0 = time.perf_counter()
    res = train_and_evaluate(config, workdir, entries=entries, validate=False, quiet=quiet,
                             stop_after=stop_after, mesh=mesh)
    t1 = time.perf_counter()
    val_ds = common.make_dataset(config, config.val_split)
    evaluator = Evaluator(config, model_cfg, mesh, vmapped=True)
    skips = SkipLog(res.skipped_frames)
    results = evaluator.evaluate({"params": res.state.params, "batch_stats": res.state.batch_stats}, val_ds,
                                 switches=stacked_switches(entries, model_cfg.focal_level), votes=votes,
                                 max_frames=int(config.eval_max_frames), skips=skips)
    t2 = time.perf_counter()
    rows = variants.summarize(entries, results, vs)
    title = (f"Ablation on {info.name} {config.val_split} ({len(val_ds)} frames), {res.steps}/{res.total_steps} "
             f"steps, {seeds} seed(s), per-point mIoU")
    table = format_ablation_table(rows, vs, model_cfg.focal_level, title)
    payload = {
        "dataset": config.dataset, "split": config.val_split, "steps": res.steps, "total_steps": res.total_steps,
        "seeds": seeds, "votes": votes, "focal_level": model_cfg.focal_level,
        "variants": [{"name": v.name, "design": v.describe(model_cfg.focal_level),
                      "switches": {"focal_levels": int(v.switches(model_cfg.focal_level).focal_levels),
                                   "global_pool": v.global_pool, "sfp_blocks": v.sfp_blocks},
                      "paper_delta": dict(v.paper), **r} for v, r in zip(vs, rows)],
        "entries": [{"name": e.name, "variant": e.variant.name, "seed": e.seed, "miou": 100 * r["miou"],
                     "macc": 100 * r["macc"], "oa": 100 * r["oa"],
                     "iou": {c: (None if np.isnan(x) else 100 * float(x)) for c, x in zip(info.class_names, r["iou"])},
                     "skipped_steps": int(res.skipped[i]), "final_train_loss": float(res.final_loss[i])}
                    for i, (e, r) in enumerate(zip(entries, results))],
        "timing_s": {"train": t1 - t0, "train_loop": res.seconds, "first_step": res.first_step_s,
                     "eval": t2 - t1, "total": t2 - t0},
        "resumed_from": res.resumed_from, "compiled_train_shapes": res.compiled_shapes, "table": table,
        "skipped_frames": [{"path": p, "reason": r} for p, r in skips.entries],
    }
    (workdir / "ablation.json").write_text(json.dumps(jsonable(payload), indent=1))
    plot_ablation(rows, vs, model_cfg.focal_level, workdir / "ablation.png", title.split(",")[0])
    if not quiet:
        print("\n" + table)
        if res.skipped.any():
            print("non-finite steps skipped per entry: "
                  + ", ".join(f"{e.name}={int(s)}" for e, s in zip(entries, res.skipped) if s))
        print(f"train {t1 - t0:.0f} s (first step {res.first_step_s:.0f} s), eval {t2 - t1:.0f} s; "
              f"wrote {workdir / 'ablation.json'} and {workdir / 'ablation.png'}")
        print(skips.summary())
    return payload


def define_flags(fv: flags.FlagValues) -> None:
    flags.DEFINE_string("dataset", "synthetic", "without --config: experiments/configs/ablate.py:<dataset>",
                        flag_values=fv)
    flags.DEFINE_string("data_root", None, "the dataset's root folder (config.data_root)", flag_values=fv)
    flags.DEFINE_string("workdir", None, "default: runs/ablate_<dataset>", flag_values=fv)
    flags.DEFINE_integer("num_devices", None, "default: all local devices (with --entry_shards on a CPU "
                         "host: that many CPU devices)", flag_values=fv)
    flags.DEFINE_integer("entry_shards", None, "devices that split the entries between them (each trains "
                         "its share on the same batches); default: on a CPU host one CPU device per core "
                         "(the largest divisor of the entry count), else 1", flag_values=fv)
    flags.DEFINE_integer("seeds", None, "shorthand for --config.ablation.seeds", flag_values=fv)
    flags.DEFINE_list("variants", None, "shorthand for --config.ablation.variants (comma-separated; the first "
                      f"is the reference; from {', '.join(variants.BY_NAME)})", flag_values=fv)
    flags.DEFINE_integer("tta", None, "shorthand for --config.ablation.tta", flag_values=fv)


def _default_config(fv: flags.FlagValues) -> str:
    common.config_file(fv.dataset)  # an unknown dataset fails here, naming the choices
    return f"{common.config_file('ablate')}:{fv.dataset.lower().replace('-', '_').replace('.', '')}"


def main(argv: list[str] | None = None) -> int:
    args = common.parse_command_line(argv, define_flags, doc=__doc__, default_config=_default_config)
    config = args.config
    if args.data_root:
        config.data_root = args.data_root
    for name in ("seeds", "variants", "tta"):
        if getattr(args, name) is not None:
            config.ablation[name] = tuple(getattr(args, name)) if name == "variants" else getattr(args, name)
    validate_config(config)
    names = [n.strip() for n in config.ablation.variants if n.strip()]
    unknown = [n for n in names if n not in variants.BY_NAME]
    if unknown:
        raise UsageError(f"unknown variant(s) {unknown}; choose from {sorted(variants.BY_NAME)}")
    if int(config.ablation.seeds) < 1:
        raise UsageError(f"config.ablation.seeds={config.ablation.seeds}: must be >= 1")
    from experiments.train import enable_compilation_cache
    from sfpnet_jax.train.parallel import make_stacked_mesh

    num_entries = len(names) * int(config.ablation.seeds)
    try:
        mesh = make_stacked_mesh(num_entries, args.num_devices, args.entry_shards)
    except ValueError as e:
        raise UsageError(f"--entry_shards={args.entry_shards}, --num_devices={args.num_devices} "
                         f"({len(names)} variants x {config.ablation.seeds} seeds): {e}") from None
    enable_compilation_cache()
    run_ablation(config, args.workdir or f"runs/ablate_{config.dataset}", seeds=int(config.ablation.seeds),
                 names=names, votes=int(config.ablation.tta), mesh=mesh)
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

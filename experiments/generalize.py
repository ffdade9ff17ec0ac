"""Cross-sensor generalisation (the paper's main claim) on the simulated scan patterns.

    python -m experiments.generalize [--steps N] [--workdir W] [--frames F] [--patterns a,b,c]
           [--config.field=value ...]

For every training pattern (``spinning``, ``solid_state``, ``hybrid_solid``: the synthetic
dataset's ``lidar=``) SFPNet and the no-SFP-block baseline train side by side in one vmapped
program (2 entries, same init seed, same batches), then both are evaluated (per point) on the
val split of every pattern. All patterns share the 12-class synthetic label table and the 4
input channels (xyz + intensity), so one model config fits all.

Prints the train-pattern x test-pattern mIoU tables of both models and their difference, writes
``W/generalize.json`` and the heat maps ``W/generalize.png``. Each training run checkpoints in
``W/train_<pattern>``; rerunning the same command resumes / only re-evaluates.

Defaults (a shared 2-core CPU): ``experiments/configs/generalize.py``, the small model of
``ablate.py``, 30 steps and 40 frames (32 train / 8 val) per pattern; ``--steps``, ``--frames``
and ``--patterns`` are shorthands for its fields, ``--config.model.*`` selects another model.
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
from sfpnet_jax.sparse.batch import ShapeStabilizer
from sfpnet_jax.train.config import jsonable
from sfpnet_jax.train.evaluator import Evaluator
from sfpnet_jax.train.loop import StepCache, train_and_evaluate
from sfpnet_jax.train.validate import validate_config
from sfpnet_jax.train.variants import Entry, stacked_switches

PATTERNS = ("spinning", "solid_state", "hybrid_solid")   # the simulator's scan patterns
MODELS = (variants.OPTIMAL, variants.NO_SFP)
MODEL_LABELS = {"optimal": "SFPNet", "no_sfp": "no SFP blocks"}


def pattern_config(base, pattern: str):
    c = base.copy_and_resolve_references()
    with c.unlocked():
        c.dataset_kwargs.lidar = pattern
    return c


def format_matrix(m: np.ndarray, patterns, title: str) -> str:
    w = max(12, max(len(p) for p in patterns) + 1)
    lines = [title, "train \\ test".ljust(w) + "".join(p.rjust(w) for p in patterns)]
    for p, row in zip(patterns, m):
        lines.append(p.ljust(w) + "".join(f"{x:{w}.1f}" for x in row))
    return "\n".join(lines)


def plot(mats: dict, patterns, path: pathlib.Path, title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = list(mats)
    fig = Figure(figsize=(4.2 * len(names), 4.0))
    FigureCanvasAgg(fig)
    for j, name in enumerate(names):
        m = mats[name]
        ax = fig.add_subplot(1, len(names), j + 1)
        diff = name.startswith("Δ")
        lim = max(1e-6, float(np.nanmax(np.abs(m)))) if diff else None
        im = ax.imshow(m, cmap="RdBu" if diff else "viridis", vmin=-lim if diff else 0,
                       vmax=lim if diff else max(1.0, float(np.nanmax(m))))
        for (a, b), x in np.ndenumerate(m):
            ax.text(b, a, f"{x:.1f}", ha="center", va="center", fontsize=9,
                    color="k" if diff or x > 0.6 * np.nanmax(m) else "w")
        ax.set_xticks(range(len(patterns)), patterns, fontsize=8, rotation=15)
        ax.set_yticks(range(len(patterns)), patterns, fontsize=8)
        ax.set_xlabel("test pattern")
        if j == 0:
            ax.set_ylabel("train pattern")
        ax.set_title(name, fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def run_generalize(config, workdir: str | pathlib.Path, patterns=PATTERNS, *, quiet: bool = False,
                   mesh=None) -> dict:
    from sfpnet_jax.train.parallel import make_stacked_mesh

    workdir = pathlib.Path(workdir)
    common.save_config(workdir, config)
    entries = [Entry(v, 0) for v in MODELS]
    mesh = mesh or make_stacked_mesh(len(entries))     # on a CPU host: one entry per core
    cfgs = {p: pattern_config(config, p) for p in patterns}
    infos = {p: common.dataset_info(c) for p, c in cfgs.items()}
    model_cfgs = {p: common.model_config(c, infos[p]) for p, c in cfgs.items()}
    if len(set(model_cfgs.values())) != 1:
        raise UsageError("the scan patterns need different model configs (classes/channels)")
    model_cfg = model_cfgs[patterns[0]]
    val = {p: common.make_dataset(cfgs[p], cfgs[p].val_split) for p in patterns}
    steps = StepCache()                                # one compiled step for all three trainings
    train_shapes = ShapeStabilizer(infos[patterns[0]].ignore_label)
    evaluator = Evaluator(config, model_cfg, mesh, vmapped=True)      # one compiled evaluation
    switches = stacked_switches(entries, model_cfg.focal_level)
    miou = np.zeros((len(MODELS), len(patterns), len(patterns)))
    runs = {}
    t0 = time.perf_counter()
    skips = SkipLog()                   # frames skipped as bad, over every run and split
    for a, p in enumerate(patterns):
        if not quiet:
            print(f"\n== train on {p}: {', '.join(MODEL_LABELS[v.name] for v in MODELS)} (vmapped)", flush=True)
        t1 = time.perf_counter()
        res = train_and_evaluate(cfgs[p], workdir / f"train_{p}", entries=entries, validate=False, quiet=quiet,
                                 mesh=mesh, steps=steps, stabilizer=train_shapes)
        for path, reason in res.skipped_frames:
            skips.add(path, reason)
        t2 = time.perf_counter()
        variables = {"params": res.state.params, "batch_stats": res.state.batch_stats}
        for b, q in enumerate(patterns):
            results = evaluator.evaluate(variables, val[q], switches=switches,
                                         max_frames=int(config.eval_max_frames), skips=skips)
            for v, r in enumerate(results):
                miou[v, a, b] = 100 * r["miou"]
        runs[p] = {"steps": res.steps, "train_s": t2 - t1, "eval_s": time.perf_counter() - t2,
                   "first_step_s": res.first_step_s, "resumed_from": res.resumed_from,
                   "skipped_steps": res.skipped.tolist(), "final_train_loss": res.final_loss.tolist()}
    total = time.perf_counter() - t0
    tables = [format_matrix(miou[v], patterns, f"{MODEL_LABELS[m.name]}: val mIoU (%)")
              for v, m in enumerate(MODELS)]
    tables.append(format_matrix(miou[0] - miou[1], patterns, "SFPNet minus no-SFP-blocks (points)"))
    offdiag = ~np.eye(len(patterns), dtype=bool)
    cross = {MODEL_LABELS[m.name]: {"same_pattern": float(np.diag(miou[v]).mean()),
                                    "cross_pattern": float(miou[v][offdiag].mean()) if offdiag.any() else None}
             for v, m in enumerate(MODELS)}
    payload = {"patterns": list(patterns), "steps": int(config.num_train_steps),
               "frames_per_pattern": int(config.dataset_kwargs.num_frames),
               "miou": {MODEL_LABELS[m.name]: miou[v].tolist() for v, m in enumerate(MODELS)},
               "summary": cross, "runs": runs, "seconds": total, "tables": tables}
    (workdir / "generalize.json").write_text(json.dumps(jsonable(payload), indent=1))
    mats = {MODEL_LABELS[m.name] + " mIoU": miou[v] for v, m in enumerate(MODELS)}
    mats["Δ SFPNet − no SFP"] = miou[0] - miou[1]
    plot(mats, patterns, workdir / "generalize.png",
         f"train pattern x test pattern, {int(config.num_train_steps)} steps")
    if not quiet:
        print()
        for t in tables:
            print(t + "\n")
        for k, s in cross.items():
            print(f"{k}: same-pattern mean {s['same_pattern']:.1f}, cross-pattern mean "
                  f"{s['cross_pattern'] if s['cross_pattern'] is None else round(s['cross_pattern'], 1)}")
        print(f"total {total:.0f} s; wrote {workdir / 'generalize.json'} and {workdir / 'generalize.png'}")
        print(skips.summary())
    return payload


def define_flags(fv: flags.FlagValues) -> None:
    flags.DEFINE_integer("steps", None, "shorthand for --config.num_train_steps (steps per pattern)",
                         flag_values=fv)
    flags.DEFINE_integer("frames", None, "shorthand for --config.dataset_kwargs.num_frames (simulated "
                         "frames per pattern, train + val)", flag_values=fv)
    flags.DEFINE_list("patterns", None, f"shorthand for --config.generalize.patterns (from {', '.join(PATTERNS)})",
                      flag_values=fv)
    flags.DEFINE_string("workdir", "runs/generalize", "output folder", flag_values=fv)


def main(argv: list[str] | None = None) -> int:
    args = common.parse_command_line(argv, define_flags, doc=__doc__,
                                     default_config=lambda f: common.config_file("generalize"))
    config = args.config
    if args.steps is not None:
        config.num_train_steps = args.steps
    if args.frames is not None:
        config.dataset_kwargs.num_frames = args.frames
    if args.patterns is not None:
        config.generalize.patterns = tuple(args.patterns)
    validate_config(config)
    patterns = tuple(p.strip() for p in config.generalize.patterns if p.strip())
    bad = [p for p in patterns if p not in PATTERNS]
    if bad or not patterns:
        raise UsageError(f"unknown pattern(s) {bad}; choose from {PATTERNS}")
    from experiments.train import enable_compilation_cache

    enable_compilation_cache()
    run_generalize(config, args.workdir, patterns)
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import app_run

    app_run(main)

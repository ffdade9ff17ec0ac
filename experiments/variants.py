"""The paper's ablation variants (switches of one network) and their summary over seeds.

The machinery is the library's: :mod:`sfpnet_jax.train.variants` (``Variant``, ``Entry``, the
stacked state), :func:`sfpnet_jax.train.loop.train_and_evaluate` with ``entries=`` (all
entries trained side by side in one vmapped program) and
:class:`sfpnet_jax.train.evaluator.Evaluator` with ``vmapped=True`` (all evaluated at once).

Randomness: entry ``(variant, seed s)`` initialises from ``PRNGKey(config.seed + s)``, so all
variants of one seed start from the same parameters (the comparison is paired). Batches, their
augmentation and the dropout/drop-path key are shared by all entries; the spread over seeds
therefore measures the initialisation only.

Used by ``experiments.ablate``, ``experiments.generalize`` and ``scripts/bench_ablate.py``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from sfpnet_jax.train.variants import Entry, Variant, entries_for  # noqa: F401  (the commands' names)

# The paper's ablation table (mIoU deltas on nuScenes and S.MID against the optimal design).
OPTIMAL = Variant("optimal", "{L} focal levels + global pooling (optimal)", paper=(("nuScenes", 0.0), ("S.MID", 0.0)))
FEWER_LEVELS = Variant("focal_minus1", "{L} focal levels + global pooling", focal_drop=1,
                       paper=(("nuScenes", -1.9), ("S.MID", -2.0)))
NO_POOL = Variant("no_global_pool", "{L} focal levels, no global pooling", global_pool=False,
                  paper=(("nuScenes", -2.0), ("S.MID", -2.1)))
NO_SFP = Variant("no_sfp", "no SFP blocks", sfp_blocks=False, paper=(("nuScenes", -4.7), ("S.MID", -4.3)))
ABLATIONS = (OPTIMAL, FEWER_LEVELS, NO_POOL, NO_SFP)
BY_NAME = {v.name: v for v in ABLATIONS}


def summarize(entries: Sequence[Entry], results: Sequence[dict], variants: Sequence[Variant]) -> list[dict]:
    """Per variant: mIoU over seeds (mean, sample std, values) and the change of the mean
    against the first variant (all in mIoU points x100)."""
    rows = []
    for v in variants:
        vals = np.array([100 * r["miou"] for e, r in zip(entries, results) if e.variant == v], np.float64)
        rows.append({"variant": v.name, "miou": vals.tolist(), "mean": float(vals.mean()),
                     "std": float(vals.std(ddof=1)) if len(vals) > 1 else 0.0})
    base = rows[0]["mean"]
    for r in rows:
        r["delta"] = r["mean"] - base
    return rows

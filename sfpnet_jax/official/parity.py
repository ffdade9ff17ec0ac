"""Parity checks against test vectors made with the authors' PyTorch/spconv model.

A fixture folder holds ``meta.json`` (the official constructor ``config``, ``n_params``),
``state_dict.npz`` (and/or a ``.pth``), ``operators.npz`` (single spconv operators),
``network.npz`` (eval-mode module inputs/outputs and logits) and ``train_step.npz`` (one
training-mode step: loss, logits, gradients, BatchNorm statistics; :func:`check_train_step`).
See ``scripts/check_parity.py``.

Every check, of every kind, is one :class:`Check` made by :func:`compare` under one rule
(:class:`Tolerance`): with ``err = ||ours - ref||`` and ``ref = ||reference||`` in the check's
norm, it passes when ``err <= rtol * ref``, or, for a tensor that is zero up to rounding
(``ref < atol``), when ``err <= atol``. The eval-mode checks (operators, modules, logits) use
the max norm (the largest absolute value) at ``rtol`` = :data:`EVAL_RTOL`; the training step
uses the L2 norm per tensor at :data:`STEP_RTOL`, with the absolute floor :data:`GRAD_ATOL` for
gradients only.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from types import SimpleNamespace
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from sfpnet_jax.model import structure
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, Switches, count_params, positional_embedding
from sfpnet_jax.official.convert import export_state_dict, load_official
from sfpnet_jax.sparse import ops, tables
from sfpnet_jax.sparse.batch import FrameVoxels, build_batch, stack_for_devices
from sfpnet_jax.sparse.spconv_layout import from_spconv
from sfpnet_jax.sparse.tables import KernelSpec
from sfpnet_jax.train.parallel import make_mesh, replicate, shard_batch
from sfpnet_jax.train.state import TrainState
from sfpnet_jax.train.step import create_model, make_grad_step

NETWORK_MODULES = ("input_conv", "unet.blocks", "unet.focalblk", "unet.conv", "unet.u.focalblk",
                   "unet.u.u.u.u.focalblk", "unet.deconv", "unet.blocks_tail")
"""The authors' modules whose outputs ``network.npz`` may hold (``<name>.out.features`` and
``.indices``); the same names are this model's module paths (:mod:`sfpnet_jax.model.structure`)."""

EVAL_RTOL = 1e-4
"""Eval mode: max |ours - ref| <= EVAL_RTOL * max |ref| per operator / module output."""
STEP_RTOL = 1e-4
"""Training step: relative L2 error per tensor. The official float32 arithmetic supports ~1e-4
(measured on the shared fixture: loss 0, logits 2.5e-6, statistics 3e-7, gradients <= 1.4e-5)."""
GRAD_ATOL = 1e-6
"""Training step: the absolute L2 floor for a gradient that is zero up to rounding (reference
L2 norm below it). The SFP blocks' ``fc2`` biases are followed by a BatchNorm that removes any
per-channel shift, so their exact gradient is 0 and both sides hold rounding noise (2e-10 ..
4e-8 L2 on the fixture, differing by as much): such a tensor has no meaningful relative error.
1e-6 lies 25x above that noise and 200x below the smallest non-zero gradient tensor of the
fixture (2e-4 L2), which is therefore still judged relatively."""
ZERO_NOTE = "zero: abs floor"
"""The note of a check decided by the absolute floor."""
TRAIN_STEP_FILE = "train_step.npz"


@dataclasses.dataclass(frozen=True)
class Tolerance:
    """The pass rule of one check: ``err <= rtol * ref``; where ``ref < atol`` (zero up to
    rounding), ``err <= atol`` instead. ``atol`` 0: relative only (an all-zero reference then
    needs an exact zero)."""

    rtol: float = EVAL_RTOL
    atol: float = 0.0

    def allowed(self, ref: float) -> float:
        """The largest error that passes against a reference of norm ``ref``."""
        return self.atol if ref < self.atol else self.rtol * ref

    def on_floor(self, ref: float) -> bool:
        return ref < self.atol


@dataclasses.dataclass
class Check:
    """One compared quantity.

    kind: ``count`` (parameter count), ``operator``, ``module``, ``logits`` (eval mode) or
    ``loss``, ``logits``, ``grad``, ``stats`` (training step: ``mode`` says which);
    norm: ``max`` (largest absolute value) or ``l2``; err: ``||ours - ref||``; ref:
    ``||ref||``; allowed: the largest passing ``err`` (:meth:`Tolerance.allowed`)."""

    name: str
    kind: str
    norm: str
    err: float
    ref: float
    allowed: float
    ok: bool
    note: str = ""
    mode: str = "eval"

    @property
    def rel(self) -> float:
        """``err / ref`` (0 for two zeros, inf for an error against a zero reference)."""
        return self.err / self.ref if self.ref > 0 else (0.0 if self.err == 0 else np.inf)

    def __str__(self) -> str:
        return (f"{self.name}: {self.norm} err {self.err:.3e} (rel {self.rel:.3e}, allowed "
                f"{self.allowed:.3e}) {'ok' if self.ok else 'MISMATCH'}{' ' + self.note if self.note else ''}")


_NORMS = {"max": lambda a: float(np.abs(a).max()) if a.size else 0.0,
          "l2": lambda a: float(np.linalg.norm(a))}


def compare(name: str, kind: str, got, want, tol: Tolerance, norm: str = "max",
            mode: str = "eval") -> Check:
    """``got`` against the reference ``want`` under ``tol`` in ``norm`` (float64 arithmetic)."""
    size = _NORMS[norm]
    got = np.asarray(got, np.float64)
    want = np.asarray(want, np.float64)
    if got.shape != want.shape:
        return Check(name, kind, norm, np.inf, size(want), 0.0, False,
                     f"shape {got.shape} vs {want.shape}", mode)
    err, ref = size(got - want), size(want)
    allowed = tol.allowed(ref)
    return Check(name, kind, norm, err, ref, allowed, bool(err <= allowed),
                 ZERO_NOTE if tol.on_floor(ref) else "", mode)


def failed(name: str, kind: str, norm: str, ref: float, note: str, mode: str = "eval") -> Check:
    """A failing line for a quantity present on one side only."""
    return Check(name, kind, norm, np.inf, ref, 0.0, False, note, mode)


def _key(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, np.int64)
    lo = c.min(axis=0)
    ext = c.max(axis=0) - lo + 1
    c = c - lo
    return ((c[:, 0] * ext[1] + c[:, 1]) * ext[2] + c[:, 2]) * ext[3] + c[:, 3]


def match_rows(ours: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Row of ``ours`` holding each coordinate row of ``ref`` (both ``[N, 4]``)."""
    both = np.concatenate([ours, ref])
    k = _key(both)
    ko, kr = k[: len(ours)], k[len(ours):]
    order = np.argsort(ko)
    pos = np.minimum(np.searchsorted(ko[order], kr), len(order) - 1)
    rows = order[pos]
    if not (ko[rows] == kr).all():
        raise ValueError(f"coordinate sets differ: {int((ko[rows] != kr).sum())} reference voxels not found")
    return rows


def load_meta(fixture: str | pathlib.Path) -> dict:
    return json.loads((pathlib.Path(fixture) / "meta.json").read_text())


# ---- eval mode ---------------------------------------------------------------------------------

def check_operators(fixture: str | pathlib.Path, rtol: float = EVAL_RTOL) -> list[Check]:
    """Single operators of ``operators.npz`` (submanifold k present, strided conv, inverse)."""
    tol = Tolerance(rtol)
    path = pathlib.Path(fixture) / "operators.npz"
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    coords, x = d["coords"], jnp.asarray(d["feats"])
    out = []
    for name in sorted(k[: -len(".weight")] for k in d if k.startswith("subm") and k.endswith(".weight")):
        w = d[f"{name}.weight"]
        size = w.shape[1:4]
        kernel = jnp.asarray(from_spconv(w))
        bias = jnp.asarray(d[f"{name}.bias"]) if f"{name}.bias" in d else None
        if np.prod(size) == 1:
            y = ops.pointwise_conv(x, kernel[0], bias)
        else:
            spec = KernelSpec(tuple(size))
            hrb = tables.subm_rulebook(tables.neighbor_table(coords, spec), spec)
            rb = ops.Rulebook(*map(jnp.asarray, (hrb.in_rows, hrb.out_rows, hrb.kernel)))
            y = ops.subm_conv(x, kernel, rb, spec, bias)
        out.append(compare(name, "operator", y, d[f"{name}.out"], tol))
    if "down.weight" in d:
        coarse, parent, kidx = tables.downsample(coords)
        hrb = tables.down_rulebook(parent, kidx, len(coords), len(coarse))
        rb = ops.Rulebook(*map(jnp.asarray, (hrb.in_rows, hrb.out_rows, hrb.kernel)))
        down = np.asarray(ops.down_conv(x, jnp.asarray(from_spconv(d["down.weight"])), rb, len(coarse)))
        rows = match_rows(coarse, d["down.out.indices"])
        out.append(compare("down", "operator", down[rows], d["down.out.features"], tol))
        if "up.weight" in d:
            xc = np.zeros_like(down)
            xc[rows] = d["down.out.features"]
            up = ops.up_conv(jnp.asarray(xc), jnp.asarray(from_spconv(d["up.weight"])), rb, len(coords))
            out.append(compare("up", "operator", np.asarray(up)[match_rows(coords, d["up.out.indices"])],
                               d["up.out.features"], tol))
    return out


def check_network(fixture: str | pathlib.Path, checkpoint: str | pathlib.Path | None = None,
                  rtol: float = EVAL_RTOL, cfg: SFPNetConfig | None = None) -> list[Check]:
    """Whole model in eval mode: captured module outputs and logits of ``network.npz``.

    ``cfg``: the model config (e.g. inferred from the checkpoint); None: ``meta.json``'s."""
    tol = Tolerance(rtol)
    fixture = pathlib.Path(fixture)
    if cfg is None:
        cfg = SFPNetConfig.from_official(load_meta(fixture)["config"])
    variables = load_official(checkpoint or fixture / "state_dict.npz", cfg)
    with np.load(fixture / "network.npz") as z:
        d = {k: z[k] for k in z.files}
    coords, feats = d["coords"], d["feats"]
    frames = []
    for b in np.unique(coords[:, 0]):
        sel = coords[:, 0] == b
        frames.append(FrameVoxels(coords=coords[sel, 1:], feats=feats[sel]))
    batch = build_batch(frames, cfg.kernels_per_level())
    model = SFPNet(cfg)
    apply = jax.jit(lambda v, b: model.apply(v, b, capture_intermediates=True, mutable=["intermediates"]))
    logits, state = apply(variables, batch)
    inter = state["intermediates"]
    out = []
    # Our batch renumbers frames 0..B-1 in the order of their ids; map reference ids likewise.
    ids = {int(b): i for i, b in enumerate(np.unique(coords[:, 0]))}

    def renumber(c):
        c = np.array(c)
        c[:, 0] = [ids[int(v)] for v in c[:, 0]]
        return c

    if "input_conv.in.features" in d:
        # The exact input of the first conv: point features + the float32 sinusoidal embedding.
        x_in = np.asarray(jnp.concatenate([jnp.asarray(feats), positional_embedding(jnp.asarray(feats[:, :3]))], -1))
        rows = match_rows(coords, d["input_conv.in.indices"])
        out.append(compare("input_conv.in (embedding)", "module", x_in[rows], d["input_conv.in.features"], tol))
    for name in NETWORK_MODULES:
        if f"{name}.out.features" not in d:
            continue
        module, level = structure.parse_module(name.split("."))
        try:
            ours = np.asarray(structure.lookup(inter, structure.module_path(module, level))["__call__"][0])
        except KeyError:
            out.append(failed(name, "module", "max", 0.0, "module missing in this config"))
            continue
        lvl = batch.levels[structure.module_output_level(module, level)]
        n = int(np.asarray(lvl.valid).sum())
        rows = match_rows(np.asarray(lvl.coords)[:n], renumber(d[f"{name}.out.indices"]))
        out.append(compare(name, "module", ours[rows], d[f"{name}.out.features"], tol))
    lvl0 = batch.levels[0]
    n0 = int(np.asarray(lvl0.valid).sum())
    rows = match_rows(np.asarray(lvl0.coords)[:n0], renumber(coords))
    out.append(compare("logits", "logits", np.asarray(logits)[rows], d["logits"], tol))
    return out


def check_param_count(fixture: str | pathlib.Path, cfg: SFPNetConfig | None = None) -> Check:
    """Trainable parameters of ``cfg`` (None: ``meta.json``'s config) against ``meta.json``'s
    count (exact: a tolerance of 0)."""
    meta = load_meta(fixture)
    n = count_params(cfg if cfg is not None else SFPNetConfig.from_official(meta["config"]))
    want = int(meta["n_params"])
    c = compare("n_params", "count", np.float64(n), np.float64(want), Tolerance(rtol=0.0))
    return dataclasses.replace(c, note=f"ours {n:,} vs official {want:,}")


# ---- training mode: one step's loss, logits, gradients and BatchNorm statistics -------------

def step_tolerances(rtol: float = STEP_RTOL, grad_atol: float = GRAD_ATOL) -> dict[str, Tolerance]:
    """The training step's rule per kind: relative L2 everywhere, the absolute floor for
    gradients only (the loss, logits and statistics have no zero-up-to-rounding tensors)."""
    return {"loss": Tolerance(rtol), "logits": Tolerance(rtol), "grad": Tolerance(rtol, grad_atol),
            "stats": Tolerance(rtol)}


def train_step_outputs(fixture: str | pathlib.Path, checkpoint: str | pathlib.Path | None = None,
                       cfg: SFPNetConfig | None = None) -> dict[str, np.ndarray]:
    """Run the training loop's loss-and-gradient step on ``train_step.npz``'s frame.

    The step is :func:`sfpnet_jax.train.step.make_grad_step` (the same per-device function that
    ``make_train_step``'s ``train_step`` calls) on a 1-device mesh, with the model the loop
    builds (:func:`~sfpnet_jax.train.step.create_model`), drop path off (the fixture's rate is
    replaced by 0), the focal loss at gamma = 0 (= cross-entropy), no class weights, the
    fixture's labels, all switches on, at the highest matmul precision.

    Returns the keys of ``train_step.npz`` in the authors' names and layouts (``loss``,
    ``logits`` in the fixture's row order, ``grad.<name>``, ``stats.<BN name>.running_mean|
    running_var``); gradients and statistics go through the weights' converter, inverted
    (:func:`~sfpnet_jax.official.convert.export_state_dict`).
    """
    fixture = pathlib.Path(fixture)
    if cfg is None:
        cfg = SFPNetConfig.from_official(load_meta(fixture)["config"])
    cfg = cfg.replace(drop_path_rate=0.0)
    variables = load_official(checkpoint or fixture / "state_dict.npz", cfg)
    with np.load(fixture / TRAIN_STEP_FILE) as z:
        d = {k: z[k] for k in z.files}
    coords = np.asarray(d["coords"])
    if len(np.unique(coords[:, 0])) != 1:
        raise ValueError(f"{fixture / TRAIN_STEP_FILE}: expected one frame, got frame ids "
                         f"{np.unique(coords[:, 0]).tolist()}")
    ignore_label = 255
    frame = FrameVoxels(coords=coords[:, 1:], feats=np.asarray(d["feats"], np.float32),
                        labels=np.asarray(d["labels"], np.int32))
    host = stack_for_devices([build_batch([frame], cfg.kernels_per_level(), ignore_label=ignore_label)],
                             ignore_label)
    mesh = make_mesh(1)
    loss_cfg = SimpleNamespace(gamma=0.0, class_weights=())
    with jax.default_matmul_precision("highest"):
        grad_step = make_grad_step(create_model(cfg), loss_cfg, ignore_label, mesh)
        state = replicate(TrainState(step=np.zeros((), np.int32), params=variables["params"],
                                     batch_stats=variables["batch_stats"], opt_state=()), mesh)
        out = jax.device_get(grad_step(state, shard_batch(host, mesh), jax.random.PRNGKey(0),
                                       Switches.full(cfg.focal_level)))
    n = int(np.asarray(host.levels[0].valid[0]).sum())
    ours_coords = np.asarray(host.levels[0].coords[0])[:n]
    ref_coords = coords.copy()
    ref_coords[:, 0] = 0
    rows = match_rows(ours_coords, ref_coords)        # our row of each fixture row
    result = {"loss": np.asarray(out.loss), "logits": np.asarray(out.logits[0])[rows]}
    sd = export_state_dict({"params": out.grads, "batch_stats": out.batch_stats}, cfg)
    for key, value in sd.items():
        if key.endswith((".running_mean", ".running_var")):
            result[f"stats.{key}"] = value
        elif not key.endswith(".num_batches_tracked"):
            result[f"grad.{key}"] = value
    return result


def load_train_step(fixture: str | pathlib.Path) -> dict[str, np.ndarray]:
    """The reference values of ``train_step.npz``: ``loss``, ``logits``, ``grad.*``, ``stats.*``."""
    with np.load(pathlib.Path(fixture) / TRAIN_STEP_FILE) as z:
        return {k: z[k] for k in z.files if k in ("loss", "logits") or k.startswith(("grad.", "stats."))}


def compare_train_step(ours: Mapping[str, np.ndarray], ref: Mapping[str, np.ndarray],
                       tols: Mapping[str, Tolerance] | None = None) -> list[Check]:
    """One L2 :class:`Check` per reference tensor (loss, logits, gradients, statistics; rule per
    kind: ``tols``, default :func:`step_tolerances`), and a failing line for every tensor
    present on one side only."""
    tols = step_tolerances() if tols is None else tols
    out = []
    for key in ["loss", "logits"] + sorted(k for k in ref if k.startswith("grad.")) \
            + sorted(k for k in ref if k.startswith("stats.")):
        kind = key.split(".")[0]
        if key not in ref:
            out.append(failed(key, kind, "l2", 0.0, "missing from the reference", "train"))
        elif key not in ours:
            out.append(failed(key, kind, "l2", float(np.linalg.norm(ref[key])), "not in this model", "train"))
        else:
            out.append(compare(key, kind, ours[key], ref[key], tols[kind], "l2", "train"))
    for key in sorted(set(ours) - set(ref)):
        out.append(failed(key, key.split(".")[0], "l2", 0.0, "no reference value", "train"))
    return out


def check_train_step(fixture: str | pathlib.Path, checkpoint: str | pathlib.Path | None = None,
                     cfg: SFPNetConfig | None = None, tols: Mapping[str, Tolerance] | None = None
                     ) -> list[Check]:
    """Training mode against ``train_step.npz``: the loss, the training-mode logits, every
    parameter's gradient and every BatchNorm running statistic after the step, one
    :class:`Check` each (rule: :func:`step_tolerances`). A tensor present on one side only is
    a failing line. See :func:`train_step_outputs` for what runs."""
    return compare_train_step(train_step_outputs(fixture, checkpoint, cfg), load_train_step(fixture), tols)

"""Parity checks against test vectors made with the authors' PyTorch/spconv model.

A fixture folder holds ``meta.json`` (the official constructor ``config``, ``n_params``),
``state_dict.npz`` (and/or a ``.pth``), ``operators.npz`` (single spconv operators),
``network.npz`` (eval-mode module inputs/outputs and logits) and ``train_step.npz`` (one
training-mode step: loss, logits, gradients, BatchNorm statistics; :func:`check_train_step`).
See ``scripts/check_parity.py``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.official import export_state_dict, load_official
from sfpnet_jax.model.sfpnet import SFPNet, Switches, count_params, positional_embedding
from sfpnet_jax.sparse import ops, tables
from sfpnet_jax.sparse.batch import FrameVoxels, build_batch, stack_for_devices
from sfpnet_jax.sparse.spconv_layout import from_spconv
from sfpnet_jax.sparse.tables import KernelSpec
from sfpnet_jax.train.parallel import make_mesh, replicate, shard_batch
from sfpnet_jax.train.state import TrainState
from sfpnet_jax.train.step import create_model, make_grad_step

# Captured official modules -> (path of our module, U-Net level of its output).
NETWORK_MODULES = {
    "input_conv": (("input_conv",), 0),
    "unet.blocks": (("unet", "blocks"), 0),
    "unet.focalblk": (("unet", "focalblk"), 0),
    "unet.conv": (("unet", "conv"), 1),
    "unet.u.focalblk": (("unet", "u", "focalblk"), 1),
    "unet.u.u.u.u.focalblk": (("unet", "u", "u", "u", "u", "focalblk"), 4),
    "unet.deconv": (("unet", "deconv"), 0),
    "unet.blocks_tail": (("unet", "blocks_tail"), 0),
}


@dataclasses.dataclass
class Check:
    name: str
    max_abs: float
    max_rel: float
    ok: bool
    note: str = ""


def _check(name: str, got: np.ndarray, want: np.ndarray, rtol: float) -> Check:
    got = np.asarray(got, np.float64)
    want = np.asarray(want, np.float64)
    if got.shape != want.shape:
        return Check(name, np.inf, np.inf, False, f"shape {got.shape} vs {want.shape}")
    err = float(np.abs(got - want).max()) if got.size else 0.0
    scale = float(np.abs(want).max()) if want.size else 0.0
    rel = err / scale if scale > 0 else err
    return Check(name, err, rel, rel <= rtol)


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


def check_operators(fixture: str | pathlib.Path, rtol: float = 1e-4) -> list[Check]:
    """Single operators of ``operators.npz`` (submanifold k present, strided conv, inverse)."""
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
        out.append(_check(name, y, d[f"{name}.out"], rtol))
    if "down.weight" in d:
        coarse, parent, kidx = tables.downsample(coords)
        hrb = tables.down_rulebook(parent, kidx, len(coords), len(coarse))
        rb = ops.Rulebook(*map(jnp.asarray, (hrb.in_rows, hrb.out_rows, hrb.kernel)))
        down = np.asarray(ops.down_conv(x, jnp.asarray(from_spconv(d["down.weight"])), rb, len(coarse)))
        rows = match_rows(coarse, d["down.out.indices"])
        out.append(_check("down", down[rows], d["down.out.features"], rtol))
        if "up.weight" in d:
            xc = np.zeros_like(down)
            xc[rows] = d["down.out.features"]
            up = ops.up_conv(jnp.asarray(xc), jnp.asarray(from_spconv(d["up.weight"])), rb, len(coords))
            out.append(_check("up", np.asarray(up)[match_rows(coords, d["up.out.indices"])],
                              d["up.out.features"], rtol))
    return out


def check_network(fixture: str | pathlib.Path, checkpoint: str | pathlib.Path | None = None,
                  rtol: float = 1e-4, cfg: SFPNetConfig | None = None) -> list[Check]:
    """Whole model in eval mode: captured module outputs and logits of ``network.npz``.

    ``cfg``: the model config (e.g. inferred from the checkpoint); None: ``meta.json``'s."""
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
        out.append(_check("input_conv.in (embedding)", x_in[rows], d["input_conv.in.features"], rtol))
    for name, (path, level) in NETWORK_MODULES.items():
        if f"{name}.out.features" not in d:
            continue
        node = inter
        try:
            for p in path:
                node = node[p]
        except KeyError:
            out.append(Check(name, np.inf, np.inf, False, "module missing in this config"))
            continue
        ours = np.asarray(node["__call__"][0])
        lvl = batch.levels[level]
        n = int(np.asarray(lvl.valid).sum())
        rows = match_rows(np.asarray(lvl.coords)[:n], renumber(d[f"{name}.out.indices"]))
        out.append(_check(name, ours[rows], d[f"{name}.out.features"], rtol))
    lvl0 = batch.levels[0]
    n0 = int(np.asarray(lvl0.valid).sum())
    rows = match_rows(np.asarray(lvl0.coords)[:n0], renumber(coords))
    out.append(_check("logits", np.asarray(logits)[rows], d["logits"], rtol))
    return out


def check_param_count(fixture: str | pathlib.Path, cfg: SFPNetConfig | None = None) -> Check:
    """Trainable parameters of ``cfg`` (None: ``meta.json``'s config) against ``meta.json``'s count."""
    meta = load_meta(fixture)
    n = count_params(cfg if cfg is not None else SFPNetConfig.from_official(meta["config"]))
    want = int(meta["n_params"])
    return Check("n_params", abs(n - want), abs(n - want) / max(want, 1), n == want,
                 f"ours {n:,} vs official {want:,}")


# ---- training mode: one step's loss, logits, gradients and BatchNorm statistics -------------

TRAIN_STEP_FILE = "train_step.npz"
ZERO_NOTE = "zero: abs floor"


@dataclasses.dataclass(frozen=True)
class StepTolerance:
    """The pass rule of :func:`check_train_step`, per tensor (the loss is a 1-element tensor).

    With ``err = ||ours - ref||_2`` and ``ref = ||reference||_2``:

    * a line passes when ``err <= rtol * ref`` (relative L2 per tensor). The official float32
      arithmetic supports ~1e-4 (measured on the shared fixture: loss 0, logits 2.5e-6,
      statistics 3e-7, gradients <= 1.1e-5);
    * except a gradient that is zero up to rounding, ``ref < grad_atol``: it passes when
      ``err <= grad_atol`` (an absolute floor; such a tensor has no meaningful relative error).
      The SFP blocks' ``fc2`` biases are followed by a BatchNorm that removes any per-channel
      shift, so their exact gradient is 0 and both sides hold rounding noise (2e-10 .. 4e-8 L2
      on the fixture, differing by as much). ``grad_atol`` = 1e-6 lies 25x above that noise and
      200x below the smallest non-zero gradient tensor of the fixture (2e-4 L2), which is
      therefore still judged relatively.
    """

    rtol: float = 1e-4
    grad_atol: float = 1e-6


@dataclasses.dataclass
class StepCheck:
    """One line of the training-mode table."""

    name: str
    kind: str            # "loss", "logits", "grad" or "stats"
    err: float           # ||ours - ref||_2
    ref: float           # ||ref||_2
    tol: float           # the allowed err (see StepTolerance)
    ok: bool
    note: str = ""

    @property
    def rel(self) -> float:
        return self.err / self.ref if self.ref > 0 else (0.0 if self.err == 0 else np.inf)


def _step_check(name: str, kind: str, got, want, tol: StepTolerance) -> StepCheck:
    got = np.asarray(got, np.float64)
    want = np.asarray(want, np.float64)
    if got.shape != want.shape:
        return StepCheck(name, kind, np.inf, float(np.linalg.norm(want)), 0.0, False,
                         f"shape {got.shape} vs {want.shape}")
    err = float(np.linalg.norm(got - want))
    ref = float(np.linalg.norm(want))
    zero = kind == "grad" and ref < tol.grad_atol
    allowed = tol.grad_atol if zero else tol.rtol * ref
    return StepCheck(name, kind, err, ref, allowed, bool(err <= allowed), ZERO_NOTE if zero else "")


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
    (:func:`~sfpnet_jax.model.official.export_state_dict`).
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


def compare_train_step(ours: dict[str, np.ndarray], ref: dict[str, np.ndarray],
                       tol: StepTolerance = StepTolerance()) -> list[StepCheck]:
    """One :class:`StepCheck` per reference tensor (loss, logits, gradients, statistics), and a
    failing line for every tensor present on one side only."""
    out = []
    for key in ["loss", "logits"] + sorted(k for k in ref if k.startswith("grad.")) \
            + sorted(k for k in ref if k.startswith("stats.")):
        kind = key.split(".")[0]
        if key not in ref:
            out.append(StepCheck(key, kind, np.inf, 0.0, 0.0, False, "missing from the reference"))
        elif key not in ours:
            out.append(StepCheck(key, kind, np.inf, float(np.linalg.norm(ref[key])), 0.0, False,
                                 "not in this model"))
        else:
            out.append(_step_check(key, kind, ours[key], ref[key], tol))
    for key in sorted(set(ours) - set(ref)):
        out.append(StepCheck(key, key.split(".")[0], np.inf, 0.0, 0.0, False, "no reference value"))
    return out


def check_train_step(fixture: str | pathlib.Path, checkpoint: str | pathlib.Path | None = None,
                     cfg: SFPNetConfig | None = None, tol: StepTolerance = StepTolerance()
                     ) -> list[StepCheck]:
    """Training mode against ``train_step.npz``: the loss, the training-mode logits, every
    parameter's gradient and every BatchNorm running statistic after the step, one
    :class:`StepCheck` each (rule: :class:`StepTolerance`). A tensor present on one side only
    is a failing line. See :func:`train_step_outputs` for what runs."""
    return compare_train_step(train_step_outputs(fixture, checkpoint, cfg), load_train_step(fixture), tol)


def format_step_table(checks: list[StepCheck]) -> str:
    """The training-mode table, one line per tensor."""
    lines = [f"{'training-mode check':64s} {'rel L2 err':>10s} {'L2 err':>10s} {'|ref| L2':>10s} "
             f"{'allowed':>10s}  result"]
    for c in checks:
        lines.append(f"{c.name:64s} {c.rel:10.2e} {c.err:10.2e} {c.ref:10.2e} {c.tol:10.2e}  "
                     f"{'ok' if c.ok else 'MISMATCH'}{' ' + c.note if c.note else ''}")
    return "\n".join(lines)


def summarize_step_checks(checks: list[StepCheck]) -> str:
    """Per kind: lines, failures and the worst relative error (zero gradients apart)."""
    lines = [f"{'kind':8s} {'lines':>6s} {'failed':>6s} {'worst rel L2':>12s}  {'worst line'}"]
    for kind in ("loss", "logits", "grad", "stats"):
        cs = [c for c in checks if c.kind == kind]
        if not cs:
            continue
        rel = [c for c in cs if c.note != ZERO_NOTE] or cs
        worst = max(rel, key=lambda c: c.rel)
        zero = [c for c in cs if c.note == ZERO_NOTE]
        extra = (f"; {len(zero)} zero up to rounding, on the abs floor (max L2 err "
                 f"{max(c.err for c in zero):.1e})" if zero else "")
        lines.append(f"{kind:8s} {len(cs):6d} {sum(not c.ok for c in cs):6d} {worst.rel:12.2e}  "
                     f"{worst.name}{extra}")
    return "\n".join(lines)

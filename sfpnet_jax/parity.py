"""Parity checks against test vectors made with the authors' PyTorch/spconv model.

A fixture folder holds ``meta.json`` (the official constructor ``config``, ``n_params``),
``state_dict.npz`` (and/or a ``.pth``), ``operators.npz`` (single spconv operators) and
``network.npz`` (eval-mode module inputs/outputs and logits). See ``scripts/check_parity.py``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.official import load_official
from sfpnet_jax.model.sfpnet import SFPNet, count_params, positional_embedding
from sfpnet_jax.sparse import ops, tables
from sfpnet_jax.sparse.batch import FrameVoxels, build_batch
from sfpnet_jax.sparse.spconv_layout import from_spconv
from sfpnet_jax.sparse.tables import KernelSpec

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

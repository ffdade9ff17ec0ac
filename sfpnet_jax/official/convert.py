"""The authors' ``state_dict`` <-> this model's Flax variables.

The authors' names map one to one onto this model's variables (both module trees have the same
``unet.u...`` nesting); the meaning of a variable comes from :mod:`sfpnet_jax.model.structure`
and only the authors' spelling of it lives here (:func:`official_key` / :func:`parse_official_key`).

* :func:`convert_state_dict` is strict: unknown keys, missing keys and shape mismatches raise
  :class:`~sfpnet_jax.official.state_dict.CheckpointMismatch`, whose message is a summary and
  the first few of each kind, with the full list written to a file that the message names.
* :func:`export_state_dict` / :func:`official_shapes` are the inverse: our variables (or only a
  config) -> the authors' names, layouts and shapes.
* :func:`load_official` reads and converts a file in one step.
"""

from __future__ import annotations

import pathlib
import tempfile
from typing import Any, Callable, Mapping, Sequence

import jax
import numpy as np
from flax import traverse_util

from sfpnet_jax.model import structure
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, dummy_batch
from sfpnet_jax.model.structure import UnknownPath, VariablePath
from sfpnet_jax.official.config import config_differences, infer_config
from sfpnet_jax.official.state_dict import CheckpointMismatch, read_state_dict, shape_of, strip_prefix
from sfpnet_jax.sparse.spconv_layout import from_spconv, linear_from_torch, to_spconv

BN_COUNTER = "num_batches_tracked"
"""The authors' BatchNorm step counters: not variables of this model (dropped on load, 0 on export)."""

# Our leaf -> theirs, per layer kind.
_LEAF = {"bn": {"scale": "weight", "bias": "bias", "mean": "running_mean", "var": "running_var"},
         "ln": {"scale": "weight", "bias": "bias"}}
_PARAM_LEAF = {"kernel": "weight", "bias": "bias"}
# Residual block layer -> index in the authors' ``conv_branch`` Sequential (1 and 4 are ReLUs).
_BRANCH = {"bn1": "0", "conv1": "2", "bn2": "3", "conv2": "5"}
_SFP_PREFIX = {"norm": (), "mlp": ("mlp",), structure.SFPM: ("modulation",)}


def official_name(v: VariablePath) -> str:
    """The authors' state_dict key of one of our variables."""
    leaf = _LEAF.get(v.kind, _PARAM_LEAF)[v.leaf]
    if v.module == structure.INPUT_CONV:
        return f"input_conv.0.{leaf}"
    if v.module == structure.OUTPUT_LAYER:
        return f"output_layer.0.{leaf}"
    if v.module == structure.LINEAR:
        return f"linear.{leaf}"
    parts = ["unet"] + ["u"] * v.level + [v.module]
    if v.module in (structure.BLOCKS, structure.BLOCKS_TAIL):
        parts.append(f"block{v.block}")
        parts += ["i_branch", "0"] if v.layer == "i_branch" else ["conv_branch", _BRANCH[v.layer]]
    elif v.module in (structure.DOWN_PATH, structure.UP_PATH):
        parts.append("0" if v.layer == "bn" else "2")      # Sequential(BN, ReLU, conv)
    else:                                                    # focalblk
        parts += _SFP_PREFIX[v.part]
        if v.focal_level is not None:
            parts += ["focal_layers", str(v.focal_level)]
        parts.append(v.layer)
    return ".".join(parts + [leaf])


def official_key(col: str, path: Sequence[str]) -> str:
    """Our variable (collection, Flax path) -> the authors' state_dict key. Raises
    :class:`~sfpnet_jax.model.structure.UnknownPath` (a KeyError) for a variable the authors'
    model does not have."""
    return official_name(structure.parse(path, col))


def parse_official_key(key: str) -> VariablePath | None:
    """The authors' state_dict key -> the variable it holds (None for ``num_batches_tracked``).
    Raises :class:`~sfpnet_jax.model.structure.UnknownPath` for a key that names none."""
    p = key.split(".")
    if p[-1] == BN_COUNTER:
        return None
    try:
        v = _parse_official(p)
    except (IndexError, ValueError, KeyError):
        v = None
    if v is None or official_name(v) != key:
        raise UnknownPath(f"not a parameter of the authors' SFPNet: {key}")
    return v


def _our_leaf(kind: str, theirs: str) -> str:
    inverse = {t: o for o, t in _LEAF.get(kind, _PARAM_LEAF).items()}
    return inverse[theirs]


def _parse_official(p: list[str]) -> VariablePath | None:
    """Reads the key's structure; :func:`parse_official_key` checks that it spells it exactly."""
    if p[0] == "input_conv":
        return VariablePath(structure.INPUT_CONV, "input_conv", _our_leaf("subm", p[-1]))
    if p[0] == "output_layer":
        return VariablePath(structure.OUTPUT_LAYER, "bn", _our_leaf("bn", p[-1]))
    if p[0] == "linear":
        return VariablePath(structure.LINEAR, "linear", _our_leaf("dense", p[-1]))
    if p[0] != "unet":
        return None
    level = 0
    while p[level + 1] == "u":
        level += 1
    module, rest, theirs = p[level + 1], p[level + 2:-1], p[-1]
    if module in (structure.BLOCKS, structure.BLOCKS_TAIL):
        block = int(rest[0][len("block"):])
        layer = "i_branch" if rest[1] == "i_branch" else {i: n for n, i in _BRANCH.items()}[rest[2]]
        kind = structure.KINDS[layer]
        return VariablePath(module, layer, _our_leaf(kind, theirs), level, block=block)
    if module in (structure.DOWN_PATH, structure.UP_PATH):
        layer = "bn" if rest == ["0"] else "down" if module == structure.DOWN_PATH else "up"
        return VariablePath(module, layer, _our_leaf(structure.KINDS[layer], theirs), level)
    if module == structure.FOCALBLK:
        layer, focal = rest[-1], None
        if rest[:2] == ["modulation", "focal_layers"]:
            focal = int(rest[2])
        part = structure.SFP_PARTS[layer]
        return VariablePath(module, layer, _our_leaf(structure.KINDS[layer], theirs), level,
                            part=part, focal_level=focal)
    return None


def _ident(x):
    return np.asarray(x)


def _from_official(v: VariablePath) -> Callable[[np.ndarray], np.ndarray]:
    """The array transform from the authors' layout to ours."""
    return {"conv": from_spconv, "linear": linear_from_torch}.get(v.layout, _ident)


def official_shape(v: VariablePath, shape: tuple[int, ...], cfg: SFPNetConfig) -> tuple[int, ...]:
    """The authors' shape of our variable ``v`` of ``shape``: spconv ``[C_out, k0, k1, k2,
    C_in]`` for conv kernels, ``nn.Linear`` ``[out, in]``, vectors unchanged."""
    if v.layout == "conv":
        return (shape[2], *v.kernel_size(cfg), shape[1])
    if v.layout == "linear":
        return (shape[1], shape[0])
    return tuple(shape)


SHOWN_PER_KIND = 5
"""Entries of each kind (unknown / missing / mis-shaped) a :class:`CheckpointMismatch` message shows."""


def _expected_variables(cfg: SFPNetConfig) -> dict[tuple[str, ...], Any]:
    expected = jax.eval_shape(lambda k: SFPNet(cfg).init(k, dummy_batch(cfg)), jax.random.PRNGKey(0))
    return {(col,) + path: s for col in ("params", "batch_stats")
            for path, s in traverse_util.flatten_dict(expected[col]).items()}


def convert_state_dict(state_dict: Mapping[str, Any], cfg: SFPNetConfig, *,
                       report_dir: str | pathlib.Path | None = None) -> dict:
    """Official ``state_dict`` (NumPy arrays) -> ``{'params': ..., 'batch_stats': ...}``.

    Raises :class:`CheckpointMismatch` on any unknown, missing or mis-shaped entry; the full
    list goes to a file in ``report_dir`` (default: the system's temporary folder)."""
    sd = strip_prefix(state_dict)
    flat_expected = _expected_variables(cfg)
    out: dict[tuple, np.ndarray] = {}
    seen: set[tuple] = set()
    unknown, mismatched = [], []
    for key, value in sd.items():
        try:
            v = parse_official_key(key)
        except UnknownPath:
            unknown.append(f"{key} {shape_of(value)}")
            continue
        if v is None:
            continue
        full = (v.collection,) + v.path
        if full not in flat_expected:
            unknown.append(f"{key} {shape_of(value)}")
            continue
        seen.add(full)
        want = tuple(flat_expected[full].shape)
        try:
            arr = _from_official(v)(np.asarray(value, np.float32))
        except ValueError:
            arr = None
        if arr is None or arr.shape != want:
            mismatched.append(f"{key}: checkpoint {shape_of(value)}, model expects "
                              f"{official_shape(v, want, cfg)}")
            continue
        out[full] = arr
    missing = []
    for k in sorted(k for k in flat_expected if k not in seen):
        name, shape = _official_entry(k[0], k[1:], tuple(flat_expected[k].shape), cfg)
        missing.append(f"{name} (ours {'/'.join(k[1:])}) {shape}")
    if unknown or missing or mismatched:
        raise _mismatch(sd, cfg, sorted(unknown), missing, mismatched, report_dir)
    nested = traverse_util.unflatten_dict(out)
    return {"params": nested["params"], "batch_stats": nested.get("batch_stats", {})}


def _mismatch(sd: Mapping[str, Any], cfg: SFPNetConfig, unknown: list[str], missing: list[str],
              mismatched: list[str], report_dir: str | pathlib.Path | None) -> CheckpointMismatch:
    """A short message (summary, architecture differences, first few entries of each kind) and
    the full list in a file."""
    summary = (f"checkpoint does not match the model config: {len(unknown)} unknown, "
               f"{len(missing)} missing, {len(mismatched)} mis-shaped key(s)")
    head: list[str] = []
    try:
        diffs: list[str] | None = config_differences(infer_config(sd), cfg)
    except CheckpointMismatch:
        diffs = None
    if diffs:
        head.append("the checkpoint's architecture differs from the config: " + "; ".join(diffs)
                    + " (load it with the inferred config: sfpnet_jax.official.config.infer_config)")
    elif diffs is None:
        head.append("the checkpoint's architecture could not be inferred (not an SFPNet state_dict?)")
    kinds = [("unknown key(s)", unknown), ("model variable(s) missing from the checkpoint", missing),
             ("shape mismatch(es)", mismatched)]
    lines = list(head)
    for title, items in kinds:
        if items:
            more = f", ... and {len(items) - SHOWN_PER_KIND} more" if len(items) > SHOWN_PER_KIND else ""
            lines.append(f"{len(items)} {title}: " + ", ".join(items[:SHOWN_PER_KIND]) + more)
    directory = pathlib.Path(report_dir) if report_dir is not None else pathlib.Path(tempfile.gettempdir())
    directory.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix="sfpnet-checkpoint-mismatch-", suffix=".txt", dir=directory)
    report = pathlib.Path(name)
    body = [summary, *head, ""]
    for title, items in kinds:
        body += [f"{len(items)} {title}:", *(f"  {x}" for x in items), ""]
    with open(fd, "w") as f:
        f.write("\n".join(body))
    message = f"{summary}; full list in {report}\n  " + "\n  ".join(lines)
    return CheckpointMismatch(message, unknown=unknown, missing=missing, mismatched=mismatched,
                              report=report)


# ---- the inverse: our variables -> the authors' names and layouts ---------------------------

def _official_entry(col: str, path: Sequence[str], shape: tuple[int, ...], cfg: SFPNetConfig
                    ) -> tuple[str, tuple[int, ...]]:
    """(official key, official shape) of one of our variables (key ``?`` if it has none)."""
    try:
        v = structure.parse(path, col)
    except UnknownPath:
        return "?", shape
    return official_name(v), official_shape(v, shape, cfg)


def _bn_counters(keys: Sequence[str]) -> list[str]:
    return sorted({k[: -len("running_mean")] + BN_COUNTER for k in keys if k.endswith(".running_mean")})


def export_state_dict(variables: Mapping[str, Any], cfg: SFPNetConfig) -> dict[str, np.ndarray]:
    """Our ``{'params', 'batch_stats'}`` -> a state_dict with the authors' names and layouts
    (the inverse of :func:`convert_state_dict`; BatchNorm ``num_batches_tracked`` are 0)."""
    out: dict[str, np.ndarray] = {}
    for col in ("params", "batch_stats"):
        for path, value in traverse_util.flatten_dict(dict(variables.get(col, {}))).items():
            v = structure.parse(path, col)
            arr = np.asarray(value, np.float32)
            if v.layout == "conv":
                arr = to_spconv(arr, v.kernel_size(cfg))
            elif v.layout == "linear":
                arr = np.ascontiguousarray(arr.T)
            out[official_name(v)] = arr
    for k in _bn_counters(list(out)):
        out[k] = np.zeros((), np.int64)
    return out


def official_shapes(cfg: SFPNetConfig) -> dict[str, tuple[int, ...]]:
    """The authors' state_dict key -> shape table of a config (nothing is allocated)."""
    out = {}
    for (col, *path), s in _expected_variables(cfg).items():
        key, shape = _official_entry(col, path, tuple(s.shape), cfg)
        out[key] = shape
    for k in _bn_counters(list(out)):
        out[k] = ()
    return out


# ---- files --------------------------------------------------------------------------------

def load_official(path: str | pathlib.Path, cfg: SFPNetConfig | None = None) -> dict:
    """Read and convert an official checkpoint in one step (``cfg`` None: the inferred one;
    :func:`load_official_with_config` also returns it)."""
    return load_official_with_config(path, cfg)[1]


def load_official_with_config(path: str | pathlib.Path, cfg: SFPNetConfig | None = None
                              ) -> tuple[SFPNetConfig, dict]:
    """``(config, variables)`` of an official checkpoint; ``cfg`` None: :func:`infer_config`."""
    try:
        sd = read_state_dict(path)
        cfg = infer_config(sd) if cfg is None else cfg
        return cfg, convert_state_dict(sd, cfg)
    except CheckpointMismatch as e:
        raise e.with_prefix(f"{path}: ") from None

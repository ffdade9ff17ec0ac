"""Loading the authors' PyTorch checkpoints (``state_dict`` names as their module tree spells
them, optionally prefixed ``module.`` by DataParallel) into this model's Flax variables.

* :func:`infer_config` recovers every constructor argument of the authors' ``Semantic`` network
  from a state_dict's key names and shapes, so a checkpoint loads without knowing its config.
* :func:`convert_state_dict` is strict: unknown keys, missing keys and shape mismatches raise
  :class:`CheckpointMismatch`, whose message is a summary and the first few of each kind, with
  the full list written to a file that the message names.
* :func:`export_state_dict` / :func:`official_shapes` are the inverse: our variables (or only a
  config) -> the authors' names, layouts and shapes.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re
import tempfile
from typing import Any, Callable, Mapping, Sequence

import jax
import numpy as np
from flax import traverse_util

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, dummy_batch
from sfpnet_jax.sparse.spconv_layout import from_spconv, linear_from_torch, to_spconv


class CheckpointMismatch(UserInputError):
    """The checkpoint does not fit the configured model (or is not an SFPNet state_dict).

    ``unknown`` / ``missing`` / ``mismatched``: the offending entries, one readable line each;
    ``report``: the file holding all of them (None when nothing was written).
    """

    def __init__(self, message: str, *, unknown: Sequence[str] = (), missing: Sequence[str] = (),
                 mismatched: Sequence[str] = (), report: pathlib.Path | None = None):
        super().__init__(message)
        self.unknown, self.missing, self.mismatched = list(unknown), list(missing), list(mismatched)
        self.report = report

    def with_prefix(self, prefix: str) -> "CheckpointMismatch":
        """The same error with ``prefix`` before its message (e.g. the checkpoint's path)."""
        return CheckpointMismatch(f"{prefix}{self}", unknown=self.unknown, missing=self.missing,
                                  mismatched=self.mismatched, report=self.report)


_BN = {"weight": ("params", "scale"), "bias": ("params", "bias"),
       "running_mean": ("batch_stats", "mean"), "running_var": ("batch_stats", "var")}
_LN = {"weight": "scale", "bias": "bias"}
_BRANCH = {"0": "bn1", "2": "conv1", "3": "bn2", "5": "conv2"}


def _ident(x):
    return np.asarray(x)


def _map_key(key: str) -> tuple[str, tuple[str, ...], Callable] | None:
    """Official key -> (collection, flax path, array transform); None for keys to drop
    (``num_batches_tracked``)."""
    parts = key.split(".")
    if parts[-1] == "num_batches_tracked":
        return None
    path: list[str] = []
    i = 0

    def bn(prefix: list[str], leaf: str):
        if leaf not in _BN:
            raise KeyError(key)
        col, name = _BN[leaf]
        return col, tuple(prefix + [name]), _ident

    if parts[0] == "input_conv" and parts[1:] == ["0", "weight"]:
        return "params", ("input_conv", "kernel"), from_spconv
    if parts[0] == "output_layer" and parts[1] == "0":
        return bn(["output_layer", "bn"], parts[2])
    if parts[0] == "linear":
        leaf = parts[1]
        return "params", ("linear", "dense", "kernel" if leaf == "weight" else "bias"), (
            linear_from_torch if leaf == "weight" else _ident)
    if parts[0] != "unet":
        raise KeyError(key)
    path = ["unet"]
    i = 1
    while parts[i] == "u":
        path.append("u")
        i += 1
    head, rest = parts[i], parts[i + 1:]
    if head in ("blocks", "blocks_tail"):
        block, branch = rest[0], rest[1]
        prefix = path + [head, block]
        if branch == "i_branch" and rest[2:] == ["0", "weight"]:
            return "params", tuple(prefix + ["i_branch", "kernel"]), from_spconv
        if branch == "conv_branch":
            sub = _BRANCH[rest[2]]
            if sub.startswith("bn"):
                return bn(prefix + [sub], rest[3])
            if rest[3] == "weight":
                return "params", tuple(prefix + [sub, "kernel"]), from_spconv
        raise KeyError(key)
    if head in ("conv", "deconv"):
        if rest[0] == "0":
            return bn(path + [head, "bn"], rest[1])
        if rest == ["2", "weight"]:
            return "params", tuple(path + [head, "kernel"]), from_spconv
        raise KeyError(key)
    if head == "focalblk":
        prefix = path + ["focalblk"]
        if rest[0] in ("norm1", "norm2"):
            return "params", tuple(prefix + [rest[0], _LN[rest[1]]]), _ident
        if rest[0] == "mlp":
            return _dense(prefix + [rest[1]], rest[2])
        if rest[0] == "modulation":
            m = prefix + ["modulation"]
            if rest[1] in ("f", "proj"):
                return _dense(m + [rest[1]], rest[2])
            if rest[1] == "h":
                return ("params", tuple(m + ["h", "kernel"]), from_spconv) if rest[2] == "weight" \
                    else ("params", tuple(m + ["h", "bias"]), _ident)
            if rest[1] == "focal_layers":
                fl = m + [f"focal_layers_{rest[2]}"]
                if rest[3] == "ctx":
                    return ("params", tuple(fl + ["ctx", "kernel"]), from_spconv) if rest[4] == "weight" \
                        else ("params", tuple(fl + ["ctx", "bias"]), _ident)
                if rest[3] == "ln":
                    return "params", tuple(fl + ["ln", _LN[rest[4]]]), _ident
    raise KeyError(key)


def _dense(prefix: list[str], leaf: str):
    if leaf == "weight":
        return "params", tuple(prefix + ["dense", "kernel"]), linear_from_torch
    if leaf == "bias":
        return "params", tuple(prefix + ["dense", "bias"]), _ident
    raise KeyError(".".join(prefix + [leaf]))


def strip_prefix(state_dict: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Drop DataParallel's ``module.`` prefix when every key has it."""
    keys = list(state_dict)
    if keys and all(k.startswith("module.") for k in keys):
        return {k[len("module."):]: state_dict[k] for k in keys}
    return dict(state_dict)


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
            mapped = _map_key(key)
        except (KeyError, IndexError):
            unknown.append(f"{key} {_shape(value)}")
            continue
        if mapped is None:
            continue
        col, path, fn = mapped
        full = (col,) + path
        if full not in flat_expected:
            unknown.append(f"{key} {_shape(value)}")
            continue
        seen.add(full)
        want = tuple(flat_expected[full].shape)
        try:
            arr = fn(np.asarray(value, np.float32))
        except ValueError:
            arr = None
        if arr is None or arr.shape != want:
            theirs = _official_entry(col, path, want, cfg)[1]
            mismatched.append(f"{key}: checkpoint {_shape(value)}, model expects {theirs}")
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


def _shape(value: Any) -> tuple[int, ...]:
    return tuple(int(d) for d in np.shape(value))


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
                    + " (load it with the inferred config: sfpnet_jax.model.official.infer_config)")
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

_BN_INV = {("params", "scale"): "weight", ("params", "bias"): "bias",
           ("batch_stats", "mean"): "running_mean", ("batch_stats", "var"): "running_var"}
_BRANCH_INV = {v: k for k, v in _BRANCH.items()}
_LN_INV = {"scale": "weight", "bias": "bias"}
_PARAM_INV = {"kernel": "weight", "bias": "bias"}


def official_key(col: str, path: Sequence[str]) -> str:
    """Our variable (collection, Flax path) -> the authors' state_dict key (the inverse of the
    converter's mapping). Raises KeyError for a variable the authors' model does not have."""
    try:
        key = _official_key(col, list(path))
    except (KeyError, IndexError):
        key = None
    if key is None:
        raise KeyError(f"{col}/{'/'.join(path)}")
    return key


def _official_key(col: str, p: list[str]) -> str | None:
    leaf = p[-1]
    is_bn = len(p) >= 2 and p[-2] in ("bn", "bn1", "bn2")
    if col == "batch_stats" and not is_bn:
        return None
    bn_leaf = _BN_INV[(col, leaf)] if is_bn else None
    if p == ["input_conv", "kernel"]:
        return "input_conv.0.weight"
    if p[:2] == ["output_layer", "bn"] and len(p) == 3:
        return f"output_layer.0.{bn_leaf}"
    if p[:2] == ["linear", "dense"] and len(p) == 3:
        return f"linear.{_PARAM_INV[leaf]}"
    if p[0] != "unet":
        return None
    out, i = ["unet"], 1
    while p[i] == "u":
        out.append("u")
        i += 1
    head, rest = p[i], p[i + 1:]
    if head in ("blocks", "blocks_tail") and re.fullmatch(r"block\d+", rest[0]):
        pre = out + [head, rest[0]]
        if rest[1:] == ["i_branch", "kernel"]:
            return ".".join(pre + ["i_branch", "0", "weight"])
        sub = _BRANCH_INV[rest[1]]
        if is_bn and len(rest) == 3:
            return ".".join(pre + ["conv_branch", sub, bn_leaf])
        if rest[2:] == ["kernel"] and not is_bn:
            return ".".join(pre + ["conv_branch", sub, "weight"])
    if head in ("conv", "deconv"):
        if rest[0] == "bn" and len(rest) == 2:
            return ".".join(out + [head, "0", bn_leaf])
        if rest == ["kernel"]:
            return ".".join(out + [head, "2", "weight"])
    if head == "focalblk":
        pre = out + ["focalblk"]
        if rest[0] in ("norm1", "norm2") and len(rest) == 2:
            return ".".join(pre + [rest[0], _LN_INV[leaf]])
        if rest[0] in ("fc1", "fc2") and rest[1] == "dense" and len(rest) == 3:
            return ".".join(pre + ["mlp", rest[0], _PARAM_INV[leaf]])
        if rest[0] == "modulation":
            m = pre + ["modulation"]
            if rest[1] in ("f", "proj") and rest[2] == "dense" and len(rest) == 4:
                return ".".join(m + [rest[1], _PARAM_INV[leaf]])
            if rest[1] == "h" and len(rest) == 3:
                return ".".join(m + ["h", _PARAM_INV[leaf]])
            fl = re.fullmatch(r"focal_layers_(\d+)", rest[1])
            if fl and rest[2] == "ctx" and len(rest) == 4:
                return ".".join(m + ["focal_layers", fl.group(1), "ctx", _PARAM_INV[leaf]])
            if fl and rest[2] == "ln" and len(rest) == 4:
                return ".".join(m + ["focal_layers", fl.group(1), "ln", _LN_INV[leaf]])
    return None


def _official_entry(col: str, path: Sequence[str], shape: tuple[int, ...], cfg: SFPNetConfig
                    ) -> tuple[str, tuple[int, ...]]:
    """(official key, official shape) of one of our variables (key ``?`` if it has none)."""
    try:
        key = official_key(col, path)
    except KeyError:
        return "?", shape
    kind, size = _layout(path, shape, cfg)
    if kind == "conv":
        return key, (shape[2], *size, shape[1])
    if kind == "linear":
        return key, (shape[1], shape[0])
    return key, shape


def _layout(path: Sequence[str], shape: tuple[int, ...], cfg: SFPNetConfig
            ) -> tuple[str, tuple[int, int, int] | None]:
    """("conv", kernel size) for sparse conv kernels, ("linear", None) for Dense kernels,
    ("plain", None) for everything else."""
    if path[-1] != "kernel":
        return "plain", None
    if path[-2] == "dense":
        return "linear", None
    fl = re.fullmatch(r"focal_layers_(\d+)", path[-3]) if len(path) >= 3 else None
    if fl and path[-2] == "ctx":
        level = sum(1 for p in path if p == "u")
        return "conv", cfg.focal_kernels(level)[int(fl.group(1))].size
    k = round(shape[0] ** (1 / 3))
    if k ** 3 != shape[0]:
        raise ValueError(f"{'/'.join(path)}: kernel volume {shape[0]} is not a cube")
    return "conv", (k, k, k)


def _bn_counters(keys: Sequence[str]) -> list[str]:
    return sorted({k[: -len("running_mean")] + "num_batches_tracked"
                   for k in keys if k.endswith(".running_mean")})


def export_state_dict(variables: Mapping[str, Any], cfg: SFPNetConfig) -> dict[str, np.ndarray]:
    """Our ``{'params', 'batch_stats'}`` -> a state_dict with the authors' names and layouts
    (the inverse of :func:`convert_state_dict`; BatchNorm ``num_batches_tracked`` are 0)."""
    out: dict[str, np.ndarray] = {}
    for col in ("params", "batch_stats"):
        for path, value in traverse_util.flatten_dict(dict(variables.get(col, {}))).items():
            arr = np.asarray(value, np.float32)
            kind, size = _layout(path, arr.shape, cfg)
            if kind == "conv":
                arr = to_spconv(arr, size)
            elif kind == "linear":
                arr = np.ascontiguousarray(arr.T)
            out[official_key(col, path)] = arr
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


# ---- architecture inference ------------------------------------------------------------------

def infer_config(state_dict: Mapping[str, Any]) -> SFPNetConfig:
    """Every constructor argument of the authors' ``Semantic`` network, from a state_dict's key
    names and shapes (``module.`` prefix allowed; values may be arrays or anything with a shape).

    ``input_c`` and ``m`` from ``input_conv``, one width per U-Net level from the nested
    ``unet.u...blocks``, ``block_reps`` from the block indices, ``classes`` from ``linear``,
    ``unet_layers`` from the levels with ``focalblk`` keys, ``focal_level`` and each level's
    base kernel sizes from the ``focal_layers.*.ctx`` shapes, ``mlp_ratio`` from ``mlp.fc1`` and
    ``global_pool`` from the gate count of ``modulation.f``. Not in a state_dict: the
    ``d_1..d_L`` entries of ``focal_r/th/h`` (the authors' network ignores them; set to 1) and
    ``drop_path_rate`` (training only; the paper's 0.3). Levels without an SFP block get the
    paper's ``[3, 1, 1, 1]`` focal entries (unused). Raises :class:`CheckpointMismatch` when the
    keys are not those of the authors' network."""
    sd = strip_prefix(state_dict)
    shapes = {k: _shape(v) for k, v in sd.items()}

    def fail(why: str) -> CheckpointMismatch:
        return CheckpointMismatch(f"cannot infer the architecture from the checkpoint: {why}")

    def need(key: str) -> tuple[int, ...]:
        if key not in shapes:
            raise fail(f"no {key!r} (is it a state_dict of the authors' SFPNet?)")
        return shapes[key]

    w = need("input_conv.0.weight")
    if len(w) != 5 or w[1:4] != (3, 3, 3) or w[4] < 7:
        raise fail(f"input_conv.0.weight has shape {w}, expected [m, 3, 3, 3, input_c + 6]")
    m, input_c = w[0], w[4] - 6
    lin = need("linear.weight")
    if len(lin) != 2 or lin[1] != m:
        raise fail(f"linear.weight has shape {lin}, expected [classes, m={m}]")
    layers: list[int] = []
    reps: set[int] = set()
    sfp: list[int] = []
    focal: dict[int, tuple[int, tuple[int, ...]]] = {}
    mlp_ratios: set[float] = set()
    pools: set[int] = set()
    depth = 0
    while True:
        pre = "unet." + "u." * depth
        blocks = {int(mo.group(1)) for k in shapes
                  if (mo := re.match(re.escape(pre) + r"blocks\.block(\d+)\.", k))}
        if not blocks:
            break
        if blocks != set(range(len(blocks))):
            raise fail(f"{pre}blocks has blocks {sorted(blocks)}, expected 0..{len(blocks) - 1}")
        reps.add(len(blocks))
        c = need(f"{pre}blocks.block0.conv_branch.2.weight")[0]
        layers.append(c)
        if any(k.startswith(f"{pre}focalblk.") for k in shapes):
            sfp.append(depth + 1)
            ctx = re.escape(pre) + r"focalblk\.modulation\.focal_layers\.(\d+)\.ctx\.weight$"
            n_focal = len({mo.group(1) for k in shapes if (mo := re.match(ctx, k))})
            bases = set()
            for l in range(n_focal):
                cw = need(f"{pre}focalblk.modulation.focal_layers.{l}.ctx.weight")
                bases.add(tuple(k - 2 * l for k in cw[1:4]))
            if len(bases) != 1:
                raise fail(f"the focal kernels of level {depth + 1} do not grow by 2 per focal level")
            focal[depth] = (n_focal, bases.pop())
            mlp_ratios.add(need(f"{pre}focalblk.mlp.fc1.weight")[0] / c)
            pools.add(need(f"{pre}focalblk.modulation.f.weight")[0] - 2 * c - n_focal)
        depth += 1
    if not layers:
        raise fail("no 'unet.blocks.block0.*' keys (is it a state_dict of the authors' SFPNet?)")
    if layers[0] != m:
        raise fail(f"input_conv gives {m} channels but level 1 is {layers[0]} wide")
    if len(reps) != 1:
        raise fail(f"levels have different block counts {sorted(reps)}")
    n_levels = {n for n, _ in focal.values()}
    if len(n_levels) > 1:
        raise fail(f"SFP blocks have different numbers of focal levels {sorted(n_levels)}")
    if len(mlp_ratios) > 1 or not pools <= {0, 1}:
        raise fail("the SFP blocks' MLP widths or gate counts are inconsistent")
    focal_level = n_levels.pop() if n_levels else 3
    specs: dict[str, list[tuple[int, ...]]] = {"focal_r": [], "focal_th": [], "focal_h": []}
    for d in range(len(layers)):
        base = focal[d][1] if d in focal else (3, 3, 3)
        for a, name in enumerate(specs):
            specs[name].append((base[a],) + (1,) * focal_level)
    kw: dict[str, Any] = dict(input_c=input_c, m=m, classes=lin[0], block_reps=reps.pop(),
                              layers=tuple(layers), focal_level=focal_level, unet_layers=tuple(sfp),
                              **{k: tuple(v) for k, v in specs.items()})
    if mlp_ratios:
        kw["mlp_ratio"] = float(mlp_ratios.pop())
    if pools:
        kw["global_pool"] = bool(pools.pop())
    return SFPNetConfig(**kw)


ARCHITECTURE_FIELDS = ("input_c", "m", "classes", "block_reps", "layers", "focal_level",
                       "unet_layers", "global_pool", "mlp_ratio")
"""Config fields that shape the network (besides the focal kernels, compared as kernel specs)."""


def config_differences(checkpoint: SFPNetConfig, given: SFPNetConfig,
                       labels: tuple[str, str] = ("checkpoint", "given")) -> list[str]:
    """Where two configs build different networks: one ``field: checkpoint X, given Y`` line each
    (focal entries are compared through the kernels they build, so ``d_1..d_L`` only count with
    ``focal_dilation``)."""
    la, lb = labels
    out = []
    def value(cfg: SFPNetConfig, f: str) -> Any:
        v = getattr(cfg, f)      # SFP levels past the last U-Net level build nothing
        return tuple(sorted(l for l in v if 1 <= l <= cfg.num_levels)) if f == "unet_layers" else v

    for f in ARCHITECTURE_FIELDS:
        a, b = value(checkpoint, f), value(given, f)
        if a != b:
            out.append(f"{f}: {la} {_fmt(a)}, {lb} {_fmt(b)}")
    if checkpoint.focal_level == given.focal_level:
        for lvl in checkpoint.unet_layers:
            if lvl <= min(checkpoint.num_levels, given.num_levels) and lvl in given.unet_layers:
                a, b = checkpoint.focal_kernels(lvl - 1), given.focal_kernels(lvl - 1)
                if a != b:
                    out.append(f"focal kernels of level {lvl}: {la} {_fmt_specs(a)}, "
                               f"{lb} {_fmt_specs(b)}")
    return out


def _fmt(v: Any) -> str:
    return str(list(v)) if isinstance(v, tuple) else str(v)


def _fmt_specs(specs) -> str:
    return "[" + ", ".join("x".join(map(str, s.size)) + ("" if s.dilation == (1, 1, 1) else
                           " dil " + "x".join(map(str, s.dilation))) for s in specs) + "]"


def resolve_config(checkpoint: SFPNetConfig, given: SFPNetConfig | None = None,
                   overrides: Mapping[str, Any] | None = None) -> tuple[SFPNetConfig, list[str]]:
    """The config to load a checkpoint with: ``given`` (an explicit full config) if any, else the
    checkpoint's inferred one; then the explicit field ``overrides``. Returns it with its
    :func:`config_differences` from the checkpoint (empty when both build the same network)."""
    cfg = given if given is not None else checkpoint
    if overrides:
        try:
            cfg = SFPNetConfig.from_official({**dataclasses.asdict(cfg), **dict(overrides)})
        except (TypeError, ValueError) as e:
            raise UserInputError(f"invalid config overrides {dict(overrides)}: {e}") from None
    return cfg, config_differences(checkpoint, cfg)


def dataset_mismatch(checkpoint: SFPNetConfig, dataset: str, classes: int, input_c: int) -> str | None:
    """One line when a checkpoint's classes or input channels differ from a dataset's, else None."""
    if (checkpoint.classes, checkpoint.input_c) == (classes, input_c):
        return None
    return (f"checkpoint has {checkpoint.classes} classes and {checkpoint.input_c} input channels; "
            f"{dataset} has {classes} and {input_c}")


def config_from_json(path: str | pathlib.Path) -> SFPNetConfig:
    """A config from a JSON file of the authors' constructor arguments (a ``meta.json`` holding
    them under ``config`` too, or a converted checkpoint's ``config.json``)."""
    import json

    d = json.loads(pathlib.Path(path).read_text())
    return SFPNetConfig.from_official(d.get("config", d))


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["classes=16", "layers=[32,64]"]`` (values as JSON) -> config field overrides."""
    import json

    fields = {f.name for f in dataclasses.fields(SFPNetConfig)}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in fields:
            raise UserInputError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of "
                                 f"{', '.join(sorted(fields))}")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text
    return out


def read_state_dict(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """Read an official checkpoint: ``torch.save``'d state_dict (``.pth``/``.pt``/``.tar``,
    needs the ``torch`` extra) or an ``.npz`` with the same names. A dict holding the state
    dict under ``state_dict``/``model``/``net`` is unwrapped."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    try:
        import torch
    except ImportError as e:
        raise ImportError(f"reading {path} needs PyTorch: pip install 'sfpnet-jax[torch]'") from e
    obj = torch.load(str(path), map_location="cpu", weights_only=True)
    for wrapper in ("state_dict", "model", "net"):
        if isinstance(obj, dict) and wrapper in obj and isinstance(obj[wrapper], dict):
            obj = obj[wrapper]
    if not isinstance(obj, dict):
        raise CheckpointMismatch(f"{path}: expected a state_dict (a dict of tensors), got {type(obj).__name__}")
    return {k: v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v) for k, v in obj.items()}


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


def save_converted(out_dir: str | pathlib.Path, cfg: SFPNetConfig, variables: dict,
                   *, overwrite: bool = False) -> pathlib.Path:
    """Write converted variables as an orbax checkpoint (``out_dir/variables``) next to the
    model config (``out_dir/config.json``)."""
    import dataclasses
    import json

    from sfpnet_jax.train.checkpoint import save_pytree

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_pytree(out / "variables", jax.tree_util.tree_map(np.asarray, variables), overwrite=overwrite)
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=1))
    return out


def load_converted(path: str | pathlib.Path) -> tuple[SFPNetConfig, dict]:
    """Read what :func:`save_converted` wrote."""
    import json

    from sfpnet_jax.train.checkpoint import load_pytree

    path = pathlib.Path(path)
    if not (path / "config.json").exists():
        raise FileNotFoundError(f"{path} is not a converted checkpoint (no config.json)")
    cfg = SFPNetConfig.from_official(json.loads((path / "config.json").read_text()))
    return cfg, load_pytree(path / "variables")

"""Loading the authors' PyTorch checkpoints (``state_dict`` names as their module tree spells
them, optionally prefixed ``module.`` by DataParallel) into this model's Flax variables.

Strict: unknown keys, missing keys and shape mismatches raise :class:`CheckpointMismatch`
listing every offending name.
"""

from __future__ import annotations

import pathlib
from typing import Any, Callable, Mapping

import jax
import numpy as np
from flax import traverse_util

from sfpnet_jax.errors import UserInputError
from sfpnet_jax.model.config import SFPNetConfig
from sfpnet_jax.model.sfpnet import SFPNet, dummy_batch
from sfpnet_jax.sparse.spconv_layout import from_spconv, linear_from_torch


class CheckpointMismatch(UserInputError):
    """The checkpoint does not fit the configured model."""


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


def convert_state_dict(state_dict: Mapping[str, Any], cfg: SFPNetConfig) -> dict:
    """Official ``state_dict`` (NumPy arrays) -> ``{'params': ..., 'batch_stats': ...}``."""
    sd = strip_prefix(state_dict)
    expected = jax.eval_shape(lambda k: SFPNet(cfg).init(k, dummy_batch(cfg)), jax.random.PRNGKey(0))
    flat_expected = {(col,) + path: s for col in ("params", "batch_stats")
                     for path, s in traverse_util.flatten_dict(expected[col]).items()}
    out: dict[tuple, np.ndarray] = {}
    unknown, mismatched = [], []
    for key, value in sd.items():
        try:
            mapped = _map_key(key)
        except (KeyError, IndexError):
            unknown.append(key)
            continue
        if mapped is None:
            continue
        col, path, fn = mapped
        full = (col,) + path
        if full not in flat_expected:
            unknown.append(key)
            continue
        arr = fn(np.asarray(value, np.float32))
        want = tuple(flat_expected[full].shape)
        if arr.shape != want:
            mismatched.append(f"{key}: checkpoint {tuple(np.shape(value))} -> {arr.shape}, model expects {want}")
            continue
        out[full] = arr
    missing = sorted("/".join(k) for k in flat_expected if k not in out)
    if unknown or missing or mismatched:
        lines = []
        if unknown:
            lines.append(f"{len(unknown)} unknown key(s): " + ", ".join(sorted(unknown)))
        if missing:
            lines.append(f"{len(missing)} model variable(s) missing from the checkpoint: " + ", ".join(missing))
        if mismatched:
            lines.append(f"{len(mismatched)} shape mismatch(es): " + "; ".join(mismatched))
        raise CheckpointMismatch("checkpoint does not match the model config:\n  " + "\n  ".join(lines))
    nested = traverse_util.unflatten_dict(out)
    return {"params": nested["params"], "batch_stats": nested.get("batch_stats", {})}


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


def load_official(path: str | pathlib.Path, cfg: SFPNetConfig) -> dict:
    """Read and convert an official checkpoint in one step."""
    try:
        return convert_state_dict(read_state_dict(path), cfg)
    except CheckpointMismatch as e:
        raise CheckpointMismatch(f"{path}: {e}") from None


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

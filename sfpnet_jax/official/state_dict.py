"""Reading the authors' ``state_dict`` files, and the error for one that does not fit.

A ``state_dict`` here is a mapping from the authors' parameter names (their module tree, e.g.
``unet.u.focalblk.modulation.h.weight``) to arrays, or to anything with a shape (config
inference and the shape tables need no values).
"""

from __future__ import annotations

import pathlib
from typing import Any, Mapping, Sequence

import numpy as np

from sfpnet_jax.errors import UserInputError

DATA_PARALLEL_PREFIX = "module."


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


def strip_prefix(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """Drop DataParallel's ``module.`` prefix when every key has it."""
    keys = list(state_dict)
    if keys and all(k.startswith(DATA_PARALLEL_PREFIX) for k in keys):
        return {k[len(DATA_PARALLEL_PREFIX):]: state_dict[k] for k in keys}
    return dict(state_dict)


def shape_of(value: Any) -> tuple[int, ...]:
    """The shape of an array (or of anything ``np.shape`` understands) as plain ints."""
    return tuple(int(d) for d in np.shape(value))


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

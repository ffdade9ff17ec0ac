"""The one JSON sanitiser of the project: configs, metric logs, checkpoint metrics and
evaluation results all go through :func:`jsonable` before ``json.dumps(..., allow_nan=False)``."""

from __future__ import annotations

import math
from typing import Any, Mapping

import ml_collections
import numpy as np

__all__ = ["jsonable"]


def jsonable(x: Any) -> Any:
    """``x`` as strict-JSON Python values: mappings (and ``ConfigDict``) as dicts with string
    keys, tuples and lists as lists, NumPy / JAX scalars and arrays as Python numbers and
    (nested) lists, NaN and inf as ``None`` (strict JSON has no NaN). Strings, ``None``,
    bools and ints are kept; other objects are returned unchanged (``json.dumps`` names them)."""
    if isinstance(x, (Mapping, ml_collections.ConfigDict)):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if x is None or isinstance(x, (str, int)):          # bool is an int
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, np.generic) or hasattr(x, "__array__"):   # NumPy / JAX scalars and arrays
        arr = np.asarray(x)
        if arr.dtype == object:
            return x
        return jsonable(arr.tolist() if arr.ndim else arr.item())
    return x

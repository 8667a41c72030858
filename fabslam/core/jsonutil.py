"""JSON output of numpy-bearing results."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def json_default(o: object) -> object:
    """`json.dumps` default: numpy scalars and arrays, and paths."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def finite(obj: object) -> object:
    """`obj` with every NaN or infinite float replaced by None (JSON has no such numbers:
    Python's `Infinity`/`NaN` tokens make the file unreadable to other JSON parsers)."""
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite(obj.tolist())
    return obj


def dumps(obj: object) -> str:
    """Indented JSON text of `obj` (numpy values converted, NaN and infinities as null)."""
    return json.dumps(finite(obj), indent=2, default=json_default, allow_nan=False)

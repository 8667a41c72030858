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


def dumps(obj: object) -> str:
    """Indented JSON text of `obj` (numpy values converted)."""
    return json.dumps(obj, indent=2, default=json_default)

"""The one JSON serialiser of vcrl's records (run files, CLI output): NumPy scalars, tuples and sets as JSON.

Non-finite floats are not valid JSON; `dumps` writes them as null.
"""

from __future__ import annotations

import json
import math
from typing import Any


def default(x: Any) -> Any:
    """json.dumps' fallback: NumPy scalars and 0-d arrays by value, arrays, tuples and sets as lists."""
    if hasattr(x, "tolist"):
        return x.tolist()
    if hasattr(x, "item"):
        return x.item()
    if isinstance(x, tuple | set | frozenset):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _finite(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def dumps(obj: Any, indent: int | None = None) -> str:
    """`obj` as JSON text (no trailing newline); non-finite floats become null."""
    return json.dumps(_finite(json.loads(json.dumps(obj, default=default))), indent=indent)

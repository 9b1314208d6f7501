"""JSON that strict parsers read: the one conversion the table files and the Zenoh payloads share."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plain"]


def plain(obj: Any) -> Any:
    """``obj`` with numpy scalars and arrays as Python numbers and lists, paths as text, non-finite floats as None.

    Strict JSON has no NaN/Infinity (browsers and jq reject them): unknown values travel as null.
    """
    if isinstance(obj, np.generic):
        obj = obj.item()
    elif isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    return obj

"""JSON that strict parsers accept: a figure that could not be measured is ``null``.

Python's ``json`` writes ``NaN`` and ``Infinity`` by default, which JSON does not have. The
benchmarks' lines and the experiments' ``results.json`` go through here, so a NaN never
reaches a file or a pipe. It sits in the bottom layer beside ``errors`` so that both can
import it.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def finite_json(obj: Any) -> Any:
    """``obj`` with every NaN or infinity replaced by None (numpy scalars made plain)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if isinstance(obj, np.generic):
        return finite_json(obj.item())
    return obj


def json_line(payload: dict) -> str:
    """Exactly one line of valid JSON (``null`` for figures that are not numbers)."""
    return json.dumps(finite_json(payload), sort_keys=True, allow_nan=False)


def json_text(payload: Any, indent: int = 2) -> str:
    """Indented valid JSON for a file."""
    return json.dumps(finite_json(payload), indent=indent, allow_nan=False)

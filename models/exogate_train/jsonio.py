"""Strict JSON for the Rust readers: NaN/inf become null, numpy scalars and arrays plain Python.
Its own module (numpy only) so that the torch-free and sklearn-free tools can use it."""

from __future__ import annotations

import math

import numpy as np


def json_clean(o):
    """NaN/inf -> null, numpy scalars -> Python."""
    if isinstance(o, dict):
        return {str(k): json_clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return json_clean(o.tolist())
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    return o

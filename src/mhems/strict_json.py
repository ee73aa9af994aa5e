"""Strict JSON for everything mhems prints or writes: ``NaN`` and ``inf`` are not JSON.

Python's ``json.dumps`` writes ``NaN``, ``Infinity`` and ``-Infinity`` by default, which
strict parsers (``jq``, JavaScript's ``JSON.parse``, Rust's serde) refuse. A figure that is
undefined (a fuel per 100 km over no distance, a gap against an infeasible DP) is ``null``
instead, and the encoder runs with ``allow_nan=False`` so that a non-finite float that slipped
through is a bug found at once, not a file no one can read.

>>> from mhems.strict_json import dumps
>>> dumps({"fuel_g": float("nan"), "n": [1.0, float("inf")]})
'{"fuel_g": null, "n": [1.0, null]}'
"""

from __future__ import annotations

import json
import math
from typing import IO, Any

import numpy as np

__all__ = ["dump", "dumps", "finite", "loads"]


def finite(obj: Any) -> Any:
    """A copy of ``obj`` (dicts, lists, tuples, scalars, numpy scalars and arrays) with every
    NaN or infinite float replaced by None; numpy values become Python ones."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite(obj.tolist())
    if isinstance(obj, np.generic):
        return finite(obj.item())
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`finite` ``(obj)`` with ``allow_nan=False``.

    Raises
    ------
    TypeError
        For an object JSON cannot hold (as ``json.dumps``).
    """
    return json.dumps(finite(obj), allow_nan=False, **kwargs)


def dump(obj: Any, fp: IO[str], **kwargs: Any) -> None:
    """``json.dump`` of :func:`finite` ``(obj)`` with ``allow_nan=False`` (see :func:`dumps`)."""
    json.dump(finite(obj), fp, allow_nan=False, **kwargs)


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def loads(text: str | bytes) -> Any:
    """``json.loads`` that refuses ``NaN``, ``Infinity`` and ``-Infinity`` (ValueError), as a
    strict parser does: metadata read from a file holds no non-finite number.

    Raises
    ------
    ValueError
        Invalid JSON, or one of those constants.
    """
    return json.loads(text, parse_constant=_no_constant)

"""Strict JSON: the one way rtctl writes JSON (stdout, files, the control socket).

JavaScript, Go and Rust parsers reject ``NaN`` and ``Infinity``, which Python's ``json``
writes by default. Here a figure that does not exist (NaN, +-inf) is ``null``, numpy
scalars and arrays become plain numbers and lists, and the text is made with
``allow_nan=False``, so nothing non-standard can slip out. Standard library only, numpy
recognised without importing it: ``rtctl ctl`` uses this and must stay cheap to start.
The HIL rig (which may not import rtctl) keeps an identical copy, ``hil/strict_json.py``;
a test holds the two equal.
"""

from __future__ import annotations

import json
import math
from typing import Any


def strict_value(obj: Any) -> Any:
    """``obj`` with every non-finite float as None, numpy values as Python ones, tuples as
    lists; other objects are left for ``json.dumps``'s ``default`` (or its TypeError)."""
    if isinstance(obj, float):  # numpy.float64 too (a float subclass)
        return float(obj) if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (str, bool, int)):
        return obj
    if isinstance(obj, dict):
        return {strict_key(k): strict_value(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_value(v) for v in obj]
    if hasattr(obj, "dtype") and callable(getattr(obj, "tolist", None)):  # numpy scalar or array
        return strict_value(obj.tolist())
    return obj


def strict_key(key: Any) -> Any:
    """A dict key as ``json.dumps`` takes it (a numpy scalar key as its Python value)."""
    if hasattr(key, "dtype") and callable(getattr(key, "item", None)):
        return key.item()
    return key


def strict_dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps(obj, **kwargs)`` as strict JSON: non-finite figures as ``null``, numpy
    values converted, ``allow_nan=False`` (a caller may not turn it on)."""
    if kwargs.pop("allow_nan", False):
        raise ValueError("strict JSON: allow_nan cannot be turned on")
    default = kwargs.get("default")
    if default is not None:  # what ``default`` makes is made strict as well
        kwargs["default"] = lambda o: strict_value(default(o))
    return json.dumps(strict_value(obj), allow_nan=False, **kwargs)


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"not strict JSON: {name}")


def strict_loads(text: str | bytes) -> Any:
    """``json.loads`` that refuses ``NaN``, ``Infinity`` and ``-Infinity`` (ValueError), as
    the parsers of other languages do: the check for what this module writes."""
    return json.loads(text, parse_constant=_refuse_constant)

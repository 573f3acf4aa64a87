"""Helpers for the recorder tests."""

from __future__ import annotations

import dataclasses
import math


def same_message(a, b) -> bool:
    """Equality that treats NaN == NaN (SafetyEvent defaults are NaN)."""
    return type(a) is type(b) and _eq(_fields(a), _fields(b))


def _fields(value):
    if dataclasses.is_dataclass(value):
        return {f.name: _fields(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_fields(v) for v in value]
    return value


def _eq(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_eq(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_eq(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b

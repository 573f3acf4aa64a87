"""Helpers for the recorder tests."""

from __future__ import annotations

import math

from services.common import codec


def same_message(a, b) -> bool:
    """Equality that treats NaN == NaN (SafetyEvent defaults are NaN)."""
    wa, wb = codec._to_wire(a), codec._to_wire(b)  # noqa: SLF001 (field-by-field view of a message)
    return _eq(wa, wb)


def _eq(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_eq(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_eq(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b

"""Small rules shared by the monitor and the run metrics, so both count the same things."""

from __future__ import annotations

import math
import re

AIRBORNE_ALT_M = 1.0  # a vehicle whose world ENU z is above this is airborne
GROUND_CRASH_SPEED_MPS = 3.0  # a ground contact at or above this speed is a crash, below it a landing
_UAV_OTHER = re.compile(r"^uav_(\d{1,4})$")


def airborne(pos_enu_m, alt_m: float = AIRBORNE_ALT_M) -> bool:
    return pos_enu_m[2] > alt_m


def other_uav(other: str) -> int | None:
    """The vehicle id when a collision's ``other`` is another drone (``uav_3`` -> 3), else None."""
    m = _UAV_OTHER.match(other)
    return int(m.group(1)) if m else None


def collision_kind(other: str, speed_mps: float, crash_speed_mps: float = GROUND_CRASH_SPEED_MPS) -> str | None:
    """'drone', 'obstacle' or 'ground' for a collision that counts; None for a gentle touch-down.

    Contact with ``ground`` at a speed below ``crash_speed_mps`` (the vehicle's speed in the last
    WorldState; NaN/unknown counts as a crash) is a landing, not a collision.
    """
    if other_uav(other) is not None:
        return "drone"
    if other == "ground":
        if math.isfinite(speed_mps) and speed_mps < crash_speed_mps:
            return None
        return "ground"
    return "obstacle"

"""Small rules shared by the monitor and the run metrics, so both count the same things."""

from __future__ import annotations

import math
import re

from services.common.messages import CollisionEvent, MissionProgress, SafetyEvent, WorldState

AIRBORNE_ALT_M = 1.0  # a vehicle whose world ENU z is above this is airborne
# A ground contact below this speed (the drone's speed in its last WorldState) is a landing, not a
# collision. 0 = count every ground CollisionEvent: the physics server already drops touch-downs
# slower than its own GROUND_CRASH_SPEED_MPS (2 m/s, from the step before contact), which is more
# exact than a 50 Hz WorldState. Raise it only for a source that reports every ground contact.
GROUND_CRASH_SPEED_MPS = 0.0
_UAV_OTHER = re.compile(r"^uav_(\d{1,4})$")


def airborne(pos_enu_m, alt_m: float = AIRBORNE_ALT_M) -> bool:
    return pos_enu_m[2] > alt_m


def other_uav(other: str) -> int | None:
    """The vehicle id when a collision's ``other`` is another drone (``uav_3`` -> 3), else None."""
    m = _UAV_OTHER.match(other)
    return int(m.group(1)) if m else None


def vehicles_named(msg) -> list[int]:
    """The vehicle ids a WorldState, MissionProgress, CollisionEvent or SafetyEvent is about (a collision's
    ``other`` counts when it is a drone); [] for any other message. The safety monitor and the control plane both
    refuse one about a vehicle that is not a drone of the run (the monitor publishes SafetyEvents, it does not
    take them in)."""
    if isinstance(msg, WorldState):
        return [v.uav_id for v in msg.vehicles]
    if isinstance(msg, MissionProgress):
        return [msg.uav_id]
    if isinstance(msg, CollisionEvent):
        other = other_uav(msg.other)
        return [msg.uav_id] if other is None else [msg.uav_id, other]
    if isinstance(msg, SafetyEvent):
        return list(msg.uav_ids)
    return []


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

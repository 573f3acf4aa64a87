"""Rally points (pure core): safe landing points that a ground station uploads with the mission protocol
(MAV_MISSION_TYPE_RALLY, https://mavlink.io/en/services/mission.html), for PX4's default multicopter
return (RTL_TYPE 0, https://docs.px4.io/main/en/flight_modes_mc/return): the vehicle climbs to its
return altitude, flies to the closest of home and the rally points, descends and lands there.

Items: MAV_CMD_NAV_RALLY_POINT (5100), latitude/longitude in degrees * 1e7, altitude (the point's
ground) AMSL (GLOBAL frames) or above home (GLOBAL_RELATIVE_ALT frames); at most ``MAX_RALLY_ITEMS``
(PX4's dataman DM_KEY_SAFE_POINTS_MAX). Stored as the mission (``storage.py``).
"""

from __future__ import annotations

import math

from services.autopilot import mission as mis
from services.common.mavlink import mavlink
from services.common.plan import MissionItem

CMD_RALLY_POINT = mavlink.MAV_CMD_NAV_RALLY_POINT
MAX_RALLY_ITEMS = 32


def check_item(item: MissionItem, seq: int, max_alt_m: float) -> tuple[int, str] | None:
    """Why rally ``item`` (expected at ``seq``) cannot be stored: (MAV_MISSION_RESULT, reason), or None."""
    if item.seq != seq:
        return mavlink.MAV_MISSION_INVALID_SEQUENCE, f"rally point {item.seq} where {seq} was expected"
    if item.command != CMD_RALLY_POINT:
        return mavlink.MAV_MISSION_UNSUPPORTED, f"rally point {seq}: command {item.command} is not a rally point"
    return mis.check_position(item, f"rally point {seq}", max_alt_m)


def closest(here_ne: tuple[float, float], home: tuple[float, float, float],
            points: list[tuple[float, float, float]]) -> tuple[int, tuple[float, float, float]]:
    """(index, local NED point) of the closest safe point to ``here_ne`` horizontally: -1 and ``home`` if
    home is at least as close as every rally point (ties go to home)."""
    best, best_d = -1, math.hypot(home[0] - here_ne[0], home[1] - here_ne[1])
    for i, p in enumerate(points):
        d = math.hypot(p[0] - here_ne[0], p[1] - here_ne[1])
        if d < best_d:
            best, best_d = i, d
    return best, (home if best < 0 else points[best])

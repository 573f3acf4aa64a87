"""Uploaded geofences (pure core): polygons and circles that a ground station sends with the mission
protocol (MAV_MISSION_TYPE_FENCE, https://mavlink.io/en/services/geofence.html), as PX4's navigator
Geofence keeps them.

Items (MISSION_ITEM_INT, global frames; latitude/longitude in degrees * 1e7, altitude unused):

* MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION (5001) / _EXCLUSION (5002): one item per vertex, param1 the
  polygon's vertex count (at least 3), the same on each of its consecutive vertices;
* MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION (5003) / _EXCLUSION (5004): the centre, param1 the radius in m;
* MAV_CMD_NAV_FENCE_RETURN_POINT (5000): stored and downloaded, not used (as PX4).

The vehicle is inside the fence when it is inside at least one inclusion shape (if there are any) and
outside every exclusion shape (PX4's ``Geofence::isInsidePolygonOrCircle``), on top of the world's box
(GF_MAX_XY_M, GF_MAX_ALT_M). As PX4 does, a shape that home violates, or (flying, with a breach action) the vehicle's
own position, is not applied: the upload is still accepted and downloads as sent, and the autopilot says
which shape it dropped. Polygons are tested with PNPOLY on the local north/east plane (non-self-
intersecting polygons, as PX4), by ``services.common.fence_geometry``, which the safety monitor uses too.
The applied shapes are published (``VehicleFence``) for the safety monitor. The fence is stored as the
mission (``storage.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.autopilot import mission as mis
from services.common import fence_geometry as geometry
from services.common.mavlink import mavlink, ned_from_gps
from services.common.plan import MissionItem

CMD_RETURN_POINT = mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT
CMD_POLYGON_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
CMD_POLYGON_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
CMD_CIRCLE_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
CMD_CIRCLE_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
POLYGONS = (CMD_POLYGON_INCLUSION, CMD_POLYGON_EXCLUSION)
CIRCLES = (CMD_CIRCLE_INCLUSION, CMD_CIRCLE_EXCLUSION)
INCLUSIONS = (CMD_POLYGON_INCLUSION, CMD_CIRCLE_INCLUSION)
FENCE_COMMANDS = frozenset((CMD_RETURN_POINT, *POLYGONS, *CIRCLES))
MAX_FENCE_ITEMS = 64  # PX4's dataman DM_KEY_FENCE_POINTS_MAX
MAX_RADIUS_M = 100_000.0
NAMES = {CMD_POLYGON_INCLUSION: "inclusion polygon", CMD_POLYGON_EXCLUSION: "exclusion polygon",
         CMD_CIRCLE_INCLUSION: "inclusion circle", CMD_CIRCLE_EXCLUSION: "exclusion circle"}


@dataclass(frozen=True)
class Shape:
    """One polygon (``vertices``: latitude, longitude in degrees) or circle (one vertex, its centre, and
    ``radius_m``); ``seq`` is its first item."""

    command: int
    seq: int
    vertices: tuple[tuple[float, float], ...]
    radius_m: float = 0.0

    @property
    def name(self) -> str:
        return f"{NAMES[self.command]} (fence item {self.seq})"


def check_item(item: MissionItem, seq: int) -> tuple[int, str] | None:
    """Why fence ``item`` (expected at ``seq``) cannot be stored: (MAV_MISSION_RESULT, reason), or None."""
    if item.seq != seq:
        return mavlink.MAV_MISSION_INVALID_SEQUENCE, f"fence item {item.seq} where {seq} was expected"
    if item.command not in FENCE_COMMANDS:
        return mavlink.MAV_MISSION_UNSUPPORTED, f"fence item {seq}: command {item.command} is not a fence command"
    bad = mis.check_position(item, f"fence item {seq}", None)  # the altitude is not used
    if bad is not None:
        return bad
    p1 = item.param1
    if item.command in POLYGONS and not (math.isfinite(p1) and p1 == int(p1) and 3 <= p1 <= MAX_FENCE_ITEMS):
        return mavlink.MAV_MISSION_INVALID_PARAM1, f"fence item {seq}: vertex count {p1} invalid (3 to {MAX_FENCE_ITEMS})"
    if item.command in CIRCLES and not (math.isfinite(p1) and 0.0 < p1 <= MAX_RADIUS_M):
        return mavlink.MAV_MISSION_INVALID_PARAM1, f"fence item {seq}: radius {p1} m invalid"
    return None


def shapes_of(items) -> tuple[list[Shape], tuple[int, str] | None]:
    """The shapes of valid items, or the reason they do not make a fence: a polygon whose vertices are
    not as many as its count says, or more than one return point."""
    out: list[Shape] = []
    i, n, returns = 0, len(items), 0
    while i < n:
        it = items[i]
        if it.command == CMD_RETURN_POINT:
            returns += 1
            if returns > 1:
                return [], (mavlink.MAV_MISSION_ERROR, f"fence item {it.seq}: a second return point")
            i += 1
        elif it.command in CIRCLES:
            out.append(Shape(it.command, it.seq, ((it.lat_deg, it.lon_deg),), it.param1))
            i += 1
        else:
            count = int(it.param1) if math.isfinite(it.param1) else 0
            if count < 3:  # check_item refuses these: not a polygon, and no progress through the items
                return [], (mavlink.MAV_MISSION_INVALID_PARAM1, f"fence item {it.seq}: vertex count {it.param1}")
            run = items[i:i + count]
            if len(run) < count or any(v.command != it.command or v.param1 != it.param1 for v in run):
                return [], (mavlink.MAV_MISSION_INVALID_PARAM1,
                            f"fence item {it.seq}: a polygon of {count} vertices, but not {count} such items in a row")
            out.append(Shape(it.command, it.seq, tuple((v.lat_deg, v.lon_deg) for v in run)))
            i += count
    return out, None


class LocalFence:
    """Shapes projected onto the local north/east plane of an origin (the estimator's)."""

    def __init__(self, shapes: list[Shape], origin_lat_deg: float, origin_lon_deg: float):
        self.origin = (origin_lat_deg, origin_lon_deg)
        self.shapes = list(shapes)
        self._geometry = [([ned_from_gps(lat, lon, origin_lat_deg, origin_lon_deg) for lat, lon in s.vertices],
                           s.radius_m if s.command in CIRCLES else 0.0, s.command in INCLUSIONS) for s in self.shapes]

    def violated(self, n: float, e: float) -> Shape | None:
        """The shape that local point (n, e) violates (PX4's rule: outside every exclusion shape, inside at
        least one inclusion shape if there are any), or None: inside the fence."""
        k = geometry.violation(self._geometry, n, e)
        return None if k is None else self.shapes[k]

    def without(self, n: float, e: float) -> tuple["LocalFence", list[Shape]]:
        """This fence without the shapes that point (n, e) violates, and those shapes: the exclusion shapes it
        is inside, and every inclusion shape if it is inside none of them."""
        inside = [geometry.inside(ne, r, n, e) for ne, r, _ in self._geometry]
        in_an_inclusion = any(i for i, (_, _, inclusion) in zip(inside, self._geometry) if inclusion)
        dropped = [s for s, i, (_, _, inclusion) in zip(self.shapes, inside, self._geometry)
                   if (not inclusion and i) or (inclusion and not in_an_inclusion)]
        if not dropped:
            return self, []
        return LocalFence([s for s in self.shapes if s not in dropped], *self.origin), dropped

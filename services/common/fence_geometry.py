"""Geofence shape geometry (pure), shared by the autopilot (which enforces an uploaded fence on its estimate)
and the safety monitor (which checks the same shapes on ground truth).

Points are on a local horizontal plane in metres, as (a, b) pairs of the same frame (the autopilot uses
north/east, the safety monitor world east/north: the tests are symmetric in the two axes). Polygons are
non-self-intersecting, as PX4 requires; a point is inside by PNPOLY (W. R. Franklin), as PX4's
``Geofence::insidePolygon``.
"""

from __future__ import annotations

import math

Point = tuple[float, float]


def inside_polygon(pts: list[Point], a: float, b: float) -> bool:
    """True if (a, b) is inside the polygon of vertices ``pts``."""
    inside = False
    j = len(pts) - 1
    for i in range(len(pts)):
        ai, bi = pts[i]
        aj, bj = pts[j]
        if (bi >= b) != (bj >= b) and a <= (aj - ai) * (b - bi) / (bj - bi) + ai:
            inside = not inside
        j = i
    return inside


def inside_circle(centre: Point, radius_m: float, a: float, b: float) -> bool:
    return (a - centre[0]) ** 2 + (b - centre[1]) ** 2 < radius_m ** 2


def _segment_distance(p: Point, q: Point, a: float, b: float) -> float:
    da, db = q[0] - p[0], q[1] - p[1]
    L2 = da * da + db * db
    t = 0.0 if L2 == 0.0 else max(0.0, min(1.0, ((a - p[0]) * da + (b - p[1]) * db) / L2))
    return math.hypot(a - (p[0] + t * da), b - (p[1] + t * db))


def boundary_distance(pts: list[Point], radius_m: float, a: float, b: float) -> float:
    """Distance in metres from (a, b) to the shape's edge: a circle (``pts`` its centre, ``radius_m`` > 0)
    or a polygon (``radius_m`` 0)."""
    if radius_m > 0.0:
        return abs(math.hypot(a - pts[0][0], b - pts[0][1]) - radius_m)
    return min(_segment_distance(pts[i - 1], pts[i], a, b) for i in range(len(pts)))


def violates(pts: list[Point], radius_m: float, inclusion: bool, a: float, b: float) -> bool:
    """True if (a, b) breaks the shape: outside an inclusion shape, or inside an exclusion shape."""
    inside = inside_circle(pts[0], radius_m, a, b) if radius_m > 0.0 else inside_polygon(pts, a, b)
    return inside != inclusion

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


def inside(pts: list[Point], radius_m: float, a: float, b: float) -> bool:
    """True if (a, b) is inside the circle (``radius_m`` > 0, ``pts`` its centre) or polygon (``radius_m`` 0)."""
    return inside_circle(pts[0], radius_m, a, b) if radius_m > 0.0 else inside_polygon(pts, a, b)


Shape = tuple[list[Point], float, bool]  # (points, radius_m: 0 for a polygon, inclusion)


def violation(shapes: list[Shape], a: float, b: float, margin_m: float = 0.0) -> int | None:
    """Which shape point (a, b) breaks, by PX4's rule (``Geofence::isInsidePolygonOrCircle``): the point must
    be outside every exclusion shape and, if there are inclusion shapes, inside at least one of them (their
    union). The index of the first exclusion shape it is inside, else of the first inclusion shape when it is
    inside none; None when it is inside the fence.

    With ``margin_m`` > 0 (the test for a breach being over), the point must also be that far from the edges:
    from every exclusion shape's, and inside the union of the inclusion shapes by that much (one shape that
    holds it that deep, or else every point of a ring of that radius around it inside the union: the seam
    of two adjacent inclusion shapes is not an edge)."""
    first_inclusion, inclusions = None, []
    for k, (pts, radius_m, inclusion) in enumerate(shapes):
        if inclusion:
            if first_inclusion is None:
                first_inclusion = k
            inclusions.append((pts, radius_m))
        elif inside(pts, radius_m, a, b) or (margin_m > 0.0 and boundary_distance(pts, radius_m, a, b) < margin_m):
            return k
    if first_inclusion is None:
        return None
    holders = [(pts, r) for pts, r in inclusions if inside(pts, r, a, b)]
    if not holders:
        return first_inclusion
    if margin_m <= 0.0 or any(boundary_distance(pts, r, a, b) >= margin_m for pts, r in holders):
        return None
    ring_inside = all(any(inside(pts, r, a + margin_m * c, b + margin_m * s) for pts, r in inclusions)
                      for c, s in _RING)
    return None if ring_inside else first_inclusion


_RING = [(math.cos(2 * math.pi * k / 16), math.sin(2 * math.pi * k / 16)) for k in range(16)]

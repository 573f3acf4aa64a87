"""Mission items and files (pure): the one ``MissionItem`` (MISSION_ITEM_INT's fields), and QGroundControl
``.plan`` JSON and ``QGC WPL 110`` waypoint text (MAVProxy, QGC, Mission Planner) read into it and
written back as WPL text. A .plan's ``geoFence`` (version 2: polygons and circles, inclusion or exclusion,
and its breach return point) and ``rallyPoints`` are read too (``load_plan``), as the items QGroundControl
uploads for them: one NAV_FENCE_POLYGON_VERTEX_* item per vertex with the vertex count in param1, one
NAV_FENCE_CIRCLE_* item with the radius in param1, NAV_FENCE_RETURN_POINT, one NAV_RALLY_POINT per point
(altitude above home, as QGC sends them). A coordinate there must be a number (``null`` is an error).

Only simple items are read: a QGC ComplexItem (survey, corridor scan, structure scan) is an error naming
the item, as are a missing field, a value of the wrong type and a latitude or longitude out of range.
QGC writes NaN as ``null``; a NaN altitude stays NaN (the vehicle refuses it for a positional item).
A Mission Planner (ArduPilot) WPL file's line 0 is its home position: it is read as an item like the
others, so remove it before flying such a file on a PX4-style vehicle.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from services.common.mavlink import FLOAT32_MAX, mavlink

WPL_HEADER = "QGC WPL 110"
FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT = mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT


class PlanError(ValueError):
    """A mission file that cannot be read; the message names the item and the field."""


NAV_WITH_POSITION = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_UNLIM, mavlink.MAV_CMD_NAV_LOITER_TIME,
                     mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_TAKEOFF)


@dataclass(frozen=True)
class MissionItem:
    """One mission item as MISSION_ITEM_INT carries it, for the autopilot's store, the mission protocol
    and the files: ``x``/``y`` latitude/longitude in degrees * 1e7, ``z`` altitude in m (AMSL or above home,
    by ``frame``); params as MAVLink defines them for ``command`` (waypoints: param1 hold time in s, param2
    acceptance radius in m, param4 yaw in degrees, NaN: keep the heading)."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = math.nan
    x: int = 0
    y: int = 0
    z: float = 0.0
    autocontinue: int = 1
    current: int = 0

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7

    @property
    def positional(self) -> bool:
        return self.command in NAV_WITH_POSITION

    @classmethod
    def from_message(cls, m) -> "MissionItem":
        """From a MISSION_ITEM_INT, or a MISSION_ITEM (float degrees)."""
        x, y = (m.x, m.y) if m.get_type() == "MISSION_ITEM_INT" else (int(round(m.x * 1e7)), int(round(m.y * 1e7)))
        return cls(seq=m.seq, frame=m.frame, command=m.command, param1=m.param1, param2=m.param2, param3=m.param3,
                   param4=m.param4, x=x, y=y, z=m.z, autocontinue=m.autocontinue, current=m.current)

    def to_message(self, target_system: int, target_component: int, current: int | None = None,
                   mission_type: int = 0, as_int: bool = True):
        """As MISSION_ITEM_INT (or MISSION_ITEM in float degrees) to ``target``; ``current`` overrides the flag."""
        make, x, y = ((mavlink.MAVLink_mission_item_int_message, self.x, self.y) if as_int
                      else (mavlink.MAVLink_mission_item_message, self.lat_deg, self.lon_deg))
        return make(target_system, target_component, self.seq, self.frame, self.command,
                    self.current if current is None else current, self.autocontinue, self.param1, self.param2,
                    self.param3, self.param4, x, y, self.z, mission_type)


def _e7(deg: float, limit: float, where: str) -> int:
    """Degrees to degrees * 1e7; NaN (QGC's null: "no position", e.g. a takeoff or land "here") is 0."""
    if deg != deg:
        return 0
    if not -limit <= deg <= limit:
        raise PlanError(f"{where}: {deg} is not within +-{limit:g} degrees")
    return int(round(deg * 1e7))


def json_number(v, where: str) -> float:
    """A JSON number as a float (null: NaN, as QGC writes it); PlanError naming ``where`` otherwise."""
    if v is None:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise PlanError(f"{where}: {v!r} is not a number")
    try:
        return float(v)
    except OverflowError:  # a JSON integer beyond a double's range
        raise PlanError(f"{where}: an integer too large for a number") from None


def json_int(v, where: str) -> int:
    """A JSON integer (not a bool); PlanError naming ``where`` otherwise."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise PlanError(f"{where}: {v!r} is not an integer")
    return v


MAX_ITEMS = 65535  # MISSION_COUNT.count is a uint16


def _check_wire(items: list[MissionItem], where) -> list[MissionItem]:
    """PlanError unless every item fits MISSION_ITEM_INT's fields (frame, current, autocontinue uint8, command
    uint16, params and z float32: NaN and infinities pass, a finite value beyond float32 does not), so an upload
    never fails half way on a value it cannot pack. ``where(i)`` names item i."""
    if len(items) > MAX_ITEMS:
        raise PlanError(f"{len(items)} items, more than MAVLink's {MAX_ITEMS}")
    for i, it in enumerate(items):
        for name, hi in (("frame", 255), ("command", 65535), ("current", 255), ("autocontinue", 255)):
            v = getattr(it, name)
            if not 0 <= v <= hi:
                raise PlanError(f"{where(i)}: {name} {v} is not in [0, {hi}]")
        for name in ("param1", "param2", "param3", "param4", "z"):
            v = getattr(it, name)
            if math.isfinite(v) and abs(v) > FLOAT32_MAX:
                raise PlanError(f"{where(i)}: {name} {v} is too large for a 32-bit float")
    return items


def from_qgc_plan(doc: dict) -> list[MissionItem]:
    """Items of a QGroundControl .plan document (its ``mission.items``)."""
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise PlanError('not a QGroundControl plan: "fileType" is not "Plan"')
    mission = doc.get("mission", {})
    if not isinstance(mission, dict):
        raise PlanError("mission: not an object")
    items = mission.get("items")
    if not isinstance(items, list):
        raise PlanError("mission.items: missing or not a list")
    out = []
    for i, it in enumerate(items):
        where = f"mission.items.{i}"
        if not isinstance(it, dict):
            raise PlanError(f"{where}: not an object")
        if it.get("type") != "SimpleItem":
            raise PlanError(f"{where}.type: {it.get('type')!r} items (surveys, scans) are not supported")
        params = it.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise PlanError(f"{where}.params: must be a list of 7 values")
        p = [json_number(v, f"{where}.params.{k}") for k, v in enumerate(params)]
        out.append(MissionItem(seq=i, frame=json_int(it.get("frame"), f"{where}.frame"),
                               command=json_int(it.get("command"), f"{where}.command"),
                               param1=p[0], param2=p[1], param3=p[2], param4=p[3],
                               x=_e7(p[4], 90.0, f"{where}.params.4 (latitude)"),
                               y=_e7(p[5], 180.0, f"{where}.params.5 (longitude)"),
                               z=p[6], autocontinue=int(bool(it.get("autoContinue", True)))))
    return _check_wire(out, lambda i: f"mission.items.{i}")


def _coord(v, where: str) -> float:
    """A coordinate or altitude that must be there: a number (``null`` is refused, not "here")."""
    if v is None:
        raise PlanError(f"{where}: null where a number is needed")
    x = json_number(v, where)
    if not math.isfinite(x):
        raise PlanError(f"{where}: {v!r} is not a finite number")
    return x


def _latlon(v, where: str) -> tuple[int, int]:
    if not isinstance(v, list) or len(v) < 2:
        raise PlanError(f"{where}: must be [latitude, longitude]")
    return (_e7(_coord(v[0], f"{where}.0"), 90.0, f"{where}.0 (latitude)"),
            _e7(_coord(v[1], f"{where}.1"), 180.0, f"{where}.1 (longitude)"))


def _inclusion(v, where: str) -> bool:
    if not isinstance(v, bool):
        raise PlanError(f"{where}: {v!r} is not true or false")
    return v


def _section(doc: dict, name: str) -> dict | None:
    """A .plan's ``geoFence`` or ``rallyPoints`` object; None if the file has none."""
    if not isinstance(doc, dict):
        raise PlanError("not a QGroundControl plan: not an object")
    if name not in doc:
        return None
    sec = doc[name]
    if not isinstance(sec, dict):
        raise PlanError(f"{name}: not an object")
    if "version" in sec and sec["version"] != 2:
        raise PlanError(f"{name}.version: {sec['version']!r}, only version 2 (QGroundControl's) is read")
    return sec


def _qgc_item(seq: int, command: int, param1: float, x: int, y: int, frame: int = FRAME_GLOBAL,
              z: float = 0.0) -> MissionItem:
    # a fence or rally item as QGroundControl sends it: autocontinue 0, params 2-4 zero
    return MissionItem(seq=seq, frame=frame, command=command, param1=param1, param4=0.0, x=x, y=y, z=z,
                       autocontinue=0)


def fence_from_qgc_plan(doc: dict) -> list[MissionItem] | None:
    """The geofence items of a .plan (``geoFence.polygons``, then ``geoFence.circles``, then its
    ``breachReturn`` point if set), or None if it has no ``geoFence``."""
    fence = _section(doc, "geoFence")
    if fence is None:
        return None
    out: list[MissionItem] = []
    polygons = fence.get("polygons", [])
    if not isinstance(polygons, list):
        raise PlanError("geoFence.polygons: not a list")
    for i, pg in enumerate(polygons):
        where = f"geoFence.polygons.{i}"
        if not isinstance(pg, dict) or not isinstance(pg.get("polygon"), list):
            raise PlanError(f"{where}.polygon: missing or not a list")
        vertices = pg["polygon"]
        if len(vertices) < 3:
            raise PlanError(f"{where}.polygon: {len(vertices)} vertices, at least 3 needed")
        cmd = (mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION if _inclusion(pg.get("inclusion"), f"{where}.inclusion")
               else mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
        for k, v in enumerate(vertices):
            x, y = _latlon(v, f"{where}.polygon.{k}")
            out.append(_qgc_item(len(out), cmd, float(len(vertices)), x, y))
    circles = fence.get("circles", [])
    if not isinstance(circles, list):
        raise PlanError("geoFence.circles: not a list")
    for i, c in enumerate(circles):
        where = f"geoFence.circles.{i}"
        body = c.get("circle") if isinstance(c, dict) else None
        if not isinstance(body, dict):
            raise PlanError(f"{where}.circle: missing or not an object")
        x, y = _latlon(body.get("center"), f"{where}.circle.center")
        radius = _coord(body.get("radius"), f"{where}.circle.radius")
        if radius <= 0.0:
            raise PlanError(f"{where}.circle.radius: {body.get('radius')!r} is not a radius in m")
        cmd = (mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION if _inclusion(c.get("inclusion"), f"{where}.inclusion")
               else mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION)
        out.append(_qgc_item(len(out), cmd, radius, x, y))
    ret = fence.get("breachReturn")
    if isinstance(ret, list) and ret and ret[0] is not None:  # QGC writes [null, null, null] when unset
        x, y = _latlon(ret, "geoFence.breachReturn")
        alt = _coord(ret[2], "geoFence.breachReturn.2 (altitude)") if len(ret) > 2 else 0.0
        out.append(_qgc_item(len(out), mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT, 0.0, x, y,
                               FRAME_GLOBAL_RELATIVE_ALT, alt))
    elif ret is not None and not isinstance(ret, list):
        raise PlanError("geoFence.breachReturn: must be [latitude, longitude, altitude]")
    return _check_wire(out, lambda i: f"geoFence item {i}")


def rally_from_qgc_plan(doc: dict) -> list[MissionItem] | None:
    """The rally point items of a .plan (``rallyPoints.points``: [lat, lon, alt above home]), or None if it
    has no ``rallyPoints``."""
    rally = _section(doc, "rallyPoints")
    if rally is None:
        return None
    points = rally.get("points", [])
    if not isinstance(points, list):
        raise PlanError("rallyPoints.points: not a list")
    out = []
    for i, pt in enumerate(points):
        where = f"rallyPoints.points.{i}"
        x, y = _latlon(pt, where)
        alt = _coord(pt[2], f"{where}.2 (altitude)") if len(pt) > 2 else 0.0
        out.append(_qgc_item(i, mavlink.MAV_CMD_NAV_RALLY_POINT, 0.0, x, y, FRAME_GLOBAL_RELATIVE_ALT, alt))
    return _check_wire(out, lambda i: f"rallyPoints.points.{i}")


@dataclass(frozen=True)
class PlanFile:
    """What a mission file holds: the mission, and for a .plan its geofence and rally points (None: the
    file has no such section, and an upload leaves the vehicle's list as it is)."""

    mission: list[MissionItem]
    fence: list[MissionItem] | None = None
    rally: list[MissionItem] | None = None


def from_wpl(text: str) -> list[MissionItem]:
    """Items of a ``QGC WPL 110`` file: seq current frame command p1 p2 p3 p4 lat lon alt autocontinue."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or lines[0].strip() != WPL_HEADER:
        raise PlanError(f"line 1: expected {WPL_HEADER!r}")
    out = []
    for n, ln in enumerate(lines[1:], start=2):
        f = ln.split()
        if len(f) != 12:
            raise PlanError(f"line {n}: 12 fields expected, got {len(f)}")
        try:
            seq, cur, frame, cmd = (int(x) for x in f[:4])
            p = [float(x) for x in f[4:11]]
            auto = int(f[11])
        except ValueError as exc:
            raise PlanError(f"line {n}: {exc}") from None
        if seq != n - 2:
            raise PlanError(f"line {n}: sequence number {seq}, expected {n - 2}")
        out.append(MissionItem(seq=seq, frame=frame, command=cmd, param1=p[0], param2=p[1], param3=p[2], param4=p[3],
                               x=_e7(p[4], 90.0, f"line {n}: latitude"), y=_e7(p[5], 180.0, f"line {n}: longitude"),
                               z=p[6], autocontinue=auto, current=cur))
    return _check_wire(out, lambda i: f"line {i + 2}")


def load(path: str | Path) -> list[MissionItem]:
    """The mission of a .plan (JSON) or WPL file, by its content."""
    return load_plan(path).mission


def load_plan(path: str | Path) -> PlanFile:
    """A .plan (JSON: mission, geofence, rally points) or WPL file (a mission), by its content."""
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError as exc:  # a binary file (OSError, e.g. a missing file, is the caller's)
        raise PlanError(f"{path}: not a text file: {exc}") from None
    if text.lstrip().startswith("{"):
        try:
            doc = json.loads(text)
        except (ValueError, RecursionError) as exc:  # JSONDecodeError, an integer of > 4300 digits, deep nesting
            raise PlanError(f"{path}: not JSON: {exc}") from None
        return PlanFile(from_qgc_plan(doc), fence_from_qgc_plan(doc), rally_from_qgc_plan(doc))
    return PlanFile(from_wpl(text))


def to_wpl(items: list[MissionItem]) -> str:
    rows = [WPL_HEADER]
    for i, it in enumerate(items):
        rows.append("\t".join([str(i), str(it.current), str(it.frame), str(it.command)]
                              + [f"{v:.8g}" for v in (it.param1, it.param2, it.param3, it.param4)]
                              + [f"{it.lat_deg:.7f}", f"{it.lon_deg:.7f}", f"{it.z:.3f}", str(it.autocontinue)]))
    return "\n".join(rows) + "\n"

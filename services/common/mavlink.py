"""MAVLink 2 helpers over pymavlink's ``common`` dialect (the vehicles' own language, as on PX4).

Zenoh payloads on ``mavlink/*`` and ``sim/*`` keys are one or more concatenated MAVLink 2 frames.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink.mavutil is imported anywhere

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

# PX4 custom modes (px4_custom_mode.h): main mode in bits 16-23, sub mode in bits 24-31.
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_SUB_AUTO_READY = 1
PX4_SUB_AUTO_TAKEOFF = 2
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_MISSION = 4
PX4_SUB_AUTO_RTL = 5
PX4_SUB_AUTO_LAND = 6


# Geodetic reference of the world origin (ENU 0,0,0 on the ground): PX4 SITL's default home.
# The physics server fills HIL_GPS from world ENU with ``gps_from_ned``; the autopilot maps its
# GPS fixes back to world coordinates (geofence) with ``ned_from_gps``. Both use these numbers.
WORLD_ORIGIN_LAT_DEG = 47.397742
WORLD_ORIGIN_LON_DEG = 8.545594
WORLD_ORIGIN_ALT_M = 488.0  # AMSL of the world ground plane
EARTH_RADIUS_M = 6371000.0  # as PX4's CONSTANTS_RADIUS_OF_EARTH
# Earth magnetic field in the world (NED, gauss); declination 0 so magnetic north is true north.
WORLD_MAG_NED_GAUSS = (0.21, 0.0, 0.42)


def ned_from_gps(lat_deg: float, lon_deg: float, ref_lat_deg: float = WORLD_ORIGIN_LAT_DEG,
                 ref_lon_deg: float = WORLD_ORIGIN_LON_DEG) -> tuple[float, float]:
    """North, east metres of (lat, lon) from the reference (PX4 MapProjection: azimuthal equidistant)."""
    import math
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    rlat, rlon = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    sin_r, cos_r = math.sin(rlat), math.cos(rlat)
    sin_l, cos_l = math.sin(lat), math.cos(lat)
    cos_d = math.cos(lon - rlon)
    arg = max(-1.0, min(1.0, sin_r * sin_l + cos_r * cos_l * cos_d))
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
    return (k * (cos_r * sin_l - sin_r * cos_l * cos_d) * EARTH_RADIUS_M,
            k * cos_l * math.sin(lon - rlon) * EARTH_RADIUS_M)


def gps_from_ned(north_m: float, east_m: float, ref_lat_deg: float = WORLD_ORIGIN_LAT_DEG,
                 ref_lon_deg: float = WORLD_ORIGIN_LON_DEG) -> tuple[float, float]:
    """Latitude, longitude (degrees) of a point north/east metres from the reference (inverse of ``ned_from_gps``)."""
    import math
    rlat, rlon = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    x, y = north_m / EARTH_RADIUS_M, east_m / EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c < 1e-15:
        return ref_lat_deg, ref_lon_deg
    sin_c, cos_c = math.sin(c), math.cos(c)
    sin_r, cos_r = math.sin(rlat), math.cos(rlat)
    lat = math.asin(cos_c * sin_r + (x * sin_c * cos_r) / c)
    lon = rlon + math.atan2(y * sin_c, c * cos_r * cos_c - x * sin_r * sin_c)
    return math.degrees(lat), math.degrees(lon)


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def px4_mode_parts(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


_MAIN_NAMES = {PX4_MAIN_MANUAL: "MANUAL", PX4_MAIN_ALTCTL: "ALTCTL", PX4_MAIN_POSCTL: "POSCTL", PX4_MAIN_AUTO: "AUTO",
               PX4_MAIN_ACRO: "ACRO", PX4_MAIN_OFFBOARD: "OFFBOARD", PX4_MAIN_STABILIZED: "STABILIZED"}
_AUTO_NAMES = {PX4_SUB_AUTO_READY: "READY", PX4_SUB_AUTO_TAKEOFF: "TAKEOFF", PX4_SUB_AUTO_LOITER: "LOITER",
               PX4_SUB_AUTO_MISSION: "MISSION", PX4_SUB_AUTO_RTL: "RTL", PX4_SUB_AUTO_LAND: "LAND"}


def px4_mode_name(custom_mode: int) -> str:
    """A PX4 custom mode as QGroundControl names it (AUTO.LOITER is "Hold"): e.g. ``AUTO.LOITER``."""
    main, sub = px4_mode_parts(custom_mode)
    name = _MAIN_NAMES.get(main, f"main mode {main}")
    if main == PX4_MAIN_AUTO:
        name += "." + _AUTO_NAMES.get(sub, str(sub))
    return name


FLOAT32_MAX = 3.4028234663852886e38  # the largest finite value of a MAVLink float field
STATUSTEXT_BYTES = 50  # of text in one STATUSTEXT
STATUSTEXT_MAX_CHUNKS = 256  # chunk_seq is a uint8
TEXTS_IN_PROGRESS = 16  # chunked texts a TextAssembler waits for at once


class TextAssembler:
    """Puts chunked STATUSTEXTs (MavEndpoint.statustext) back together, per sender and id."""

    def __init__(self) -> None:
        self._parts: dict[tuple[int, int, int], tuple[int, list[str]]] = {}  # -> (next chunk_seq, texts)

    def feed(self, m) -> str | None:
        """The whole text once ``m`` (a STATUSTEXT) completes one; None while chunks are missing."""
        text_id = getattr(m, "id", 0)
        if not text_id:
            return m.text
        key = (m.get_srcSystem(), m.get_srcComponent(), text_id)
        want, parts = self._parts.get(key, (0, []))
        if m.chunk_seq < want:
            return None  # a duplicate
        if m.chunk_seq > want:  # chunks lost on the way: marked
            parts.append("[...]")
        parts.append(m.text)
        self._parts[key] = (m.chunk_seq + 1, parts)
        if len(m.text.encode()) < STATUSTEXT_BYTES or m.chunk_seq + 1 >= STATUSTEXT_MAX_CHUNKS:
            del self._parts[key]
            return "".join(parts)
        if len(self._parts) > TEXTS_IN_PROGRESS:  # texts never finished
            del self._parts[next(iter(self._parts))]
        return None


class MavEndpoint:
    """Packs messages as one MAVLink 2 system/component and parses incoming bytes.

    ``pack(msg)`` returns the frame bytes; ``parse(data)`` returns the decoded messages
    (frames with a bad CRC are dropped and counted in ``bad_frames``).
    """

    def __init__(self, system_id: int, component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1):
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self._rx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx.robust_parsing = True
        self.bad_frames = 0
        self._text_id = 0  # the last STATUSTEXT id of a chunked text

    def pack(self, msg) -> bytes:
        """Frame bytes; the sequence number goes up by one per frame (as pymavlink's ``send`` does)."""
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> bytes:
        """STATUSTEXT frames of ``text``: one (id 0) if it fits MAVLink's 50 bytes, else chunks of 50 bytes with
        one non-zero ``id`` and ``chunk_seq`` 0, 1, ..., the last shorter than 50 (an empty one if needed), as
        MAVLink 2's STATUSTEXT extension says, for ground stations to put back together."""
        data = text.encode("utf-8", "replace")
        if len(data) <= STATUSTEXT_BYTES:
            return self.pack(mavlink.MAVLink_statustext_message(severity, data))
        chunks = [data[i:i + STATUSTEXT_BYTES] for i in range(0, len(data), STATUSTEXT_BYTES)]
        if len(chunks[-1]) == STATUSTEXT_BYTES:
            chunks.append(b"")
        del chunks[STATUSTEXT_MAX_CHUNKS:]  # (about 12 kB of text)
        self._text_id = self._text_id % 65535 + 1
        return b"".join(self.pack(mavlink.MAVLink_statustext_message(severity, c, self._text_id, k))
                        for k, c in enumerate(chunks))

    def parse(self, data: bytes) -> list:
        """The messages of one payload of whole frames: a partial frame at its end is dropped (a bad frame),
        never completed from the bytes of the next payload, whose frames it would swallow."""
        out = []
        rx = self._rx
        try:
            msgs = rx.parse_buffer(bytes(data))
        except mavlink.MAVError:
            msgs = None
        if msgs is None or rx.buf_len() > 0:
            self.bad_frames += 1
            rx.buf = bytearray()  # pymavlink's parser state, as its __init__ sets it
            rx.buf_index = 0
            rx.expected_length = mavlink.HEADER_LEN_V1 + 2
            rx.have_prefix_error = False
        for m in msgs or ():
            if m.get_type() == "BAD_DATA":
                self.bad_frames += 1
            else:
                out.append(m)
        return out

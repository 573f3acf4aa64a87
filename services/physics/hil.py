"""PX4's simulator contract in MAVLink 2 (pure): pack HIL_* sensor messages, parse HIL_ACTUATOR_CONTROLS.

Frames are byte-identical to pymavlink's (``services.common.mavlink``) but packed with
``struct`` + the pymavlink CRC directly, ~4x faster (tests compare the bytes).

Units (MAVLink spec): HIL_SENSOR acc m/s^2, gyro rad/s, mag gauss, abs_pressure hPa,
pressure_alt m, temperature degC, body FRD; HIL_GPS lat/lon degE7, alt mm AMSL, eph/epv cm,
vel/vn/ve/vd cm/s, cog cdeg; HIL_STATE_QUATERNION attitude FRD->NED (w x y z), body rates rad/s,
lat/lon degE7, alt mm, vx/vy/vz cm/s (NED), accel mG. OBSTACLE_DISTANCE: 16 sectors of 22.5 deg
clockwise from the nose (frame BODY_FRD), cm, max_distance + 1 = nothing in range.
Every ``time_usec`` is the simulation time in microseconds.
"""

from __future__ import annotations

import math
import struct
from typing import NamedTuple

from pymavlink.generator.mavcrc import x25crc

from services.common.mavlink import FLOAT32_MAX
from services.common.mavlink import mavlink as ml

from . import frames
from .core import Drone
from .sensors import cog_deg

# fields_updated bits of HIL_SENSOR (PX4 SimulatorMavlink's SensorSource)
FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111000
FIELDS_MAG = 0b111000000
FIELDS_BARO = 0b1101000000000  # abs_pressure | pressure_alt | temperature
FLAG_LOCKSTEP = 1  # HIL_ACTUATOR_CONTROLS flags bit 1 (value 1)
ARMED = ml.MAV_MODE_FLAG_SAFETY_ARMED

_HDR = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SENSOR = ml.MAVLink_hil_sensor_message
_GPS = ml.MAVLink_hil_gps_message
_STATE = ml.MAVLink_hil_state_quaternion_message
_OBST = ml.MAVLink_obstacle_distance_message
_ACT = ml.MAVLink_hil_actuator_controls_message
_ACT_LEN = _ACT.unpacker.size
MG_PER_MPS2 = 1000.0 / 9.80665

_EXTRA = [bytes((i,)) for i in range(256)]

try:  # pymavlink's fast path (fastcrc), else its pure-Python CRC
    from fastcrc import crc16 as _fcrc

    _mcrf4xx = _fcrc.mcrf4xx

    def _crc(buf: bytes, extra: int) -> int:
        return _mcrf4xx(buf + _EXTRA[extra], 0xFFFF)
except Exception:  # pragma: no cover
    def _crc(buf: bytes, extra: int) -> int:
        c = x25crc(buf)
        c.accumulate(_EXTRA[extra])
        return c.crc


_LAT_E7, _LON_E7 = 900_000_000, 1_800_000_000
_I32_MIN, _I32_MAX = -(2 ** 31), 2 ** 31 - 1


def _clamp_i(v: float, lo: int, hi: int) -> int:
    """An integer field: rounded, clamped to [lo, hi]; NaN (a state gone bad) is 0, never an exception."""
    if v != v:
        return 0
    return lo if v < lo else hi if v > hi else int(round(v))


def _f32_fields(values: tuple) -> tuple:
    """The float fields of ``values`` as a MAVLink float can carry them: beyond float32's range is
    +-inf, anything not a real number NaN (a state gone bad must not stop the frames with an exception)."""
    out = []
    for v in values:
        if isinstance(v, float):
            if v > FLOAT32_MAX or v < -FLOAT32_MAX:
                v = math.copysign(math.inf, v)
        elif not isinstance(v, int):
            try:
                v = float(v)
            except (TypeError, ValueError):
                v = math.nan
        out.append(v)
    return tuple(out)


def _pack(unpacker: struct.Struct, *values) -> bytes:
    try:
        return unpacker.pack(*values)
    except (OverflowError, struct.error):  # the rare path: only a state gone bad gets here
        return unpacker.pack(*_f32_fields(values))


class HilPacker:
    """One vehicle's MAVLink 2 sender (its own sequence number), as PX4's simulator is for it."""

    def __init__(self, system_id: int = 1, component_id: int = 0):
        self.sys, self.comp = system_id, component_id
        self.seq = 0

    def frame(self, msg_id: int, crc_extra: int, payload: bytes) -> bytes:
        payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 trailing-zero truncation
        n = len(payload)
        hdr = _HDR.pack(0xFD, n, 0, 0, self.seq, self.sys, self.comp, msg_id & 0xFFFF, msg_id >> 16)
        self.seq = (self.seq + 1) & 0xFF
        body = hdr[1:] + payload
        return hdr[:1] + body + _CRC.pack(_crc(body, crc_extra))

    def sensor(self, time_usec: int, d: Drone) -> bytes:
        ax, ay, az, gx, gy, gz = d.imu
        mx, my, mz = d.mag
        p, palt, temp = d.baro
        bits = FIELDS_ACCEL | FIELDS_GYRO
        if d.updated & 2:
            bits |= FIELDS_MAG | FIELDS_BARO
        return self.frame(_SENSOR.id, _SENSOR.crc_extra, _pack(
            _SENSOR.unpacker, time_usec, ax, ay, az, gx, gy, gz, mx, my, mz, p, 0.0, palt, temp, bits, 0))

    def gps(self, time_usec: int, d: Drone) -> bytes:
        lat, lon, alt, vn, ve, vd = d.gps
        vel = math.hypot(vn, ve)
        return self.frame(_GPS.id, _GPS.crc_extra, _GPS.unpacker.pack(
            time_usec, _clamp_i(lat * 1e7, -_LAT_E7, _LAT_E7), _clamp_i(lon * 1e7, -_LON_E7, _LON_E7),
            _clamp_i(alt * 1000.0, _I32_MIN, _I32_MAX), d.suite.gps_eph_cm, d.suite.gps_epv_cm,
            _clamp_i(vel * 100, 0, 65534),
            _clamp_i(vn * 100, -32767, 32767), _clamp_i(ve * 100, -32767, 32767), _clamp_i(vd * 100, -32767, 32767),
            _clamp_i(cog_deg(vn, ve) * 100, 0, 35999) if vel > 0.2 else 65535, 3, 12, 0, 0))

    def state(self, time_usec: int, d: Drone, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> bytes:
        """Ground truth; ``lat/lon/alt`` from the true position (the adapter computes them)."""
        q = frames.quat_ned_frd(d.quat)
        p, qr, r = d.ang_vel_frd()
        vn, ve, vd = frames.enu_to_ned(d.vel)
        ax, ay, az = d.imu[0:3]
        speed = _clamp_i(d.airspeed_mps * 100, 0, 65535)
        return self.frame(_STATE.id, _STATE.crc_extra, _pack(
            _STATE.unpacker, time_usec, *q, p, qr, r, _clamp_i(lat_deg * 1e7, -_LAT_E7, _LAT_E7),
            _clamp_i(lon_deg * 1e7, -_LON_E7, _LON_E7), _clamp_i(alt_amsl_m * 1000.0, _I32_MIN, _I32_MAX),
            _clamp_i(vn * 100, -32767, 32767), _clamp_i(ve * 100, -32767, 32767), _clamp_i(vd * 100, -32767, 32767),
            speed, speed, _clamp_i(ax * MG_PER_MPS2, -32767, 32767), _clamp_i(ay * MG_PER_MPS2, -32767, 32767),
            _clamp_i(az * MG_PER_MPS2, -32767, 32767)))

    def obstacles(self, time_usec: int, ranges, max_range_m: float) -> bytes:
        n = len(ranges)
        max_cm = int(max_range_m * 100)
        dist = [65535] * 72
        for k in range(min(n, 72)):
            v = ranges[k]
            dist[k] = max_cm + 1 if v == math.inf else _clamp_i(v * 100, 0, max_cm)
        inc = 360.0 / n
        return self.frame(_OBST.id, _OBST.crc_extra, _OBST.unpacker.pack(
            time_usec, *dist, 10, max_cm, ml.MAV_DISTANCE_SENSOR_LASER, int(round(inc)), inc, 0.0,
            ml.MAV_FRAME_BODY_FRD))


class ActuatorCommand(NamedTuple):
    time_usec: int
    motors: tuple[float, float, float, float]  # normalised 0..1, PX4 motor order (0 when disarmed)
    armed: bool
    lockstep: bool


_ACT_HEAD = struct.Struct("<QQffff")  # time_usec, flags, controls[0:4]
_ACT_MODE_AT = 10 + 8 + 8 + 16 * 4  # offset of ``mode`` in a full-length frame


class ActuatorParser:
    """Parses one Zenoh payload of HIL_ACTUATOR_CONTROLS; ``parse`` returns (command, None) or (None, reason)
    and never raises.

    Fast path: unsigned MAVLink 2 HIL_ACTUATOR_CONTROLS frames only, CRC-checked (the last one counts); a
    payload longer than the known fields (extensions of a newer dialect) is read up to them, as MAVLink 2
    requires. Anything else goes through pymavlink, with a fresh parser per payload (no bytes of one
    payload are taken for the start of the next).
    """

    def parse(self, data: bytes) -> tuple[ActuatorCommand | None, str | None]:
        try:
            return self._parse(data)
        except Exception as exc:  # a payload must never take the caller (a Zenoh callback, the main loop) down
            return None, f"unparseable HIL_ACTUATOR_CONTROLS: {type(exc).__name__}: {exc}"

    def _parse(self, data: bytes) -> tuple[ActuatorCommand | None, str | None]:
        if not isinstance(data, bytes):
            data = bytes(data)
        n = len(data)
        off, last, plen = 0, -1, 0
        # fast path: one or more unsigned MAVLink 2 HIL_ACTUATOR_CONTROLS frames back to back (an autopilot
        # answering a batch of sensor frames at once), each CRC-checked; the last one is the command
        while off + 12 <= n and data[off] == 0xFD and data[off + 2] == 0 and data[off + 7] == _ACT_ID0 \
                and data[off + 8] == _ACT_ID1 and data[off + 9] == 0:
            p = data[off + 1]
            end = off + 12 + p
            if end > n:
                break
            if _crc(data[off + 1:off + 10 + p], _ACT.crc_extra) != data[end - 2] | (data[end - 1] << 8):
                return None, "bad CRC"
            last, plen, off = off, p, end
        if last >= 0 and off == n:
            if plen >= _ACT_LEN:  # bytes past the known fields: extensions we do not know, ignored
                t, flags, c0, c1, c2, c3 = _ACT_HEAD.unpack_from(data, last + 10)
                return _command(t, flags, c0, c1, c2, c3, data[last + _ACT_MODE_AT])
            v = _ACT.unpacker.unpack(data[last + 10:last + 10 + plen] + bytes(_ACT_LEN - plen))  # zero-truncated
            return _command(v[0], v[1], v[2], v[3], v[4], v[5], v[18])
        slow = ml.MAVLink(None)
        slow.robust_parsing = True
        try:
            msgs = slow.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises several types on garbage
            return None, f"not MAVLink: {exc}"
        acts = [m for m in msgs if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
        if not acts:
            kinds = sorted({m.get_type() for m in msgs})
            return None, f"no HIL_ACTUATOR_CONTROLS in payload (got {kinds or 'nothing'})"
        m = acts[-1]
        return _command(m.time_usec, m.flags, *m.controls[:4], m.mode)


_ACT_ID0, _ACT_ID1 = _ACT.id & 0xFF, (_ACT.id >> 8) & 0xFF


def _clamp01(c: float) -> float:
    return 0.0 if c < 0.0 else 1.0 if c > 1.0 else c


def _command(t, flags, c0, c1, c2, c3, mode) -> tuple[ActuatorCommand | None, str | None]:
    if c0 != c0 or c1 != c1 or c2 != c2 or c3 != c3:
        return None, "NaN motor command"
    armed = bool(mode & ARMED)
    motors = (_clamp01(c0), _clamp01(c1), _clamp01(c2), _clamp01(c3)) if armed else (0.0, 0.0, 0.0, 0.0)
    return ActuatorCommand(t, motors, armed, bool(flags & FLAG_LOCKSTEP)), None


def pack_actuator(packer: HilPacker, time_usec: int, motors, armed: bool = True, lockstep: bool = True) -> bytes:
    """What an autopilot sends (tests, benchmarks): HIL_ACTUATOR_CONTROLS with controls[0:4] = motors."""
    controls = list(motors) + [0.0] * (16 - len(motors))
    mode = ARMED if armed else 0
    return packer.frame(_ACT.id, _ACT.crc_extra,
                        _ACT.unpacker.pack(time_usec, FLAG_LOCKSTEP if lockstep else 0, *controls, mode))

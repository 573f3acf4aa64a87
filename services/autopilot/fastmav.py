"""Fast MAVLink 2 framing for the lockstep hot path (HIL_SENSOR / HIL_GPS in, HIL_ACTUATOR_CONTROLS out).

pymavlink parses one message in ~10-15 us of pure Python and computes its CRC byte by byte; at
250 Hz x 3 vehicles that alone eats a good part of the step budget. This module splits frames and
checks their CRC in C (services.common.mavframe, whose names it re-exports) and unpacks the two sensor
messages with precompiled ``struct`` formats. Everything else is handed to pymavlink unchanged.
Frames it produces are ordinary MAVLink 2 (pymavlink parses them; see tests).
"""

from __future__ import annotations

import struct

from services.common.mavlink import mavlink
from services.common.mavframe import _HDR, _REV8, _REV8_1, _REV16, STX2, crc_hqx, crc_mcrf4xx
from services.common.mavframe import FrameError, split_frames, split_payloads  # noqa: F401  (callers use them here)


HIL_SENSOR_ID = mavlink.MAVLINK_MSG_ID_HIL_SENSOR
HIL_GPS_ID = mavlink.MAVLINK_MSG_ID_HIL_GPS
HIL_ACTUATOR_CONTROLS_ID = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS


def _spec(cls) -> tuple[struct.Struct, int, int]:
    s = struct.Struct(cls.unpacker.format)
    return s, s.size, cls.crc_extra


_SENSOR, _SENSOR_LEN, _SENSOR_CRC = _spec(mavlink.MAVLink_hil_sensor_message)
_GPS, _GPS_LEN, _GPS_CRC = _spec(mavlink.MAVLink_hil_gps_message)
_ACT, _ACT_LEN, _ACT_CRC = _spec(mavlink.MAVLink_hil_actuator_controls_message)
_STATE, _STATE_LEN, _STATE_CRC = _spec(mavlink.MAVLink_hil_state_quaternion_message)
HIL_STATE_QUATERNION_ID = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION


def _pad(payload: bytes, size: int) -> bytes:
    if len(payload) < size:
        return payload + bytes(size - len(payload))
    return payload[:size]


def decode_hil_sensor(payload: bytes) -> tuple:
    """(time_usec, xacc, yacc, zacc, xgyro, ygyro, zgyro, xmag, ymag, zmag, abs_pressure,
    diff_pressure, pressure_alt, temperature, fields_updated, id) in HIL_SENSOR units."""
    return _SENSOR.unpack(_pad(payload, _SENSOR_LEN))


def decode_hil_gps(payload: bytes) -> tuple:
    """Wire order: (time_usec, lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, fix_type, sats, id, yaw)."""
    return _GPS.unpack(_pad(payload, _GPS_LEN))


def decode_hil_state_quaternion(payload: bytes) -> tuple:
    """(time_usec, qw, qx, qy, qz, p, q, r, lat, lon, alt, vx, vy, vz, ias, tas, xacc, yacc, zacc)."""
    return _STATE.unpack(_pad(payload, _STATE_LEN))


class FramePacker:
    """Packs HIL_ACTUATOR_CONTROLS frames as one MAVLink 2 system/component (sequence numbers kept)."""

    def __init__(self, system_id: int, component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1):
        self.system_id = system_id & 0xFF
        self.component_id = component_id & 0xFF
        self.seq = 0

    def _frame(self, msgid: int, payload: bytes, crc_extra: int) -> bytes:
        payload = payload.rstrip(b"\0") or b"\0"  # MAVLink 2 trailing-zero truncation
        hdr = _HDR.pack(STX2, len(payload), 0, 0, self.seq, self.system_id, self.component_id,
                        msgid & 0xFFFF, msgid >> 16)
        self.seq = (self.seq + 1) & 0xFF
        body = hdr[1:] + payload
        crc = crc_mcrf4xx(body, crc_extra)
        return hdr + payload + bytes((crc & 0xFF, crc >> 8))

    def hil_actuator_controls(self, time_usec: int, controls: tuple, mode: int, flags: int) -> bytes:
        """``controls``: 16 floats (wire order: time_usec, flags, controls[16], mode)."""
        return self._frame(HIL_ACTUATOR_CONTROLS_ID, _ACT.pack(time_usec, flags, *controls, mode), _ACT_CRC)

    def motors(self, time_usec: int, m0: float, m1: float, m2: float, m3: float, mode: int) -> bytes:
        """HIL_ACTUATOR_CONTROLS with controls[0:4] = motors, the other 12 zero, flags 1: the same bytes as
        ``hil_actuator_controls(time_usec, (m0, m1, m2, m3) + (0.0,) * 12, mode, 1)``, packed in one go.

        ``mode`` must be non-zero (it always carries MAV_MODE_FLAG_CUSTOM_MODE_ENABLED): the last payload
        byte is then never zero and the payload is never truncated."""
        if not mode & 0xFF:
            return self.hil_actuator_controls(time_usec, (m0, m1, m2, m3) + (0.0,) * 12, mode, 1)
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        frame = _MOTORS.pack(STX2, _ACT_LEN, 0, 0, seq, self.system_id, self.component_id, HIL_ACTUATOR_CONTROLS_ID,
                             0, time_usec, 1, m0, m1, m2, m3, mode)
        crc = _REV16[crc_hqx(frame[1:].translate(_REV8) + _ACT_CRC_REV, 0xFFFF)]
        return frame + _CRC_BYTES.pack(crc)


# HIL_ACTUATOR_CONTROLS as header + payload with controls[4:16] as zero padding (0.0f is four zero bytes)
assert _ACT.format == "<QQ16fB" and HIL_ACTUATOR_CONTROLS_ID < 0x10000
_MOTORS = struct.Struct("<BBBBBBBHBQQ4f48xB")
_CRC_BYTES = struct.Struct("<H")
_ACT_CRC_REV = _REV8_1[_ACT_CRC]


class TelemetryPacker:
    """The high-rate telemetry (ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT) packed with precompiled
    ``struct`` and the C CRC, byte for byte what pymavlink's ``msg.pack(mav)`` gives (trailing-zero
    truncation included), on the sequence number of the pymavlink ``mav`` it shares with the slower messages
    (each frame takes ``mav.seq`` and increments it, as ``MavEndpoint.pack`` does). Falls back to pymavlink
    when the link signs its frames."""

    def __init__(self, mav):
        self.mav = mav

    def _frame(self, msgid: int, payload: bytes, crc_extra_rev: bytes) -> bytes:
        mav = self.mav
        plen = len(payload)
        if payload[plen - 1] == 0:
            payload = payload.rstrip(b"\0") or b"\0"
            plen = len(payload)
        seq = mav.seq
        mav.seq = (seq + 1) % 256
        hdr = _HDR.pack(STX2, plen, 0, 0, seq, mav.srcSystem & 0xFF, mav.srcComponent & 0xFF, msgid, 0)
        crc = _REV16[crc_hqx((hdr[1:] + payload).translate(_REV8) + crc_extra_rev, 0xFFFF)]
        return hdr + payload + _CRC_BYTES.pack(crc)

    def attitude(self, time_boot_ms: int, roll: float, pitch: float, yaw: float,
                 rollspeed: float, pitchspeed: float, yawspeed: float) -> bytes:
        if self.mav.signing.sign_outgoing:
            return self._slow(mavlink.MAVLink_attitude_message(time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed,
                                                               yawspeed))
        return self._frame(_ATTITUDE_ID, _ATTITUDE.pack(time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed,
                                                        yawspeed), _ATTITUDE_CRC_REV)

    def local_position_ned(self, time_boot_ms: int, x: float, y: float, z: float,
                           vx: float, vy: float, vz: float) -> bytes:
        if self.mav.signing.sign_outgoing:
            return self._slow(mavlink.MAVLink_local_position_ned_message(time_boot_ms, x, y, z, vx, vy, vz))
        return self._frame(_LOCAL_ID, _LOCAL.pack(time_boot_ms, x, y, z, vx, vy, vz), _LOCAL_CRC_REV)

    def global_position_int(self, time_boot_ms: int, lat: int, lon: int, alt: int, relative_alt: int,
                            vx: int, vy: int, vz: int, hdg: int) -> bytes:
        if self.mav.signing.sign_outgoing:
            return self._slow(mavlink.MAVLink_global_position_int_message(time_boot_ms, lat, lon, alt, relative_alt,
                                                                          vx, vy, vz, hdg))
        return self._frame(_GLOBAL_ID, _GLOBAL.pack(time_boot_ms, lat, lon, alt, relative_alt, vx, vy, vz, hdg),
                           _GLOBAL_CRC_REV)

    def forward(self, msgid: int, payload: bytes, crc_extra: int) -> bytes:
        """A message received from elsewhere (its MAVLink 2 payload), sent on as this system."""
        if self.mav.signing.sign_outgoing:  # pymavlink signs: it packs the decoded message
            return self._slow(decode_payload(msgid, payload, crc_extra))
        return self._frame(msgid, payload, _REV8_1[crc_extra])

    def _slow(self, msg) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data


def decode_payload(msgid: int, payload: bytes, crc_extra: int):
    """A MAVLink 2 payload (of a message id < 2**16, as received) as pymavlink's message object."""
    hdr = _HDR.pack(STX2, len(payload), 0, 0, 0, 0, 0, msgid, 0)
    crc = crc_mcrf4xx(hdr[1:] + payload, crc_extra)
    return mavlink.MAVLink(None).decode(bytearray(hdr + payload + _CRC_BYTES.pack(crc)))


def _telemetry_spec(cls, fields: list[str]) -> tuple[struct.Struct, int, bytes]:
    # the fast packers take their arguments in wire order: make sure it is the declaration order
    assert list(cls.ordered_fieldnames) == fields == list(cls.fieldnames), cls.msgname
    assert cls.id < 0x10000
    return struct.Struct(cls.unpacker.format), cls.id, _REV8_1[cls.crc_extra]


_ATTITUDE, _ATTITUDE_ID, _ATTITUDE_CRC_REV = _telemetry_spec(
    mavlink.MAVLink_attitude_message, ["time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"])
_LOCAL, _LOCAL_ID, _LOCAL_CRC_REV = _telemetry_spec(
    mavlink.MAVLink_local_position_ned_message, ["time_boot_ms", "x", "y", "z", "vx", "vy", "vz"])
_GLOBAL, _GLOBAL_ID, _GLOBAL_CRC_REV = _telemetry_spec(
    mavlink.MAVLink_global_position_int_message,
    ["time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg"])

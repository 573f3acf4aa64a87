"""MAVLink for the safety monitor (pure): PX4 hold/land commands, and a cheap header scan.

The monitor only needs HEARTBEAT (staleness) and COMMAND_ACK (its own commands) from the
autopilots' ``mavlink_out`` telemetry, which is mostly other messages. ``scan_frames`` walks the
MAVLink 2 headers (no CRC, no payload decode: ~1 us a frame) so that only the frames it wants are
handed to pymavlink (``MavEndpoint.parse``, CRC-checked) and everything else is skipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.common.mavlink import (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER, MavEndpoint, mavlink)

SAFETY_SYSTEM_ID = 245  # the monitor's own MAVLink system id (GCSs use 255, autopilots 1 + uav id)
SAFETY_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
HEARTBEAT_ID = mavlink.MAVLINK_MSG_ID_HEARTBEAT
COMMAND_ACK_ID = mavlink.MAVLINK_MSG_ID_COMMAND_ACK
STX2 = 0xFD
CMD_RETRY_S = 0.5  # resend an unacknowledged command after this long
CMD_ATTEMPTS = 4  # sends in all, then give up (logged)


def autopilot_system_id(uav_id: int) -> int:
    return 1 + uav_id


def uav_of_system_id(system_id: int) -> int:
    return system_id - 1


def hold_command(mav: MavEndpoint, uav_id: int):
    """PX4 AUTO.LOITER (hold position) via MAV_CMD_DO_SET_MODE, as QGroundControl sends it."""
    return mav.mav.command_long_encode(autopilot_system_id(uav_id), mavlink.MAV_COMP_ID_AUTOPILOT1,
                                       mavlink.MAV_CMD_DO_SET_MODE, 0,
                                       float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN_AUTO),
                                       float(PX4_SUB_AUTO_LOITER), 0.0, 0.0, 0.0, 0.0)


def land_command(mav: MavEndpoint, uav_id: int):
    """MAV_CMD_NAV_LAND at the current position (yaw, latitude, longitude NaN: keep current)."""
    return mav.mav.command_long_encode(autopilot_system_id(uav_id), mavlink.MAV_COMP_ID_AUTOPILOT1,
                                       mavlink.MAV_CMD_NAV_LAND, 0,
                                       0.0, 0.0, 0.0, math.nan, math.nan, math.nan, 0.0)


COMMANDS = {"hold": (hold_command, mavlink.MAV_CMD_DO_SET_MODE), "land": (land_command, mavlink.MAV_CMD_NAV_LAND)}


@dataclass(frozen=True)
class Frame:
    msgid: int
    system_id: int
    start: int
    end: int


def scan_frames(data: bytes, wanted: frozenset[int] = frozenset((HEARTBEAT_ID, COMMAND_ACK_ID))) -> tuple[list[Frame], str]:
    """The frames of ``data`` whose msgid is in ``wanted``, and '' or why the rest was not walkable."""
    out, i, n = [], 0, len(data)
    while i < n:
        if data[i] != STX2:
            return out, f"byte {i}: 0x{data[i]:02x} is not a MAVLink 2 start marker"
        if n - i < 12:
            return out, f"byte {i}: truncated header"
        end = i + 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        if end > n:
            return out, f"byte {i}: truncated frame"
        msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        if msgid in wanted:
            out.append(Frame(msgid, data[i + 5], i, end))
        i = end
    return out, ""

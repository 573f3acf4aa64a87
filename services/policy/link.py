"""MAVLink 2 messages an offboard computer sends to a PX4-like autopilot, and the per-vehicle link.

Identity as MAVSDK's ground-station role: system 255, component 190 (MAV_COMP_ID_MISSIONPLANNER),
HEARTBEAT type MAV_TYPE_GCS so the autopilot's data-link-loss failsafe (NAV_DLL) sees a link.
Targets: system ``1 + uav_id``, component 1 (the autopilot).
"""

from __future__ import annotations

import math

from services.common.mavlink import MavEndpoint, mavlink, px4_custom_mode, px4_mode_parts, PX4_MAIN_OFFBOARD

OFFBOARD_SYSTEM_ID = 255
OFFBOARD_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190, as MAVSDK
AUTOPILOT_COMPONENT_ID = 1

#: Velocity + yaw setpoint (PX4 rules: position, acceleration and yaw rate ignored; force bit clear).
VELOCITY_YAW_TYPE_MASK = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)  # == 2503 (0x09C7)

OFFBOARD_CUSTOM_MODE = px4_custom_mode(PX4_MAIN_OFFBOARD)


def target_system(uav_id: int) -> int:
    return 1 + uav_id


def velocity_setpoint(uav_id: int, time_boot_ms: int, vel_ned_mps, yaw_rad: float):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system(uav_id), AUTOPILOT_COMPONENT_ID, mavlink.MAV_FRAME_LOCAL_NED,
        VELOCITY_YAW_TYPE_MASK, 0.0, 0.0, 0.0, float(vel_ned_mps[0]), float(vel_ned_mps[1]), float(vel_ned_mps[2]),
        0.0, 0.0, 0.0, float(yaw_rad), 0.0)


def command_long(uav_id: int, command: int, confirmation: int, *params: float):
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target_system(uav_id), AUTOPILOT_COMPONENT_ID, command,
                                               confirmation & 0xFF, *p)


def set_offboard_mode(uav_id: int, confirmation: int = 0):
    """MAV_CMD_DO_SET_MODE: param1 base mode (custom enabled), param2 PX4 main mode, param3 sub mode."""
    main, sub = px4_mode_parts(OFFBOARD_CUSTOM_MODE)
    return command_long(uav_id, mavlink.MAV_CMD_DO_SET_MODE, confirmation,
                        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)


def arm(uav_id: int, confirmation: int = 0):
    return command_long(uav_id, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, confirmation, 1.0)


def land(uav_id: int, confirmation: int = 0):
    """MAV_CMD_NAV_LAND at the current position (lat/lon/alt/yaw NaN: unchanged, as PX4 reads them)."""
    return command_long(uav_id, mavlink.MAV_CMD_NAV_LAND, confirmation, 0.0, 0.0, 0.0,
                        math.nan, math.nan, math.nan, math.nan)


def gcs_heartbeat():
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mavlink.MAV_STATE_ACTIVE, 3)


def is_offboard(heartbeat) -> bool:
    return bool(heartbeat.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and \
        px4_mode_parts(heartbeat.custom_mode)[0] == PX4_MAIN_OFFBOARD


def is_armed(heartbeat) -> bool:
    return bool(heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


class VehicleLink:
    """Bytes <-> messages for one vehicle: packs as the offboard computer, keeps only its autopilot's frames."""

    def __init__(self, uav_id: int):
        self.uav_id = uav_id
        self._ep = MavEndpoint(OFFBOARD_SYSTEM_ID, OFFBOARD_COMPONENT_ID)
        self.foreign = 0  # frames from another system (counted, dropped)

    @property
    def bad_frames(self) -> int:
        return self._ep.bad_frames

    def parse(self, data: bytes) -> list:
        out = []
        for m in self._ep.parse(data):
            if m.get_srcSystem() == target_system(self.uav_id):
                out.append(m)
            else:
                self.foreign += 1
        return out

    def pack(self, msgs) -> bytes:
        return b"".join(self._ep.pack(m) for m in msgs)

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


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def px4_mode_parts(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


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

    def pack(self, msg) -> bytes:
        return msg.pack(self.mav)

    def parse(self, data: bytes) -> list:
        out = []
        try:
            msgs = self._rx.parse_buffer(bytes(data))
        except mavlink.MAVError:
            self.bad_frames += 1
            return out
        for m in msgs or ():
            if m.get_type() == "BAD_DATA":
                self.bad_frames += 1
            else:
                out.append(m)
        return out

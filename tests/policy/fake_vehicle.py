"""A trivial PX4-like vehicle for the policy tests: a kinematic point that speaks MAVLink 2.

It follows PX4's offboard rules that the mission relies on: OFFBOARD is DENIED unless setpoints
streamed in the last OFFBOARD_STREAM_TIMEOUT_S; velocity setpoints are obeyed only when armed in
OFFBOARD; NAV_LAND switches to AUTO.LAND and descends, then disarms on the ground. Telemetry:
LOCAL_POSITION_NED every step, HEARTBEAT at 1 Hz, EXTENDED_SYS_STATE at 2 Hz, COMMAND_ACK per
command. Time is its own sim time (``time_boot_ms``).
"""

from __future__ import annotations

import math

from services.common.mavlink import (PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL, PX4_SUB_AUTO_LAND,
                                     PX4_SUB_AUTO_LOITER, MavEndpoint, gps_from_ned, mavlink, px4_custom_mode, px4_mode_parts)

OFFBOARD_STREAM_TIMEOUT_S = 0.5
VELOCITY_TAU_S = 0.3
LAND_SPEED_MPS = 1.5

POSCTL = px4_custom_mode(PX4_MAIN_POSCTL)
OFFBOARD = px4_custom_mode(PX4_MAIN_OFFBOARD)
AUTO_LAND = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)
AUTO_LOITER = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)


class FakeVehicle:
    def __init__(self, uav_id: int, disturbance_ned_mps=(0.0, 0.0, 0.0), deny_offboard: int = 0,
                 deny_arm: int = 0, ignore_commands: bool = False, ack_arm: bool = True,
                 horizontal_gain: float = 1.0, gps_start_enu_m=None):
        self.uav_id = uav_id
        self.ep = MavEndpoint(1 + uav_id, 1)
        self.t = 0.0
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.armed = False
        self.mode = POSCTL
        self.disturbance = tuple(disturbance_ned_mps)
        self.deny_offboard = deny_offboard
        self.deny_arm = deny_arm
        self.ignore_commands = ignore_commands
        self.ack_arm = ack_arm
        self.horizontal_gain = horizontal_gain  # 0: a vehicle stuck in the horizontal plane
        self.gps_start_enu_m = gps_start_enu_m  # where it really is in the world (None: no GPS telemetry)
        self._next_gps = 0.0
        self.sp_vel = (0.0, 0.0, 0.0)
        self.last_sp_t = -math.inf
        self.last_sp_ms = -1
        self.sp_count = 0
        self.log: list[tuple[float, object]] = []  # (t, message) of everything received
        self.max_speed_cmd = 0.0
        self._next_hb = 0.0
        self._next_ext = 0.0
        self.ground_time = 0.0
        self.land_cmd_pos: tuple | None = None  # where it was when NAV_LAND arrived

    # ------------------------------------------------------------------ uplink
    def receive(self, data: bytes) -> bytes:
        out = []
        for m in self.ep.parse(data):
            self.log.append((self.t, m))
            out += self._handle(m)
        return b"".join(self.ep.pack(m) for m in out)

    def _ack(self, cmd: int, result: int):
        return mavlink.MAVLink_command_ack_message(cmd, result, 0, 0, 255, 190)

    def _handle(self, m) -> list:
        t = m.get_type()
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            if m.target_system != 1 + self.uav_id:
                return []
            self.last_sp_t = self.t
            self.sp_count += 1
            self.sp_vel = (m.vx, m.vy, m.vz)
            self.last_sp_ms = m.time_boot_ms
            self.max_speed_cmd = max(self.max_speed_cmd, math.sqrt(m.vx ** 2 + m.vy ** 2 + m.vz ** 2))
            return []
        if t != "COMMAND_LONG" or m.target_system != 1 + self.uav_id or self.ignore_commands:
            return []
        if m.command == mavlink.MAV_CMD_DO_SET_MODE:
            if int(m.param2) == PX4_MAIN_OFFBOARD:
                streaming = self.t - self.last_sp_t <= OFFBOARD_STREAM_TIMEOUT_S
                if self.deny_offboard > 0 or not streaming:
                    self.deny_offboard -= 1
                    return [self._ack(m.command, mavlink.MAV_RESULT_DENIED)]
                self.mode = OFFBOARD
                return [self._ack(m.command, mavlink.MAV_RESULT_ACCEPTED)]
            return [self._ack(m.command, mavlink.MAV_RESULT_UNSUPPORTED)]
        if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if self.deny_arm > 0:
                self.deny_arm -= 1
                return [self._ack(m.command, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)]
            self.armed = m.param1 == 1.0
            return [self._ack(m.command, mavlink.MAV_RESULT_ACCEPTED)] if self.ack_arm else []
        if m.command == mavlink.MAV_CMD_NAV_LAND:
            self.land_cmd_pos = tuple(self.pos)
            if not self.armed:
                return [self._ack(m.command, mavlink.MAV_RESULT_DENIED)]
            self.mode = AUTO_LAND
            return [self._ack(m.command, mavlink.MAV_RESULT_ACCEPTED)]
        return [self._ack(m.command, mavlink.MAV_RESULT_UNSUPPORTED)]

    # ------------------------------------------------------------------ physics + downlink
    @property
    def on_ground(self) -> bool:
        return self.pos[2] >= -0.05

    def step(self, dt: float) -> bytes:
        self.t += dt
        cmd = (0.0, 0.0, 0.0)
        if self.armed and self.mode == OFFBOARD:
            if self.t - self.last_sp_t > OFFBOARD_STREAM_TIMEOUT_S:
                self.mode = AUTO_LOITER  # offboard loss failsafe: hold
            else:
                g = self.horizontal_gain
                cmd = (self.sp_vel[0] * g, self.sp_vel[1] * g, self.sp_vel[2])
        elif self.armed and self.mode == AUTO_LAND:
            cmd = (0.0, 0.0, LAND_SPEED_MPS)
        k = min(1.0, dt / VELOCITY_TAU_S)
        for i in range(3):
            self.vel[i] += (cmd[i] - self.vel[i]) * k
        flying = self.armed and not (self.on_ground and self.vel[2] >= 0)
        for i in range(3):
            self.pos[i] += (self.vel[i] + (self.disturbance[i] if flying else 0.0)) * dt
        if self.pos[2] > 0.0:
            self.pos[2] = 0.0
            self.vel = [0.0, 0.0, 0.0]
        if self.on_ground and self.armed and self.mode == AUTO_LAND:
            self.ground_time += dt
            if self.ground_time > 0.5:
                self.armed = False
        return self.telemetry()

    def telemetry(self) -> bytes:
        ms = int(round(self.t * 1000))
        msgs = [mavlink.MAVLink_local_position_ned_message(ms, *self.pos, *self.vel)]
        if self.t >= self._next_hb:
            self._next_hb += 1.0
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            msgs.append(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                                          self.mode, mavlink.MAV_STATE_ACTIVE, 3))
        if self.gps_start_enu_m is not None and self.t >= self._next_gps:
            self._next_gps += 0.2
            s = self.gps_start_enu_m
            lat, lon = gps_from_ned(s[1] + self.pos[0], s[0] + self.pos[1])
            msgs.append(mavlink.MAVLink_global_position_int_message(
                ms, int(round(lat * 1e7)), int(round(lon * 1e7)), 488000, int(-self.pos[2] * 1000), 0, 0, 0, 0))
        if self.t >= self._next_ext:
            self._next_ext += 0.5
            if self.on_ground:
                landed = mavlink.MAV_LANDED_STATE_ON_GROUND
            elif self.mode == AUTO_LAND:
                landed = mavlink.MAV_LANDED_STATE_LANDING
            else:
                landed = mavlink.MAV_LANDED_STATE_IN_AIR
            msgs.append(mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed))
        return b"".join(self.ep.pack(m) for m in msgs)

    # ------------------------------------------------------------------ queries for tests
    def received(self, mtype: str) -> list[tuple[float, object]]:
        return [(t, m) for t, m in self.log if m.get_type() == mtype]

    def commands(self, command: int) -> list[tuple[float, object]]:
        return [(t, m) for t, m in self.received("COMMAND_LONG") if m.command == command]

    @property
    def main_mode(self) -> int:
        return px4_mode_parts(self.mode)[0]


def fly(fleet, vehicles: dict[int, FakeVehicle], t_max_s: float, dt: float = 0.02, until=None) -> float:
    """Closed loop: every step each vehicle's telemetry goes to the fleet and its reply back. Returns sim time."""
    t = 0.0
    while t < t_max_s:
        t += dt
        for i, v in vehicles.items():
            reply, _ = fleet.on_mavlink(i, v.step(dt))
            back = v.receive(reply) if reply else b""
            while back:
                reply, _ = fleet.on_mavlink(i, back)
                back = v.receive(reply) if reply else b""
        if (until or (lambda: fleet.finished))():
            break
    return t

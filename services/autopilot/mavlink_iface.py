"""The autopilot's MAVLink side (pure: bytes in, frames out), as PX4's mavlink module and simulator link.

* ``handle_sim(payload)``: one physics payload (HIL_SENSOR [+ HIL_GPS, HIL_STATE_QUATERNION, ...]);
  runs one control step per HIL_SENSOR and returns the HIL_ACTUATOR_CONTROLS reply frames (same
  ``time_usec``) plus the telemetry due at that sim time.
* ``handle_mavlink(data)``: client frames (COMMAND_LONG, SET_MODE, SET_POSITION_TARGET_LOCAL_NED,
  HEARTBEAT); returns the responses (COMMAND_ACK, POSITION_TARGET_LOCAL_NED echo, STATUSTEXT).
* ``heartbeat()``: one HEARTBEAT (the adapter's wall-clock fallback when the simulation is paused).

System id is 1 + vehicle id (PX4 SITL instance i uses MAV_SYS_ID i+1), component 1 (autopilot).
"""

from __future__ import annotations

import logging
import math

from services.autopilot import fastmav
from services.autopilot import mission as mis
from services.autopilot.commander import Result, State
from services.autopilot.control import Setpoint
from services.autopilot.core import SIM_RESTART_US, Autopilot
from services.autopilot.mission_link import MissionLink
from services.autopilot.params import PARAMS
from services.common import mavlink as mavdefs
from services.common.mavlink import MavEndpoint, mavlink

log = logging.getLogger("skylane.autopilot.mavlink")

NAN = float("nan")
# Telemetry streams: name -> rate in Hz of sim time (PX4's default onboard/offboard profile-ish)
STREAM_RATES_HZ = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 2.0,
    "EXTENDED_SYS_STATE": 5.0,
    "ATTITUDE": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 10.0,
    "POSITION_TARGET_LOCAL_NED": 5.0,
    "HOME_POSITION": 0.5,
    "GPS_RAW_INT": 5.0,
    "MISSION_CURRENT": 1.0,
    "OBSTACLE_DISTANCE": 10.0,  # the proximity sensor's readings, each sent on once (PX4: onboard profile)
}
_STREAM_BY_ID = {getattr(mavlink, "MAVLINK_MSG_ID_" + name): name for name in STREAM_RATES_HZ}
_NEVER_US = 1 << 62
MIN_STREAM_INTERVAL_US = 4000  # one HIL step: streams are produced per control step
AUTOPILOT_SW_VERSION = (1 << 24) | (15 << 16) | (0xFF)  # reported like PX4 v1.15 (major.minor.patch.type)
# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK)
TM_X, TM_Y, TM_Z = 1, 2, 4
TM_VX, TM_VY, TM_VZ = 8, 16, 32
TM_AX, TM_AY, TM_AZ = 64, 128, 256
TM_FORCE = 512
TM_YAW, TM_YAW_RATE = 1024, 2048

_STATE_MODE = {
    State.DISARMED: mavdefs.px4_custom_mode(mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_LOITER),
    State.IDLE: mavdefs.px4_custom_mode(mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_LOITER),
    State.HOLD: mavdefs.px4_custom_mode(mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_LOITER),
    State.TAKEOFF: mavdefs.px4_custom_mode(mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_TAKEOFF),
    State.LAND: mavdefs.px4_custom_mode(mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_LAND),
    State.RTL: mavdefs.px4_custom_mode(mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_RTL),
    State.OFFBOARD: mavdefs.px4_custom_mode(mavdefs.PX4_MAIN_OFFBOARD),
    State.MISSION: mavdefs.px4_custom_mode(mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_MISSION),
}


def _whole(v: float) -> int | None:
    """A float command parameter as the whole number it stands for, or None (NaN, infinite, fractional or
    beyond int32), so that no parameter value can raise."""
    if not (math.isfinite(v) and v == int(v) and -2**31 <= v < 2**31):
        return None
    return int(v)


class MavlinkInterface:
    def __init__(self, autopilot: Autopilot, vehicle_id: int):
        self.ap = autopilot
        self.vehicle_id = vehicle_id
        self.system_id = 1 + vehicle_id
        self.ep = MavEndpoint(self.system_id)
        self.act = fastmav.FramePacker(self.system_id)
        self._due_us = {name: 0 for name in STREAM_RATES_HZ}
        self._period_us = {name: int(1e6 / hz) for name, hz in STREAM_RATES_HZ.items()}
        self._next_due_us = 0
        self.counts = {"sim_payloads": 0, "hil_sensor": 0, "hil_gps": 0, "commands": 0,
                       "setpoints": 0, "setpoints_rejected": 0, "wrong_target": 0, "bad_frames": 0,
                       "param_set": 0, "param_refused": 0, "param_unknown": 0, "handler_errors": 0}
        self.boot_us = None
        self.truth = TruthCheck()
        self._state_logged = State.DISARMED
        self._restarts_seen = autopilot.restarts
        self._pending: list = []
        self.tele = fastmav.TelemetryPacker(self.ep.mav)
        self.missions = MissionLink(autopilot, self.ep)
        self._stream_frames = self._stream_frame_fns()
        # sim payload work left for sim_after (after the reply is on the wire)
        self._after_payloads = self._after_sensors = self._after_gps = 0
        self._truth_pending: list = []
        self._obstacle_body: bytes | None = None  # the latest OBSTACLE_DISTANCE payload from the simulator
        self._obstacle_t = -1  # its time_usec
        self._obstacle_new = False  # not sent on yet
        self.params_set: dict[str, float] = {}  # PARAM_SETs accepted since the adapter last looked

    # -- simulator link (hot path) ---------------------------------------------------------
    def handle_sim(self, payload: bytes) -> tuple[list[bytes], list[bytes], str | None]:
        """Returns (actuator reply frames, telemetry frames, rejection reason or None):
        ``sim_reply`` then ``sim_after``, for callers that need not put the reply on the wire first."""
        replies, err = self.sim_reply(payload)
        if err is not None:
            return [], [], err
        return replies, self.sim_after(), None

    def sim_reply(self, payload: bytes) -> tuple[list[bytes], str | None]:
        """The lockstep critical path: one control step per HIL_SENSOR in ``payload``; returns the
        HIL_ACTUATOR_CONTROLS reply frames (or a rejection reason). Only what the motor outputs need
        happens here; call ``sim_after`` (under the same lock) once the replies are on the wire."""
        try:
            frames = _split_payloads(payload)
        except fastmav.FrameError as exc:
            self.counts["bad_frames"] += 1
            return [], str(exc)
        ap = self.ap
        sensors = None
        n_gps = 0
        for msgid, body in frames:
            if msgid == _HIL_SENSOR_ID:
                if sensors is None:
                    sensors = [body]
                else:
                    sensors.append(body)
            elif msgid == _HIL_GPS_ID:
                g = _decode_gps(body)
                # wire order: time_usec lat lon alt eph epv vel vn ve vd cog fix sats id yaw
                ap.on_gps(g[0], g[11], g[1], g[2], g[3], g[4], g[7], g[8], g[9], g[12], g[5])
                n_gps += 1
            elif msgid == _OBSTACLE_DISTANCE_ID:  # the simulator's proximity sensor: sent on as telemetry
                t = int.from_bytes(body[:8], "little")  # time_usec (the payload's first field)
                last = self._obstacle_t
                if t > last or t < last - SIM_RESTART_US:  # a new reading (not a lockstep re-send), or a new sim
                    self._obstacle_body, self._obstacle_t, self._obstacle_new = body, t, True
            elif msgid == _HIL_STATE_QUATERNION_ID:
                est = ap.est
                if est.origin_set and est.att_ok:  # compared after the reply, with the estimate of now
                    p, v = est.pos, est.vel
                    self._truth_pending.append((body, est.q, (p[0], p[1], p[2]), (v[0], v[1], v[2]),
                                                est.origin_lat_deg, est.origin_lon_deg, est.origin_alt_m))
        self._after_gps += n_gps
        if sensors is None:
            self._after_payloads += 1
            return [], None
        replies = []
        step = ap.control_step
        pack = self.act.motors
        for body in sensors:
            s = _decode_sensor(body)
            t_us = s[0]
            m = step(t_us, s[1:4], s[4:7], s[7:10], s[10], s[14])  # acc, gyro, mag, hPa, fields
            replies.append(pack(t_us, m[0], m[1], m[2], m[3], _MODE_ARMED if ap.cmd.state is not _DISARMED else _MODE))
        if self.boot_us is None:
            self.boot_us = _decode_sensor(sensors[0])[0]
        self._after_payloads += 1
        self._after_sensors += len(sensors)
        return replies, None

    def sim_after(self) -> list[bytes]:
        """Everything of the sim payloads since the last call that the reply did not need: the autopilot's
        supervision (commander, failsafes, land detector, battery), counters, the estimator-vs-truth check,
        restart handling and the telemetry due (returned)."""
        self.ap.supervise()
        c = self.counts
        n_sensors = self._after_sensors
        c["sim_payloads"] += self._after_payloads
        c["hil_sensor"] += n_sensors
        c["hil_gps"] += self._after_gps
        self._after_payloads = self._after_sensors = self._after_gps = 0
        if self._truth_pending:
            truth = self.truth
            for body, *estimate in self._truth_pending:
                truth.compare(fastmav.decode_hil_state_quaternion(body), *estimate)
            self._truth_pending.clear()
        ap = self.ap
        if ap.restarts != self._restarts_seen:
            self._restarts_seen = ap.restarts
            log.warning("vehicle %d: sim time went back to %.3f s: new simulation, vehicle reset",
                        self.vehicle_id, ap.now_us * 1e-6)
            self._due_us = {name: 0 for name in STREAM_RATES_HZ}
            self._next_due_us = 0
            if self._obstacle_t > ap.now_us:  # a reading of the simulation before: forget it
                self._obstacle_body, self._obstacle_t, self._obstacle_new = None, -1, False
            out = self.missions.cancel("mission upload cancelled: simulation restarted")
        else:
            out = []
        if n_sensors:
            out += self.telemetry(ap.now_us)
            if self.missions.upload is not None:
                out += self.missions.tick(ap.now_us)
        return out

    # -- telemetry -------------------------------------------------------------------------
    def _boot_ms(self) -> int:
        return max(0, int(self.ap.now_us // 1000)) & 0xFFFFFFFF

    def telemetry(self, now_us: int) -> list[bytes]:
        if now_us < self._next_due_us and not self.ap.cmd.events and self.ap.cmd.state is self._state_logged:
            return []
        out = []
        due, period = self._due_us, self._period_us
        for name, frame in self._stream_frames:
            d = due[name]
            if now_us >= d:
                nxt = d + period[name]
                due[name] = nxt if nxt > now_us else now_us + period[name]
                f = frame()
                if f is not None:
                    out.append(f)
        self._next_due_us = min(due.values())
        out.extend(self.drain_events())
        return out

    def _stream_frame_fns(self) -> list:
        """(stream name, () -> frame bytes or None) in STREAM_RATES_HZ order; the high-rate streams are
        packed by ``fastmav.TelemetryPacker`` (the same bytes as pymavlink's packer), the rest by pymavlink."""
        fast = {"ATTITUDE": self._frame_attitude, "LOCAL_POSITION_NED": self._frame_local_position_ned,
                "GLOBAL_POSITION_INT": self._frame_global_position_int,
                "OBSTACLE_DISTANCE": self._frame_obstacle_distance}
        pack = self.ep.pack

        def slow(make):
            def frame():
                msg = make()
                return None if msg is None else pack(msg)
            return frame

        return [(name, fast.get(name) or slow(getattr(self, "_msg_" + name.lower()))) for name in STREAM_RATES_HZ]

    def _frame_attitude(self) -> bytes:
        e = self.ap.est
        r = e.rates
        return self.tele.attitude(self._boot_ms(), e.roll, e.pitch, e.yaw, r[0], r[1], r[2])

    def _frame_local_position_ned(self) -> bytes | None:
        e = self.ap.est
        if not e.origin_set:
            return None
        p, v = e.pos, e.vel
        return self.tele.local_position_ned(self._boot_ms(), p[0], p[1], p[2], v[0], v[1], v[2])

    def _frame_obstacle_distance(self) -> bytes | None:
        """The proximity reading received since the last one sent, if any (each reading goes out once)."""
        if not self._obstacle_new:
            return None
        self._obstacle_new = False
        return self.tele.forward(_OBSTACLE_DISTANCE_ID, self._obstacle_body, _OBSTACLE_DISTANCE_CRC)

    def _msg_obstacle_distance(self):
        """The latest proximity reading (MAV_CMD_REQUEST_MESSAGE), or None before the first one."""
        if self._obstacle_body is None:
            return None
        return fastmav.decode_payload(_OBSTACLE_DISTANCE_ID, self._obstacle_body, _OBSTACLE_DISTANCE_CRC)

    def _frame_global_position_int(self) -> bytes | None:
        args = self._global_position_int_fields()
        return None if args is None else self.tele.global_position_int(*args)

    def drain_events(self) -> list[bytes]:
        ev = self.ap.cmd.events
        out = []
        st = self.ap.cmd.state
        if st is not self._state_logged:
            log.info("vehicle %d: %s -> %s at t=%.3f s", self.vehicle_id, self._state_logged.value, st.value,
                     self.ap.now_us * 1e-6)
            self._state_logged = st
        while ev:
            sev, text = ev.pop(0)
            log.log(logging.WARNING if sev <= 4 else logging.INFO, "vehicle %d: %s", self.vehicle_id, text)
            out.append(self.ep.statustext(text, sev))
        if self.ap.mission.changed or self.ap.mission.reached:
            out.extend(self.missions.drain())
        return out

    def heartbeat(self) -> bytes:
        return self.ep.pack(self._msg_heartbeat())

    def _msg_heartbeat(self):
        ap = self.ap
        st = ap.cmd.state
        shown = ap.cmd.selected if st is State.DISARMED else st
        custom = _STATE_MODE[shown]
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if shown is State.OFFBOARD:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        else:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.cmd.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if ap.cmd.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        elif ap.cmd.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                 base, custom, status, 3)

    def _msg_sys_status(self):
        b = self.ap.battery
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | mavlink.MAV_SYS_STATUS_SENSOR_GPS)
        health = sensors if self.ap.est.gps_ok() else sensors & ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        # as PX4: PREARM_CHECK present and enabled, healthy when the arming checks pass (MAVSDK's is_armable);
        # GEOFENCE present and enabled, healthy while inside it (GCSs such as MAVProxy report a breach)
        prearm, fence = mavlink.MAV_SYS_STATUS_PREARM_CHECK, mavlink.MAV_SYS_STATUS_GEOFENCE
        if self.ap.cmd.armed or self.ap.arming_failure() is None:
            health |= prearm
        if self.ap.health.inside_geofence:
            health |= fence
        return mavlink.MAVLink_sys_status_message(
            sensors | prearm | fence, sensors | prearm | fence, health, 0, int(b.voltage_v * 1000), min(32767, int(b.current_a * 100)),
            max(0, min(100, int(round(b.remaining * 100)))), 0, 0, 0, 0, 0, 0)

    def _msg_extended_sys_state(self):
        return mavlink.MAVLink_extended_sys_state_message(0, self.ap.landed_state())

    def _msg_attitude(self):
        e = self.ap.est
        r = e.rates
        return mavlink.MAVLink_attitude_message(self._boot_ms(), e.roll, e.pitch, e.yaw, r[0], r[1], r[2])

    def _msg_local_position_ned(self):
        e = self.ap.est
        if not e.origin_set:
            return None
        p, v = e.pos, e.vel
        return mavlink.MAVLink_local_position_ned_message(self._boot_ms(), p[0], p[1], p[2], v[0], v[1], v[2])

    def _msg_global_position_int(self):
        args = self._global_position_int_fields()
        return None if args is None else mavlink.MAVLink_global_position_int_message(*args)

    def _global_position_int_fields(self) -> tuple | None:
        e = self.ap.est
        if not e.origin_set:
            return None
        lat, lon, alt = e.global_position()
        v = e.vel
        hdg = int(round(math.degrees(e.yaw) * 100)) % 36000
        return (self._boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                int(round((self.ap.home[2] - e.pos[2]) * 1000)), _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100),
                hdg)

    def _msg_gps_raw_int(self):
        g = self.ap.est.gps_raw
        if g is None:
            return None
        t_us, fix, lat, lon, alt, eph, vn, ve, vd, sats, epv = g
        vel = min(65534, int(math.hypot(vn, ve)))
        cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000 if vel > 20 else 65535
        return mavlink.MAVLink_gps_raw_int_message(t_us, fix, lat, lon, alt, eph, epv, vel, cog, sats)

    def _msg_home_position(self):
        e, h = self.ap.est, self.ap.home
        if not e.origin_set:
            return None
        lat, lon = mavdefs.gps_from_ned(h[0], h[1], e.origin_lat_deg, e.origin_lon_deg)
        return mavlink.MAVLink_home_position_message(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(self.ap.home_amsl_m * 1000)),
            h[0], h[1], h[2], [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.ap.now_us))

    def _msg_mission_current(self):
        return self.missions.current_msg()

    def _msg_position_target_local_ned(self):
        if self.ap.cmd.state is not State.OFFBOARD:
            return None
        return self._target_msg(self.ap.offboard_sp, self.ap.offboard_type_mask)

    def _target_msg(self, sp: Setpoint, type_mask: int):
        return mavlink.MAVLink_position_target_local_ned_message(
            self._boot_ms(), mavlink.MAV_FRAME_LOCAL_NED, type_mask, *sp.pos, *sp.vel, *sp.acc,
            sp.yaw, sp.yawspeed)

    # -- client link -----------------------------------------------------------------------
    def handle_mavlink(self, data: bytes) -> list[bytes]:
        """One datagram / Zenoh payload of whole frames (a trailing partial frame is dropped, so links never mix)."""
        bad0 = self.ep.bad_frames
        msgs = self.ep.parse(data)
        self.counts["bad_frames"] += self.ep.bad_frames - bad0  # (a trailing partial frame is one: ep.parse)
        out: list[bytes] = []
        for m in msgs:
            t = m.get_type()
            h = _HANDLERS.get(t)
            if h is not None:
                try:
                    h(self, m, out)
                except Exception:  # a bug must cost this message only, never the link or the callback
                    self.counts["handler_errors"] += 1
                    log.exception("%s from %d/%d could not be handled", t, m.get_srcSystem(), m.get_srcComponent())
        out.extend(self.drain_events())
        return out

    def _for_us(self, m) -> bool:
        ts = getattr(m, "target_system", 0)
        if ts not in (0, self.system_id):
            self.counts["wrong_target"] += 1
            return False
        tc = getattr(m, "target_component", 0)
        if tc not in (0, mavlink.MAV_COMP_ID_AUTOPILOT1):
            self.counts["wrong_target"] += 1
            return False
        return True

    def _on_heartbeat(self, m, out) -> None:
        if m.type == mavlink.MAV_TYPE_GCS:
            self.ap.gcs_heartbeat()

    def _ack(self, m, command: int, res: Result, reason: str, out) -> None:
        if reason and res is not Result.ACCEPTED:
            log.info("command %d -> %s: %s", command, res.name, reason)
            out.append(self.ep.statustext(reason))
        out.append(self.ep.pack(mavlink.MAVLink_command_ack_message(
            command, int(res), 0, 0, m.get_srcSystem(), m.get_srcComponent())))

    def _on_command_long(self, m, out) -> None:
        if not self._for_us(m):
            return
        self.counts["commands"] += 1
        res, reason = self._command(m.command, (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7))
        self._ack(m, m.command, res, reason, out)
        while self._pending:  # requested messages follow their ACK, as in PX4
            out.append(self.ep.pack(self._pending.pop(0)))

    def _on_command_int(self, m, out) -> None:
        """COMMAND_INT: the same commands as COMMAND_LONG, x/y as degE7 (PX4 passes x/1e7, y/1e7 as params 5
        and 6 for every command; INT32_MAX: not given), and ``frame`` says what z is."""
        if not self._for_us(m):
            return
        self.counts["commands"] += 1
        x, y = (m.x * 1e-7 if m.x != 0x7FFFFFFF else NAN), (m.y * 1e-7 if m.y != 0x7FFFFFFF else NAN)
        res, reason = self._command(m.command, (m.param1, m.param2, m.param3, m.param4, x, y, m.z), m.frame)
        self._ack(m, m.command, res, reason, out)
        while self._pending:
            out.append(self.ep.pack(self._pending.pop(0)))

    def _reposition(self, p: tuple, frame: int | None) -> tuple[Result, str]:
        """DO_REPOSITION: param1 speed (m/s, -1 default), param2 flags (1: switch to hold), param4 yaw (rad,
        as PX4 and MAVSDK; NaN keep), lat/lon (deg; NaN or INT32_MAX: not given), z: AMSL (COMMAND_LONG;
        COMMAND_INT in a GLOBAL frame) or above home (COMMAND_INT in a GLOBAL_RELATIVE_ALT frame). A value
        that is not finite is not given (PX4_ISFINITE)."""
        fin = math.isfinite
        p = tuple(v if fin(v) else NAN for v in p)
        ap = self.ap
        est = ap.est
        if not est.origin_set:
            return Result.DENIED, "reposition: no position estimate"
        if frame is None or frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            d = mis.local_down(p[6], False, est.origin_alt_m, ap.home[2])
        elif frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            d = mis.local_down(p[6], True, est.origin_alt_m, ap.home[2])
        else:
            return Result.UNSUPPORTED, f"reposition: frame {frame} not supported (global frames)"
        lat, lon = p[4], p[5]
        if lat == lat and lon == lon:
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                return Result.DENIED, f"reposition: latitude/longitude {lat}, {lon} invalid"
            n, e = mavdefs.ned_from_gps(lat, lon, est.origin_lat_deg, est.origin_lon_deg)
        else:
            n = e = NAN
        flags = int(p[1]) if p[1] == p[1] else 0
        if flags & ~mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE or not 0 <= flags:
            return Result.UNSUPPORTED, f"reposition: flags {flags} unknown"
        if not flags and ap.cmd.state is not State.HOLD:
            return Result.UNSUPPORTED, "reposition: not holding (param2 = 1 switches to hold)"
        return ap.reposition((n, e, d), p[3], p[0], bool(flags))

    def _command(self, c: int, p: tuple, frame: int | None = None) -> tuple[Result, str]:
        """One command's (result, reason); ``frame`` is COMMAND_INT's (None: COMMAND_LONG)."""
        ap = self.ap
        if c == mavlink.MAV_CMD_DO_REPOSITION:
            return self._reposition(p, frame)
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = p[1] == 21196.0  # PX4's magic number for a forced arm or disarm
            if p[0] == 1.0:
                return ap.arm(force)
            if p[0] == 0.0:
                return ap.disarm(force)
            return Result.DENIED, f"arm param1 {p[0]} is neither 0 nor 1"
        if c == mavlink.MAV_CMD_NAV_TAKEOFF:
            return ap.takeoff(self._takeoff_alt(p[6]))
        if c == mavlink.MAV_CMD_NAV_LAND:
            return ap.do_land()
        if c == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.rtl()
        if c == mavlink.MAV_CMD_DO_SET_MODE:
            if not all(_whole(v) is not None for v in p[:3]):
                return Result.DENIED, f"set mode params {p[0]}, {p[1]}, {p[2]} are not whole numbers"
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return Result.UNSUPPORTED, "only PX4 custom modes are supported"
            return self._set_mode(int(p[1]), int(p[2]))
        if c == mavlink.MAV_CMD_MISSION_START:
            # as PX4's commander: param1 the first item (-1: the current one; NaN is refused, PX4_ISFINITE);
            # switches to AUTO.MISSION and arms
            if _whole(p[0]) is None or p[0] < -1:
                return Result.DENIED, f"mission start item {p[0]} invalid"
            return ap.start_mission(int(p[0]) if p[0] >= 0 else None, arm=True)
        if c == mavlink.MAV_CMD_DO_CHANGE_SPEED:  # param1 speed type, param2 m/s (-1 unchanged)
            if p[0] not in (0.0, 1.0):  # 0 airspeed (no wind sensor: taken as ground speed), 1 ground speed
                return Result.UNSUPPORTED, f"change speed: speed type {p[0]} not supported (0, 1: horizontal)"
            return ap.change_speed(p[1])
        if c == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            if _whole(p[0]) is None or p[0] < 0:
                return Result.DENIED, f"mission item {p[0]} invalid"
            return ap.set_mission_current(int(p[0]))
        if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1])
        if c in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = _whole(p[0]) if c == mavlink.MAV_CMD_REQUEST_MESSAGE else mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            if msg_id is None:
                return Result.DENIED, f"message id {p[0]} is not a whole number"
            name = _STREAM_BY_ID.get(msg_id)
            if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._pending.append(self._msg_autopilot_version())
            elif name is not None:
                msg = getattr(self, "_msg_" + name.lower())()
                if msg is None:
                    return Result.TEMPORARILY_REJECTED, f"{name} not available yet"
                self._pending.append(msg)
            else:
                return Result.UNSUPPORTED, f"message {msg_id} cannot be requested"
            return Result.ACCEPTED, ""
        return Result.UNSUPPORTED, ""

    def _set_interval(self, msg_id: float, interval_us: float) -> tuple[Result, str]:
        """MAV_CMD_SET_MESSAGE_INTERVAL on the streams above: -1 stops, 0 restores the default."""
        name = _STREAM_BY_ID.get(_whole(msg_id))
        if name is None:
            return Result.UNSUPPORTED, f"message {msg_id} is not a stream"
        if interval_us == -1:
            self._period_us[name] = _NEVER_US
        elif interval_us == 0:
            self._period_us[name] = int(1e6 / STREAM_RATES_HZ[name])
        elif interval_us > 0 and math.isfinite(interval_us):
            self._period_us[name] = max(MIN_STREAM_INTERVAL_US, int(interval_us))
        else:
            return Result.DENIED, f"interval {interval_us} us is invalid"
        self._due_us[name] = _NEVER_US if interval_us == -1 else self.ap.now_us
        self._next_due_us = 0
        return Result.ACCEPTED, ""

    def _msg_autopilot_version(self):
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT)
        return mavlink.MAVLink_autopilot_version_message(
            caps, AUTOPILOT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.system_id)

    def _takeoff_alt(self, param7: float) -> float | None:
        """PX4: param7 is the AMSL altitude (NaN: MIS_TAKEOFF_ALT). Convenience: a value below the
        home altitude AMSL is taken as metres above home."""
        if param7 != param7:
            return None
        home = self.ap.home_amsl_m
        if home == home and param7 >= home:
            return param7 - home
        return param7

    def _set_mode(self, main: int, sub: int) -> tuple[Result, str]:
        ap = self.ap
        if main == mavdefs.PX4_MAIN_OFFBOARD:
            return ap.offboard()
        if main == mavdefs.PX4_MAIN_AUTO:
            if sub == mavdefs.PX4_SUB_AUTO_LOITER:
                return ap.hold()
            if sub == mavdefs.PX4_SUB_AUTO_TAKEOFF:
                if not ap.cmd.armed:
                    ap.cmd.select_takeoff()
                    return Result.ACCEPTED, ""
                return ap.takeoff(None)
            if sub == mavdefs.PX4_SUB_AUTO_LAND:
                return ap.do_land()
            if sub == mavdefs.PX4_SUB_AUTO_MISSION:
                return ap.start_mission()
            if sub == mavdefs.PX4_SUB_AUTO_RTL:
                return ap.rtl()
        return Result.UNSUPPORTED, f"mode {main}/{sub} not supported (no RC: offboard and auto modes only)"

    # -- parameter protocol (https://mavlink.io/en/services/parameter.html), every value REAL32 ----------
    def _param_value(self, index: int) -> bytes:
        name = _PARAM_NAMES[index]
        return self.ep.pack(mavlink.MAVLink_param_value_message(
            name.encode(), getattr(self.ap.p, name), mavlink.MAV_PARAM_TYPE_REAL32, len(_PARAM_NAMES), index))

    @staticmethod
    def _param_index(param_id: str, index: int) -> int | None:
        """By index if ``index`` >= 0, else by name (pymavlink gives char[16] as str, cut at the NUL)."""
        if index >= 0:
            return index if index < len(_PARAM_NAMES) else None
        return _PARAM_INDEX.get(param_id)

    def _param_unknown(self, what, out) -> None:
        self.counts["param_unknown"] += 1
        out.append(self.ep.statustext(f"unknown parameter {what}"))

    def _on_param_request_list(self, m, out) -> None:
        if self._for_us(m):
            out.extend(self._param_value(i) for i in range(len(_PARAM_NAMES)))

    def _on_param_request_read(self, m, out) -> None:
        if not self._for_us(m):
            return
        i = self._param_index(m.param_id, m.param_index)
        if i is None:
            self._param_unknown(m.param_id if m.param_index < 0 else f"#{m.param_index}", out)
        else:
            out.append(self._param_value(i))

    def _on_param_set(self, m, out) -> None:
        """Set, range-checked; the answer is PARAM_VALUE with the value now in force (the old one if refused,
        plus a STATUSTEXT saying why), as PX4 does. The float32 on the wire is read as its shortest decimal
        (0.8f is 0.800000011920929, which must still pass a 0.8 upper limit)."""
        if not self._for_us(m):
            return
        i = self._param_index(m.param_id, -1)
        if i is None:
            self._param_unknown(m.param_id, out)
            return
        name = _PARAM_NAMES[i]
        value = float(f"{m.param_value:.7g}")
        try:
            self.ap.set_param(name, value)
            self.counts["param_set"] += 1
            self.params_set[name] = value  # the adapter saves the parameters file (no I/O in the core)
            log.info("parameter %s set to %g", name, value)
        except ValueError as exc:
            self.counts["param_refused"] += 1
            log.info("PARAM_SET refused: %s", exc)
            out.append(self.ep.statustext(str(exc)))
        out.append(self._param_value(i))

    # -- mission protocol (services.autopilot.mission_link) -----------------------------------------
    def _on_mission(self, m, out) -> None:
        if self._for_us(m):
            _MISSION_HANDLERS[m.get_type()](self.missions, m, out)

    def _on_set_mode(self, m, out) -> None:
        if m.target_system not in (0, self.system_id):
            self.counts["wrong_target"] += 1
            return
        main, sub = mavdefs.px4_mode_parts(m.custom_mode)
        res, reason = self._set_mode(main, sub)
        self._ack(m, mavlink.MAV_CMD_DO_SET_MODE, res, reason, out)  # PX4 acks SET_MODE as DO_SET_MODE

    def _on_set_position_target_local_ned(self, m, out) -> None:
        if not self._for_us(m):
            return
        frame = m.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            self._reject_sp(f"frame {frame} not supported (LOCAL_NED, BODY_NED)", out)
            return
        sp = setpoint_from_mavlink(m)
        if sp is None:
            self._reject_sp("force setpoints (type_mask bit 512) are not supported", out)
            return
        if frame == mavlink.MAV_FRAME_BODY_NED:  # PX4: velocity/acceleration rotated by the heading
            if any(v == v for v in sp.pos):
                self._reject_sp("BODY_NED position setpoints are not supported", out)
                return
            sp = rotate_by_yaw(sp, self.ap.est.yaw)
        self._apply_sp(sp, m.type_mask, out)

    def _apply_sp(self, sp: Setpoint, type_mask: int, out) -> None:
        """An offboard setpoint to the autopilot, echoed as POSITION_TARGET_LOCAL_NED, or rejected with why."""
        why = self.ap.set_offboard_setpoint(sp, type_mask)
        if why is not None:
            self._reject_sp(why, out)
            return
        self.counts["setpoints"] += 1
        out.append(self.ep.pack(self._target_msg(self.ap.offboard_sp, type_mask)))

    def _on_set_position_target_global_int(self, m, out) -> None:
        """As SET_POSITION_TARGET_LOCAL_NED (the same type_mask rules), with the position in latitude/
        longitude degE7 and altitude AMSL (GLOBAL_INT) or above home (GLOBAL_RELATIVE_ALT_INT): PX4's
        projection onto the local frame of the estimator's origin. Velocities and accelerations are NED."""
        if not self._for_us(m):
            return
        frame = m.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            self._reject_sp(f"frame {frame} not supported (GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT)", out)
            return
        tm = m.type_mask
        est, ap = self.ap.est, self.ap
        if not est.origin_set:
            self._reject_sp("no position estimate for a global setpoint", out)
            return
        n = e = d = NAN
        if not tm & (TM_X | TM_Y):
            if not (-900_000_000 <= m.lat_int <= 900_000_000 and -1_800_000_000 <= m.lon_int <= 1_800_000_000):
                self._reject_sp(f"latitude/longitude {m.lat_int}, {m.lon_int} (degE7) invalid", out)
                return
            n, e = mavdefs.ned_from_gps(m.lat_int * 1e-7, m.lon_int * 1e-7, est.origin_lat_deg, est.origin_lon_deg)
        elif (tm & (TM_X | TM_Y)) != (TM_X | TM_Y):
            self._reject_sp("give lat and lon together", out)
            return
        if not tm & TM_Z:
            d = mis.local_down(m.alt, frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, est.origin_alt_m, ap.home[2])
        sp = setpoint_from_mavlink(m, (n, e, d))
        if sp is None:
            self._reject_sp("force setpoints (type_mask bit 512) are not supported", out)
            return
        self._apply_sp(sp, tm, out)

    def _reject_sp(self, why: str, out) -> None:
        n = self.counts["setpoints_rejected"] = self.counts["setpoints_rejected"] + 1
        if n == 1 or n % 50 == 0:
            log.warning("setpoint rejected (%d so far): %s", n, why)
            out.append(self.ep.statustext("setpoint rejected: " + why))


class TruthCheck:
    """Diagnostics only: estimator error against HIL_STATE_QUATERNION (ground truth), never fed back."""

    def __init__(self):
        self.n = 0
        self.att_max_deg = self.pos_max_m = self.vel_max_mps = 0.0
        self._att2 = self._pos2 = self._vel2 = 0.0

    def update(self, est, s: tuple) -> None:
        if not est.origin_set or not est.att_ok:
            return
        self.compare(s, est.q, est.pos, est.vel, est.origin_lat_deg, est.origin_lon_deg, est.origin_alt_m)

    def compare(self, s: tuple, q, p, v, origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float) -> None:
        """``s`` (decoded HIL_STATE_QUATERNION) against an estimate: attitude ``q``, local NED ``p``, ``v``."""
        qt = (s[1], s[2], s[3], s[4])
        d = abs(q[0] * qt[0] + q[1] * qt[1] + q[2] * qt[2] + q[3] * qt[3])
        att = math.degrees(2.0 * math.acos(min(1.0, d)))
        n, e = mavdefs.ned_from_gps(s[8] * 1e-7, s[9] * 1e-7, origin_lat_deg, origin_lon_deg)
        dd = origin_alt_m - s[10] * 1e-3
        pos = math.sqrt((p[0] - n) ** 2 + (p[1] - e) ** 2 + (p[2] - dd) ** 2)
        vel = math.sqrt((v[0] - s[11] * 0.01) ** 2 + (v[1] - s[12] * 0.01) ** 2 + (v[2] - s[13] * 0.01) ** 2)
        self.n += 1
        self.att_max_deg = max(self.att_max_deg, att)
        self.pos_max_m = max(self.pos_max_m, pos)
        self.vel_max_mps = max(self.vel_max_mps, vel)
        self._att2 += att * att
        self._pos2 += pos * pos
        self._vel2 += vel * vel

    def summary(self) -> dict:
        if not self.n:
            return {"samples": 0}
        return {"samples": self.n, "att_rms_deg": round(math.sqrt(self._att2 / self.n), 3),
                "att_max_deg": round(self.att_max_deg, 3), "pos_rms_m": round(math.sqrt(self._pos2 / self.n), 3),
                "pos_max_m": round(self.pos_max_m, 3), "vel_rms_mps": round(math.sqrt(self._vel2 / self.n), 3),
                "vel_max_mps": round(self.vel_max_mps, 3)}


def setpoint_from_mavlink(m, pos: tuple | None = None) -> Setpoint | None:
    """PX4's type_mask rules: a set bit ignores that field (NaN); None for a force setpoint (the FORCE bit
    with an acceleration given: PX4 ignores the bit when all accelerations are, as in the common masks
    0xFF8 = 4088 and 0xFC7 = 4039). ``pos``: the local position already worked out
    (SET_POSITION_TARGET_GLOBAL_INT), instead of x, y, z."""
    tm = m.type_mask

    def f(bit, v):
        return NAN if tm & bit else float(v)

    acc = (f(TM_AX, m.afx), f(TM_AY, m.afy), f(TM_AZ, m.afz))
    if tm & TM_FORCE and any(math.isfinite(a) for a in acc):
        return None
    return Setpoint(pos=pos if pos is not None else (f(TM_X, m.x), f(TM_Y, m.y), f(TM_Z, m.z)),
                    vel=(f(TM_VX, m.vx), f(TM_VY, m.vy), f(TM_VZ, m.vz)),
                    acc=acc, yaw=f(TM_YAW, m.yaw), yawspeed=f(TM_YAW_RATE, m.yaw_rate))


def rotate_by_yaw(sp: Setpoint, yaw: float) -> Setpoint:
    """Body-heading (FRD, level) velocity and acceleration into local NED."""
    c, s_ = math.cos(yaw), math.sin(yaw)

    def rot(v):
        return (c * v[0] - s_ * v[1], s_ * v[0] + c * v[1], v[2])

    return Setpoint(pos=sp.pos, vel=rot(sp.vel), acc=rot(sp.acc), yaw=sp.yaw, yawspeed=sp.yawspeed)


def _i16(v: float) -> int:
    v = int(round(v))
    return -32767 if v < -32767 else 32767 if v > 32767 else v


_HIL_SENSOR_ID = fastmav.HIL_SENSOR_ID
_HIL_GPS_ID = fastmav.HIL_GPS_ID
_HIL_STATE_QUATERNION_ID = fastmav.HIL_STATE_QUATERNION_ID
_OBSTACLE_DISTANCE_ID = mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE
_OBSTACLE_DISTANCE_CRC = mavlink.MAVLink_obstacle_distance_message.crc_extra
_split_payloads = fastmav.split_payloads
_PARAM_NAMES = tuple(PARAMS)  # the parameter protocol's index order
_PARAM_INDEX = {name: i for i, name in enumerate(_PARAM_NAMES)}
_decode_sensor = fastmav.decode_hil_sensor
_decode_gps = fastmav.decode_hil_gps
_DISARMED = State.DISARMED
_MODE = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_MODE_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | _MODE
_HANDLERS = {
    "HEARTBEAT": MavlinkInterface._on_heartbeat,
    "COMMAND_LONG": MavlinkInterface._on_command_long,
    "COMMAND_INT": MavlinkInterface._on_command_int,
    "SET_MODE": MavlinkInterface._on_set_mode,
    "SET_POSITION_TARGET_LOCAL_NED": MavlinkInterface._on_set_position_target_local_ned,
    "SET_POSITION_TARGET_GLOBAL_INT": MavlinkInterface._on_set_position_target_global_int,
    "PARAM_REQUEST_LIST": MavlinkInterface._on_param_request_list,
    "PARAM_REQUEST_READ": MavlinkInterface._on_param_request_read,
    "PARAM_SET": MavlinkInterface._on_param_set,
}
_MISSION_HANDLERS = {
    "MISSION_COUNT": MissionLink.on_count, "MISSION_ITEM_INT": MissionLink.on_item, "MISSION_ITEM": MissionLink.on_item,
    "MISSION_REQUEST_LIST": MissionLink.on_request_list, "MISSION_REQUEST_INT": MissionLink.on_request,
    "MISSION_REQUEST": MissionLink.on_request, "MISSION_CLEAR_ALL": MissionLink.on_clear_all,
    "MISSION_SET_CURRENT": MissionLink.on_set_current, "MISSION_ACK": MissionLink.on_ack,
}
_HANDLERS.update(dict.fromkeys(_MISSION_HANDLERS, MavlinkInterface._on_mission))

"""One drone's mission state machine, as an offboard computer drives PX4 (pure: no clock, no middleware).

Steps (the public ``phase`` in brackets)::

    wait_link [idle] -> prestream [arming] -> offboard [arming] -> arm [arming] -> climb [takeoff]
      -> enroute [enroute] -> land [landing] -> done | failed | aborted

Every decision comes from telemetry: HEARTBEAT (base_mode armed flag, PX4 custom mode),
LOCAL_POSITION_NED, EXTENDED_SYS_STATE (landed_state) and COMMAND_ACK. Time is the vehicle's
telemetry time (``time_boot_ms``: sim time), so the mission behaves the same in lockstep and real
time. One velocity setpoint is sent per LOCAL_POSITION_NED while streaming, and a GCS heartbeat
every ``GCS_HEARTBEAT_PERIOD_S`` of telemetry time.

``on_message`` returns the MAVLink messages (pymavlink objects) to send to the vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from services.common.mavlink import mavlink, ned_from_gps, px4_mode_name
from services.common.scenario import DroneSpec
from services.policy import link
from services.policy.controller import VehicleObservation, VelocityCommand
from services.policy.follower import (MAX_CLIMB_MPS, MAX_DESCENT_MPS, MAX_SPEED_MPS, Vec3, WaypointFollower,
                                     enu_to_local_ned)

# --- named constants (telemetry-time seconds) ---------------------------------------------------
#: Setpoints must stream this long (and at least OFFBOARD_PRESTREAM_MIN_SETPOINTS of them, i.e.
#: more than PX4's 2 Hz) before OFFBOARD is requested.
OFFBOARD_PRESTREAM_S = 1.0
OFFBOARD_PRESTREAM_MIN_SETPOINTS = 3
#: A command without COMMAND_ACK after this long is sent again (confirmation + 1).
COMMAND_ACK_TIMEOUT_S = 1.0
#: A command ACCEPTED whose effect (HEARTBEAT mode / armed flag) is not seen after this long is sent again.
COMMAND_EFFECT_TIMEOUT_S = 2.0
#: Wait after DENIED / TEMPORARILY_REJECTED / FAILED before retrying.
COMMAND_RETRY_DELAY_S = 0.5
#: Attempts (first send included) before the mission fails.
COMMAND_MAX_ATTEMPTS = 5
#: TEMPORARILY_REJECTED means "not ready yet" (e.g. arming checks while the estimator converges):
#: retried every COMMAND_RETRY_DELAY_S without counting as an attempt, for up to this long.
COMMAND_NOT_READY_TIMEOUT_S = 30.0
GCS_HEARTBEAT_PERIOD_S = 1.0
#: Take-off is done when the altitude error is below this.
CLIMB_ACCEPTANCE_M = 1.0
#: Flight-phase timeouts: MARGIN + FACTOR * (distance / speed).
TIMEOUT_MARGIN_S = 20.0
TIMEOUT_FACTOR = 3.0
#: Descent speed assumed for the landing timeout (PX4 MPC_LAND_SPEED is 0.7 m/s).
LAND_SPEED_ASSUMED_MPS = 0.5
#: Before take-off, a vehicle whose GPS origin (GLOBAL_POSITION_INT projected on the world origin)
#: is farther than this from the scenario's start_enu_m is not flown: its local-NED waypoints would
#: be offset by the difference (e.g. physics spawned it somewhere else).
START_MISMATCH_M = 5.0
#: A vehicle whose telemetry is this much older (sim time) than the newest of the fleet has lost its link
#: (its autopilot died, or the network): its mission fails instead of waiting in its step for ever.
LINK_LOST_S = 10.0

IDLE, ARMING, TAKEOFF, ENROUTE, LANDING, DONE, FAILED, ABORTED = (
    "idle", "arming", "takeoff", "enroute", "landing", "done", "failed", "aborted")
PHASES = (IDLE, ARMING, TAKEOFF, ENROUTE, LANDING, DONE, FAILED, ABORTED)
TERMINAL = frozenset({DONE, FAILED, ABORTED})

_PHASE_OF_STEP = {"wait_link": IDLE, "prestream": ARMING, "offboard": ARMING, "arm": ARMING, "climb": TAKEOFF,
                  "enroute": ENROUTE, "land": LANDING, "done": DONE, "failed": FAILED, "aborted": ABORTED}
_RETRYABLE = {mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_FAILED}
_RESULT_NAME = {v: k for k, v in vars(mavlink).items() if k.startswith("MAV_RESULT_") and isinstance(v, int)}


def leg_time_s(a: Vec3, b: Vec3, speed_mps: float) -> float:
    """How long a leg a -> b (NED) takes flown as the follower flies it: at ``speed_mps`` along the line, the
    whole velocity scaled down if its vertical part passes the climb or descent limit (limit_velocity)."""
    dz = b[2] - a[2]
    vertical_cap = MAX_DESCENT_MPS if dz > 0 else MAX_CLIMB_MPS  # NED: positive z is down
    return max(math.dist(a, b) / speed_mps, abs(dz) / vertical_cap)


@dataclass
class _Command:
    """A COMMAND_LONG in flight, with its retry bookkeeping."""

    name: str
    build: Callable[[int], object]  # confirmation -> message
    command: int
    attempts: int = 0
    not_ready: int = 0  # TEMPORARILY_REJECTED answers (not counted against COMMAND_MAX_ATTEMPTS)
    first_t: float | None = None
    sent_t: float = 0.0
    accepted_t: float | None = None
    retry_at: float | None = None
    last_result: str = ""

    def send(self, t: float) -> object:
        msg = self.build(self.attempts)  # confirmation counts re-sends, as MAVLink asks
        self.attempts += 1
        if self.first_t is None:
            self.first_t = t
        self.sent_t, self.accepted_t, self.retry_at = t, None, None
        return msg


class DroneMission:
    """Drives one vehicle from power-on to landed along its route; see the module docstring."""

    def __init__(self, uav_id: int, drone: DroneSpec, duration_s: float,
                 command_fn: Callable[[VehicleObservation], VelocityCommand], waypoint_count: int | None = None):
        self.uav_id = uav_id
        self.start_enu_m: Vec3 = tuple(drone.start_enu_m)  # type: ignore[assignment]
        self.speed_mps = min(drone.speed_mps, MAX_SPEED_MPS)
        self.duration_s = duration_s
        self._command_fn = command_fn
        self._route_ned: list[Vec3] = [enu_to_local_ned(w, drone.start_enu_m) for w in drone.waypoints_enu_m]
        self.waypoint_count = len(self._route_ned) if waypoint_count is None else waypoint_count
        self.step = "wait_link"
        self.detail = "waiting for HEARTBEAT"
        self.waypoint_index = 0
        self.collided = False
        self.changed = True  # phase/detail changed since the owner last looked
        # telemetry
        self.t_s: float | None = None
        self.t0_s: float | None = None
        self.pos_ned_m: Vec3 | None = None
        self.vel_ned_mps: Vec3 = (0.0, 0.0, 0.0)
        self.yaw_rad = 0.0
        self.heartbeat = None
        self.landed_state = mavlink.MAV_LANDED_STATE_UNDEFINED
        self.setpoints_sent = 0
        self.gps_start_enu_m: tuple[float, float] | None = None  # measured origin (GLOBAL_POSITION_INT)
        # step state
        self._streaming = False
        self._stream_t0: float | None = None
        self._cmd: _Command | None = None
        self._step_t0: float = 0.0
        self._step_timeout_s: float = math.inf
        self._climb: WaypointFollower | None = None
        self._last_hb_sent_t: float | None = None
        self._land_seen_heartbeat = False
        self._land_seen_landed_state = False
        self._first_fleet_t_s: float | None = None  # fleet time when check_silent first saw no telemetry

    # ------------------------------------------------------------------ public view
    @property
    def phase(self) -> str:
        return _PHASE_OF_STEP[self.step]

    @property
    def finished(self) -> bool:
        return self.phase in TERMINAL

    @property
    def success(self) -> bool:
        return self.step == "done" and not self.collided and self.waypoint_index >= self.waypoint_count

    @property
    def on_ground(self) -> bool:
        """The autopilot reports it on the ground or disarmed (or it never showed up)."""
        if self.heartbeat is None:
            return True
        return not link.is_armed(self.heartbeat) or self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND

    @property
    def streaming(self) -> bool:
        return self._streaming

    def observation(self) -> VehicleObservation | None:
        if self.pos_ned_m is None or self.t_s is None:
            return None
        return VehicleObservation(self.uav_id, self.t_s, self.pos_ned_m, self.vel_ned_mps, self.start_enu_m)

    # ------------------------------------------------------------------ inputs
    def on_message(self, msg) -> list:
        """Feed one telemetry message from this vehicle's autopilot; returns messages to send."""
        out: list = []
        mtype = msg.get_type()
        t = getattr(msg, "time_boot_ms", None)
        if isinstance(t, int):
            self.t_s = t / 1000.0
            if self.t0_s is None:
                self.t0_s = self.t_s
        if mtype == "HEARTBEAT":
            if msg.get_srcComponent() != link.AUTOPILOT_COMPONENT_ID:
                return out
            self.heartbeat = msg
            if self.step == "land":
                self._land_seen_heartbeat = True
            if self.t_s is None:  # no telemetry time yet: answer heartbeats so the link is up
                out.append(link.gcs_heartbeat())
        elif mtype == "LOCAL_POSITION_NED":
            self.pos_ned_m = (msg.x, msg.y, msg.z)
            self.vel_ned_mps = (msg.vx, msg.vy, msg.vz)
        elif mtype == "ATTITUDE":
            if self.step in ("wait_link", "prestream", "offboard", "arm") and math.isfinite(msg.yaw):
                self.yaw_rad = msg.yaw
        elif mtype == "GLOBAL_POSITION_INT":
            if self.step in ("wait_link", "prestream") and self.pos_ned_m is not None:
                origin = self._gps_origin_enu(msg)
                first = self.gps_start_enu_m is None
                self.gps_start_enu_m = origin
                off = math.hypot(origin[0] - self.start_enu_m[0], origin[1] - self.start_enu_m[1])
                if first and off <= START_MISMATCH_M:
                    self.detail += f" (GPS origin {off:.1f} m from start_enu_m)"
                    self.changed = True
                if off > START_MISMATCH_M:
                    return out + self._fail(
                        f"vehicle origin by GPS ({origin[0]:.1f}, {origin[1]:.1f}) is {off:.1f} m from the "
                        f"scenario start_enu_m ({self.start_enu_m[0]:g}, {self.start_enu_m[1]:g}): not flying")
        elif mtype == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
            if self.step == "land":
                self._land_seen_landed_state = True
        elif mtype == "COMMAND_ACK":
            self._on_ack(msg)
        if self.t_s is not None:  # also when finished: an e-stopped vehicle must not see a data-link loss
            if self._last_hb_sent_t is None or not 0 <= self.t_s - self._last_hb_sent_t < GCS_HEARTBEAT_PERIOD_S:
                self._last_hb_sent_t = self.t_s
                out.append(link.gcs_heartbeat())
        if self.finished:
            return out
        out += self._advance()
        if mtype == "LOCAL_POSITION_NED" and self._streaming and not self.finished:
            out += self._setpoint()
        return out

    def _gps_origin_enu(self, gpi) -> tuple[float, float]:
        """World ENU (x, y) of this vehicle's local-NED origin, from a GPS fix and the local position."""
        north, east = ned_from_gps(gpi.lat / 1e7, gpi.lon / 1e7)
        return east - self.pos_ned_m[1], north - self.pos_ned_m[0]

    def on_collision(self, other: str) -> list:
        """A CollisionEvent for this vehicle. Physics reports ground contact only at a crash speed (2 m/s;
        a landing is not one), so it counts once the vehicle may have left the ground: in the climb, en
        route and while landing (a hard landing), as the run metrics count it."""
        if self.finished:
            return []
        if other == "ground" and self.step not in ("climb", "enroute", "land"):
            return []
        self.collided = True
        return self._fail(f"collision with {other}")

    def abort(self, reason: str) -> list:
        """E-stop: stop sending setpoints and commands; the autopilot brakes or lands by itself. A finished
        mission (done, failed, aborted) keeps its outcome and reason."""
        if self.finished:
            return []
        self._end("aborted", f"e-stop: {reason}" if reason else "e-stop")
        return []

    # ------------------------------------------------------------------ internals
    def _set_step(self, step: str, detail: str) -> None:
        if step != self.step or detail != self.detail:
            self.changed = True
        self.step, self.detail = step, detail
        self._step_t0 = self.t_s if self.t_s is not None else 0.0
        self._step_timeout_s = math.inf

    def _end(self, step: str, why: str) -> None:
        """The mission ends (failed or aborted): no more setpoints, no command in flight."""
        self._streaming = False
        self._cmd = None
        self._set_step(step, why)

    def _fail(self, why: str) -> list:
        airborne = self.step in ("climb", "enroute", "land")
        self._end("failed", why)
        # best effort: bring it down where it is (no retries; the autopilot's failsafes cover the rest)
        return [link.land(self.uav_id)] if airborne else []

    def check_silent(self, fleet_t_s: float) -> bool:
        """Called with the newest telemetry time of the fleet (sim time): a vehicle heard from for
        ``LINK_LOST_S`` less than the others (or never, past its ``duration_s``) has lost its link; its
        mission fails, with no command (it would not arrive). True if it failed now."""
        if self.finished:
            return False
        if self.t_s is None:
            if self._first_fleet_t_s is None:
                self._first_fleet_t_s = fleet_t_s
            if fleet_t_s - self._first_fleet_t_s <= self.duration_s:
                return False
            why = f"no telemetry from the vehicle in duration_s={self.duration_s:g} (the others flew)"
        elif fleet_t_s - self.t_s > LINK_LOST_S:
            why = f"link lost: no telemetry for {fleet_t_s - self.t_s:.0f} s of sim time while the others flew"
        else:
            return False
        self._end("failed", why)
        return True

    def _taken_over(self, hb) -> list:
        """In the air, the autopilot left OFFBOARD for another mode: a safety monitor's hold, a failsafe's
        return or landing, an operator. That mode is now in charge: no LAND of ours on top of it, no more
        setpoints. The mission is aborted (not a success, not a failure of the vehicle)."""
        self._end("aborted", f"taken over in flight: the autopilot is in {px4_mode_name(hb.custom_mode)} "
                             "(a safety hold, a failsafe or an operator); no more setpoints")
        return []

    def _start_command(self, name: str, build: Callable[[int], object], command: int) -> list:
        self._cmd = _Command(name, build, command)
        return [self._cmd.send(self.t_s or 0.0)]

    def _on_ack(self, ack) -> None:
        cmd = self._cmd
        if cmd is None or ack.command != cmd.command:
            return
        if getattr(ack, "target_system", 0) not in (0, link.OFFBOARD_SYSTEM_ID):
            return
        t = self.t_s or 0.0
        cmd.last_result = _RESULT_NAME.get(ack.result, str(ack.result))
        if ack.result == mavlink.MAV_RESULT_ACCEPTED:
            if cmd.accepted_t is None:
                cmd.accepted_t = t
        elif ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
            cmd.sent_t = t  # keep waiting
        elif ack.result in _RETRYABLE:
            if ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
                cmd.not_ready += 1
            cmd.retry_at = t + COMMAND_RETRY_DELAY_S
            self.detail = f"{cmd.name}: {cmd.last_result} (attempt {cmd.attempts})"
            self.changed = True
        else:  # UNSUPPORTED, CANCELLED, ...: retrying cannot help
            cmd.retry_at = -1.0

    def _command_tick(self) -> list:
        """Resend or give up on the command in flight."""
        cmd, t = self._cmd, self.t_s
        if cmd is None or t is None:
            return []
        if cmd.retry_at is not None and cmd.retry_at < 0:
            return self._fail(f"{cmd.name}: {cmd.last_result}")
        due = False
        if cmd.retry_at is not None:
            due = t >= cmd.retry_at
        elif cmd.accepted_t is None:
            due = t - cmd.sent_t >= COMMAND_ACK_TIMEOUT_S
            if due:
                cmd.last_result = "no COMMAND_ACK"
        else:
            due = t - cmd.accepted_t >= COMMAND_EFFECT_TIMEOUT_S
            if due:
                cmd.last_result = "accepted but no effect"
        if not due:
            return []
        if cmd.attempts - cmd.not_ready >= COMMAND_MAX_ATTEMPTS:
            return self._fail(f"{cmd.name}: gave up after {cmd.attempts} attempts ({cmd.last_result})")
        if t - cmd.first_t >= COMMAND_NOT_READY_TIMEOUT_S:
            return self._fail(f"{cmd.name}: still {cmd.last_result} after {COMMAND_NOT_READY_TIMEOUT_S:g} s")
        msg = cmd.send(t)
        self.detail = f"{cmd.name} (attempt {cmd.attempts}, last: {cmd.last_result})"
        self.changed = True
        return [msg]

    def _advance(self) -> list:
        out: list = []
        t = self.t_s
        hb = self.heartbeat
        if t is not None and self.t0_s is not None and t - self.t0_s > self.duration_s and \
                (self.step != "wait_link" or hb is not None):  # a live vehicle that never had a position counts
            return self._fail(f"mission exceeded duration_s={self.duration_s:g}"
                              + (" waiting for a position estimate" if self.step == "wait_link" else ""))
        if t is not None and t - self._step_t0 > self._step_timeout_s:
            return self._fail(f"{self.step} timed out after {self._step_timeout_s:.0f} s")
        if self.step == "wait_link":
            if hb is not None and self.pos_ned_m is None and self.detail == "waiting for HEARTBEAT":
                self._set_step("wait_link", "waiting for a position estimate (LOCAL_POSITION_NED)")
            if hb is not None and self.pos_ned_m is not None and t is not None:
                self._set_step("prestream", "streaming setpoints before OFFBOARD")
                self._streaming = True
                self._stream_t0 = None  # set by the first setpoint
                self.setpoints_sent = 0
            return out
        if self.step in ("climb", "enroute") and hb is not None:
            if not link.is_armed(hb):
                return self._fail("vehicle disarmed in flight")
            if not link.is_offboard(hb):
                return self._taken_over(hb)
        if self.step == "prestream":
            if self._stream_t0 is not None and t - self._stream_t0 >= OFFBOARD_PRESTREAM_S and \
                    self.setpoints_sent >= OFFBOARD_PRESTREAM_MIN_SETPOINTS:
                if link.is_offboard(hb):
                    self._set_step("arm", "arming")
                    if not link.is_armed(hb):
                        out += self._start_command("ARM", lambda c: link.arm(self.uav_id, c),
                                                   mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
                else:
                    self._set_step("offboard", "requesting OFFBOARD")
                    out += self._start_command("OFFBOARD", lambda c: link.set_offboard_mode(self.uav_id, c),
                                               mavlink.MAV_CMD_DO_SET_MODE)
            return out
        if self.step == "offboard":
            if link.is_offboard(hb):
                self._cmd = None
                self._set_step("arm", "arming")
                if not link.is_armed(hb):
                    out += self._start_command("ARM", lambda c: link.arm(self.uav_id, c),
                                               mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
            else:
                out += self._command_tick()
            return out
        if self.step == "arm":
            if link.is_armed(hb) and link.is_offboard(hb):
                self._cmd = None
                self._start_climb()
            elif not link.is_offboard(hb):
                return self._fail(f"autopilot left OFFBOARD while arming (custom_mode 0x{hb.custom_mode:08x})")
            else:
                out += self._command_tick()
            return out
        if self.step == "climb":
            if abs(self.pos_ned_m[2] - self._climb.waypoints[0][2]) <= CLIMB_ACCEPTANCE_M:
                self._start_enroute()
            return out
        if self.step == "land":
            if (self._land_seen_landed_state and self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND) or \
                    (self._land_seen_heartbeat and not link.is_armed(hb)):
                self._cmd = None
                self._set_step("done", "landed" if self.success_route else "landed (route incomplete)")
                return out
            if self._cmd is not None:
                land_started = (self._land_seen_heartbeat and not link.is_offboard(hb)) or (
                    self._land_seen_landed_state and self.landed_state == mavlink.MAV_LANDED_STATE_LANDING)
                if land_started:
                    self._cmd = None
                    self._streaming = False  # the autopilot flies the landing now
                    self.detail = "landing (autopilot)"
                    self.changed = True
                else:
                    out += self._command_tick()
            return out
        return out

    @property
    def success_route(self) -> bool:
        return self.waypoint_index >= self.waypoint_count

    def _start_climb(self) -> None:
        x, y, z = self.pos_ned_m
        target_z = self._route_ned[0][2]
        self._climb = WaypointFollower([(x, y, target_z)], min(self.speed_mps, MAX_CLIMB_MPS), CLIMB_ACCEPTANCE_M,
                                       yaw_rad=self.yaw_rad, start_ned_m=(x, y, z))
        self._set_step("climb", f"climbing to {-target_z:.1f} m")
        self._step_timeout_s = TIMEOUT_MARGIN_S + TIMEOUT_FACTOR * leg_time_s((x, y, z), (x, y, target_z), self.speed_mps)

    def _start_enroute(self) -> None:
        self._set_step("enroute", f"to waypoint {self.waypoint_index}")
        self._leg_timeout()

    def _leg_timeout(self) -> None:
        i = min(self.waypoint_index, len(self._route_ned) - 1)
        a = self.pos_ned_m if self.pos_ned_m is not None else self._route_ned[i]
        self._step_t0 = self.t_s or 0.0
        self._step_timeout_s = TIMEOUT_MARGIN_S + TIMEOUT_FACTOR * leg_time_s(a, self._route_ned[i], self.speed_mps)

    def _start_land(self) -> list:
        self._set_step("land", "landing")
        self._land_seen_heartbeat = False
        self._land_seen_landed_state = False
        alt = -self.pos_ned_m[2]
        self._step_timeout_s = TIMEOUT_MARGIN_S + TIMEOUT_FACTOR * max(alt, 0.0) / LAND_SPEED_ASSUMED_MPS
        return self._start_command("LAND", lambda c: link.land(self.uav_id, c), mavlink.MAV_CMD_NAV_LAND)

    def _setpoint(self) -> list:
        """The velocity setpoint for this LOCAL_POSITION_NED (and LAND once the route is finished)."""
        out: list = []
        vel, yaw = (0.0, 0.0, 0.0), self.yaw_rad
        if self.step == "climb":
            c = self._climb.update(self.pos_ned_m)
            vel, yaw = c.vel_ned_mps, self.yaw_rad
        elif self.step in ("enroute", "land"):
            c = self._command_fn(self.observation())
            vel, yaw = c.vel_ned_mps, c.yaw_rad
            if self.step == "enroute":
                if c.waypoint_index != self.waypoint_index:
                    self.waypoint_index = min(c.waypoint_index, self.waypoint_count)
                    self.detail = f"to waypoint {self.waypoint_index}"
                    self.changed = True
                    self._leg_timeout()
                if c.finished:
                    self.waypoint_index = self.waypoint_count
                    out += self._start_land()
        self.setpoints_sent += 1
        if self._stream_t0 is None:
            self._stream_t0 = self.t_s
        out.insert(0, link.velocity_setpoint(self.uav_id, int(round((self.t_s or 0.0) * 1000)), vel, yaw))
        return out

"""One vehicle's autopilot (pure core): estimator -> commander/navigator -> control cascade -> mixer.

``step()`` runs once per HIL_SENSOR on its sim time and returns the four motor commands. Commands
(arm, takeoff, offboard setpoints, ...) are methods that return ``(Result, reason)``; they act on
the latest sim time. No Zenoh, no clock, no environment here.
"""

from __future__ import annotations

import math

from services.autopilot.battery import Battery
from services.autopilot.commander import Commander, Health, Result, State
from services.autopilot.control import Cascade, Setpoint, check_setpoint
from services.autopilot.estimator import Estimator
from services.autopilot import fence
from services.autopilot import mission as mis
from services.autopilot import rally
from services.autopilot.mathx import NAN
from services.autopilot.mission import Mission
from services.autopilot.mixer import Mixer
from services.autopilot.params import Params

MOTOR_IDLE = 0.05  # armed on the ground (PX4 spins the motors at idle)
BRAKE_DECEL_MPS2 = 3.0  # hold: stop at the braking point, not the current point
TAKEOFF_DONE_M = 0.3  # takeoff complete this close below the target altitude
MAX_STEP_DT_S = 0.05  # larger gaps between HIL_SENSORs are clamped
SIM_RESTART_US = 1_000_000  # sim time going back more than this: a new simulation, reset
SEV_CRITICAL = 2  # MAV_SEVERITY_CRITICAL
LAND_OVER_DEST_M = 5.0  # a LAND this close (horizontally) to an RTL's destination lands on its ground
MISSION_ITEMS_PER_STEP = 8  # items a mission may pass in one control step (zero-hold items, jumps)
GEOFENCE_EVERY = 25  # geofence test every this many steps (10 Hz at 250 Hz)
YAW_TO_WP_MIN_M = 2.0  # MIS_YAWMODE 1: the heading follows the waypoint's bearing until this close
# enum members as module constants: ``State.X`` costs an enum lookup (~0.1 us) on the per-step path
_DISARMED, _IDLE, _TAKEOFF, _HOLD = State.DISARMED, State.IDLE, State.TAKEOFF, State.HOLD
_OFFBOARD, _LAND, _RTL, _MISSION = State.OFFBOARD, State.LAND, State.RTL, State.MISSION


class LandDetector:
    """Landed / in air, from vertical speed, horizontal speed and commanded thrust (PX4 MulticopterLandDetector, simplified)."""

    CLIMB_DETECT_M = 0.5  # above the arming altitude: airborne
    THRUST_LANDED = 0.75  # fraction of hover thrust below which it may be landed

    def __init__(self, params: Params):
        self.p = params
        self.landed = True
        self._since_us = -1
        self.ground_z = 0.0

    def reset(self, z: float) -> None:
        self.landed = True
        self._since_us = -1
        self.ground_z = z

    def update(self, now_us: int, armed: bool, pos, vel, collective: float, horizontal_ok: bool = True) -> bool:
        p = self.p
        if not armed:
            self.landed = True
            self.ground_z = pos[2]
            return True
        if self.landed:
            if self.ground_z - pos[2] > self.CLIMB_DETECT_M or vel[2] < -0.5:
                self.landed = False
                self._since_us = -1
            return self.landed
        maybe = (abs(vel[2]) < p.LNDMC_Z_VEL_MAX and (not horizontal_ok or math.hypot(vel[0], vel[1]) < 1.0)
                 and collective < self.THRUST_LANDED * p.MPC_THR_HOVER)
        if not maybe:
            self._since_us = -1
        elif self._since_us < 0:
            self._since_us = now_us
        elif now_us - self._since_us >= p.LNDMC_TRIG_T * 1e6:
            self.landed = True
            self.ground_z = pos[2]
        return self.landed


class Autopilot:
    def __init__(self, params: Params | None = None):
        self.p = params or Params()
        self.est = Estimator(self.p)
        self.cmd = Commander(self.p)
        self.ctl = Cascade(self.p)
        self.mixer = Mixer()
        self.battery = Battery(self.p)
        self.land = LandDetector(self.p)
        self.health = Health()
        self.mission = Mission()  # kept over a reset, as PX4 keeps it in storage
        self.fence_items: list = []  # the uploaded geofence (MAV_MISSION_TYPE_FENCE) as sent, also kept
        self._fence_shapes: list[fence.Shape] = []
        self.fence_changes = 0  # counts every change of what may apply (the adapter publishes VehicleFence on one)
        self.rally_items: list = []  # uploaded rally points (MAV_MISSION_TYPE_RALLY), also kept
        self.restarts = 0
        self.reset()

    def set_param(self, name: str, value: float) -> None:
        """Set one parameter (``ValueError`` names it if unknown or out of range) and refresh what the
        stages derive from it, as PX4 modules do on parameter_update."""
        self.p.set(name, value)
        self.ctl.update_params()
        self.battery.update_params()
        if name == "GF_ACTION":
            self._fence = None  # which uploaded shapes apply depends on it: decided again
            self.fence_changes += 1

    def reset(self) -> None:
        """Back to power-on: disarmed, estimator and battery reset."""
        self.est.reset()
        self.cmd.reset()
        self.ctl.reset()
        self.battery.reset()
        self.land.reset(0.0)
        self.health = Health()
        self.motors = (0.0, 0.0, 0.0, 0.0)
        self.now_us = 0
        self.home = (0.0, 0.0, 0.0)
        self.sp = Setpoint()  # setpoint flown this step
        self.offboard_sp = Setpoint()
        self.offboard_type_mask = 0
        self._state_seen = State.DISARMED
        self._transitions_seen = 0
        self._drawn: list = []  # (dt, motors) of the control steps not supervised yet, for the battery
        self._geofence_due = 1  # the step count at which supervise tests the geofence next
        self._hold_pos = (0.0, 0.0, 0.0)
        self._hold_yaw = 0.0
        self._hold_sp = None
        self._rtl_phase = ""
        self._rtl_alt_z = 0.0
        self._rtl_dest = (0.0, 0.0, 0.0)  # local NED of the safe point RTL flies to (home or a rally point)
        self._land_ground_z = 0.0  # LAND: the ground's z (home's, or the rally point's it was brought over)
        self._mis_item = None  # the mission item being flown
        self._mis_phase = ""  # climb, fly, wait, approach, descend, done
        self._mis_after_climb = ""  # the phase after a climb ("next": the item was a takeoff)
        self._mis_target = (0.0, 0.0, 0.0)
        self._mis_wait_until_us = 0
        self._mis_speed = NAN  # set by DO_CHANGE_SPEED items
        self._mis_yaw_to_wp = False  # the item flown gives no heading: face its waypoint (MIS_YAWMODE 1)
        self.mission.reset()
        self._fence: fence.LocalFence | None = None  # the shapes projected on the estimator's origin
        self.fence_changes += 1
        self.steps = 0

    # -- sensor inputs ---------------------------------------------------------------------
    def on_gps(self, t_us, fix_type, lat_e7, lon_e7, alt_mm, eph_cm, vn, ve, vd, sats, epv_cm=0xFFFF) -> None:
        self.est.on_gps(t_us, fix_type, lat_e7, lon_e7, alt_mm, eph_cm, vn, ve, vd, sats, epv_cm)

    def step(self, t_us: int, acc, gyro, mag, abs_pressure_hpa: float, fields: int) -> tuple:
        """One HIL_SENSOR: estimate, control, mix, then supervise. Returns motor commands (PX4 order, 0..1)."""
        m = self.control_step(t_us, acc, gyro, mag, abs_pressure_hpa, fields)
        self.supervise()
        return m

    def control_step(self, t_us: int, acc, gyro, mag, abs_pressure_hpa: float, fields: int) -> tuple:
        """What the motor outputs of one HIL_SENSOR need: the estimator, the navigator's setpoint in the
        commander's current state, the cascade and the mixer. The lockstep reply goes out after this;
        ``supervise`` follows (as on PX4, where commander, land detector and battery run beside the
        controllers, not before them: their decisions act from the next control step on)."""
        if self.steps:
            if t_us < self.now_us - SIM_RESTART_US:  # the simulation started over: so do we
                self.reset()
                self.restarts += 1
            elif t_us <= self.now_us:  # re-sent (lockstep retry) or late: same answer, no step
                return self.motors
        dt = (t_us - self.now_us) * 1e-6 if self.steps else 0.004
        dt = 0.0 if dt < 0.0 else MAX_STEP_DT_S if dt > MAX_STEP_DT_S else dt
        self.now_us = t_us
        self.steps += 1
        est = self.est
        est.on_sensor(t_us, acc, gyro, mag, abs_pressure_hpa, fields)
        cmd = self.cmd
        if cmd.transitions != self._transitions_seen:  # a command (MAVLink, e-stop) changed the state
            self._enter(cmd.state)
        state = cmd.state
        if state is _DISARMED or state is _IDLE or dt <= 0.0:
            self.ctl.reset()
            self.ctl.collective = 0.0
            self.ctl.yaw_sp = est.yaw
            m = MOTOR_IDLE if state is _IDLE else 0.0
            self.motors = (m, m, m, m)
        else:
            sp = self._navigate(state)
            self.sp = sp
            if self.health.landed and (state is _LAND or (state is _RTL and self._rtl_phase == "land")
                                       or (state is _MISSION and (self._mis_phase == "descend"
                                                                  or (self._mis_phase == "wait" and self.land.landed)))):
                self.ctl.reset()  # landed, idle
                self.ctl.collective = 0.0
                m = MOTOR_IDLE
                self.motors = (m, m, m, m)
            else:
                ctl = self.ctl
                thrust, torque = ctl.update(dt, sp, est.pos, est.vel, est.acc, est.q, est.rates, est.yaw)
                mixer = self.mixer
                self.motors = mixer.mix(thrust, torque)
                ctl.rate_ctl.saturated = mixer.saturated
        self._drawn.append((dt, self.motors))  # the battery draws each step's motors (supervise)
        return self.motors

    def supervise(self) -> None:
        """After the control steps of a sim payload (nothing if none stepped): estimator health, geofence
        (every GEOFENCE_EVERY steps), land detector, battery (each step since the last call with its own
        motor outputs) and the commander's failsafes and transitions, for the next control step."""
        if not self._drawn:
            return
        est = self.est
        cmd = self.cmd
        h = self.health
        h.converged, h.gps_ok = est.health()
        battery = self.battery
        for dt, motors in self._drawn:
            battery.update(dt, motors)
        self._drawn.clear()
        h.battery = battery.remaining
        armed = cmd.state is not _DISARMED
        if self.steps >= self._geofence_due or not armed:  # every GEOFENCE_EVERY steps, however batched
            self._geofence_due = self.steps + GEOFENCE_EVERY
            self._check_geofence(h)
        h.landed = self.land.update(self.now_us, armed, est.pos, est.vel, self.ctl.collective, h.gps_ok)
        cmd.update(self.now_us, h)
        if cmd.transitions != self._transitions_seen:
            self._enter(cmd.state)

    # -- navigation ------------------------------------------------------------------------
    def _check_geofence(self, h: Health) -> None:
        if not self.est.origin_set or not h.gps_ok:  # no position, no fence (position loss lands)
            h.inside_geofence = True
            return
        # predictive, as PX4's GF_PREDICT: test the braking point, so a hold stops near the fence
        why = self.geofence_violation(self._brake_point())
        h.inside_geofence, h.geofence_reason = why is None, why or ""

    def geofence_violation(self, ned: tuple[float, float, float]) -> str | None:
        """Why local NED point ``ned`` is outside the geofence (the world's box, GF_MAX_XY_M and GF_MAX_ALT_M,
        then the uploaded shapes), or None; the estimator's origin must be set. The one test of the
        breach check, the mission and reposition checks and the rally point choice."""
        est, p = self.est, self.p
        n0, e0 = est.origin_world_ne
        x, y, z = e0 + ned[1], n0 + ned[0], est.origin_world_up_m - ned[2]
        if abs(x) > p.GF_MAX_XY_M or abs(y) > p.GF_MAX_XY_M:
            return f"xy ({x:.1f}, {y:.1f}) beyond {p.GF_MAX_XY_M:g} m"
        if z > p.GF_MAX_ALT_M:
            return f"altitude {z:.1f} above {p.GF_MAX_ALT_M:g} m"
        if self._fence_shapes and (shape := self._local_fence().violated(ned[0], ned[1])) is not None:
            return ("outside the " if shape.command in fence.INCLUSIONS else "inside the ") + shape.name
        return None

    # -- the uploaded geofence -------------------------------------------------------------
    def set_fence(self, items) -> None:
        """A new (uploaded or cleared) geofence of valid items (``fence.check_item``; ``ValueError`` with the
        reason if ``fence.shapes_of`` refuses them)."""
        shapes, bad = fence.shapes_of(list(items))
        if bad is not None:
            raise ValueError(bad[1])
        self.fence_items = list(items)
        self._fence_shapes = shapes
        self._fence = None
        if self.est.origin_set:
            self._local_fence()  # counts the change
        else:
            self.fence_changes += 1

    def applied_fence(self) -> tuple[list[fence.Shape], list[fence.Shape]]:
        """The uploaded shapes this vehicle applies now, and those it does not (PX4's drop rules, decided on
        the estimator's origin). Before there is an origin it applies none (nor has it dropped any)."""
        if not self._fence_shapes or not self.est.origin_set:
            return [], []
        applied = self._local_fence().shapes
        return list(applied), [s for s in self._fence_shapes if s not in applied]

    def _local_fence(self) -> fence.LocalFence:
        """The fence on the estimator's origin (built again when that changes). As PX4, a shape that home
        violates is dropped, and so is one that the vehicle's own position violates while it flies with a
        breach action: each with a critical message."""
        est = self.est
        origin = (est.origin_lat_deg, est.origin_lon_deg)
        f = self._fence
        if f is not None and f.origin == origin:
            return f
        f = fence.LocalFence(self._fence_shapes, *origin)
        home = self.home if self.cmd.armed else est.pos
        f, dropped = f.without(home[0], home[1])
        for shape in dropped:
            self.cmd.event(SEV_CRITICAL, f"Geofence invalid, doesn't contain Home position: {shape.name} not applied")
        if self.cmd.armed and not self.land.landed and int(self.p.GF_ACTION) != 0:
            f, dropped = f.without(est.pos[0], est.pos[1])
            for shape in dropped:
                self.cmd.event(SEV_CRITICAL,
                               f"Geofence invalid, doesn't contain current vehicle position: {shape.name} not applied")
        self._fence = f
        self.fence_changes += 1
        return f

    def _brake_point(self) -> tuple:
        pos, vel = self.est.pos, self.est.vel
        out = []
        for i in range(3):
            v = vel[i]
            out.append(pos[i] + v * abs(v) / (2.0 * BRAKE_DECEL_MPS2))
        return tuple(out)

    def _enter(self, state: State) -> None:
        prev = self._state_seen
        self._state_seen = state
        self._transitions_seen = self.cmd.transitions
        est = self.est
        pc = self.ctl.pos_ctl
        p = self.p
        pc.vel_max_xy, pc.vel_max_up, pc.vel_max_dn = p.MPC_XY_CRUISE, p.MPC_Z_VEL_MAX_UP, p.MPC_Z_VEL_MAX_DN
        if prev is State.DISARMED and state is not State.DISARMED:
            self.home = tuple(est.pos)
            self.land.reset(est.pos[2])
        if state in (State.HOLD, State.RTL, State.LAND) and prev is not state:
            # a new setpoint source: drop the horizontal integrator the last one wound up (e.g. a
            # vehicle pinned against a wall by an unreachable offboard target could not climb away)
            self.ctl.vel_ctl.reset_xy()
        self._hold_sp = None
        if state is State.HOLD or state is State.LAND:
            if state is State.LAND:
                self._hold_pos = tuple(est.pos)
                # the ground it lands on: a (raised) rally point an RTL brought it over, else home's
                dest = self._rtl_dest
                over = prev is State.RTL and math.hypot(est.pos[0] - dest[0], est.pos[1] - dest[1]) <= max(
                    p.NAV_ACC_RAD, LAND_OVER_DEST_M)
                self._land_ground_z = dest[2] if over else self.home[2]
            else:
                bp = self._brake_point()
                # a hold entered again (failsafe, e-stop) while holding: brake, unless the hold point being
                # flown to is nearer than that (then braking would carry the vehicle past it, e.g. into
                # the fence whose breach asked for the hold)
                if not (prev is State.HOLD and math.dist(est.pos, self._hold_pos) < math.dist(est.pos, bp)):
                    self._hold_pos = bp
            self._hold_yaw = est.yaw
        elif state is State.TAKEOFF:
            z = self.home[2] - self.cmd.takeoff_alt_m
            if z > est.pos[2]:  # NED: never down to a take-off altitude (PX4's Takeoff::set_takeoff_position)
                self.cmd.event(6, "Already higher than takeoff altitude")
                z = est.pos[2]
            self._hold_pos = (est.pos[0], est.pos[1], z)
            self._hold_yaw = est.yaw
            pc.vel_max_up = p.MPC_TKO_SPEED
        elif state is State.RTL:
            self._rtl_phase = "climb"
            self._rtl_dest = dest = self._rtl_destination()
            # RTL_RETURN_ALT above home and above the destination, never lower than the vehicle is
            self._rtl_alt_z = min(est.pos[2], min(self.home[2], dest[2]) - p.RTL_RETURN_ALT)
            self._hold_pos = (est.pos[0], est.pos[1], self._rtl_alt_z)
            self._hold_yaw = est.yaw
        elif state is State.OFFBOARD:
            pc.vel_max_xy = p.MPC_XY_VEL_MAX
            self._hold_yaw = est.yaw
        elif state is State.MISSION and prev is not state:
            self._hold_pos = tuple(est.pos)
            self._hold_yaw = est.yaw
            self._mis_begin(self.mission.resume())

    def _navigate(self, state: State) -> Setpoint:
        est = self.est
        if state is _OFFBOARD:
            return self.offboard_sp
        if state is _HOLD:
            return self._hold_setpoint()
        if state is _TAKEOFF:
            if est.pos[2] <= self._hold_pos[2] + TAKEOFF_DONE_M:
                target = self._hold_pos
                self.cmd.takeoff_done()
                self._enter(self.cmd.state)
                self._hold_pos = target  # hold at the takeoff altitude, not the braking point
                return Setpoint(pos=self._hold_pos, yaw=self._hold_yaw)
            return self._hold_setpoint()
        if state is _MISSION:
            return self._mission_sp()
        if state is _LAND:
            return self._land_sp()
        if state is _RTL:
            return self._rtl_sp()
        return Setpoint(pos=tuple(est.pos), yaw=est.yaw)

    # -- missions ----------------------------------------------------------------------------
    def mission_check(self) -> str | None:
        """Why the stored mission cannot be flown from here (None: it can): PX4's feasibility checks,
        here a position estimate and every item's target inside the geofence (the world's box and the
        uploaded fence)."""
        m, est = self.mission, self.est
        if not m.items:
            return "no mission"
        if not est.origin_set:
            return "no position estimate"
        home_z = self.home[2] if self.cmd.armed else est.pos[2]
        for it in m.items:
            if it.positional and (why := self.geofence_violation(self._item_target(it, home_z))) is not None:
                return f"item {it.seq} is outside the geofence: {why}"
        return None

    def _item_target(self, item, home_z: float) -> tuple[float, float, float]:
        """Local NED target of a positional item. Latitude = longitude = 0 means "here" (takeoff, land);
        a landing keeps the current altitude until it is over the spot."""
        est = self.est
        if item.x == 0 and item.y == 0:
            pos = est.pos
            d = pos[2] if item.command == mis.CMD_LAND else self._item_local(item, home_z)[2]
            return (pos[0], pos[1], d)
        n, e, d = self._item_local(item, home_z)
        return (n, e, est.pos[2]) if item.command == mis.CMD_LAND else (n, e, d)

    def _item_local(self, item, home_z: float) -> tuple[float, float, float]:
        est = self.est
        return mis.local_target(item, est.origin_lat_deg, est.origin_lon_deg, est.origin_alt_m, home_z)

    def _mis_begin(self, item) -> None:
        """Start flying ``item`` (None: the mission is complete, hold where it ended). Items that act at once
        (DO_CHANGE_SPEED, camera/gimbal) are taken here in a loop, up to the next one that flies."""
        p = self.p
        if self.mission.take_from_start():
            self._mis_speed = NAN  # the mission from its start: MPC_XY_CRUISE until a DO_CHANGE_SPEED
        while item is not None and item.command in mis.INSTANT_COMMANDS:
            if item.command == mis.CMD_CHANGE_SPEED and item.param2 > 0.0:
                self._mis_speed = min(item.param2, p.MPC_XY_VEL_MAX)
            item = self.mission.advance()
        self._mis_item = item
        self._hold_sp = None
        pos = self.est.pos
        pc = self.ctl.pos_ctl
        pc.vel_max_up = p.MPC_Z_VEL_MAX_UP
        if item is None:  # hold at _hold_pos: where the last item ended
            if self._mis_phase != "descend":
                self._mis_phase = "done"
            if self.mission.failed:
                self.cmd.event(3, self.mission.failed)  # MAV_SEVERITY_ERROR; it holds where it is
            else:
                self.cmd.event(6, "mission finished")
            return
        if item.param4 == item.param4 and item.command in mis.YAW_COMMANDS:
            self._hold_yaw = math.radians(item.param4)
        # no heading given: PX4's MIS_YAWMODE 1 turns the nose towards the waypoint while flying there
        self._mis_yaw_to_wp = item.param4 != item.param4 and p.MIS_YAWMODE == 1.0 and \
            item.command in mis.FACE_WP_COMMANDS
        if item.command == mis.CMD_RTL:
            self.mission.finish()
            self.cmd.mission_rtl()
            self._mis_phase = "done"
            return
        if item.command == mis.CMD_DELAY:  # hold where it stops for param1 s (on the ground: wait there)
            self._mis_target = self._hold_pos = tuple(pos) if self.land.landed else self._brake_point()
            self._mis_wait(item.param1)
            return
        pc.vel_max_xy = self._mis_speed if self._mis_speed == self._mis_speed else p.MPC_XY_CRUISE
        home_z = self.home[2]
        t = self._mis_target = self._item_target(item, home_z)
        if item.command == mis.CMD_TAKEOFF:
            self._mis_phase, self._mis_after_climb = "climb", "next"
            self._hold_pos = (pos[0], pos[1], t[2])
        else:
            hold = item.command in mis.HOLD_COMMANDS  # a waypoint or a loiter (else a landing)
            self._mis_phase = "fly" if hold else "approach"
            far = math.hypot(pos[0] - t[0], pos[1] - t[1]) > p.NAV_ACC_RAD
            if self.land.landed and (far or hold):
                # on the ground without a takeoff item: straight up first (at least MIS_TAKEOFF_ALT), as PX4
                self._mis_phase, self._mis_after_climb = "climb", self._mis_phase
                z = min(t[2], home_z - p.MIS_TAKEOFF_ALT) if hold else home_z - p.MIS_TAKEOFF_ALT
                self._hold_pos = (pos[0], pos[1], z)
                if item.command == mis.CMD_LAND:
                    self._mis_target = (t[0], t[1], z)
        if self._mis_phase == "climb":
            pc.vel_max_up = p.MPC_TKO_SPEED

    def _mis_next(self) -> None:
        """The item flown is done: on to the next one. An item with autocontinue 0 is reported reached and
        held, as PX4 does, until the mission is moved on from outside (MISSION_SET_CURRENT, MISSION_START)."""
        item = self._mis_item
        if item is not None and not item.autocontinue:
            self.mission.report_reached()
            self._mis_item = None  # reported once; the hold is the "wait" below, which never ends by itself
            self._mis_wait(math.inf)
            return
        self._mis_begin(self.mission.advance())

    def _mis_wait(self, seconds: float) -> None:
        """Hold ``seconds`` (inf: until the mission is moved on from outside: NAV_LOITER_UNLIM)."""
        self._mis_phase = "wait"
        self._mis_wait_until_us = self.now_us + int(seconds * 1e6) if seconds < math.inf else 1 << 62

    def _mission_sp(self, depth: int = 0) -> Setpoint:
        """The mission's setpoint of this step; an item reached without a hold time is left at once for the next
        one, up to MISSION_ITEMS_PER_STEP items in a step (a loop of zero-hold items jumped over and over goes
        on in the next steps, as PX4's navigator advances one item per cycle)."""
        est, p = self.est, self.p
        pos = est.pos
        phase = self._mis_phase
        if phase == "climb":
            if pos[2] > self._hold_pos[2] + TAKEOFF_DONE_M:
                return self._hold_setpoint()
            self.ctl.pos_ctl.vel_max_up = p.MPC_Z_VEL_MAX_UP
            if self._mis_after_climb == "next":
                self._mis_next()
            else:
                self._mis_phase = self._mis_after_climb
            return self._mission_next_sp(depth) if self._mis_phase != "climb" else self._hold_setpoint()
        t = self._mis_target
        if phase == "fly" or phase == "wait":
            item = self._mis_item
            if phase == "fly":
                cmd = item.command
                r = item.param2 if cmd == mis.CMD_WAYPOINT and item.param2 > 0.0 else p.NAV_ACC_RAD
                dxy = self._fly_towards(t, r)
                if dxy <= r and abs(pos[2] - t[2]) <= p.NAV_MC_ALT_RAD:
                    self._hold_pos = t
                    hold_s = math.inf if cmd == mis.CMD_LOITER_UNLIM else item.param1
                    if hold_s > 0.0:
                        self._mis_wait(hold_s)
                    else:
                        self._mis_next()
                        return self._mission_next_sp(depth)
            elif self.now_us >= self._mis_wait_until_us:
                self._mis_next()
                return self._mission_next_sp(depth)
            return Setpoint(pos=t, yaw=self._hold_yaw)
        if phase == "approach":
            if self._fly_towards(t, p.NAV_ACC_RAD) <= p.NAV_ACC_RAD:
                self._mis_phase = "descend"
                self._hold_pos = (t[0], t[1], pos[2])
                return self._land_sp()
            return Setpoint(pos=t, yaw=self._hold_yaw)
        if phase == "descend":
            if self.health.landed and self._mis_item is not None:
                self.mission.finish()  # landed: the mission is over (the commander disarms)
                self._mis_item = None
                self.cmd.event(6, "mission finished: landed")
            return self._land_sp()
        return self._hold_setpoint()  # done: hold where it ended

    def _fly_towards(self, t, radius_m: float) -> float:
        """Horizontal distance (m) to the mission target ``t``; an item without a heading faces it while
        farther than its acceptance radius (and YAW_TO_WP_MIN_M: no spin right above it)."""
        pos = self.est.pos
        dxy = math.hypot(pos[0] - t[0], pos[1] - t[1])
        if self._mis_yaw_to_wp and dxy > max(radius_m, YAW_TO_WP_MIN_M):
            self._hold_yaw = math.atan2(t[1] - pos[1], t[0] - pos[0])
        return dxy

    def _mission_next_sp(self, depth: int) -> Setpoint:
        if depth + 1 >= MISSION_ITEMS_PER_STEP:
            return self._hold_setpoint()
        return self._mission_sp(depth + 1)

    def _hold_setpoint(self) -> Setpoint:
        """Hold at _hold_pos, _hold_yaw: the same Setpoint object every step until either changes."""
        sp = self._hold_sp
        if sp is None or sp.pos is not self._hold_pos or sp.yaw is not self._hold_yaw:
            sp = self._hold_sp = Setpoint(pos=self._hold_pos, yaw=self._hold_yaw)
        return sp

    def _land_sp(self) -> Setpoint:
        """PX4's land speed profile on the height above home: fast above MPC_LAND_ALT1, MPC_LAND_SPEED
        below MPC_LAND_ALT2 (a rooftop below home is not known: it lands at the slow speed from ALT2)."""
        p, hp = self.p, self._hold_pos
        state = self.cmd.state
        ground_z = self._rtl_dest[2] if state is State.RTL else self._land_ground_z if state is State.LAND \
            else self.home[2]
        h = ground_z - self.est.pos[2]
        slow, fast = p.MPC_LAND_SPEED, max(p.MPC_LAND_SPEED, p.MPC_Z_VEL_MAX_DN)
        a1, a2 = max(p.MPC_LAND_ALT1, p.MPC_LAND_ALT2), p.MPC_LAND_ALT2
        if h >= a1:
            v = fast
        elif h <= a2 or a1 <= a2:
            v = slow
        else:
            v = slow + (fast - slow) * (h - a2) / (a1 - a2)
        if not self.health.gps_ok:  # no horizontal position: descend level (PX4's "descend")
            return Setpoint(pos=(NAN, NAN, NAN), vel=(NAN, NAN, v), acc=(0.0, 0.0, NAN), yaw=self._hold_yaw)
        return Setpoint(pos=(hp[0], hp[1], NAN), vel=(NAN, NAN, v), yaw=self._hold_yaw)

    def set_rally(self, items) -> None:
        """New (uploaded or cleared) rally points, each valid (``rally.check_item``)."""
        self.rally_items = list(items)

    def _rtl_destination(self) -> tuple[float, float, float]:
        """The closest safe point (PX4's RTL_TYPE 0): home, or a rally point if one is closer. A rally
        point whose ground is not within -50 m .. GF_MAX_ALT_M of home, or that lies outside the geofence,
        is passed over with a warning (a wrong altitude would descend into the ground or climb away)."""
        est, p, home = self.est, self.p, self.home
        if not self.rally_items or not est.origin_set:
            return home
        usable, items = [], []
        for it in self.rally_items:
            n, e, d = point = self._item_local(it, home[2])
            if not -50.0 <= home[2] - d <= p.GF_MAX_ALT_M:
                why = f"its ground {home[2] - d:.0f} m above home is out of range"
            elif (why := self.geofence_violation(point)) is not None:
                why = "it is outside the geofence: " + why
            if why:
                self.cmd.event(4, f"RTL: rally point {it.seq} passed over: {why}")  # MAV_SEVERITY_WARNING
                continue
            usable.append((n, e, d))
            items.append(it)
        i, dest = rally.closest((est.pos[0], est.pos[1]), home, usable)
        if i >= 0:
            dist = math.hypot(dest[0] - est.pos[0], dest[1] - est.pos[1])
            self.cmd.event(6, f"RTL: to rally point {items[i].seq}, {dist:.0f} m")  # MAV_SEVERITY_INFO
        return dest

    def _rtl_sp(self) -> Setpoint:
        p, est, dest = self.p, self.est, self._rtl_dest  # home or the closest rally point
        pos = est.pos
        if self._rtl_phase == "climb":
            if pos[2] <= self._rtl_alt_z + 0.5:
                self._rtl_phase = "return"
            return Setpoint(pos=self._hold_pos, yaw=self._hold_yaw)
        if self._rtl_phase == "return":
            if math.hypot(pos[0] - dest[0], pos[1] - dest[1]) <= p.NAV_ACC_RAD and math.hypot(est.vel[0], est.vel[1]) < 0.5:
                self._rtl_phase = "descend"
            return Setpoint(pos=(dest[0], dest[1], self._rtl_alt_z), yaw=self._hold_yaw)
        target_z = dest[2] - p.RTL_DESCEND_ALT
        if self._rtl_phase == "descend":
            # the ground higher than the point said (a landed vehicle): land from here, motors to idle
            if pos[2] >= target_z - 0.5 or self._rtl_alt_z >= target_z or self.land.landed:
                self._rtl_phase = "land"
                self._hold_pos = (dest[0], dest[1], pos[2])
            return Setpoint(pos=(dest[0], dest[1], max(target_z, self._rtl_alt_z)), yaw=self._hold_yaw)
        return self._land_sp()

    # -- commands (act on the latest sim time) ---------------------------------------------
    @property
    def _h(self) -> Health:
        self.health.landed = self.land.landed if self.cmd.armed else True
        return self.health

    def _after(self, res: tuple[Result, str]) -> tuple[Result, str]:
        if self.cmd.transitions != self._transitions_seen:
            self._enter(self.cmd.state)
        return res

    def _mission_arming_failure(self) -> str | None:
        """As PX4: no arming in mission mode with a mission it cannot fly."""
        if self.cmd.selected is State.MISSION and (why := self.mission_check()) is not None:
            return "mission: " + why
        return None

    def arming_failure(self) -> str | None:
        """Why arming would be denied now (None: it would pass; SYS_STATUS reports it as PREARM_CHECK)."""
        return self.cmd.prearm_failure(self._h, self.now_us) or self._mission_arming_failure()

    def arm(self, force: bool = False):
        cmd = self.cmd
        why_not = None if force or cmd.armed else self._mission_arming_failure()
        return self._after(cmd.arm(self.now_us, self._h, force, why_not))

    def disarm(self, force: bool = False):
        return self._after(self.cmd.disarm(self.now_us, self._h, force))

    def takeoff(self, alt_above_home_m: float | None = None):
        return self._after(self.cmd.takeoff(self.now_us, self._h, alt_above_home_m))

    def do_land(self):
        return self._after(self.cmd.land(self.now_us, self._h))

    def rtl(self):
        return self._after(self.cmd.rtl(self.now_us, self._h))

    def hold(self):
        return self._after(self.cmd.hold(self.now_us, self._h))

    def change_speed(self, speed_mps: float) -> tuple[Result, str]:
        """MAV_CMD_DO_CHANGE_SPEED (ground speed): the horizontal speed of what is being flown (a mission's
        next items too, a hold's reposition, a return), at most MPC_XY_VEL_MAX; -1 leaves it as it is."""
        if speed_mps == -1.0:
            return Result.ACCEPTED, ""
        if not (math.isfinite(speed_mps) and speed_mps > 0.0):
            return Result.DENIED, f"change speed: {speed_mps} m/s is not a speed (> 0, or -1: unchanged)"
        if self.cmd.state not in (State.MISSION, State.HOLD, State.RTL):
            return Result.DENIED, f"change speed: only in a mission, a hold or a return (now {self.cmd.state.value})"
        v = min(speed_mps, self.p.MPC_XY_VEL_MAX)
        self.ctl.pos_ctl.vel_max_xy = v
        if self.cmd.state is State.MISSION:
            self._mis_speed = v
        return Result.ACCEPTED, ""

    def reposition(self, target_ned: tuple[float, float, float], yaw: float = NAN, speed_mps: float = NAN,
                   change_mode: bool = True) -> tuple[Result, str]:
        """MAV_CMD_DO_REPOSITION as PX4's navigator: fly to local NED ``target_ned`` and hold there
        (AUTO.LOITER), heading ``yaw`` (rad; NaN: keep it), at ``speed_mps`` horizontally (NaN or <= 0:
        MPC_XY_CRUISE, or the speed of the reposition being flown; at most MPC_XY_VEL_MAX). A NaN
        component keeps the hold point's (the one being flown to, if holding, else the braking point);
        all NaN is a pause: hold at the braking point. In the air only, not below home - 50 m, and inside
        the geofence; ``change_mode`` False moves the hold point only if already holding."""
        cmd, est, p = self.cmd, self.est, self.p
        if not cmd.armed or self.land.landed:
            return Result.DENIED, "reposition: not flying"
        if not est.origin_set:
            return Result.DENIED, "reposition: no position estimate"
        if cmd.state is not State.HOLD and not change_mode:
            return Result.DENIED, "reposition: not holding (param2 bit 1 switches to hold)"
        holding = cmd.state is State.HOLD
        base = self._hold_pos if holding and (any(v == v for v in target_ned) or yaw == yaw) else self._brake_point()
        t = tuple(base[i] if target_ned[i] != target_ned[i] else target_ned[i] for i in range(3))
        if t[2] > self.home[2] + 50.0:
            return Result.DENIED, f"reposition: {t[2] - self.home[2]:.0f} m below home is below the ground"
        why = self.geofence_violation(t)
        if why is not None:
            return Result.DENIED, f"reposition: outside the geofence: {why}"
        if not holding:
            res = self.hold()
            if res[0] is not Result.ACCEPTED:
                return res
        self._hold_pos = t
        if yaw == yaw:
            self._hold_yaw = yaw
        pc = self.ctl.pos_ctl
        if speed_mps == speed_mps and speed_mps > 0.0:
            pc.vel_max_xy = min(speed_mps, p.MPC_XY_VEL_MAX)
        elif not holding:
            pc.vel_max_xy = p.MPC_XY_CRUISE  # else the speed of the reposition being flown stays
        return Result.ACCEPTED, ""

    def offboard(self):
        return self._after(self.cmd.offboard(self.now_us, self._h))

    def start_mission(self, first: int | None = None, arm: bool = False):
        """AUTO.MISSION, from item ``first`` if given (else the current item); ``arm``: also arm if
        disarmed (MAV_CMD_MISSION_START, as PX4). Refused, nothing changes."""
        m = self.mission
        why = self.mission_check()
        if why is None and first is not None and not 0 <= first < len(m.items):
            why = f"item {first} does not exist ({len(m.items)} items)"
        if why is not None:
            return Result.DENIED, "mission denied: " + why
        before = (m.current, m.complete)
        if first is not None:
            m.set_current(first)
        if self.cmd.state is State.MISSION:
            self._mis_begin(m.resume())
            return Result.ACCEPTED, ""
        res = self._after(self.cmd.mission(self.now_us, self._h, None))
        if res[0] is Result.ACCEPTED and arm and not self.cmd.armed:
            res = self.arm()
        if res[0] is not Result.ACCEPTED:
            m.current, m.complete = before
        return res

    def set_mission_current(self, seq: int) -> tuple[Result, str]:
        why = self.mission.set_current(seq)
        if why is not None:
            return Result.DENIED, why
        if self.cmd.state is State.MISSION:
            self._mis_begin(self.mission.item())
        return Result.ACCEPTED, ""

    def set_mission(self, items) -> None:
        """A new (uploaded or cleared) mission. A vehicle flying the old one goes on with the new one from
        its first item, as PX4 does (the upload's item flagged current is applied after this). A new
        mission it cannot fly (empty, or an item outside the geofence) makes it hold where it is, as PX4
        loiters on an invalid mission; it says why. A vehicle landing (a LAND item), or landed by one and
        not yet disarmed, goes on landing: an upload never makes it take off again."""
        self.mission.replace(items)
        if self.cmd.state is State.MISSION:
            if self._mis_phase == "descend":  # landing, or landed and about to disarm: it goes on landing
                self._after(self.cmd.land(self.now_us, self._h))
                return
            why = self.mission_check()
            if why is None:
                self._mis_begin(self.mission.resume())
            else:
                self.cmd.event(SEV_CRITICAL, f"new mission not flown: {why}; holding")
                self._after(self.cmd.hold(self.now_us, self._h))

    def estop(self, behaviour: str):
        return self._after(self.cmd.estop(behaviour, self._h))

    def gcs_heartbeat(self) -> None:
        self.cmd.gcs_heartbeat(self.now_us)

    def set_offboard_setpoint(self, sp: Setpoint, type_mask: int = 0) -> str | None:
        """Apply an offboard setpoint at once; returns the rejection reason, or None if accepted."""
        why = check_setpoint(sp, self.p)
        if why is not None:
            return why
        if sp.yaw != sp.yaw and sp.yawspeed != sp.yawspeed:
            sp = Setpoint(sp.pos, sp.vel, sp.acc, self._offboard_yaw(), NAN)
        self.offboard_sp = sp
        self.offboard_type_mask = type_mask
        self.cmd.offboard_setpoint(self.now_us)
        return None

    def _offboard_yaw(self) -> float:
        y = self.offboard_sp.yaw
        if y == y and self.cmd.state is State.OFFBOARD:
            return y
        return self.ctl.yaw_sp if self.cmd.armed else self.est.yaw

    # -- telemetry helpers -----------------------------------------------------------------
    @property
    def home_amsl_m(self) -> float:
        return self.est.origin_alt_m - self.home[2]

    def landed_state(self) -> int:
        """MAV_LANDED_STATE: 1 on ground, 2 in air, 3 takeoff, 4 landing."""
        s = self.cmd.state
        if not self.cmd.armed or self.land.landed:
            return 3 if s is State.TAKEOFF else 1
        if s is State.TAKEOFF:
            return 3
        if s is State.LAND or (s is State.RTL and self._rtl_phase == "land"):
            return 4
        return 2

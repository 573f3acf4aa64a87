"""Commander (pure core): arming, flight-mode state machine and failsafes, after PX4's commander.

States: DISARMED, IDLE (armed on the ground), TAKEOFF, HOLD (loiter), OFFBOARD, MISSION, LAND, RTL.
Requests return a ``Result`` (and a reason); they never raise. ``update(now_us, health)`` runs the
failsafes and auto-disarm on sim time. Failsafe meanings follow PX4's defaults, and the parameters take
PX4's values (``GF_ACTIONS``, ``OBL_ACTIONS``, ``DLL_ACTIONS``):

* offboard setpoint loss for COM_OF_LOSS_T (1.0 s) -> COM_OBL_ACT (hold)
* data link loss (no GCS HEARTBEAT for COM_DL_LOSS_T, once one was seen) -> NAV_DLL_ACT (return)
* geofence breach -> GF_ACTION (hold)
* battery low -> return, critical -> land
* GPS lost (position estimate gone) -> land
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from services.autopilot.params import Params


class State(enum.Enum):
    DISARMED = "disarmed"
    IDLE = "idle"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    OFFBOARD = "offboard"
    MISSION = "mission"
    LAND = "land"
    RTL = "rtl"


class Result(enum.IntEnum):
    """Values match MAV_RESULT. As PX4's commander: a request the vehicle's state refuses now (not armed,
    no position estimate, no setpoint stream, in the air) is TEMPORARILY_REJECTED, one that can never
    work as given (a parameter out of range, a mission that cannot be flown) DENIED."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


# Failsafe actions, and what each parameter's (PX4) values mean
ACT_NONE, ACT_HOLD, ACT_LAND, ACT_RETURN, ACT_WARN = 0, 1, 2, 3, 4
GF_ACTIONS = {0: ACT_NONE, 1: ACT_WARN, 2: ACT_HOLD, 3: ACT_RETURN, 5: ACT_LAND}  # GF_ACTION
OBL_ACTIONS = {0: ACT_LAND, 1: ACT_HOLD, 2: ACT_RETURN}  # COM_OBL_ACT
DLL_ACTIONS = {0: ACT_NONE, 1: ACT_HOLD, 2: ACT_RETURN, 3: ACT_LAND}  # NAV_DLL_ACT
FORCE_ARM_MAGIC = 21196
# how severe a failsafe's mode is (PX4's failsafe framework: the most severe active action wins)
_SEVERITY = {State.HOLD: 1, State.RTL: 2, State.LAND: 3}


@dataclass
class Health:
    """What the arming checks and failsafes look at (filled by ``Autopilot.supervise`` after each sim payload's
    control steps)."""

    converged: bool = False
    gps_ok: bool = False
    battery: float = 1.0  # remaining fraction
    inside_geofence: bool = True
    landed: bool = True  # land detector
    geofence_reason: str = ""


class Commander:
    def __init__(self, params: Params | None = None):
        self.p = params or Params()
        self.reset()

    def reset(self) -> None:
        self.state = State.DISARMED
        self.selected = State.HOLD  # mode chosen while disarmed (shown in HEARTBEAT)
        self.armed_at_us = -1
        self.ever_in_air = False
        self.landed_since_us = -1
        self.takeoff_alt_m = self.p.MIS_TAKEOFF_ALT  # above home
        self.failsafe = ""  # reason of the last failsafe still in effect ("" none)
        self._fs_state = State.DISARMED  # the state that failsafe (or e-stop) put the vehicle in
        self.events: list[tuple[int, str]] = []  # (MAV_SEVERITY, text), drained by the MAVLink layer
        self.last_sp_us = -1
        self.gcs_seen = False
        self.last_gcs_us = -1
        self._dl_lost = False
        self._gf_latched = False
        self._bat_low = False
        self._bat_crit = False
        self._pos_lost = False
        self.transitions = 0

    # -- helpers ---------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self.state is not State.DISARMED

    def event(self, severity: int, text: str) -> None:
        self.events.append((severity, text))
        if len(self.events) > 32:
            del self.events[:-32]

    def _set(self, state: State, again: bool = False) -> None:
        """Switch to ``state``; ``again``: a failsafe or e-stop hold while holding enters it anew (the
        navigator brakes to a new hold point, as PX4 stops a reposition in progress)."""
        if state is not self.state or again:
            self.state = state
            self.transitions += 1

    def offboard_ready(self, now_us: int) -> bool:
        """The setpoint stream is on: a setpoint arrived within COM_OF_LOSS_T. This is PX4's commander
        (offboard_control_update): offboard is available from the first setpoint and lost COM_OF_LOSS_T
        after the last one, so MAVSDK's "one setpoint, then start()" works here as on PX4."""
        return self.last_sp_us >= 0 and now_us - self.last_sp_us <= self.p.COM_OF_LOSS_T * 1e6

    # -- inputs ----------------------------------------------------------------------------
    def offboard_setpoint(self, now_us: int) -> None:
        self.last_sp_us = now_us

    def gcs_heartbeat(self, now_us: int) -> None:
        self.gcs_seen = True
        self.last_gcs_us = now_us
        if self._dl_lost:
            self._dl_lost = False
            self.event(5, "data link regained")

    def data_link_lost(self, now_us: int) -> bool:
        """A ground station was heard, and not for COM_DL_LOSS_T (no GCS ever: no link to lose)."""
        return self.gcs_seen and now_us - self.last_gcs_us > self.p.COM_DL_LOSS_T * 1e6

    # -- requests --------------------------------------------------------------------------
    def arm(self, now_us: int, health: Health, force: bool = False, why_not: str | None = None) -> tuple[Result, str]:
        """Arm, unless an arming check fails (``why_not``: the navigator's own reason, e.g. the mission)."""
        if self.armed:
            return Result.ACCEPTED, "already armed"
        if not force:
            why = self.prearm_failure(health, now_us) or why_not
            if why is not None:
                return Result.TEMPORARILY_REJECTED, "arming denied: " + why
        if self.data_link_lost(now_us):  # the last GCS left before this flight: it does not supervise it
            self.gcs_seen = False
            self.event(4, "no ground station link: data-link failsafe off until one is heard")
        self.armed_at_us = now_us
        self.ever_in_air = False
        self.landed_since_us = now_us
        self.failsafe = ""
        self._gf_latched = self._dl_lost = False
        if self.selected is State.OFFBOARD and self.offboard_ready(now_us):
            self._set(State.OFFBOARD)
        elif self.selected is State.TAKEOFF:
            self._set(State.TAKEOFF)
        elif self.selected is State.MISSION:  # as PX4: arming in mission mode starts the mission
            self._set(State.MISSION)
        else:
            self._set(State.IDLE)
        self.event(6, "armed" + (" (forced)" if force else ""))
        return Result.ACCEPTED, ""

    def prearm_failure(self, health: Health, now_us: int | None = None) -> str | None:
        """The first arming check that fails (None: all pass; SYS_STATUS reports it as PREARM_CHECK).
        A data link already lost does not refuse arming (PX4 without RC refuses it): the flight then has
        no data-link failsafe until a ground station is heard again (see ``arm``), since one-shot MAVLink
        tools (``skylane mission start``, scripts) send no HEARTBEAT."""
        if not health.converged:
            return "estimator not converged"
        if not health.gps_ok:
            return "no GPS fix"
        if health.battery <= self.p.BAT_LOW_THR:
            return "battery low"
        if not health.inside_geofence:
            return "outside geofence"
        if not health.landed:
            return "not landed"
        if self.selected is State.OFFBOARD and now_us is not None and not self.offboard_ready(now_us):
            return "offboard mode selected: no offboard signal"  # PX4's mode check (no silent arming in hold)
        return None

    def disarm(self, now_us: int, health: Health, force: bool = False) -> tuple[Result, str]:
        if not self.armed:
            return Result.ACCEPTED, "already disarmed"
        if not health.landed and not force:
            return Result.TEMPORARILY_REJECTED, "disarm denied: in air (force with 21196)"
        self._disarm("disarmed")
        return Result.ACCEPTED, ""

    def _disarm(self, why: str) -> None:
        self._set(State.DISARMED)
        self.selected = State.HOLD
        self.failsafe = ""  # on the ground, disarmed: the failsafe is over (HEARTBEAT back to STANDBY)
        self.takeoff_alt_m = self.p.MIS_TAKEOFF_ALT  # a NAV_TAKEOFF altitude is used once, as PX4's triplet
        self.event(6, why)

    def takeoff(self, now_us: int, health: Health, alt_above_home_m: float | None = None) -> tuple[Result, str]:
        if alt_above_home_m is not None:
            if not 0.5 <= alt_above_home_m <= self.p.GF_MAX_ALT_M:
                return Result.DENIED, f"takeoff altitude {alt_above_home_m:.1f} m out of range"
        if not self.armed:
            return Result.TEMPORARILY_REJECTED, "takeoff denied: not armed"
        if not health.gps_ok:
            return Result.TEMPORARILY_REJECTED, "takeoff denied: no position estimate"
        self.takeoff_alt_m = alt_above_home_m if alt_above_home_m is not None else self.p.MIS_TAKEOFF_ALT
        self.failsafe = ""
        self._restart_landed_timer(now_us)
        self._set(State.TAKEOFF)
        return Result.ACCEPTED, ""

    def _restart_landed_timer(self, now_us: int) -> None:
        """A mode that may take off was entered on the ground: the landing auto-disarm counts from now, not
        from the touchdown before (a takeoff commanded just before COM_DISARM_LAND ran out was disarmed
        while spooling up: PX4's land detector leaves 'landed' at once on the takeoff thrust)."""
        if self.landed_since_us >= 0:
            self.landed_since_us = now_us

    def takeoff_done(self) -> None:
        if self.state is State.TAKEOFF:
            self.takeoff_alt_m = self.p.MIS_TAKEOFF_ALT
            self._set(State.HOLD)

    def land(self, now_us: int, health: Health) -> tuple[Result, str]:
        if not self.armed:
            return Result.TEMPORARILY_REJECTED, "land denied: not armed"
        self._set(State.LAND)
        return Result.ACCEPTED, ""

    def rtl(self, now_us: int, health: Health) -> tuple[Result, str]:
        if not self.armed:
            return Result.TEMPORARILY_REJECTED, "return denied: not armed"
        if health.landed:  # also after a landing, before the auto-disarm: never take off again (PX4 neither)
            return Result.TEMPORARILY_REJECTED, "return denied: landed"
        if not health.gps_ok:
            return Result.TEMPORARILY_REJECTED, "return denied: no position estimate"
        self._set(State.RTL)
        return Result.ACCEPTED, ""

    def hold(self, now_us: int, health: Health) -> tuple[Result, str]:
        if not self.armed:
            self.selected = State.HOLD
            return Result.ACCEPTED, ""
        if not health.gps_ok and not health.landed:
            return Result.TEMPORARILY_REJECTED, "hold denied: no position estimate"
        self.failsafe = ""
        self._set(State.IDLE if health.landed and not self.ever_in_air else State.HOLD)
        return Result.ACCEPTED, ""

    def offboard(self, now_us: int, health: Health) -> tuple[Result, str]:
        if not self.offboard_ready(now_us):
            return Result.TEMPORARILY_REJECTED, "offboard denied: no setpoint stream (send setpoints first)"
        return self._select_or_enter(State.OFFBOARD, health, now_us)

    def mission(self, now_us: int, health: Health, why_not: str | None) -> tuple[Result, str]:
        """AUTO.MISSION. ``why_not`` is the navigator's reason the stored mission cannot be flown
        (None: it can). Disarmed, the mode is selected and arming starts the mission."""
        if why_not is not None:
            return Result.DENIED, "mission denied: " + why_not
        return self._select_or_enter(State.MISSION, health, now_us)

    def _select_or_enter(self, state: State, health: Health, now_us: int) -> tuple[Result, str]:
        """Disarmed: select ``state`` (arming enters it). Armed: enter it, given a position estimate."""
        if not self.armed:
            self.selected = state
            return Result.ACCEPTED, ""
        if not health.gps_ok:
            return Result.TEMPORARILY_REJECTED, f"{state.value} denied: no position estimate"
        self.failsafe = ""
        if state is not self.state:
            self._restart_landed_timer(now_us)
        self._set(state)
        return Result.ACCEPTED, ""

    def mission_rtl(self) -> None:
        """A RETURN_TO_LAUNCH mission item: the return mode takes over."""
        if self.state is State.MISSION:
            self._set(State.RTL)

    def select_takeoff(self) -> None:
        """Disarmed vehicles may have AUTO.TAKEOFF selected; arming then takes off."""
        self.selected = State.TAKEOFF

    # -- failsafe actions ------------------------------------------------------------------
    def _failsafe(self, action: int, reason: str, health: Health) -> bool:
        """Apply a failsafe action; False if it does not apply yet (disarmed, or on the ground: it applies
        once the vehicle is in the air, so the caller must not latch it before)."""
        if not self.armed or health.landed:  # on the ground (also after a landing): no mode change
            return False
        if action == ACT_NONE:
            return True
        if action == ACT_WARN:  # PX4's GF_ACTION 1: a critical message, no mode change
            self.event(2, f"failsafe: {reason} (warning only)")
            return True
        target = {ACT_HOLD: State.HOLD, ACT_LAND: State.LAND, ACT_RETURN: State.RTL}.get(action)
        if target is None:
            return True
        if target is State.RTL and self.state is State.LAND:
            return True  # never climb away from a landing
        if not health.gps_ok:
            target = State.LAND  # hold and return need a position
        if self.failsafe and self.state is self._fs_state and _SEVERITY[target] < _SEVERITY.get(self.state, 0):
            # as PX4, the most severe failsafe action in effect wins: a fence breach or link loss (hold)
            # never stops a battery-critical or e-stop landing, nor a battery-low return
            self.event(4, f"failsafe: {reason} (already {self.state.value}: {self.failsafe})")
            return True
        self.failsafe = reason
        self._fs_state = target
        self.event(2, f"failsafe: {reason} -> {target.value}")
        self._set(target, again=target is State.HOLD)
        return True

    def estop(self, behaviour: str, health: Health) -> tuple[Result, str]:
        """E-stop: 'hover' brakes to a hold at the current position, 'land' lands."""
        if not self.armed:
            return Result.ACCEPTED, "disarmed"
        if behaviour == "land":
            self.failsafe = "estop"
            self._fs_state = State.LAND
            self._set(State.LAND)
        elif behaviour == "hover":
            self.failsafe = "estop"
            if not (health.landed and not self.ever_in_air):
                target = State.HOLD if health.gps_ok else State.LAND
                self._fs_state = target
                self._set(target, again=target is State.HOLD)
        else:
            return Result.DENIED, f"unknown e-stop behaviour {behaviour!r}"
        self.event(2, f"e-stop: {behaviour}")
        return Result.ACCEPTED, ""

    # -- periodic --------------------------------------------------------------------------
    def update(self, now_us: int, health: Health) -> None:
        p = self.p
        state = self.state
        if state is _DISARMED:
            return
        landed = health.landed
        if not landed:
            self.ever_in_air = True
            self.landed_since_us = -1
        elif self.landed_since_us < 0:
            self.landed_since_us = now_us
        # auto-disarm
        if landed and self.landed_since_us >= 0 and state is not _TAKEOFF:  # a takeoff under way: never
            if self.ever_in_air and now_us - self.landed_since_us >= p.COM_DISARM_LAND * 1e6:
                self._disarm("auto-disarmed after landing")
                return
            if (not self.ever_in_air and p.COM_DISARM_PRFLT > 0
                    and now_us - self.armed_at_us >= p.COM_DISARM_PRFLT * 1e6):
                self._disarm("auto-disarmed: no takeoff")
                return
        # Each failsafe is latched once applied. On the ground none applies (_failsafe returns False, no mode
        # change there): it is not latched, and applies once the vehicle is in the air.
        # position loss (GPS gone): land, as PX4 does without a position estimate
        if not health.gps_ok:
            if not self._pos_lost:
                self._pos_lost = self._failsafe(ACT_LAND, "position lost (no GPS)", health)
        else:
            self._pos_lost = False
        # battery
        battery = health.battery
        if battery <= p.BAT_CRIT_THR and not self._bat_crit:
            self._bat_crit = self._failsafe(ACT_LAND, "battery critical", health)
        elif battery <= p.BAT_LOW_THR and not self._bat_low:
            self._bat_low = self._failsafe(ACT_RETURN, "battery low", health)
        # geofence
        if not health.inside_geofence:
            if not self._gf_latched:
                self._gf_latched = self._failsafe(GF_ACTIONS.get(int(p.GF_ACTION), ACT_HOLD),
                                                  "geofence breach " + health.geofence_reason, health)
        else:
            self._gf_latched = False
        # offboard loss
        if self.state is _OFFBOARD and not self.offboard_ready(now_us):
            self._failsafe(OBL_ACTIONS.get(int(p.COM_OBL_ACT), ACT_HOLD), "offboard setpoints lost", health)
            if self.state is _OFFBOARD:  # action none / on ground: still leave offboard
                self._set(State.HOLD if self.ever_in_air else State.IDLE)
        # data link loss
        if not self._dl_lost and self.data_link_lost(now_us):
            self._dl_lost = self._failsafe(DLL_ACTIONS.get(int(p.NAV_DLL_ACT), ACT_RETURN), "data link lost", health)


# enum members as module constants: ``State.X`` costs an enum lookup (~0.1 us) on the per-step path
_DISARMED, _TAKEOFF, _OFFBOARD = State.DISARMED, State.TAKEOFF, State.OFFBOARD

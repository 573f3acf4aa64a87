"""Missions (pure core): the stored mission items, their checks, and where each one sends the vehicle.

A mission is a list of MAVLink mission items (https://mavlink.io/en/services/mission.html), as a
ground station uploads them. The navigator (``core.Autopilot`` in State.MISSION) flies them in order:

* MAV_CMD_NAV_TAKEOFF (22): climb straight up to the item's altitude;
* MAV_CMD_NAV_WAYPOINT (16): fly to the item (acceptance radius param2, or NAV_ACC_RAD; vertical
  acceptance NAV_MC_ALT_RAD), then wait param1 seconds;
* MAV_CMD_NAV_LOITER_TIME (19): fly to the item (NAV_ACC_RAD), then hold there param1 seconds;
* MAV_CMD_NAV_LOITER_UNLIM (17): fly to the item, then hold there until told otherwise (a mode change,
  MISSION_SET_CURRENT); yaw param4, as a waypoint's (and NAV_LOITER_TIME's: PX4 takes it as the
  multicopter's yaw, where the spec has a fixed-wing cross-track setting);
* MAV_CMD_NAV_LAND (21): fly to the item's position at the current altitude, then land there;
* MAV_CMD_NAV_RETURN_TO_LAUNCH (20): return (the RTL mode takes over);
* MAV_CMD_NAV_DELAY (93): hold where the vehicle is for param1 seconds;
* MAV_CMD_DO_CHANGE_SPEED (178): param2 the horizontal speed in m/s for the items after it (-1: unchanged),
  at most MPC_XY_VEL_MAX;
* MAV_CMD_DO_JUMP (177): go on at item param1, param2 times; then the item after the jump (PX4's and the
  MAVLink spec's meaning: a repeat count of 2 flies the items in between three times in all). The counts
  start again when the mission completes; a set-current onto a jump follows it without using a repeat;
  more than MAX_JUMPS_IN_A_ROW jumps with no item flown between end the mission (as PX4);
* camera, gimbal and region-of-interest items (``PAYLOAD_COMMANDS``, the ones QGroundControl and MAVSDK
  put in missions): passed over, as PX4 on a vehicle without a camera or gimbal (a ROI does not turn
  the vehicle here).

Frames: GLOBAL (0) and GLOBAL_INT (5) with altitude AMSL, GLOBAL_RELATIVE_ALT (3) and
GLOBAL_RELATIVE_ALT_INT (6) with altitude above home; the other items take any frame. Latitude and longitude
are stored in degrees * 1e7 (MISSION_ITEM_INT). Yaw (param4, degrees) of waypoints, loiters, takeoffs and
landings is the heading to hold there; when NaN, the vehicle faces its waypoint while flying there
(MIS_YAWMODE 1, PX4's default; 0 keeps the heading it has).
As PX4, a vehicle on the ground whose mission does not start with a takeoff first climbs straight up
(to the first item's altitude, at least MIS_TAKEOFF_ALT). After the last item it holds there (mission
complete); a LAND or RETURN_TO_LAUNCH item ends the mission.
"""

from __future__ import annotations

import math

from services.common.mavlink import mavlink, ned_from_gps
from services.common.plan import MissionItem

__all__ = ["MissionItem", "Mission", "check_item", "check_mission", "local_target"]

# the dialect's MAV_CMD values, short
CMD_WAYPOINT, CMD_RTL = mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
CMD_LAND, CMD_TAKEOFF = mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_TAKEOFF
CMD_CHANGE_SPEED, CMD_DELAY = mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_CMD_NAV_DELAY
CMD_LOITER_UNLIM, CMD_LOITER_TIME = mavlink.MAV_CMD_NAV_LOITER_UNLIM, mavlink.MAV_CMD_NAV_LOITER_TIME
CMD_JUMP = mavlink.MAV_CMD_DO_JUMP
HOLD_COMMANDS = (CMD_WAYPOINT, CMD_LOITER_TIME, CMD_LOITER_UNLIM)  # fly there, then hold (param1 s; forever)
# items whose param4 is a yaw (deg); NAV_DELAY's param4 is a time of day (MAVSDK sends -1 there)
YAW_COMMANDS = frozenset((CMD_WAYPOINT, CMD_LOITER_TIME, CMD_LOITER_UNLIM, CMD_TAKEOFF, CMD_LAND))
FACE_WP_COMMANDS = frozenset((*HOLD_COMMANDS, CMD_LAND))  # no heading given: flown nose first (MIS_YAWMODE 1)
MAX_JUMP_REPEAT = 10_000
MAX_JUMPS_IN_A_ROW = 10  # PX4's MAX_JUMP_ITERATION: jumps followed without an item flown between
# camera and gimbal items (as QGroundControl and MAVSDK put in a survey): accepted and passed over, as PX4
# does on a vehicle with no camera or gimbal (it forwards them to components that are not there)
PAYLOAD_COMMANDS = frozenset(getattr(mavlink, "MAV_CMD_" + name) for name in (
    "DO_DIGICAM_CONTROL", "DO_MOUNT_CONTROL", "DO_SET_CAM_TRIGG_DIST", "DO_SET_CAM_TRIGG_INTERVAL",
    "DO_GIMBAL_MANAGER_PITCHYAW", "DO_GIMBAL_MANAGER_CONFIGURE", "IMAGE_START_CAPTURE", "IMAGE_STOP_CAPTURE",
    "VIDEO_START_CAPTURE", "VIDEO_STOP_CAPTURE", "DO_MOUNT_CONFIGURE", "SET_CAMERA_MODE", "SET_CAMERA_ZOOM",
    "SET_CAMERA_FOCUS", "DO_SET_ROI_LOCATION", "DO_SET_ROI_NONE"))
INSTANT_COMMANDS = frozenset((CMD_CHANGE_SPEED, *PAYLOAD_COMMANDS))  # done at once, in order
SUPPORTED_COMMANDS = frozenset((CMD_WAYPOINT, CMD_RTL, CMD_LAND, CMD_TAKEOFF, CMD_DELAY, CMD_LOITER_UNLIM,
                                CMD_LOITER_TIME, CMD_JUMP, *INSTANT_COMMANDS))
MAX_SPEED_MPS = 20.0
FRAME_GLOBAL, FRAME_MISSION, FRAME_GLOBAL_REL, FRAME_GLOBAL_INT, FRAME_GLOBAL_REL_INT = 0, 2, 3, 5, 6
AMSL_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_INT)
RELATIVE_FRAMES = (FRAME_GLOBAL_REL, FRAME_GLOBAL_REL_INT)
MAX_ITEMS = 500
# MAV_MISSION_RESULT codes used here (the dialect's own values)
UNSUPPORTED_FRAME, UNSUPPORTED = mavlink.MAV_MISSION_UNSUPPORTED_FRAME, mavlink.MAV_MISSION_UNSUPPORTED
NO_SPACE, INVALID_SEQUENCE = mavlink.MAV_MISSION_NO_SPACE, mavlink.MAV_MISSION_INVALID_SEQUENCE
INVALID_PARAM1, INVALID_PARAM2, INVALID_PARAM4 = (mavlink.MAV_MISSION_INVALID_PARAM1, mavlink.MAV_MISSION_INVALID_PARAM2,
                                                  mavlink.MAV_MISSION_INVALID_PARAM4)
INVALID_X, INVALID_Y, INVALID_Z = (mavlink.MAV_MISSION_INVALID_PARAM5_X, mavlink.MAV_MISSION_INVALID_PARAM6_Y,
                                   mavlink.MAV_MISSION_INVALID_PARAM7)


def check_item(item: MissionItem, seq: int, max_alt_m: float) -> tuple[int, str] | None:
    """Why ``item`` (expected at ``seq``) cannot be stored: (MAV_MISSION_RESULT, reason), or None."""
    if item.seq != seq:
        return INVALID_SEQUENCE, f"item {item.seq} where {seq} was expected"
    if item.command not in SUPPORTED_COMMANDS:
        return UNSUPPORTED, f"item {seq}: command {item.command} not supported"
    if item.command == CMD_DELAY:
        if not (math.isfinite(item.param1) and 0.0 <= item.param1 <= 3600.0):
            return INVALID_PARAM1, f"item {seq}: delay {item.param1} s invalid (a time of day is not supported)"
        return None
    if item.command == CMD_CHANGE_SPEED:
        if not (item.param2 == -1.0 or 0.0 < item.param2 <= MAX_SPEED_MPS):
            return INVALID_PARAM2, f"item {seq}: speed {item.param2} m/s invalid"
        return None
    if item.command == CMD_JUMP:
        t = item.param1
        if not (math.isfinite(t) and t == int(t) and 0 <= t < MAX_ITEMS):
            return INVALID_PARAM1, f"item {seq}: jump target {item.param1} is not an item number"
        if not (math.isfinite(item.param2) and item.param2 == int(item.param2) and 0 <= item.param2 <= MAX_JUMP_REPEAT):
            return INVALID_PARAM2, f"item {seq}: repeat count {item.param2} invalid (0 to {MAX_JUMP_REPEAT})"
        return None
    if not item.positional:  # RTL and the payload commands: nothing else to check
        return None
    bad = check_position(item, f"item {seq}", max_alt_m, here_ok=item.command != CMD_WAYPOINT)
    if bad is not None:
        return bad
    if item.command in (CMD_WAYPOINT, CMD_LOITER_TIME):
        if not (math.isfinite(item.param1) and 0.0 <= item.param1 <= 3600.0):
            return INVALID_PARAM1, f"item {seq}: hold time {item.param1} s invalid"
    if item.command == CMD_WAYPOINT:
        if not (math.isfinite(item.param2) and 0.0 <= item.param2 <= 100.0):
            return INVALID_PARAM2, f"item {seq}: acceptance radius {item.param2} m invalid"
    if item.param4 == item.param4 and not math.isfinite(item.param4):
        return INVALID_PARAM4, f"item {seq}: yaw {item.param4} invalid"
    return None


def check_position(item: MissionItem, label: str, max_alt_m: float | None,
                   here_ok: bool = False) -> tuple[int, str] | None:
    """The position checks of mission, geofence and rally items: a global frame, latitude and longitude in
    range (0, 0 only if ``here_ok``: "here"), and (unless ``max_alt_m`` is None) a finite altitude, within
    -50 m .. ``max_alt_m`` above home in a relative frame. ``label`` starts the reason ("item 3")."""
    if item.frame not in AMSL_FRAMES + RELATIVE_FRAMES:
        return UNSUPPORTED_FRAME, f"{label}: frame {item.frame} not supported (global frames only)"
    if not -900_000_000 <= item.x <= 900_000_000 or (item.x == 0 and item.y == 0 and not here_ok):
        return INVALID_X, f"{label}: latitude {item.x * 1e-7:.7f} invalid"
    if not -1_800_000_000 <= item.y <= 1_800_000_000:
        return INVALID_Y, f"{label}: longitude {item.y * 1e-7:.7f} invalid"
    if max_alt_m is not None and (not math.isfinite(item.z) or (
            item.frame in RELATIVE_FRAMES and not -50.0 <= item.z <= max_alt_m)):
        return INVALID_Z, f"{label}: altitude {item.z} m invalid"
    return None


def check_mission(items) -> tuple[int, str] | None:
    """What the items, each valid, cannot be together: a DO_JUMP to an item that does not exist, or to itself."""
    for it in items:
        if it.command == CMD_JUMP and not (int(it.param1) < len(items) and int(it.param1) != it.seq):
            return INVALID_PARAM1, f"item {it.seq}: jump to item {int(it.param1)} ({len(items)} items)"
    return None


class Mission:
    """The stored mission and the navigator's place in it."""

    def __init__(self):
        self.items: tuple[MissionItem, ...] = ()
        self.current = 0  # index of the item being flown (or to fly first)
        self.started = False
        self.complete = False
        self.reached: list[int] = []  # MISSION_ITEM_REACHED to send (drained by the MAVLink layer)
        self.changed = False  # current item changed since the MAVLink layer last looked
        self.jumps: dict[int, int] = {}  # DO_JUMP item -> jumps taken since the mission (re)started
        self.failed = ""  # why the mission ended early (too many jumps in a row), else ""
        self.from_start = True  # flown from its start since the navigator last looked (take_from_start)

    def replace(self, items: list[MissionItem] | tuple[MissionItem, ...]) -> None:
        """A new mission (an upload, or a clear with ``[]``): back to its first item."""
        self.items = tuple(items)
        self.restart()

    def restart(self) -> None:
        self.current = 0
        self.started = False
        self.complete = False
        self.changed = True
        self.jumps.clear()
        self.failed = ""
        self.from_start = True

    def take_from_start(self) -> bool:
        """Whether the mission started again from its beginning since the last call (speed back to cruise)."""
        f, self.from_start = self.from_start, False
        return f

    def _complete(self, failed: str = "") -> None:
        self.complete = True
        self.failed = failed
        self.jumps.clear()  # as PX4: the jump counters start again with the next flight of the mission

    def reset(self) -> None:
        """The autopilot restarted: the same items, from the first, nothing left to report."""
        self.restart()
        self.reached.clear()

    def resume(self) -> MissionItem | None:
        """Flying starts or goes on: the item to fly (a mission flown to its end starts again from 0)."""
        if self.complete:
            self.restart()
        self.started = True
        return self.item()

    def set_current(self, seq: int) -> str | None:
        """MISSION_SET_CURRENT / MISSION_START: go on at ``seq``. A DO_JUMP there is followed without using
        up one of its repeats (as PX4: a set-current is not the mission flying past the jump)."""
        if not 0 <= seq < len(self.items):
            return f"item {seq} does not exist ({len(self.items)} items)"
        self.current = seq
        self.complete = False
        self.failed = ""
        self.changed = True
        if seq == 0:
            self.from_start = True
        self._follow_jumps(counting=False)
        return None

    def item(self) -> MissionItem | None:
        """The item to fly now; a DO_JUMP there is followed first (the jump, or past it once repeated)."""
        self._follow_jumps()
        return self.items[self.current] if not self.complete and self.current < len(self.items) else None

    def _follow_jumps(self, counting: bool = True) -> None:
        items = self.items
        jumped = 0
        while not self.complete and self.current < len(items) and items[self.current].command == CMD_JUMP:
            it = items[self.current]
            done = self.jumps.get(it.seq, 0)
            if done < int(it.param2):
                jumped += 1
                if jumped > MAX_JUMPS_IN_A_ROW:  # jumps to jumps, with no item flown between: PX4 gives up too
                    self._complete(f"mission stopped: more than {MAX_JUMPS_IN_A_ROW} jumps in a row at item {it.seq}")
                    return
                if counting:
                    self.jumps[it.seq] = done + 1
                self.current = int(it.param1)  # check_mission: an item, not this one
            elif self.current + 1 >= len(items):
                self._complete()
            else:
                self.current += 1
            self.changed = True

    def advance(self) -> MissionItem | None:
        """The current item is reached: report it, go to the next one (None: the mission is complete)."""
        self._reached()
        if self.current + 1 >= len(self.items):
            self._complete()
            return None
        self.current += 1
        return self.item()

    def report_reached(self) -> None:
        """The current item is reached but the mission does not go on by itself (autocontinue 0)."""
        self._reached()

    def finish(self) -> None:
        """The current item ends the mission (a landing, a return): report it; the rest is not flown."""
        self._reached()
        self._complete()

    def _reached(self) -> None:
        self.reached.append(self.current)
        if len(self.reached) > 32:
            del self.reached[:-32]
        self.changed = True


def local_target(item: MissionItem, origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float,
                 home_z_m: float) -> tuple[float, float, float]:
    """The item's position in the vehicle's local NED frame (origin at the estimator's GPS origin)."""
    n, e = ned_from_gps(item.lat_deg, item.lon_deg, origin_lat_deg, origin_lon_deg)
    return (n, e, local_down(item.z, item.frame in RELATIVE_FRAMES, origin_alt_m, home_z_m))


def local_down(alt_m: float, above_home: bool, origin_alt_m: float, home_z_m: float) -> float:
    """Local NED down (m) of an altitude: AMSL, or above home (``above_home``: the GLOBAL_RELATIVE_ALT
    frames). The local frame's origin is the estimator's GPS origin at ``origin_alt_m`` AMSL; home is at
    local down ``home_z_m``. NaN stays NaN (not given)."""
    return (home_z_m if above_home else origin_alt_m) - alt_m

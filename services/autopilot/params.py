"""Autopilot parameters, each declared once with default, range, unit and description (PX4 names where one exists).

``Params`` is a plain attribute bag built from the table; ``Params(MPC_XY_VEL_MAX=5)`` overrides
with range checking. Cores read ``params.NAME``; nothing else hard-codes a tuning value.
``load_file`` / ``save_file``: the changed values as a JSON file, kept over restarts as PX4 SITL does.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from services.common import vehicle


@dataclass(frozen=True)
class Param:
    name: str
    default: float
    lo: float
    hi: float
    unit: str
    description: str
    values: tuple[float, ...] = ()  # an enum's allowed values, when not every whole number in [lo, hi]


_TABLE = (
    # --- position / velocity control (mc_pos_control) ---
    Param("MPC_XY_P", 0.95, 0.0, 2.0, "1/s", "horizontal position error -> velocity gain"),
    Param("MPC_Z_P", 1.5, 0.0, 2.0, "1/s", "vertical position error -> velocity gain (PX4 1.0)"),
    Param("MPC_XY_VEL_P_ACC", 1.8, 0.0, 10.0, "1/s", "horizontal velocity error -> acceleration gain"),
    Param("MPC_XY_VEL_I_ACC", 0.2, 0.0, 10.0, "1/s^2", "horizontal velocity integral gain (PX4 0.4; drag feed-forward carries the rest)"),
    Param("MPC_XY_INT_LIM", 2.5, 0.0, 10.0, "m/s^2", "horizontal velocity integrator limit (wind of ~5 m/s)"),
    Param("MPC_XY_VEL_D_ACC", 0.2, 0.0, 2.0, "-", "horizontal velocity derivative gain"),
    Param("MPC_Z_VEL_P_ACC", 4.0, 0.0, 15.0, "1/s", "vertical velocity error -> acceleration gain"),
    Param("MPC_Z_VEL_I_ACC", 1.0, 0.0, 10.0, "1/s^2", "vertical velocity integral gain (PX4 2.0)"),
    Param("MPC_Z_VEL_D_ACC", 0.0, 0.0, 2.0, "-", "vertical velocity derivative gain"),
    Param("MPC_DRAG_FF", 1.0, 0.0, 1.5, "-", "velocity feed-forward of the vehicle's drag model (0 off)"),
    Param("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "m/s", "horizontal velocity limit (setpoints above it are rejected)"),
    Param("MPC_XY_CRUISE", 5.0, 0.0, 20.0, "m/s", "horizontal speed of auto modes (RTL, hold re-positioning)"),
    Param("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "m/s", "climb rate limit"),
    Param("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "m/s", "descent rate limit"),
    Param("MPC_ACC_HOR_MAX", 5.0, 1.0, 15.0, "m/s^2", "horizontal acceleration limit"),
    Param("MPC_ACC_UP_MAX", 4.0, 1.0, 15.0, "m/s^2", "upward acceleration limit"),
    Param("MPC_ACC_DOWN_MAX", 3.0, 1.0, 15.0, "m/s^2", "downward acceleration limit"),
    Param("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "deg", "maximum tilt in flight"),
    Param("MPC_THR_HOVER", vehicle.HOVER_THROTTLE, 0.1, 0.8, "norm", "hover collective thrust"),
    Param("MPC_THR_MIN", 0.12, 0.05, 0.5, "norm", "minimum collective thrust in flight"),
    Param("MPC_THR_MAX", 1.0, 0.5, 1.0, "norm", "maximum collective thrust"),
    Param("MPC_TKO_SPEED", 1.5, 0.5, 5.0, "m/s", "takeoff climb rate"),
    Param("MPC_LAND_SPEED", 0.7, 0.2, 3.0, "m/s", "landing descent rate near the ground"),
    Param("MPC_LAND_ALT1", 10.0, 0.0, 122.0, "m", "above home: land descends at MPC_Z_VEL_MAX_DN"),
    Param("MPC_LAND_ALT2", 5.0, 0.0, 122.0, "m", "below it (above home): land descends at MPC_LAND_SPEED"),
    Param("MIS_TAKEOFF_ALT", 2.5, 0.5, 100.0, "m", "default takeoff altitude above home"),
    Param("MIS_YAWMODE", 1.0, 0.0, 1.0, "enum", "heading in a mission when an item gives none (yaw NaN): 0 keep "
          "it, 1 towards the waypoint (PX4's default; 2 and 3, towards or away from home, are refused)",
          values=(0.0, 1.0)),
    Param("POS_ABS_MAX_M", 10_000.0, 100.0, 100_000.0, "m", "absolute local position beyond which a setpoint is absurd"),
    # --- attitude / rate control (mc_att_control, mc_rate_control) ---
    Param("MC_ROLL_P", 6.5, 0.0, 12.0, "1/s", "roll attitude error -> rate gain"),
    Param("MC_PITCH_P", 6.5, 0.0, 12.0, "1/s", "pitch attitude error -> rate gain"),
    Param("MC_YAW_P", 2.8, 0.0, 5.0, "1/s", "yaw attitude error -> rate gain"),
    Param("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "roll rate limit"),
    Param("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "pitch rate limit"),
    Param("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s", "yaw rate limit"),
    Param("MC_RR_P", 25.0, 0.0, 100.0, "1/s", "roll rate error -> angular acceleration gain"),
    Param("MC_RR_I", 15.0, 0.0, 100.0, "1/s^2", "roll rate integral gain"),
    Param("MC_RR_D", 0.25, 0.0, 2.0, "-", "roll rate derivative gain"),
    Param("MC_YR_P", 8.0, 0.0, 50.0, "1/s", "yaw rate error -> angular acceleration gain"),
    Param("MC_YR_I", 1.0, 0.0, 50.0, "1/s^2", "yaw rate integral gain"),
    Param("MC_RATE_INT_LIM", 8.0, 0.0, 50.0, "rad/s^2", "rate integrator limit (angular acceleration)"),
    # --- estimator ---
    Param("EKF_ATT_KP", 0.3, 0.0, 10.0, "1/s", "attitude: accelerometer tilt correction gain"),
    Param("EKF_ATT_KI", 0.05, 0.0, 1.0, "1/s^2", "attitude: gyro bias correction gain"),
    Param("EKF_MAG_KP", 0.5, 0.0, 10.0, "1/s", "attitude: magnetometer heading correction gain"),
    Param("EKF_GPS_POS_K", 0.15, 0.0, 1.0, "-", "position correction per GPS fix (fraction of innovation)"),
    Param("EKF_GPS_Z_K", 0.02, 0.0, 1.0, "-", "vertical position correction per GPS fix (baro carries the altitude)"),
    Param("EKF_GPS_VEL_K", 0.25, 0.0, 1.0, "-", "velocity correction per GPS fix"),
    Param("EKF_GPS_HB_K", 0.2, 0.0, 1.0, "-", "GPS height bias learned per fix against the baro height (0: GPS "
          "height corrects the altitude as it is)"),
    Param("EKF_BARO_K", 0.02, 0.0, 1.0, "-", "vertical position correction per baro sample"),
    Param("EKF_CONV_S", 1.0, 0.0, 30.0, "s", "good GPS time before the estimator reports converged"),
    # --- commander / failsafes ---
    Param("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "s", "offboard setpoint loss timeout"),
    Param("COM_OBL_ACT", 1.0, 0.0, 2.0, "enum", "offboard loss action (PX4's values): 0 land, 1 hold, 2 return"),
    Param("COM_DL_LOSS_T", 10.0, 1.0, 300.0, "s", "data link (GCS heartbeat) loss timeout"),
    Param("NAV_DLL_ACT", 2.0, 0.0, 3.0, "enum", "data link loss action (PX4's values): 0 off, 1 hold, 2 return, 3 land"),
    Param("COM_DISARM_LAND", 2.0, 0.0, 20.0, "s", "auto-disarm this long after landing"),
    Param("COM_DISARM_PRFLT", 10.0, 0.0, 60.0, "s", "auto-disarm when armed on the ground without taking off"),
    Param("GF_MAX_XY_M", 100.0, 1.0, 10_000.0, "m", "geofence: |x|, |y| limit in the world frame"),
    Param("GF_MAX_ALT_M", 120.0, 1.0, 10_000.0, "m", "geofence: altitude ceiling above the world ground"),
    Param("GF_ACTION", 2.0, 0.0, 5.0, "enum", "geofence breach action (PX4's values): 0 none, 1 warning, 2 hold, "
          "3 return, 5 land (4, flight termination, is refused)", values=(0.0, 1.0, 2.0, 3.0, 5.0)),
    Param("RTL_RETURN_ALT", 30.0, 2.0, 120.0, "m", "return altitude above home (never descend to reach it)"),
    Param("RTL_DESCEND_ALT", 10.0, 1.0, 120.0, "m", "altitude above home at which RTL descends to land"),
    Param("NAV_ACC_RAD", 1.0, 0.1, 20.0, "m", "acceptance radius of auto waypoints"),
    Param("NAV_MC_ALT_RAD", 0.8, 0.05, 10.0, "m", "vertical acceptance radius of mission waypoints"),
    Param("LNDMC_Z_VEL_MAX", 0.25, 0.05, 2.0, "m/s", "land detector: vertical speed below which it may be landed"),
    Param("LNDMC_TRIG_T", 0.5, 0.1, 5.0, "s", "land detector: time the landed conditions must hold"),
    # --- battery ---
    Param("BAT_CAPACITY_WH", vehicle.BATTERY_CAPACITY_WH, 1.0, 10_000.0, "Wh", "usable battery energy"),
    Param("BAT_LOW_THR", 0.15, 0.05, 0.5, "norm", "remaining fraction: low -> return"),
    Param("BAT_CRIT_THR", 0.07, 0.01, 0.3, "norm", "remaining fraction: critical -> land"),
    Param("BAT_V_FULL", 16.8, 1.0, 60.0, "V", "pack voltage at full charge (4S)"),
    Param("BAT_V_EMPTY", 14.0, 1.0, 60.0, "V", "pack voltage at empty"),
    Param("BAT_AVIONICS_W", 5.0, 0.0, 100.0, "W", "constant avionics power draw"),
    Param("BAT_PROP_EFF", 0.55, 0.1, 1.0, "norm", "propulsion efficiency over ideal induced power"),
    Param("BAT_ROTOR_RAD_M", vehicle.ROTOR_RADIUS_M, 0.02, 1.0, "m", "rotor radius for the induced-power model"),
)

PARAMS: dict[str, Param] = {p.name: p for p in _TABLE}


class Params:
    """Parameter values: defaults from the table, overrides range-checked (``ValueError`` names the parameter)."""

    def __init__(self, **overrides: float):
        for p in _TABLE:
            setattr(self, p.name, float(p.default))
        for name, value in overrides.items():
            self.set(name, value)

    def set(self, name: str, value: float) -> None:
        p = PARAMS.get(name)
        if p is None:
            raise ValueError(f"unknown parameter {name!r}")
        value = float(value)
        if not math.isfinite(value) or not p.lo <= value <= p.hi:
            raise ValueError(f"{name}={value} outside [{p.lo}, {p.hi}] {p.unit}")
        if p.unit == "enum" and (value != int(value) or (p.values and value not in p.values)):
            raise ValueError(f"{name}={value:g} is not one of its values: {p.description}")
        setattr(self, name, value)

    def as_dict(self) -> dict[str, float]:
        return {p.name: getattr(self, p.name) for p in _TABLE}



# -- the parameters file: PX4 SITL keeps each instance's parameters (parameters.bson in its folder) over
#    restarts; here a JSON object {name: value} of the changed ones, loaded at start, saved on each change,
#    with FORMAT_KEY: FORMAT. A file without it (format 1) is from before the failsafe actions took PX4's
#    values: its GF_ACTION, COM_OBL_ACT and NAV_DLL_ACT are read with their old meaning (FORMAT_1_ENUMS).
FORMAT_KEY, FORMAT = "_format", 2
FORMAT_1_ENUMS = {  # old value -> the PX4 value of the same action
    "GF_ACTION": {0: 0.0, 1: 2.0, 2: 5.0, 3: 3.0},  # none, hold, land, return
    "COM_OBL_ACT": {1: 1.0, 2: 0.0, 3: 2.0},  # hold, land, return
    "NAV_DLL_ACT": {0: 0.0, 1: 1.0, 2: 3.0, 3: 2.0},  # none, hold, land, return
}


def load_file(path: str | Path, params: "Params") -> tuple[dict[str, float], list[str]]:
    """Set the parameters of a file into ``params`` (each range-checked by ``Params.set``); returns them, and
    the names it has that this version does not know (skipped: a parameter renamed or removed by an upgrade
    must not stop the vehicle from starting). ``ValueError`` names the file and what is wrong."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"parameters file {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"parameters file {path}: expected a JSON object of name: value")
    fmt = data.pop(FORMAT_KEY, 1)
    if fmt not in (1, FORMAT) or isinstance(fmt, bool):
        raise ValueError(f"parameters file {path}: {FORMAT_KEY} {fmt!r} is not 1 or {FORMAT}")
    if fmt == 1:
        for name, old in FORMAT_1_ENUMS.items():
            if name in data and data[name] in old and not isinstance(data[name], bool):
                data[name] = old[data[name]]
    values, unknown = {}, []
    for name, value in data.items():
        if name not in PARAMS:
            unknown.append(name)
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"parameters file {path}: {name}: expected a number, got {value!r}")
        try:
            params.set(name, value)
        except ValueError as exc:
            raise ValueError(f"parameters file {path}: {exc}") from exc
        values[name] = float(value)
    return values, unknown


def save_file(path: str | Path, values: dict[str, float]) -> None:
    """Write ``values`` (and the format), atomically."""
    write_json_atomic(path, {FORMAT_KEY: FORMAT, **values}, sort_keys=True)


def write_json_atomic(path: str | Path, data, **dumps_kw) -> None:
    """``data`` as JSON at ``path`` (folders made), atomically: a crash leaves the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(json.dumps(data, indent=1, **dumps_kw) + "\n")
        f.flush()
        os.fsync(f.fileno())  # on disk before it replaces the old file
    os.replace(tmp, path)

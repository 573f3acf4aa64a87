"""Waypoint follower: local NED position -> NED velocity setpoint and yaw (pure, no clock).

Frames: each vehicle's PX4-style local NED frame has its origin at that vehicle's start position
(where its EKF was initialised); scenario waypoints are world ENU, so a world point ``w`` seen from a
vehicle that started at ``s`` is ``(w_y - s_y, w_x - s_x, -(w_z - s_z))`` in its local NED.

Guidance is carrot chasing along the leg from the previous waypoint to the current one (so the
vehicle stays in the street instead of cutting across), with a speed that is the cruise speed far
from the waypoint and ``sqrt(2 a d)`` near it (slow-down), and separate climb/descent limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

Vec3 = tuple[float, float, float]

#: Deceleration used for the slow-down profile near each waypoint (m/s^2).
APPROACH_DECEL_MPS2 = 1.5
#: Carrot distance ahead of the closest point on the leg (m).
LOOKAHEAD_M = 6.0
#: Vertical speed limits (m/s), below PX4's MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN defaults.
MAX_CLIMB_MPS = 2.5
MAX_DESCENT_MPS = 1.5
#: Hard horizontal speed ceiling whatever the scenario asks (m/s): PX4's MPC_XY_VEL_MAX default,
#: above which the autopilot rejects setpoints.
MAX_SPEED_MPS = 12.0
#: Horizontal command speed below which the yaw setpoint is held rather than turned to the track.
YAW_HOLD_SPEED_MPS = 0.5
#: Gain of the hold-position loop once every waypoint is reached (1/s).
HOLD_GAIN_PER_S = 0.8


def enu_to_local_ned(p_enu_m: Sequence[float], start_enu_m: Sequence[float]) -> Vec3:
    """A world ENU point in the local NED frame of a vehicle that started at ``start_enu_m``."""
    return (float(p_enu_m[1] - start_enu_m[1]), float(p_enu_m[0] - start_enu_m[0]),
            float(-(p_enu_m[2] - start_enu_m[2])))


def local_ned_to_enu(p_ned_m: Sequence[float], start_enu_m: Sequence[float]) -> Vec3:
    """Inverse of ``enu_to_local_ned``."""
    return (float(start_enu_m[0] + p_ned_m[1]), float(start_enu_m[1] + p_ned_m[0]),
            float(start_enu_m[2] - p_ned_m[2]))


def _sub(a: Sequence[float], b: Sequence[float]) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _norm(a: Sequence[float]) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def limit_velocity(v: Sequence[float], speed_mps: float, max_climb_mps: float = MAX_CLIMB_MPS,
                   max_descent_mps: float = MAX_DESCENT_MPS) -> Vec3:
    """Scale ``v`` (NED) down, keeping its direction, so |v| <= speed and vz is within the limits."""
    scale = 1.0
    n = _norm(v)
    if n > speed_mps > 0:
        scale = speed_mps / n
    vz = v[2] * scale
    if vz < -max_climb_mps:  # NED: negative z is up
        scale *= max_climb_mps / -vz
    elif vz > max_descent_mps:
        scale *= max_descent_mps / vz
    return (v[0] * scale, v[1] * scale, v[2] * scale)


@dataclass(frozen=True)
class FollowerCommand:
    vel_ned_mps: Vec3
    yaw_rad: float
    waypoint_index: int  # next waypoint to reach (== count once all are reached)
    finished: bool  # every waypoint reached: the command holds the last one


class WaypointFollower:
    """Follows ``waypoints_ned_m`` (local NED) in order; one ``update`` per position estimate."""

    def __init__(self, waypoints_ned_m: Sequence[Sequence[float]], speed_mps: float, acceptance_radius_m: float,
                 yaw_rad: float = 0.0, start_ned_m: Sequence[float] | None = None):
        if not waypoints_ned_m:
            raise ValueError("waypoints_ned_m: at least one waypoint is needed")
        if not speed_mps > 0:
            raise ValueError(f"speed_mps: {speed_mps} must be > 0")
        if acceptance_radius_m <= 0:
            raise ValueError(f"acceptance_radius_m: {acceptance_radius_m} must be > 0")
        self.waypoints: list[Vec3] = [tuple(float(c) for c in w) for w in waypoints_ned_m]  # type: ignore[misc]
        self.speed_mps = min(float(speed_mps), MAX_SPEED_MPS)
        self.acceptance_radius_m = float(acceptance_radius_m)
        self.index = 0
        self.yaw_rad = float(yaw_rad)
        self._leg_start: Vec3 | None = tuple(float(c) for c in start_ned_m) if start_ned_m else None  # type: ignore

    @property
    def count(self) -> int:
        return len(self.waypoints)

    @property
    def finished(self) -> bool:
        return self.index >= len(self.waypoints)

    def update(self, pos_ned_m: Sequence[float]) -> FollowerCommand:
        pos = (float(pos_ned_m[0]), float(pos_ned_m[1]), float(pos_ned_m[2]))
        if self._leg_start is None:
            self._leg_start = pos
        while self.index < len(self.waypoints) and _norm(_sub(self.waypoints[self.index], pos)) <= self.acceptance_radius_m:
            self._leg_start = self.waypoints[self.index]
            self.index += 1
        if self.finished:
            err = _sub(self.waypoints[-1], pos)
            v = limit_velocity(tuple(HOLD_GAIN_PER_S * c for c in err), self.speed_mps)
            return FollowerCommand(v, self.yaw_rad, self.index, True)
        target = self.waypoints[self.index]
        dist = _norm(_sub(target, pos))
        speed = min(self.speed_mps, math.sqrt(2.0 * APPROACH_DECEL_MPS2 * dist))
        aim = self._carrot(pos, self._leg_start, target)
        d = _sub(aim, pos)
        n = _norm(d)
        v = (0.0, 0.0, 0.0) if n < 1e-9 else tuple(c / n * speed for c in d)
        v = limit_velocity(v, self.speed_mps)
        if math.hypot(v[0], v[1]) >= YAW_HOLD_SPEED_MPS:
            self.yaw_rad = math.atan2(v[1], v[0])  # NED: yaw 0 = north, +pi/2 = east
        return FollowerCommand(v, self.yaw_rad, self.index, False)

    @staticmethod
    def _carrot(pos: Vec3, a: Vec3, b: Vec3) -> Vec3:
        """The point LOOKAHEAD_M beyond ``pos``'s projection on segment a->b (clamped to b)."""
        ab = _sub(b, a)
        length = _norm(ab)
        if length < 1e-6:
            return b
        u = tuple(c / length for c in ab)
        s = sum((pos[i] - a[i]) * u[i] for i in range(3))
        s = min(max(s, 0.0) + LOOKAHEAD_M, length)
        return (a[0] + u[0] * s, a[1] + u[1] * s, a[2] + u[2] * s)

"""The ``Controller`` protocol (observations of every vehicle -> per-vehicle velocity setpoints).

The mission state machine (``mission.py``) owns the MAVLink life cycle (OFFBOARD, arming, take-off,
landing); a controller only decides how vehicles fly between take-off and landing. The scripted
waypoint follower implements it now; a learned policy implements the same two methods later.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Collection, Mapping, Protocol

from services.common.scenario import Scenario
from services.policy.follower import FollowerCommand, Vec3, WaypointFollower, enu_to_local_ned, local_ned_to_enu


@dataclass(frozen=True)
class VehicleObservation:
    """What the controller knows of one vehicle (from its own autopilot's telemetry)."""

    uav_id: int
    t_s: float  # the vehicle's telemetry time (time_boot_ms / 1000): sim time
    pos_ned_m: Vec3  # local NED, origin at the vehicle's start position
    vel_ned_mps: Vec3
    start_enu_m: Vec3  # world ENU start position (from the scenario)

    @property
    def pos_enu_m(self) -> Vec3:
        """Position in the shared world frame (lets a controller compare vehicles)."""
        return local_ned_to_enu(self.pos_ned_m, self.start_enu_m)


#: A controller's command for one vehicle (same fields as the follower's output).
VelocityCommand = FollowerCommand


class Controller(Protocol):
    """Flies vehicles along their routes. Pure: no clock, no middleware."""

    def waypoint_count(self, uav_id: int) -> int:
        """How many waypoints the vehicle's route has (progress reporting)."""
        ...

    def act(self, observations: Mapping[int, VehicleObservation], uav_ids: Collection[int]) -> dict[int, VelocityCommand]:
        """Commands for ``uav_ids`` given the latest observation of every vehicle.

        ``finished=True`` in a command means the vehicle has completed its route (the mission then lands it).
        """
        ...


class ScriptedController:
    """One waypoint follower per drone, waypoints converted from world ENU to each drone's local NED."""

    def __init__(self, scenario: Scenario):
        self.followers: dict[int, WaypointFollower] = {}
        for i, d in enumerate(scenario.drones):
            wps = [enu_to_local_ned(w, d.start_enu_m) for w in d.waypoints_enu_m]
            self.followers[i] = WaypointFollower(wps, d.speed_mps, d.acceptance_radius_m)

    def waypoint_count(self, uav_id: int) -> int:
        return self.followers[uav_id].count

    def act(self, observations: Mapping[int, VehicleObservation], uav_ids: Collection[int]) -> dict[int, VelocityCommand]:
        return {i: self.followers[i].update(observations[i].pos_ned_m) for i in uav_ids}

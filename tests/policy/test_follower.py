"""Waypoint follower and scripted controller, driven in a small kinematic sim (no middleware)."""

import math

import pytest

from services.common.scenario import load_scenario, parse_scenario
from services.policy import follower as F
from services.policy.controller import ScriptedController, VehicleObservation
from services.policy.follower import WaypointFollower, enu_to_local_ned, local_ned_to_enu


def simulate(fol: WaypointFollower, pos, dt=0.02, t_max=300.0, tau=0.3, disturbance=(0.0, 0.0, 0.0)):
    """Point mass whose velocity follows the command with a first-order lag; returns the trace."""
    pos, vel = list(pos), [0.0, 0.0, 0.0]
    trace = []
    t = 0.0
    while t < t_max:
        cmd = fol.update(pos)
        trace.append((t, tuple(pos), cmd))
        if cmd.finished and math.dist(pos, fol.waypoints[-1]) < 0.3:
            break
        for i in range(3):
            vel[i] += (cmd.vel_ned_mps[i] - vel[i]) * min(1.0, dt / tau)
            pos[i] += (vel[i] + disturbance[i]) * dt
        t += dt
    return trace


def test_enu_to_local_ned_with_non_zero_start():
    # given a vehicle that started at world ENU (3, -4, 1)
    start = (3.0, -4.0, 1.0)
    # when a world waypoint 10 m east, 20 m north of the origin and 15 m up is converted
    ned = enu_to_local_ned((10.0, 20.0, 15.0), start)
    # then north = y - s_y, east = x - s_x, down = -(z - s_z)
    assert ned == (24.0, 7.0, -14.0)
    assert local_ned_to_enu(ned, start) == (10.0, 20.0, 15.0)


def test_converges_through_every_waypoint_in_order():
    wps = [(0.0, 0.0, -10.0), (30.0, 0.0, -10.0), (30.0, 25.0, -15.0), (0.0, 25.0, -12.0)]
    fol = WaypointFollower(wps, speed_mps=5.0, acceptance_radius_m=2.0)
    trace = simulate(fol, (0.0, 0.0, 0.0))
    assert fol.finished and fol.index == len(wps)
    # every waypoint was passed within the acceptance radius, in order
    reached_at = []
    for k, w in enumerate(wps):
        times = [t for t, p, c in trace if math.dist(p, w) <= 2.0 + 0.15]
        assert times, f"waypoint {k} never reached"
        reached_at.append(times[0])
    assert reached_at == sorted(reached_at)
    assert math.dist(trace[-1][1], wps[-1]) < 0.3  # then holds the last one


@pytest.mark.parametrize("speed", [1.0, 5.0, 12.0])
def test_respects_speed_and_vertical_limits(speed):
    wps = [(0.0, 0.0, -30.0), (80.0, 40.0, -10.0), (0.0, 0.0, -2.0)]
    fol = WaypointFollower(wps, speed_mps=speed, acceptance_radius_m=2.0)
    trace = simulate(fol, (0.0, 0.0, 0.0), t_max=400)
    assert fol.finished
    for _, _, c in trace:
        v = c.vel_ned_mps
        assert math.sqrt(sum(x * x for x in v)) <= speed + 1e-9
        assert -F.MAX_CLIMB_MPS - 1e-9 <= v[2] <= F.MAX_DESCENT_MPS + 1e-9


def test_acceptance_radius_decides_when_a_waypoint_is_reached():
    wps = [(10.0, 0.0, -5.0), (20.0, 0.0, -5.0)]
    fol = WaypointFollower(wps, speed_mps=5.0, acceptance_radius_m=3.0)
    assert fol.update((6.9, 0.0, -5.0)).waypoint_index == 0  # 3.1 m away: not yet
    assert fol.update((7.1, 0.0, -5.0)).waypoint_index == 1  # 2.9 m away: reached
    assert fol.update((17.5, 0.0, -5.0)).finished  # 2.5 m from the last one: route finished


def test_slows_down_near_the_waypoint():
    fol = WaypointFollower([(100.0, 0.0, -10.0)], speed_mps=8.0, acceptance_radius_m=1.0,
                           start_ned_m=(0.0, 0.0, -10.0))
    far = fol.update((0.0, 0.0, -10.0))
    near = fol.update((98.0, 0.0, -10.0))
    speed = lambda c: math.sqrt(sum(x * x for x in c.vel_ned_mps))  # noqa: E731
    assert speed(far) == pytest.approx(8.0)
    assert speed(near) == pytest.approx(math.sqrt(2 * F.APPROACH_DECEL_MPS2 * 2.0))
    assert speed(near) < 3.0


def test_yaw_faces_the_direction_of_travel_ned():
    fol = WaypointFollower([(0.0, 50.0, -10.0)], 5.0, 2.0, start_ned_m=(0.0, 0.0, -10.0))
    c = fol.update((0.0, 0.0, -10.0))
    assert c.yaw_rad == pytest.approx(math.pi / 2)  # flying east: yaw +90 deg in NED
    fol = WaypointFollower([(-50.0, 0.0, -10.0)], 5.0, 2.0, start_ned_m=(0.0, 0.0, -10.0))
    assert abs(fol.update((0.0, 0.0, -10.0)).yaw_rad) == pytest.approx(math.pi)  # south


def test_stays_near_the_leg_in_a_crosswind():
    # a 60 m leg north with 2 m/s of unmodelled east drift: the carrot pulls it back to the line
    fol = WaypointFollower([(0.0, 0.0, -10.0), (60.0, 0.0, -10.0)], 5.0, 2.0)
    trace = simulate(fol, (0.0, 0.0, -10.0), disturbance=(0.0, 2.0, 0.0))
    assert fol.finished
    assert max(abs(p[1]) for _, p, _ in trace) < 4.0  # inside a 20 m street


def test_bad_parameters_name_the_field():
    with pytest.raises(ValueError, match="waypoints_ned_m"):
        WaypointFollower([], 5.0, 2.0)
    with pytest.raises(ValueError, match="speed_mps"):
        WaypointFollower([(1.0, 0.0, 0.0)], 0.0, 2.0)
    with pytest.raises(ValueError, match="acceptance_radius_m"):
        WaypointFollower([(1.0, 0.0, 0.0)], 5.0, 0.0)


def test_scripted_controller_flies_world_waypoints_from_a_non_zero_start():
    sc = parse_scenario({"name": "t", "drones": [
        {"start_enu_m": [40.0, -20.0, 0.0], "waypoints_enu_m": [[40.0, -20.0, 10.0], [10.0, 5.0, 10.0]],
         "speed_mps": 4.0},
        {"start_enu_m": [-30.0, 30.0, 0.0], "waypoints_enu_m": [[-30.0, 0.0, 15.0]]}]})
    ctl = ScriptedController(sc)
    assert [ctl.waypoint_count(i) for i in (0, 1)] == [2, 1]
    pos = {0: [0.0, 0.0, 0.0], 1: [0.0, 0.0, 0.0]}  # local NED: each starts at its own origin
    done = {0: False, 1: False}
    for _ in range(5000):
        obs = {i: VehicleObservation(i, 0.0, tuple(p), (0.0, 0.0, 0.0), sc.drones[i].start_enu_m)
               for i, p in pos.items()}
        cmds = ctl.act(obs, [0, 1])
        for i, c in cmds.items():
            done[i] = c.finished
            for k in range(3):
                pos[i][k] += c.vel_ned_mps[k] * 0.02
        if all(done.values()):
            break
    assert all(done.values())
    for i in (0, 1):
        world = local_ned_to_enu(pos[i], sc.drones[i].start_enu_m)
        assert math.dist(world, sc.drones[i].waypoints_enu_m[-1]) <= sc.drones[i].acceptance_radius_m


def test_demo_scenario_routes_fit_the_brief():
    sc = load_scenario("demo")
    assert len(sc.drones) == 3 and sc.clock == "realtime" and sc.wind_mps == 2.5
    for d in sc.drones:
        pts = [d.start_enu_m, *d.waypoints_enu_m, (*d.waypoints_enu_m[-1][:2], 0.0)]
        length = sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))
        assert 150 <= length <= 300
        assert all(12 <= w[2] <= 20 for w in d.waypoints_enu_m)

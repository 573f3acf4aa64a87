"""MAV_CMD_DO_REPOSITION (QGroundControl's "Go to location", MAVSDK's goto_location) and COMMAND_INT."""

from __future__ import annotations

import math

import pytest

from services.autopilot.commander import Result, State
from services.common import mavlink as mavdefs
from services.common.mavlink import mavlink
from tests.autopilot.test_fence import circle, origin_of
from tests.autopilot.test_flight import airborne
from tests.autopilot.test_mission import FlyingRig, _types, converged

FLAG_MODE = mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE


def test_given_flying_when_repositioned_then_it_flies_there_at_the_speed_asked_and_holds_with_the_heading():
    lp = airborne()
    speeds = []
    lp.hooks.append(lambda l: speeds.append(math.hypot(l.quad.vel[0], l.quad.vel[1])))
    res = lp.ap.reposition((20.0, 10.0, -15.0), yaw=math.radians(90.0), speed_mps=3.0)
    assert res == (Result.ACCEPTED, "")
    assert lp.ap.cmd.state is State.HOLD
    lp.run(20.0)
    assert math.dist(lp.quad.pos, (20.0, 10.0, -15.0)) < 0.7
    assert max(speeds) < 3.0 + 0.6 and max(speeds) > 2.5  # the speed it was asked for, not the cruise speed
    assert abs(math.remainder(lp.ap.est.yaw - math.radians(90.0), 2 * math.pi)) < math.radians(5)
    assert lp.ap.cmd.state is State.HOLD


def test_given_nan_components_then_those_stay_where_the_vehicle_is():
    lp = airborne()
    n, e, d = lp.ap.est.pos
    assert lp.ap.reposition((math.nan, math.nan, d - 5.0))[0] is Result.ACCEPTED  # 5 m up, here
    lp.run(8.0)
    assert abs(lp.quad.pos[0] - n) < 0.5 and abs(lp.quad.pos[1] - e) < 0.5 and abs(lp.quad.pos[2] - (d - 5.0)) < 0.5


def test_reposition_is_denied_on_the_ground_outside_the_fence_and_without_the_mode_flag_unless_holding():
    lp = converged()
    res, why = lp.ap.reposition((5.0, 0.0, -5.0))
    assert res is Result.DENIED and "not flying" in why
    lp = airborne()
    res, why = lp.ap.reposition((0.0, 150.0, -10.0))  # beyond the world's 100 m box
    assert res is Result.DENIED and "geofence" in why
    lp.ap.set_fence([circle(0, 30.0, 0.0, 8.0, origin=origin_of(lp))])
    res, why = lp.ap.reposition((30.0, 2.0, -10.0))  # inside an uploaded no-fly circle
    assert res is Result.DENIED and "geofence" in why
    assert lp.ap.cmd.state is State.HOLD
    assert lp.ap.reposition((5.0, 0.0, -10.0), change_mode=False)[0] is Result.ACCEPTED  # holding: moves the point
    assert lp.ap.do_land()[0] is Result.ACCEPTED
    res, why = lp.ap.reposition((5.0, 0.0, -10.0), change_mode=False)
    assert res is Result.DENIED and "not holding" in why


def _flying_rig() -> FlyingRig:
    rig = FlyingRig()
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == 0
    assert rig.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result == 0
    rig.run(10.0)
    assert rig.ap.cmd.state is State.HOLD
    return rig


def _command_int(rig, command, frame, x, y, z, p1=0.0, p2=0.0, p4=math.nan):
    out = rig.send(mavlink.MAVLink_command_int_message(1, 1, frame, command, 0, 0, p1, p2, 0.0, p4, x, y, z))
    acks = _types(out, "COMMAND_ACK")
    assert [a.command for a in acks] == [command]
    return acks[0], out


def test_given_command_int_reposition_in_a_relative_frame_then_the_vehicle_goes_there_and_reports_auto_loiter():
    rig = _flying_rig()
    e = rig.ap.est
    lat, lon = mavdefs.gps_from_ned(15.0, -5.0, e.origin_lat_deg, e.origin_lon_deg)
    ack, _ = _command_int(rig, mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                          int(round(lat * 1e7)), int(round(lon * 1e7)), 8.0, p1=-1.0, p2=FLAG_MODE)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    rig.tele.clear()
    rig.run(15.0)
    want = (15.0, -5.0, rig.ap.home[2] - 8.0)
    assert math.dist(rig.lp.quad.pos, want) < 0.7, rig.lp.quad.pos
    hb = rig.telemetry("HEARTBEAT")[-1]
    assert mavdefs.px4_mode_parts(hb.custom_mode) == (mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_LOITER)


def test_given_command_long_reposition_then_its_altitude_is_amsl_and_bad_frames_or_positions_are_refused():
    rig = _flying_rig()
    e = rig.ap.est
    lat, lon = mavdefs.gps_from_ned(-10.0, 5.0, e.origin_lat_deg, e.origin_lon_deg)
    amsl = e.origin_alt_m + 12.0  # 12 m above the estimator's origin
    ack = rig.command(mavlink.MAV_CMD_DO_REPOSITION, -1.0, FLAG_MODE, 0.0, math.nan, lat, lon, amsl)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    rig.run(15.0)
    assert math.dist(rig.lp.quad.pos, (-10.0, 5.0, -12.0)) < 0.7
    ack, out = _command_int(rig, mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_LOCAL_NED, 0, 0, 5.0, p2=FLAG_MODE)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    assert any("frame" in s.text for s in _types(out, "STATUSTEXT"))
    ack = rig.command(mavlink.MAV_CMD_DO_REPOSITION, -1.0, FLAG_MODE, 0.0, math.nan, 95.0, lon, amsl)
    assert ack.result == mavlink.MAV_RESULT_DENIED


def test_given_other_commands_as_command_int_then_they_act_as_command_long():
    rig = _flying_rig()
    ack, _ = _command_int(rig, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_FRAME_GLOBAL_INT, 0, 0, 0.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and rig.ap.cmd.state is State.LAND
    ack, _ = _command_int(rig, 31999, mavlink.MAV_FRAME_GLOBAL_INT, 0, 0, 0.0)  # not a command we know
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    out = rig.send(mavlink.MAVLink_command_int_message(7, 1, 0, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    assert _types(out, "COMMAND_ACK") == []  # for another system: ignored


@pytest.mark.parametrize("speed", [-1.0, 0.0, math.nan])
def test_a_default_speed_is_the_cruise_speed(speed):
    lp = airborne()
    assert lp.ap.reposition((10.0, 0.0, -10.0), speed_mps=speed)[0] is Result.ACCEPTED
    assert lp.ap.ctl.pos_ctl.vel_max_xy == lp.ap.p.MPC_XY_CRUISE


# -- SET_POSITION_TARGET_GLOBAL_INT (MAVSDK's offboard set_position_global) --------------------------
POS_ONLY = 0b110111111000


def _global_sp(rig, frame, north, east, alt, type_mask=POS_ONLY, yaw=0.0):
    e = rig.ap.est
    lat, lon = mavdefs.gps_from_ned(north, east, e.origin_lat_deg, e.origin_lon_deg)
    return rig.send(mavlink.MAVLink_set_position_target_global_int_message(
        0, 1, 1, frame, type_mask, int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0, 0, 0, 0, 0, 0, yaw, 0))


def test_given_global_position_setpoints_in_offboard_then_the_vehicle_flies_to_them():
    rig = _flying_rig()
    home_up = -rig.ap.home[2]
    out = _global_sp(rig, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 8.0, -4.0, 7.0)
    echo = _types(out, "POSITION_TARGET_LOCAL_NED")
    assert len(echo) == 1 and echo[0].x == pytest.approx(8.0, abs=0.05) and echo[0].z == pytest.approx(-(home_up + 7.0), abs=0.05)
    ack = rig.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mavdefs.PX4_MAIN_OFFBOARD)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    for _ in range(40):  # a 4 Hz stream for 10 s
        _global_sp(rig, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 8.0, -4.0, 7.0)
        rig.run(0.25)
    assert rig.ap.cmd.state is State.OFFBOARD
    assert math.dist(rig.lp.quad.pos, (8.0, -4.0, rig.ap.home[2] - 7.0)) < 0.6
    amsl = rig.ap.est.origin_alt_m + 9.0  # GLOBAL_INT: altitude AMSL
    for _ in range(40):
        _global_sp(rig, mavlink.MAV_FRAME_GLOBAL_INT, 0.0, 0.0, amsl)
        rig.run(0.25)
    assert math.dist(rig.lp.quad.pos, (0.0, 0.0, -9.0)) < 0.6


@pytest.mark.parametrize("frame, mask, words", [
    (mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, POS_ONLY, "frame 11"),
    (mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY, "frame 1"),
    (mavlink.MAV_FRAME_GLOBAL_INT, (POS_ONLY & ~0b111000000) | 512, "force"),  # with accelerations
    (mavlink.MAV_FRAME_GLOBAL_INT, POS_ONLY | 1, "together"),  # longitude without latitude
])
def test_given_a_bad_global_setpoint_then_rejected_with_the_reason_and_not_applied(frame, mask, words):
    rig = _flying_rig()
    before = rig.ap.offboard_sp
    out = _global_sp(rig, frame, 5.0, 0.0, 10.0, type_mask=mask)
    assert rig.ap.offboard_sp is before and _types(out, "POSITION_TARGET_LOCAL_NED") == []
    assert any(words in s.text for s in _types(out, "STATUSTEXT"))


# -- what stops or changes a reposition in progress -------------------------------------------------
def _going_north(far=60.0):
    lp = airborne()
    assert lp.ap.reposition((far, 0.0, -10.0), speed_mps=8.0)[0] is Result.ACCEPTED
    lp.run(4.0)
    assert 10.0 < lp.ap.est.pos[0] < far - 10.0 and lp.ap.est.vel[0] > 5.0
    return lp


def test_given_a_reposition_in_progress_when_e_stop_hover_then_it_brakes_and_holds_there():
    lp = _going_north()
    at = lp.ap.est.pos[0]
    assert lp.ap.estop("hover")[0] is Result.ACCEPTED
    lp.run(6.0)
    assert lp.ap.cmd.state is State.HOLD
    assert at < lp.quad.pos[0] < at + 14.0  # the braking distance from 8 m/s (~11 m), not the 60 m target


def test_given_a_reposition_in_progress_when_its_path_meets_a_no_fly_circle_then_the_failsafe_stops_it_outside():
    lp = airborne()
    lp.ap.set_fence([circle(0, 35.0, 0.0, 6.0, origin=origin_of(lp))])
    assert lp.ap.reposition((60.0, 0.0, -10.0), speed_mps=6.0)[0] is Result.ACCEPTED  # target beyond the circle
    lp.run(20.0)
    assert any("geofence" in t and "exclusion circle" in t for _, t in lp.ap.cmd.events)
    assert lp.quad.pos[0] < 35.0 - 6.0 + 1.0  # stopped at the circle's edge, not flown through it


def test_given_a_pause_with_every_component_nan_then_it_holds_at_the_braking_point_not_flying_back():
    lp = _going_north()
    at = lp.ap.est.pos[0]
    assert lp.ap.reposition((math.nan, math.nan, math.nan))[0] is Result.ACCEPTED
    lp.run(6.0)
    assert lp.quad.pos[0] > at + 2.0  # ahead of where the pause came (a hold "here" would fly back)
    assert abs(lp.quad.vel[0]) < 0.3


def test_given_an_altitude_only_reposition_during_a_goto_then_the_goto_goes_on_at_the_new_altitude():
    lp = _going_north(far=50.0)
    assert lp.ap.reposition((math.nan, math.nan, -14.0))[0] is Result.ACCEPTED
    lp.run(12.0)
    assert math.dist(lp.quad.pos, (50.0, 0.0, -14.0)) < 0.8
    assert lp.ap.ctl.pos_ctl.vel_max_xy == 8.0  # the speed of the reposition being flown


def test_a_target_below_the_ground_is_denied():
    lp = airborne()
    res, why = lp.ap.reposition((5.0, 0.0, lp.ap.home[2] + 60.0))
    assert res is Result.DENIED and "below the ground" in why


def test_over_mavlink_yaw_is_radians_non_finite_values_are_not_given_and_unknown_flags_unsupported():
    rig = _flying_rig()
    e = rig.ap.est
    lat, lon = mavdefs.gps_from_ned(4.0, 0.0, e.origin_lat_deg, e.origin_lon_deg)
    amsl = e.origin_alt_m + 6.0
    ack = rig.command(mavlink.MAV_CMD_DO_REPOSITION, -1.0, FLAG_MODE, 0.0, math.pi / 2, lat, lon, amsl)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and rig.ap._hold_yaw == pytest.approx(math.pi / 2)
    for p2, p4, p7 in ((FLAG_MODE, math.inf, amsl), (FLAG_MODE, 0.0, -math.inf), (math.inf, 0.0, amsl)):
        ack = rig.command(mavlink.MAV_CMD_DO_REPOSITION, -1.0, p2, 0.0, p4, lat, lon, p7)
        assert ack.result in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_UNSUPPORTED)
    assert all(math.isfinite(v) for v in rig.ap._hold_pos) and math.isfinite(rig.ap._hold_yaw)
    ack = rig.command(mavlink.MAV_CMD_DO_REPOSITION, -1.0, 6.0, 0.0, 0.0, lat, lon, amsl)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    rig.run(8.0)
    assert math.dist(rig.lp.quad.pos, (4.0, 0.0, -6.0)) < 0.7  # still flying, to the last good target


def test_given_a_hold_point_short_of_a_no_fly_circle_when_the_braking_point_breaches_it_then_it_settles_there():
    """At 8 m/s the braking point crosses the circle's edge before the vehicle reaches its hold point 2 m
    short of it: the breach must not move the hold point past the edge (again and again)."""
    lp = airborne()
    lp.ap.set_fence([circle(0, 40.0, 0.0, 6.0, origin=origin_of(lp))])  # edge at n = 34
    assert lp.ap.reposition((32.0, 0.0, -10.0), speed_mps=8.0)[0] is Result.ACCEPTED
    lp.run(25.0)
    assert abs(lp.quad.pos[0] - 32.0) < 0.7 and lp.ap.health.inside_geofence
    lp.ap.cmd.events.clear()
    lp.run(10.0)
    assert lp.ap.cmd.state is State.HOLD and not any("geofence" in t for _, t in lp.ap.cmd.events)


def test_a_heading_only_reposition_turns_where_the_vehicle_holds():
    lp = airborne()
    assert lp.ap.reposition((10.0, 0.0, -10.0))[0] is Result.ACCEPTED
    lp.run(8.0)
    assert lp.ap.reposition((math.nan, math.nan, math.nan), yaw=math.radians(45.0))[0] is Result.ACCEPTED
    assert lp.ap._hold_pos == (10.0, 0.0, -10.0)
    lp.run(5.0)
    assert abs(math.remainder(lp.ap.est.yaw - math.radians(45.0), 2 * math.pi)) < math.radians(5)


def test_do_change_speed_sets_the_speed_of_a_reposition_in_progress_and_refuses_bad_values():
    rig = _flying_rig()
    cs = mavlink.MAV_CMD_DO_CHANGE_SPEED
    e = rig.ap.est
    lat, lon = mavdefs.gps_from_ned(40.0, 0.0, e.origin_lat_deg, e.origin_lon_deg)
    ack, _ = _command_int(rig, mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                          int(round(lat * 1e7)), int(round(lon * 1e7)), 5.0, p1=-1.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.command(cs, 1.0, 2.0, -1.0).result == mavlink.MAV_RESULT_ACCEPTED  # ground speed 2 m/s
    speeds = []
    rig.lp.hooks.append(lambda l: speeds.append(math.hypot(*l.quad.vel[:2])))
    rig.run(6.0)
    assert 1.5 < max(speeds[-500:]) < 2.0 + 0.4  # not the 5 m/s cruise speed
    assert rig.command(cs, 1.0, -1.0).result == mavlink.MAV_RESULT_ACCEPTED  # -1: unchanged
    assert rig.ap.ctl.pos_ctl.vel_max_xy == 2.0
    for params, want in (((1.0, 0.0), mavlink.MAV_RESULT_DENIED), ((1.0, math.nan), mavlink.MAV_RESULT_DENIED),
                         ((2.0, 1.0), mavlink.MAV_RESULT_UNSUPPORTED)):  # climb speed
        assert rig.command(cs, *params).result == want, params
    assert rig.ap.ctl.pos_ctl.vel_max_xy == 2.0

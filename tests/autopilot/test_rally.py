"""Rally points: item checks, the MAVLink protocol, and RTL to the closest safe point in closed loop."""

from __future__ import annotations

import math

import pytest

from services.autopilot import rally
from services.autopilot.commander import Result, State
from services.autopilot.control import Setpoint
from services.common.mavlink import mavlink
from services.common.plan import MissionItem
from tests.autopilot.test_flight import airborne, stream
from tests.autopilot.test_mission import REL, _types, item_at, key, upload

RALLY = mavlink.MAV_MISSION_TYPE_RALLY


def point(lp_or_ap, seq: int, north: float, east: float, alt_rel: float = 0.0) -> MissionItem:
    it = item_at(lp_or_ap, seq, north, east, alt_rel)
    return MissionItem(**{**it.__dict__, "command": rally.CMD_RALLY_POINT})


GOOD = MissionItem(seq=0, frame=REL, command=rally.CMD_RALLY_POINT, x=473_977_420, y=85_455_940, z=0.0)


@pytest.mark.parametrize("change, code, words", [
    ({"seq": 2}, mavlink.MAV_MISSION_INVALID_SEQUENCE, "expected"),
    ({"command": 16}, mavlink.MAV_MISSION_UNSUPPORTED, "not a rally point"),
    ({"frame": 1}, mavlink.MAV_MISSION_UNSUPPORTED_FRAME, "frame 1"),
    ({"x": 0, "y": 0}, mavlink.MAV_MISSION_INVALID_PARAM5_X, "latitude"),
    ({"y": -1_900_000_000}, mavlink.MAV_MISSION_INVALID_PARAM6_Y, "longitude"),
    ({"z": math.nan}, mavlink.MAV_MISSION_INVALID_PARAM7, "altitude"),
    ({"z": 500.0}, mavlink.MAV_MISSION_INVALID_PARAM7, "altitude"),
])
def test_given_a_bad_rally_point_when_checked_then_its_mission_result_and_reason(change, code, words):
    assert rally.check_item(GOOD, 0, 120.0) is None
    res = rally.check_item(MissionItem(**{**GOOD.__dict__, **change}), 0, 120.0)
    assert res is not None and res[0] == code and words in res[1]


def test_closest_is_home_unless_a_rally_point_is_nearer_and_ties_go_home():
    home = (0.0, 0.0, 0.0)
    pts = [(50.0, 0.0, -3.0), (0.0, 20.0, 0.0)]
    assert rally.closest((45.0, 0.0), home, pts) == (0, pts[0])
    assert rally.closest((0.0, 15.0), home, pts) == (1, pts[1])
    assert rally.closest((2.0, 2.0), home, pts) == (-1, home)
    assert rally.closest((0.0, 10.0), home, [(0.0, 20.0, 0.0)]) == (-1, home)  # a tie
    assert rally.closest((9.0, 9.0), home, []) == (-1, home)


def upload_rally(rig, items) -> list:
    return upload(rig, items, RALLY)


def test_given_a_rally_upload_then_stored_downloaded_the_same_cleared_alone_and_bad_ones_refused(rig):
    mission = [item_at(rig, 0, 5.0, 5.0, 5.0)]
    upload(rig, mission)
    items = [point(rig, 0, 40.0, 0.0), point(rig, 1, -30.0, 10.0, 2.0)]
    out = upload_rally(rig, items)
    assert [(a.type, a.mission_type) for a in _types(out, "MISSION_ACK")] == [(mavlink.MAV_MISSION_ACCEPTED, RALLY)]
    assert [key(i) for i in rig.ap.rally_items] == [key(i) for i in items]
    out = rig.send(mavlink.MAVLink_mission_request_list_message(1, 1, RALLY))
    assert [(c.count, c.mission_type) for c in _types(out, "MISSION_COUNT")] == [(2, RALLY)]
    got = _types(rig.send(mavlink.MAVLink_mission_request_int_message(1, 1, 1, RALLY)), "MISSION_ITEM_INT")
    assert [(g.seq, g.command, g.x, g.y, g.z, g.mission_type) for g in got] == \
        [(1, rally.CMD_RALLY_POINT, items[1].x, items[1].y, 2.0, RALLY)]
    bad = [MissionItem(**{**point(rig, 0, 1.0, 1.0).__dict__, "command": 16})]
    out = upload_rally(rig, bad)
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_UNSUPPORTED]
    out = rig.send(mavlink.MAVLink_mission_count_message(1, 1, rally.MAX_RALLY_ITEMS + 1, RALLY))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_NO_SPACE]
    assert [key(i) for i in rig.ap.rally_items] == [key(i) for i in items]
    rig.send(mavlink.MAVLink_mission_clear_all_message(1, 1, RALLY))
    assert rig.ap.rally_items == [] and len(rig.ap.mission.items) == 1


def fly_to(lp, north: float, east: float, seconds: float = 15.0) -> None:
    sp = Setpoint(pos=(north, east, -10.0))
    stream(lp, sp, 0.3)
    assert lp.ap.offboard()[0] is Result.ACCEPTED
    stream(lp, sp, seconds)
    assert math.hypot(lp.ap.est.pos[0] - north, lp.ap.est.pos[1] - east) < 1.0


def test_given_rally_points_when_returning_then_it_lands_at_the_closest_safe_point():
    lp = airborne()
    lp.ap.set_rally([point(lp, 0, 40.0, 0.0), point(lp, 1, 0.0, -40.0)])
    fly_to(lp, 30.0, 0.0)  # 10 m from rally point 0, 30 m from home
    assert lp.ap.rtl()[0] is Result.ACCEPTED
    assert any("rally point 0" in t for _, t in lp.ap.cmd.events)
    assert lp.run(60, lambda l: l.ap.cmd.state is State.DISARMED), "never landed and disarmed"
    n, e = lp.quad.pos[0], lp.quad.pos[1]
    assert math.hypot(n - 40.0, e) < 1.0, (n, e)


def test_given_home_closer_than_every_rally_point_when_returning_then_it_lands_at_home():
    lp = airborne()
    lp.ap.set_rally([point(lp, 0, 40.0, 0.0)])
    fly_to(lp, 12.0, 0.0)  # 12 m from home, 28 m from the rally point
    assert lp.ap.rtl()[0] is Result.ACCEPTED
    assert lp.run(60, lambda l: l.ap.cmd.state is State.DISARMED), "never landed and disarmed"
    assert math.hypot(lp.quad.pos[0], lp.quad.pos[1]) < 1.0
    assert not any("rally point" in t for _, t in lp.ap.cmd.events)


def test_given_a_rally_point_on_a_roof_when_returning_then_it_stays_return_alt_above_it_and_lands_on_it():
    """A rally point 8 m above home (a flat roof in the rigid-body harness is not modelled, so the
    vehicle descends to RTL_DESCEND_ALT above the point and lands from there: check the return altitude)."""
    lp = airborne()
    lp.ap.set_rally([point(lp, 0, 30.0, 0.0, 8.0)])
    fly_to(lp, 25.0, 0.0)
    assert lp.ap.rtl()[0] is Result.ACCEPTED
    want = lp.ap.home[2] - 8.0 - lp.ap.p.RTL_RETURN_ALT
    assert lp.ap._rtl_alt_z == pytest.approx(min(lp.ap.est.pos[2], want))
    assert lp.ap._rtl_dest[2] == pytest.approx(lp.ap.home[2] - 8.0, abs=1e-6)


@pytest.mark.parametrize("bad, words", [
    (lambda lp: MissionItem(**{**point(lp, 0, 20.0, 0.0).__dict__, "frame": 5, "z": 0.0}), "out of range"),  # AMSL 0 m
    (lambda lp: MissionItem(**{**point(lp, 0, 20.0, 0.0).__dict__, "frame": 5, "z": 5000.0}), "out of range"),
    (lambda lp: point(lp, 0, 130.0, 0.0), "outside the geofence"),  # beyond the world's 100 m box
])
def test_given_a_rally_point_with_an_impossible_altitude_or_outside_the_fence_then_rtl_goes_home(bad, words):
    lp = airborne()
    lp.ap.set_rally([bad(lp)])
    fly_to(lp, 15.0, 0.0)  # nearer the bad point than home
    assert lp.ap.rtl()[0] is Result.ACCEPTED
    assert any("rally point 0 passed over" in t and words in t for _, t in lp.ap.cmd.events)
    assert lp.run(60, lambda l: l.ap.cmd.state is State.DISARMED), "never landed and disarmed"
    assert math.hypot(lp.quad.pos[0], lp.quad.pos[1]) < 1.0


def test_given_a_rally_point_in_an_uploaded_no_fly_zone_then_it_is_passed_over():
    from tests.autopilot.test_fence import circle, origin_of

    lp = airborne()
    lp.ap.set_fence([circle(0, 40.0, 0.0, 6.0, origin=origin_of(lp))])
    lp.ap.set_rally([point(lp, 0, 40.0, 0.0), point(lp, 1, 20.0, 40.0)])
    fly_to(lp, 30.0, 15.0)  # rally point 0 would be the closest (18 m; 1: 27 m, home: 34 m)
    assert lp.ap.rtl()[0] is Result.ACCEPTED
    texts = [t for _, t in lp.ap.cmd.events]
    assert any("rally point 0 passed over" in t for t in texts) and any("to rally point 1" in t for t in texts)


def test_given_a_land_command_over_a_raised_rally_point_during_rtl_then_it_lands_on_that_ground():
    """A LAND commanded while an RTL descends over a rally point 8 m above home: the land speed profile
    takes the point's ground, not home's (8 m lower: it would come down fast onto the roof)."""
    lp = airborne()
    lp.ap.set_rally([point(lp, 0, 30.0, 0.0, 8.0)])
    fly_to(lp, 25.0, 0.0)
    assert lp.ap.rtl()[0] is Result.ACCEPTED
    roof_z = lp.ap._rtl_dest[2]
    over = lambda l: math.hypot(l.ap.est.pos[0] - 30.0, l.ap.est.pos[1]) < 1.0  # noqa: E731
    assert lp.run(40, over), "never over the rally point"
    assert lp.ap.do_land()[0] is Result.ACCEPTED and lp.ap.cmd.state is State.LAND
    assert lp.ap._land_ground_z == pytest.approx(roof_z)
    # the same LAND far from the rally point (after a new take-off elsewhere) takes home's ground
    lp2 = airborne()
    lp2.ap.set_rally([point(lp2, 0, 30.0, 0.0, 8.0)])
    fly_to(lp2, 5.0, 0.0)
    assert lp2.ap.rtl()[0] is Result.ACCEPTED
    assert lp2.ap.do_land()[0] is Result.ACCEPTED
    assert lp2.ap._land_ground_z == pytest.approx(lp2.ap.home[2])

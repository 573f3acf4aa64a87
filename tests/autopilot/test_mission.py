"""Missions: item checks, the navigator flying them in closed loop, and the MAVLink mission protocol."""

from __future__ import annotations

import dataclasses
import math

import pytest

from services.autopilot import mission as mis
from services.autopilot import mission_link
from services.autopilot.commander import Result, State
from services.autopilot.core import Autopilot
from services.autopilot.mavlink_iface import MavlinkInterface
from services.common import mavlink as mavdefs
from services.common.mavlink import mavlink
from tests.autopilot.harness import Loop
from tests.autopilot.test_mavlink_iface import Rig

REL = mis.FRAME_GLOBAL_REL_INT


def item_at(lp_or_ap, seq: int, north: float, east: float, alt_rel: float, command=mis.CMD_WAYPOINT,
            hold_s=0.0, radius=0.0) -> mis.MissionItem:
    """A relative-altitude item at local (north, east) of the estimator's origin."""
    ap = getattr(lp_or_ap, "ap", lp_or_ap)
    e = ap.est
    lat, lon = mavdefs.gps_from_ned(north, east, e.origin_lat_deg, e.origin_lon_deg)
    return mis.MissionItem(seq=seq, frame=REL, command=command, param1=hold_s, param2=radius,
                           x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=alt_rel)


# -- item checks --------------------------------------------------------------------------------------
GOOD = mis.MissionItem(seq=0, frame=REL, command=mis.CMD_WAYPOINT, x=473_977_420, y=85_455_940, z=10.0)


@pytest.mark.parametrize("change, code, words", [
    ({"seq": 1}, mavlink.MAV_MISSION_INVALID_SEQUENCE, "expected"),
    ({"command": 183}, mavlink.MAV_MISSION_UNSUPPORTED, "command 183"),
    ({"frame": 1}, mavlink.MAV_MISSION_UNSUPPORTED_FRAME, "frame 1"),
    ({"x": 950_000_000}, mavlink.MAV_MISSION_INVALID_PARAM5_X, "latitude"),
    ({"x": 0, "y": 0}, mavlink.MAV_MISSION_INVALID_PARAM5_X, "latitude"),
    ({"y": -1_900_000_000}, mavlink.MAV_MISSION_INVALID_PARAM6_Y, "longitude"),
    ({"z": 500.0}, mavlink.MAV_MISSION_INVALID_PARAM7, "altitude"),
    ({"z": math.nan}, mavlink.MAV_MISSION_INVALID_PARAM7, "altitude"),
    ({"param1": -1.0}, mavlink.MAV_MISSION_INVALID_PARAM1, "hold time"),
    ({"param2": math.inf}, mavlink.MAV_MISSION_INVALID_PARAM2, "acceptance"),
    ({"param4": math.inf}, mavlink.MAV_MISSION_INVALID_PARAM4, "yaw"),
])
def test_given_a_bad_item_when_checked_then_its_mission_result_and_reason(change, code, words):
    assert mis.check_item(GOOD, 0, 120.0) is None
    bad = mis.MissionItem(**{**GOOD.__dict__, **change})
    res = mis.check_item(bad, 0, 120.0)
    assert res is not None and res[0] == code and words in res[1]


def test_given_rtl_or_takeoff_here_items_when_checked_then_accepted():
    assert mis.check_item(mis.MissionItem(seq=0, frame=mis.FRAME_MISSION, command=mis.CMD_RTL), 0, 120.0) is None
    assert mis.check_item(mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0), 0, 120.0) is None


# -- the navigator, closed loop ------------------------------------------------------------------------
def converged(**kw) -> Loop:
    lp = Loop(noise=1.0, **kw)
    lp.converge()
    return lp


def test_given_a_mission_when_started_then_flies_every_item_in_order_waits_and_lands_at_the_last():
    lp = converged()
    items = [mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=8.0),
             item_at(lp, 1, 20.0, 0.0, 8.0, hold_s=2.0),
             item_at(lp, 2, 20.0, 15.0, 12.0, radius=2.0),
             item_at(lp, 3, 5.0, 15.0, 0.0, command=mis.CMD_LAND)]
    lp.ap.set_mission(items)
    assert lp.ap.start_mission()[0] is Result.ACCEPTED  # disarmed: selects the mode
    assert lp.ap.cmd.state is State.DISARMED and lp.ap.cmd.selected is State.MISSION
    assert lp.ap.arm()[0] is Result.ACCEPTED  # arming in mission mode starts it
    assert lp.ap.cmd.state is State.MISSION
    reached_at = {}
    near_1 = []

    def watch(l):
        for seq in l.ap.mission.reached:
            reached_at.setdefault(seq, (l.t_us, tuple(l.quad.pos)))
        if math.dist(l.ap.est.pos, (20.0, 0.0, -8.0)) < 1.0:
            near_1.append(l.t_us)
    lp.hooks.append(watch)
    assert lp.run(90, lambda l: l.ap.cmd.state is State.DISARMED), "mission never ended"
    assert sorted(reached_at) == [0, 1, 2, 3]
    times = [reached_at[s][0] for s in range(4)]
    assert times == sorted(times)
    assert -reached_at[0][1][2] == pytest.approx(8.0, abs=0.5)  # took off to 8 m
    # reached within the acceptance radii (NAV_ACC_RAD 1 m / param2 2 m, NAV_MC_ALT_RAD 0.8 m) of the
    # estimate, which is within ~0.3 m of the truth measured here
    assert math.hypot(reached_at[1][1][0] - 20.0, reached_at[1][1][1]) < 1.0 + 0.3
    assert abs(-reached_at[1][1][2] - 8.0) < 0.8 + 0.3
    assert 1.0 < math.hypot(reached_at[2][1][0] - 20.0, reached_at[2][1][1] - 15.0) < 2.0 + 0.3
    # as PX4, an item counts as reached once its hold time is over: 2 s at item 1 here
    assert 2_000_000 <= times[1] - near_1[0] <= 2_600_000
    assert times[2] - times[1] >= 13.0 / 5.0 * 1e6  # 13 m to item 2's radius at <= MPC_XY_CRUISE
    # landed at item 3 and disarmed by the commander
    assert math.hypot(lp.quad.pos[0] - 5.0, lp.quad.pos[1] - 15.0) < 1.5
    assert lp.quad.pos[2] == 0.0 and lp.ap.mission.complete


def test_given_a_mission_without_takeoff_when_started_on_the_ground_then_climbs_first_and_holds_at_the_end():
    lp = converged()
    lp.ap.set_mission([item_at(lp, 0, 10.0, 10.0, 6.0)])
    assert lp.ap.arm()[0] is Result.ACCEPTED
    assert lp.ap.start_mission()[0] is Result.ACCEPTED
    xy_during_climb = []
    lp.hooks.append(lambda l: xy_during_climb.append(math.hypot(*l.quad.pos[:2])) if -l.quad.pos[2] < 2.0 else None)
    assert lp.run(40, lambda l: l.ap.mission.complete)
    assert max(xy_during_climb) < 0.5  # straight up first, not diagonally through whatever stands near
    lp.run(3.0)
    assert lp.ap.cmd.state is State.MISSION  # complete: holds at the last item, still in mission mode
    assert math.dist(lp.quad.pos, (10.0, 10.0, -6.0)) < 0.8
    assert any("mission finished" in text for _, text in lp.ap.cmd.events)


def test_given_an_rtl_item_when_reached_then_return_mode_takes_over_and_the_rest_is_not_flown():
    lp = converged()
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0),
                       item_at(lp, 1, 12.0, 0.0, 5.0),
                       mis.MissionItem(seq=2, frame=mis.FRAME_MISSION, command=mis.CMD_RTL),
                       item_at(lp, 3, -20.0, 0.0, 5.0)])
    assert lp.ap.arm()[0] is Result.ACCEPTED
    assert lp.ap.start_mission()[0] is Result.ACCEPTED
    assert lp.run(30, lambda l: l.ap.cmd.state is State.RTL)
    assert lp.ap.mission.complete and lp.ap.mission.reached[-1] == 2
    assert math.hypot(lp.quad.pos[0] - 12.0, lp.quad.pos[1]) < 1.5  # item 1 was flown
    assert lp.run(120, lambda l: l.ap.cmd.state is State.DISARMED), "never landed back home"
    assert math.hypot(lp.quad.pos[0], lp.quad.pos[1]) < 1.5 and lp.quad.pos[2] == 0.0  # home, not item 3


def test_given_a_land_item_far_away_when_started_on_the_ground_then_climbs_flies_over_and_lands_there():
    lp = converged()
    lp.ap.set_mission([item_at(lp, 0, 15.0, 0.0, 0.0, command=mis.CMD_LAND)])
    assert lp.ap.arm()[0] is Result.ACCEPTED
    assert lp.ap.start_mission()[0] is Result.ACCEPTED
    track = []
    lp.hooks.append(lambda l: track.append(tuple(l.quad.pos)))
    assert lp.run(60, lambda l: l.ap.cmd.state is State.DISARMED)
    assert max(math.hypot(p[0], p[1]) for p in track if -p[2] < 1.5 and p[0] < 7.0) < 0.5  # up first
    assert min(p[2] for p in track) < -(lp.ap.p.MIS_TAKEOFF_ALT - 0.5)  # at least MIS_TAKEOFF_ALT on the way
    assert math.hypot(lp.quad.pos[0] - 15.0, lp.quad.pos[1]) < 1.2 and lp.quad.pos[2] == 0.0
    assert lp.ap.mission.complete and lp.ap.mission.reached == [0]


def test_given_an_amsl_item_then_flown_at_that_altitude_above_sea_level():
    lp = converged()
    e = lp.ap.est
    it = item_at(lp, 1, 6.0, 6.0, 0.0)
    amsl = mis.MissionItem(seq=1, frame=mis.FRAME_GLOBAL_INT, command=mis.CMD_WAYPOINT, x=it.x, y=it.y,
                           z=e.origin_alt_m + 9.0)  # the local origin is where the vehicle rests
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=4.0), amsl])
    lp.ap.arm()
    assert lp.ap.start_mission()[0] is Result.ACCEPTED
    assert lp.run(40, lambda l: l.ap.mission.complete)
    lp.run(2.0)
    assert math.dist(lp.quad.pos, (6.0, 6.0, -9.0)) < 0.8


def test_given_mission_mode_selected_when_arming_with_a_mission_it_cannot_fly_then_arming_is_denied():
    lp = converged()
    lp.ap.set_mission([item_at(lp, 0, 5.0, 0.0, 5.0)])
    assert lp.ap.start_mission()[0] is Result.ACCEPTED and lp.ap.cmd.selected is State.MISSION
    lp.ap.set_mission([item_at(lp, 0, 0.0, 300.0, 5.0)])  # replaced by one beyond the geofence
    res, why = lp.ap.arm()
    assert res is Result.TEMPORARILY_REJECTED and "geofence" in why and not lp.ap.cmd.armed
    lp.ap.set_mission([])
    res, why = lp.ap.arm()
    assert res is Result.TEMPORARILY_REJECTED and "no mission" in why
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=mis.FRAME_GLOBAL_INT, command=mis.CMD_TAKEOFF,
                                       z=lp.ap.est.origin_alt_m + 300.0)])  # "here", above the ceiling
    res, why = lp.ap.arm()
    assert res is Result.TEMPORARILY_REJECTED and "item 0" in why


def test_given_a_land_item_mid_mission_when_landed_then_the_mission_is_over():
    lp = converged()
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=4.0),
                       mis.MissionItem(seq=1, frame=REL, command=mis.CMD_LAND),
                       item_at(lp, 2, 10.0, 0.0, 5.0)])
    lp.ap.arm()
    lp.ap.start_mission()
    assert lp.run(60, lambda l: l.ap.cmd.state is State.DISARMED)
    m = lp.ap.mission
    assert m.complete and m.reached == [0, 1] and math.hypot(*lp.quad.pos[:2]) < 0.6


def test_given_an_item_outside_the_geofence_or_no_mission_when_started_then_denied_with_the_reason():
    lp = converged()
    res, why = lp.ap.start_mission()
    assert res is Result.DENIED and "no mission" in why
    lp.ap.set_mission([item_at(lp, 0, 0.0, 150.0, 10.0)])
    res, why = lp.ap.start_mission()
    assert res is Result.DENIED and "item 0" in why and "geofence" in why
    assert lp.ap.cmd.selected is not State.MISSION


def _flying_to_item_1(lp):
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0),
                       item_at(lp, 1, 30.0, 0.0, 5.0)])
    lp.ap.arm()
    lp.ap.start_mission()
    assert lp.run(20, lambda l: l.ap.mission.current == 1)


def test_given_a_new_mission_while_flying_one_then_the_vehicle_flies_the_new_one_from_its_start():
    lp = converged()
    _flying_to_item_1(lp)
    lp.ap.set_mission([item_at(lp, 0, -10.0, 0.0, 5.0), item_at(lp, 1, -10.0, 10.0, 5.0)])
    assert lp.ap.cmd.state is State.MISSION and lp.ap.mission.current == 0
    assert lp.run(40, lambda l: l.ap.mission.current == 1)  # item 0 of the new mission reached
    assert lp.run(40, lambda l: l.ap.mission.complete)
    lp.run(5.0)
    assert math.dist(lp.quad.pos[:2], (-10.0, 10.0)) < 0.6 and lp.ap.mission.reached[-2:] == [0, 1]


@pytest.mark.parametrize("new", ["another", "empty"])
def test_given_landed_by_a_land_item_and_still_armed_a_new_mission_never_takes_it_off_again(new):
    lp = converged()
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=4.0),
                       mis.MissionItem(seq=1, frame=REL, command=mis.CMD_LAND)])
    lp.ap.arm()
    lp.ap.start_mission()
    assert lp.run(40, lambda l: l.ap.land.landed and l.ap.mission.complete)
    assert lp.ap.cmd.armed  # before COM_DISARM_LAND
    lp.ap.set_mission([] if new == "empty" else [mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0),
                                                 item_at(lp, 1, 10.0, 0.0, 5.0)])
    lp.run(10.0)
    assert -lp.quad.pos[2] < 0.3 and not lp.ap.cmd.armed  # stayed down and disarmed


@pytest.mark.parametrize("new", ["empty", "outside"])
def test_given_a_new_mission_it_cannot_fly_while_flying_one_then_it_holds_and_says_why(new):
    lp = converged()
    _flying_to_item_1(lp)
    lp.ap.cmd.events.clear()
    lp.ap.set_mission([] if new == "empty" else [item_at(lp, 0, 0.0, 300.0, 5.0)])
    assert lp.ap.cmd.state is State.HOLD
    texts = [t for _, t in lp.ap.cmd.events]
    assert any("new mission not flown" in t and ("no mission" if new == "empty" else "geofence") in t
               for t in texts), texts


# -- the MAVLink protocol ---------------------------------------------------------------------------
def _types(out, kind):
    return [m for m in out if m.get_type() == kind]


def mav_item(it: mis.MissionItem, target=1, mission_type=mavlink.MAV_MISSION_TYPE_MISSION):
    return mavlink.MAVLink_mission_item_int_message(target, 1, it.seq, it.frame, it.command, 0, 1, it.param1,
                                                    it.param2, it.param3, it.param4, it.x, it.y, it.z, mission_type)


def key(it: mis.MissionItem) -> tuple:
    """Every field, yaw NaN as None (NaN != NaN)."""
    return (it.seq, it.frame, it.command, it.param1, it.param2, it.param3,
            None if it.param4 != it.param4 else it.param4, it.x, it.y, it.z, it.autocontinue)


def upload(rig, items, mission_type=mavlink.MAV_MISSION_TYPE_MISSION) -> list:
    """The upload of ``items`` (a mission, geofence or rally point list), checking each request."""
    out = rig.send(mavlink.MAVLink_mission_count_message(1, 1, len(items), mission_type))
    for it in items:
        req = _types(out, "MISSION_REQUEST_INT")
        assert [(r.seq, r.mission_type) for r in req] == [(it.seq, mission_type)]
        assert (req[0].target_system, req[0].target_component) == (255, 190)
        out = rig.send(mav_item(it, mission_type=mission_type))
    return out


def test_given_an_upload_when_every_item_is_sent_then_acked_stored_and_downloaded_the_same(rig):
    items = [mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0),
             item_at(rig, 1, 10.0, 0.0, 5.0, hold_s=1.5),
             mis.MissionItem(seq=2, frame=mis.FRAME_MISSION, command=mis.CMD_RTL)]
    out = upload(rig, items)
    ack = _types(out, "MISSION_ACK")
    assert [a.type for a in ack] == [mavlink.MAV_MISSION_ACCEPTED]
    assert [c.total for c in _types(out, "MISSION_CURRENT")] == [3]
    assert [key(i) for i in rig.ap.mission.items] == [key(i) for i in items]
    # download
    out = rig.send(mavlink.MAVLink_mission_request_list_message(1, 1))
    assert [c.count for c in _types(out, "MISSION_COUNT")] == [3]
    got = []
    for seq in range(3):
        got += _types(rig.send(mavlink.MAVLink_mission_request_int_message(1, 1, seq)), "MISSION_ITEM_INT")
    assert [(g.seq, g.command, g.x, g.y, g.z, g.param1) for g in got] == \
        [(i.seq, i.command, i.x, i.y, i.z, i.param1) for i in items]
    assert [g.current for g in got] == [1, 0, 0]
    bad = rig.send(mavlink.MAVLink_mission_request_int_message(1, 1, 7))
    assert [a.type for a in _types(bad, "MISSION_ACK")] == [mavlink.MAV_MISSION_INVALID_SEQUENCE]


def test_given_a_bad_item_in_an_upload_then_refused_with_its_result_and_the_old_mission_kept(rig):
    old = [item_at(rig, 0, 5.0, 5.0, 5.0)]
    upload(rig, old)
    out = rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2))
    out = rig.send(mav_item(item_at(rig, 0, 1.0, 1.0, 5.0)))
    out = rig.send(mav_item(mis.MissionItem(seq=1, frame=1, command=mis.CMD_WAYPOINT, x=1, y=1, z=5.0)))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_UNSUPPORTED_FRAME]
    assert any(b"frame 1" in s.text.encode() if isinstance(s.text, str) else b"frame 1" in s.text
               for s in _types(out, "STATUSTEXT"))
    assert [key(i) for i in rig.ap.mission.items] == [key(i) for i in old]
    assert rig.mi.missions.upload is None


def test_given_float_items_when_uploaded_then_stored_as_int_and_requested_as_float(rig):
    it = item_at(rig, 0, 10.0, -5.0, 7.0)
    out = rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2))
    out = rig.send(mavlink.MAVLink_mission_item_message(1, 1, 0, REL, 16, 0, 1, 0, 0, 0, math.nan,
                                                        it.x * 1e-7, it.y * 1e-7, 7.0))
    assert [r.seq for r in _types(out, "MISSION_REQUEST")] == [1]  # asks the way it was answered
    out = rig.send(mavlink.MAVLink_mission_item_message(1, 1, 1, REL, 16, 0, 1, 0, 0, 0, math.nan,
                                                        it.x * 1e-7, it.y * 1e-7, 9.0))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_ACCEPTED]
    # float32 degrees: one ulp at 47 deg is 3.8e-6 deg (~0.4 m, the reason MISSION_ITEM_INT exists)
    got = rig.ap.mission.items[0]
    assert abs(got.x - it.x) <= 40 and abs(got.y - it.y) <= 40 and got.z == 7.0


def test_given_a_silent_partner_when_uploading_then_re_requested_and_cancelled_after_the_retries(rig):
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2))
    rig.tele.clear()
    rig.run((mission_link.MAX_RETRIES + 1) * mission_link.RETRY_US * 1e-6 + 0.1)
    reqs = rig.telemetry("MISSION_REQUEST_INT")
    assert [r.seq for r in reqs] == [0] * mission_link.MAX_RETRIES
    assert [a.type for a in rig.telemetry("MISSION_ACK")] == [mavlink.MAV_MISSION_OPERATION_CANCELLED]
    assert rig.mi.missions.upload is None and rig.ap.mission.items == ()


class FlyingRig(Rig):
    """Rig's MAVLink interface on the closed loop instead (the rigid-body model flies): commands in,
    telemetry out."""

    def __init__(self):
        self.lp = converged()
        self.ap = self.lp.ap
        self.mi = MavlinkInterface(self.ap, 0)
        self.tele: list = []
        self.lp.hooks.append(lambda l: self.tele.extend(self.mi.telemetry(l.ap.now_us)))

    def run(self, seconds: float) -> None:
        self.lp.run(seconds)


def test_given_a_mission_over_mavlink_when_started_then_auto_mission_mode_reached_items_and_clear():
    rig = FlyingRig()
    upload(rig, [mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=4.0),
                 item_at(rig, 1, 3.0, 4.0, 4.0)])
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == 0
    ack = rig.command(mavlink.MAV_CMD_MISSION_START, 0.0, 1.0)
    assert ack.command == mavlink.MAV_CMD_MISSION_START and ack.result == 0
    rig.tele.clear()
    rig.run(20.0)
    hb = rig.telemetry("HEARTBEAT")[-1]
    assert mavdefs.px4_mode_parts(hb.custom_mode) == (mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_MISSION)
    assert [r.seq for r in rig.telemetry("MISSION_ITEM_REACHED")] == [0, 1]
    cur = rig.telemetry("MISSION_CURRENT")[-1]
    assert (cur.total, cur.mission_state) == (2, mavlink.MISSION_STATE_COMPLETE)
    assert math.dist(rig.lp.quad.pos, (3.0, 4.0, -4.0)) < 1.0
    # set the current item back to 0 over the command, then clear everything
    assert rig.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 0.0).result == 0
    assert rig.ap.mission.current == 0 and not rig.ap.mission.complete
    assert rig.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 5.0).result == int(Result.DENIED)
    out = rig.send(mavlink.MAVLink_mission_clear_all_message(1, 1))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_ACCEPTED]
    assert rig.ap.mission.items == () and rig.ap.cmd.state is State.HOLD
    assert _types(out, "MISSION_CURRENT")[-1].mission_state == mavlink.MISSION_STATE_NO_MISSION
    # the mode over SET_MODE: no mission now, so denied with the reason
    out = rig.send(mavlink.MAVLink_set_mode_message(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                   mavdefs.px4_custom_mode(mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_MISSION)))
    assert [a.result for a in _types(out, "COMMAND_ACK")] == [int(Result.DENIED)]


def test_given_mission_commands_for_another_system_then_ignored(rig):
    assert rig.send(mavlink.MAVLink_mission_count_message(9, 1, 2)) == []
    assert rig.mi.missions.upload is None


def test_given_the_final_ack_lost_when_the_last_item_comes_again_then_acked_again(rig):
    items = [item_at(rig, 0, 5.0, 0.0, 5.0), item_at(rig, 1, 5.0, 5.0, 5.0)]
    upload(rig, items)
    again = rig.send(mav_item(items[1]))
    assert [a.type for a in _types(again, "MISSION_ACK")] == [mavlink.MAV_MISSION_ACCEPTED]
    assert rig.send(mav_item(items[0])) == []  # not the last one: no transfer, ignored


def test_a_last_item_sent_again_after_a_clear_or_a_failed_upload_is_not_answered_accepted(rig):
    items = [item_at(rig, 0, 5.0, 0.0, 5.0), item_at(rig, 1, 5.0, 5.0, 5.0)]
    upload(rig, items)
    rig.send(mavlink.MAVLink_mission_clear_all_message(1, 1))
    assert _types(rig.send(mav_item(items[1])), "MISSION_ACK") == [] and rig.ap.mission.items == ()
    upload(rig, items)
    far = item_at(rig, 1, 5.0, 5.0, 5000.0)  # above the ceiling: this upload of 2 items fails
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2))
    rig.send(mav_item(items[0]))
    assert [a.type for a in _types(rig.send(mav_item(far)), "MISSION_ACK")] != [mavlink.MAV_MISSION_ACCEPTED]
    # the ground station did not get that error and sends the last item again: not ACCEPTED
    assert [a.type for a in _types(rig.send(mav_item(far)), "MISSION_ACK")] != [mavlink.MAV_MISSION_ACCEPTED]


def test_clear_all_of_an_unknown_list_or_during_another_lists_upload_is_refused(rig):
    out = rig.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 7))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_UNSUPPORTED]
    upload(rig, [item_at(rig, 0, 5.0, 0.0, 5.0)])
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2, mavlink.MAV_MISSION_TYPE_RALLY))
    out = rig.send(mavlink.MAVLink_mission_clear_all_message(1, 1, mavlink.MAV_MISSION_TYPE_MISSION))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_ERROR]
    assert len(rig.ap.mission.items) == 1 and rig.mi.missions.upload is not None  # both untouched


def test_given_a_ground_station_without_mission_int_then_it_is_asked_with_mission_request(rig):
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 1))
    out = rig.send(mavlink.MAVLink_mission_ack_message(1, 1, mavlink.MAV_MISSION_UNSUPPORTED))
    assert [r.seq for r in _types(out, "MISSION_REQUEST")] == [0] and not _types(out, "MISSION_REQUEST_INT")
    # any other ACK from the partner cancels the upload
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2))
    rig.send(mavlink.MAVLink_mission_ack_message(1, 1, mavlink.MAV_MISSION_OPERATION_CANCELLED))
    assert rig.mi.missions.upload is None


def test_given_an_item_flagged_current_when_uploaded_then_the_mission_starts_there(rig):
    items = [item_at(rig, i, 5.0 * i, 0.0, 5.0) for i in range(3)]
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 3))
    for it in items:
        m = mav_item(it)
        m.current = int(it.seq == 1)
        out = rig.send(m)
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_ACCEPTED]
    assert rig.ap.mission.current == 1
    assert _types(out, "MISSION_CURRENT")[-1].seq == 1


def test_given_the_simulation_restarts_during_an_upload_then_it_is_cancelled_and_nothing_stale_is_reported(rig):
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2))
    rig.ap.mission.reached.append(0)
    rig.t = 1_000_000  # sim time goes back by 2 s: a new simulation
    rig.tele.clear()
    rig.run(0.1)
    assert [a.type for a in rig.telemetry("MISSION_ACK")] == [mavlink.MAV_MISSION_OPERATION_CANCELLED]
    assert rig.mi.missions.upload is None and not rig.telemetry("MISSION_ITEM_REACHED")


def test_given_mission_start_then_first_item_semantics_arming_and_a_refused_start_changes_nothing():
    rig = FlyingRig()
    upload(rig, [mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=4.0),
                 item_at(rig, 1, 8.0, 0.0, 4.0), item_at(rig, 2, 8.0, 8.0, 4.0)])
    assert _types(rig.send(mavlink.MAVLink_mission_request_list_message(1, 1)), "MISSION_COUNT")[0].count == 3
    # disarmed: MISSION_START switches to AUTO.MISSION and arms, as PX4
    assert rig.command(mavlink.MAV_CMD_MISSION_START, 0.0, 2.0).result == 0
    assert rig.ap.cmd.armed and rig.ap.cmd.state is State.MISSION
    assert rig.lp.run(30, lambda l: l.ap.mission.current == 2)
    assert rig.ap.hold()[0] is Result.ACCEPTED  # paused at item 2
    cur = rig.mi.missions.current_msg()
    assert (cur.seq, cur.mission_state, cur.mission_mode) == (2, mavlink.MISSION_STATE_PAUSED, 2)
    # refused: an item that does not exist; nothing changes
    assert rig.command(mavlink.MAV_CMD_MISSION_START, 7.0).result == int(Result.DENIED)
    assert rig.ap.mission.current == 2 and rig.ap.cmd.state is State.HOLD
    # -1: go on from the current item; 0: from the first
    assert rig.command(mavlink.MAV_CMD_MISSION_START, -1.0).result == 0
    assert rig.ap.mission.current == 2 and rig.ap.cmd.state is State.MISSION
    assert rig.mi.missions.current_msg().mission_mode == 1
    assert rig.command(mavlink.MAV_CMD_MISSION_START, 0.0).result == 0
    assert rig.ap.mission.current == 0


def test_given_no_mission_then_mission_current_reports_none_with_total_uint16_max(rig):
    cur = rig.mi.missions.current_msg()
    assert (cur.total, cur.mission_state) == (0xFFFF, mavlink.MISSION_STATE_NO_MISSION)


def test_given_speed_delay_and_camera_items_then_speed_limits_the_leg_delay_holds_and_camera_is_passed_over():
    lp = converged()
    speed = lambda seq, v: mis.MissionItem(seq=seq, frame=mis.FRAME_MISSION, command=mis.CMD_CHANGE_SPEED,  # noqa: E731
                                           param1=1.0, param2=v, param3=-1.0)
    items = [mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0),
             speed(1, 2.0),
             mis.MissionItem(seq=2, frame=mis.FRAME_MISSION, command=2000),  # IMAGE_START_CAPTURE: no camera
             dataclasses.replace(item_at(lp, 3, 25.0, 0.0, 5.0), param4=90.0),  # heading east
             # as MAVSDK sends it: param4 -1 is a time of day, not a heading
             mis.MissionItem(seq=4, frame=mis.FRAME_MISSION, command=mis.CMD_DELAY, param1=3.0, param4=-1.0),
             speed(5, 8.0),
             item_at(lp, 6, 25.0, -25.0, 5.0)]
    for it in items:
        assert mis.check_item(it, it.seq, 120.0) is None
    lp.ap.set_mission(items)
    lp.ap.arm()
    assert lp.ap.start_mission()[0] is Result.ACCEPTED
    vmax, reached_at, yaw_at = {}, {}, {}

    def watch(l):
        c = l.ap.mission.current
        vmax[c] = max(vmax.get(c, 0.0), math.hypot(*l.quad.vel[:2]))
        for seq in l.ap.mission.reached:
            reached_at.setdefault(seq, l.t_us)
            yaw_at.setdefault(seq, l.ap.est.yaw)
    lp.hooks.append(watch)
    assert lp.run(80, lambda l: l.ap.mission.complete)
    assert sorted(reached_at) == list(range(7))
    assert vmax[3] < 2.0 * 1.1  # DO_CHANGE_SPEED 2 m/s
    assert 5.0 * 1.1 < vmax[6] <= 8.0 * 1.1  # then 8 m/s (faster than the 5 m/s cruise default)
    assert 3_000_000 <= reached_at[4] - reached_at[3] <= 3_100_000  # NAV_DELAY 3 s, at the waypoint
    assert reached_at[2] == reached_at[1]  # the camera item passed over at once
    assert abs(math.degrees(yaw_at[4]) - 90.0) < 5.0  # the delay kept the heading


@pytest.mark.parametrize("yawmode", [1.0, 0.0])
def test_waypoints_without_a_heading_are_flown_nose_first_as_px4_mis_yawmode_1(yawmode):
    from services.autopilot.params import Params
    lp = converged(params=Params(MIS_YAWMODE=yawmode))  # the vehicle starts facing north
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0),
                       dataclasses.replace(item_at(lp, 1, 0.0, 25.0, 5.0), param4=math.nan),  # east
                       dataclasses.replace(item_at(lp, 2, -20.0, 25.0, 5.0), param4=math.nan)])  # then south
    lp.ap.arm()
    lp.ap.start_mission()
    yaws = {}
    lp.hooks.append(lambda l: yaws.setdefault(l.ap.mission.current, []).append(math.degrees(l.ap.est.yaw)))
    assert lp.run(60, lambda l: l.ap.mission.complete)
    mid = {seq: v[len(v) // 2] for seq, v in yaws.items()}  # halfway along each leg
    if yawmode == 1.0:
        assert abs(mid[1] - 90.0) < 10.0 and abs(abs(mid[2]) - 180.0) < 10.0, mid
    else:
        assert abs(mid[1]) < 10.0 and abs(mid[2]) < 10.0, mid  # the heading it had


def test_the_camera_gimbal_and_roi_items_qgc_and_mavsdk_put_in_missions_are_accepted():
    for name in ("DO_GIMBAL_MANAGER_CONFIGURE", "DO_SET_ROI_LOCATION", "DO_SET_ROI_NONE", "DO_MOUNT_CONFIGURE",
                 "SET_CAMERA_MODE", "SET_CAMERA_ZOOM", "SET_CAMERA_FOCUS"):
        it = mis.MissionItem(seq=0, frame=mis.FRAME_MISSION, command=getattr(mavlink, "MAV_CMD_" + name))
        assert mis.check_item(it, 0, 120.0) is None, name


def test_given_bad_speed_or_delay_items_then_refused():
    base = dict(seq=0, frame=mis.FRAME_MISSION)
    assert mis.check_item(mis.MissionItem(command=mis.CMD_CHANGE_SPEED, param2=0.0, **base), 0, 120.0)[0] == \
        mavlink.MAV_MISSION_INVALID_PARAM2
    assert mis.check_item(mis.MissionItem(command=mis.CMD_CHANGE_SPEED, param2=-1.0, **base), 0, 120.0) is None
    assert mis.check_item(mis.MissionItem(command=mis.CMD_DELAY, param1=-1.0, **base), 0, 120.0)[0] == \
        mavlink.MAV_MISSION_INVALID_PARAM1


def test_given_arming_checks_then_sys_status_reports_prearm_check_health(rig):
    fresh = MavlinkInterface(Autopilot(), 0)  # not converged: arming would be denied
    bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    s0 = fresh._msg_sys_status()
    assert s0.onboard_control_sensors_present & bit and not s0.onboard_control_sensors_health & bit
    s1 = rig.mi._msg_sys_status()  # converged on the ground
    assert s1.onboard_control_sensors_health & bit
    fence = mavlink.MAV_SYS_STATUS_GEOFENCE
    assert s1.onboard_control_sensors_enabled & fence and s1.onboard_control_sensors_health & fence
    rig.ap.health.inside_geofence = False
    s2 = rig.mi._msg_sys_status()
    assert not s2.onboard_control_sensors_health & fence and not s2.onboard_control_sensors_health & bit


def test_given_a_jump_to_a_delay_mid_leg_then_it_waits_where_it_stops_not_at_an_old_item():
    lp = converged()
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0),
                       item_at(lp, 1, 40.0, 0.0, 5.0),
                       mis.MissionItem(seq=2, frame=mis.FRAME_MISSION, command=mis.CMD_DELAY, param1=4.0),
                       item_at(lp, 3, 40.0, 0.0, 5.0)])
    lp.ap.arm()
    lp.ap.start_mission()
    assert lp.run(40, lambda l: l.ap.mission.current == 1 and l.quad.pos[0] > 15.0)
    at_jump = tuple(lp.quad.pos)
    assert lp.ap.set_mission_current(2)[0] is Result.ACCEPTED
    lp.run(3.5)
    assert lp.ap.mission.current == 2  # still waiting
    assert math.hypot(lp.quad.pos[0] - at_jump[0], lp.quad.pos[1] - at_jump[1]) < 8.0  # braked, not flown back
    assert lp.quad.pos[0] > 15.0


def test_given_a_delay_first_on_the_ground_then_it_waits_idle_there_and_then_flies_on():
    lp = converged()
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=mis.FRAME_MISSION, command=mis.CMD_DELAY, param1=3.0),
                       mis.MissionItem(seq=1, frame=REL, command=mis.CMD_TAKEOFF, z=4.0)])
    lp.ap.arm()
    assert lp.ap.start_mission()[0] is Result.ACCEPTED
    lp.run(2.5)
    assert lp.quad.pos[2] == 0.0 and max(lp.ap.motors) <= 0.05 + 1e-9  # on the ground, motors at idle
    assert lp.run(15, lambda l: l.ap.mission.complete)
    assert -lp.quad.pos[2] == pytest.approx(4.0, abs=0.5) and lp.ap.cmd.armed


def test_given_a_speed_item_when_the_mission_starts_again_from_item_0_then_cruise_speed_until_it():
    lp = converged()
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0),
                       item_at(lp, 1, 0.0, 0.0, 5.0),
                       mis.MissionItem(seq=2, frame=mis.FRAME_MISSION, command=mis.CMD_CHANGE_SPEED, param2=1.0),
                       item_at(lp, 3, 12.0, 0.0, 5.0),
                       item_at(lp, 4, 0.0, 0.0, 6.0)])
    lp.ap.arm()
    lp.ap.start_mission()
    assert lp.run(60, lambda l: l.ap.mission.complete)
    assert lp.ap.start_mission(1)[0] is Result.ACCEPTED  # item 1 (0, 0): not from 0, the 1 m/s stays
    assert lp.ap.ctl.pos_ctl.vel_max_xy == pytest.approx(1.0)
    assert lp.ap.start_mission(0)[0] is Result.ACCEPTED  # from the start: cruise until the speed item
    assert lp.run(10, lambda l: l.ap.mission.current == 1)
    assert lp.ap.ctl.pos_ctl.vel_max_xy == pytest.approx(lp.ap.p.MPC_XY_CRUISE)


def test_given_hundreds_of_instant_items_in_a_row_then_no_recursion_and_the_waypoint_is_flown():
    lp = converged()
    n = mis.MAX_ITEMS - 2
    items = [mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=4.0)]
    items += [mis.MissionItem(seq=i, frame=mis.FRAME_MISSION, command=mis.CMD_CHANGE_SPEED, param2=3.0)
              for i in range(1, n + 1)]
    items.append(item_at(lp, n + 1, 5.0, 0.0, 4.0))
    lp.ap.set_mission(items)
    lp.ap.arm()
    lp.ap.start_mission()
    assert lp.run(40, lambda l: l.ap.mission.complete)
    assert math.hypot(lp.quad.pos[0] - 5.0, lp.quad.pos[1]) < 1.3


def test_given_mission_mode_with_a_mission_it_cannot_fly_then_sys_status_says_not_armable(rig):
    rig.ap.set_mission([item_at(rig, 0, 5.0, 0.0, 5.0)])
    assert rig.ap.start_mission()[0] is Result.ACCEPTED  # selected while disarmed
    bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    assert rig.mi._msg_sys_status().onboard_control_sensors_health & bit
    rig.ap.set_mission([item_at(rig, 0, 0.0, 400.0, 5.0)])
    assert not rig.mi._msg_sys_status().onboard_control_sensors_health & bit
    assert rig.ap.arm()[0] is Result.TEMPORARILY_REJECTED


# -- loiters and jumps ----------------------------------------------------------------------------------
def jump(seq: int, target: int, repeat: int) -> mis.MissionItem:
    return mis.MissionItem(seq=seq, frame=mis.FRAME_MISSION, command=mis.CMD_JUMP, param1=float(target),
                           param2=float(repeat))


def test_given_a_do_jump_then_the_items_between_are_flown_repeat_plus_one_times_and_then_past_it():
    """MAV_CMD_DO_JUMP (PX4, MAVLink): go on at item param1, param2 times, then past the jump. A square
    of two waypoints flown three times in all, then the landing."""
    lp = converged()
    items = [mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=6.0),
             item_at(lp, 1, 12.0, 0.0, 6.0),
             item_at(lp, 2, 12.0, 12.0, 6.0),
             jump(3, 1, 2),
             item_at(lp, 4, 0.0, 12.0, 0.0, command=mis.CMD_LAND)]
    for it in items:
        assert mis.check_item(it, it.seq, 120.0) is None
    assert mis.check_mission(items) is None
    lp.ap.set_mission(items)
    lp.ap.arm()
    assert lp.ap.start_mission()[0] is Result.ACCEPTED
    reached = []

    def watch(l):
        reached.extend(l.ap.mission.reached)
        l.ap.mission.reached.clear()
    lp.hooks.append(watch)
    assert lp.run(150, lambda l: l.ap.cmd.state is State.DISARMED), "mission never ended"
    assert reached == [0, 1, 2, 1, 2, 1, 2, 4]
    assert math.hypot(lp.quad.pos[0], lp.quad.pos[1] - 12.0) < 1.5 and lp.quad.pos[2] == 0.0


def test_given_jumps_then_counted_per_jump_and_again_from_the_start_of_a_restarted_mission():
    m = mis.Mission()
    wp = lambda seq: mis.MissionItem(seq=seq, frame=REL, command=mis.CMD_WAYPOINT, x=1, y=1, z=5.0)  # noqa: E731
    m.replace([wp(0), wp(1), jump(2, 0, 1), wp(3), jump(4, 3, 0)])
    order = [m.resume().seq]
    while (it := m.advance()) is not None:
        order.append(it.seq)
    assert order == [0, 1, 0, 1, 3] and m.complete  # jump 2 once; jump 4 repeats 0 times: past it, the end
    assert m.resume().seq == 0 and m.jumps == {}  # flown to its end: from item 0, the counts cleared
    m.advance()
    assert m.advance().seq == 0  # jump 2 taken again


@pytest.mark.parametrize("item, code, words", [
    (jump(0, 0, -1), mavlink.MAV_MISSION_INVALID_PARAM2, "repeat"),
    (jump(0, 0, 1.5), mavlink.MAV_MISSION_INVALID_PARAM2, "repeat"),
    (mis.MissionItem(seq=0, frame=mis.FRAME_MISSION, command=mis.CMD_JUMP, param1=math.nan, param2=1.0),
     mavlink.MAV_MISSION_INVALID_PARAM1, "jump target"),
    (mis.MissionItem(seq=0, frame=REL, command=mis.CMD_LOITER_TIME, param1=-2.0, x=473_977_420, y=85_455_940, z=10.0),
     mavlink.MAV_MISSION_INVALID_PARAM1, "hold time"),
])
def test_given_bad_jump_or_loiter_items_then_refused(item, code, words):
    res = mis.check_item(item, 0, 120.0)
    assert res is not None and res[0] == code and words in res[1]


def test_given_a_jump_to_nowhere_or_to_itself_in_an_upload_then_refused_and_the_old_mission_kept(rig):
    good = [mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0)]
    assert _types(upload(rig, good), "MISSION_ACK")[0].type == mavlink.MAV_MISSION_ACCEPTED
    for bad in ([*good, jump(1, 7, 1)], [*good, jump(1, 1, 1)]):
        out = upload(rig, bad)
        ack = _types(out, "MISSION_ACK")[0]
        assert ack.type == mavlink.MAV_MISSION_INVALID_PARAM1
        assert any("jump to item" in t.text for t in _types(out, "STATUSTEXT"))
        assert [it.command for it in rig.ap.mission.items] == [mis.CMD_TAKEOFF]


def test_given_loiter_items_then_a_timed_one_holds_its_time_and_an_unlimited_one_until_moved_on():
    lp = converged()
    items = [mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=6.0),
             item_at(lp, 1, 10.0, 0.0, 6.0, command=mis.CMD_LOITER_TIME, hold_s=4.0),
             item_at(lp, 2, 10.0, 10.0, 8.0, command=mis.CMD_LOITER_UNLIM),
             item_at(lp, 3, 0.0, 10.0, 6.0)]
    items[1] = mis.MissionItem(**{**items[1].__dict__, "param2": 50.0, "param4": 90.0})  # heading, xtrack: not radius, yaw
    for it in items:
        assert mis.check_item(it, it.seq, 120.0) is None
    lp.ap.set_mission(items)
    lp.ap.arm()
    assert lp.ap.start_mission()[0] is Result.ACCEPTED
    reached_at, near_1 = {}, []

    def watch(l):
        for seq in l.ap.mission.reached:
            reached_at.setdefault(seq, l.t_us)
        if math.dist(l.ap.est.pos, (10.0, 0.0, -6.0)) < 1.0:
            near_1.append(l.t_us)
    lp.hooks.append(watch)
    assert lp.run(60, lambda l: 1 in reached_at)
    assert 4_000_000 <= reached_at[1] - near_1[0] <= 4_600_000  # loitered 4 s, within NAV_ACC_RAD (not 50 m)
    assert lp.run(30, lambda l: math.dist(l.ap.est.pos, (10.0, 10.0, -8.0)) < 0.5)
    assert not lp.run(20, lambda l: 2 in reached_at)  # LOITER_UNLIM: still there, item 2 current
    assert lp.ap.mission.current == 2 and math.dist(lp.quad.pos, (10.0, 10.0, -8.0)) < 1.0
    assert lp.ap.set_mission_current(3)[0] is Result.ACCEPTED  # moved on from outside
    assert lp.run(30, lambda l: l.ap.mission.complete)
    assert math.hypot(lp.quad.pos[0], lp.quad.pos[1] - 10.0) < 1.5


def _fly_order(m: mis.Mission, first) -> list[int]:
    order = [first.seq] if first is not None else []
    while (it := m.advance()) is not None:
        order.append(it.seq)
    return order


def test_given_jumps_to_jumps_with_nothing_flown_between_then_the_mission_stops_after_ten():
    """PX4's MAX_JUMP_ITERATION: a chain of jumps that flies nothing ends the mission with the reason,
    at once (not after repeat x items^2 jumps under the core lock)."""
    m = mis.Mission()
    m.replace([jump(0, 1, 10_000), jump(1, 0, 10_000), mis.MissionItem(seq=2, frame=REL, command=mis.CMD_WAYPOINT,
                                                                       x=1, y=1, z=5.0)])
    assert mis.check_mission(m.items) is None
    assert m.resume() is None and m.complete
    assert "jumps in a row" in m.failed and m.jumps == {}


def test_given_a_flown_mission_when_started_again_at_item_0_then_its_jumps_repeat_again():
    wp = lambda seq: mis.MissionItem(seq=seq, frame=REL, command=mis.CMD_WAYPOINT, x=1, y=1, z=5.0)  # noqa: E731
    m = mis.Mission()
    m.replace([wp(0), wp(1), jump(2, 0, 2), wp(3)])
    assert _fly_order(m, m.resume()) == [0, 1, 0, 1, 0, 1, 3] and m.complete
    assert m.set_current(0) is None  # MISSION_START 0 / MISSION_SET_CURRENT 0 on the flown mission
    assert _fly_order(m, m.item()) == [0, 1, 0, 1, 0, 1, 3]


def test_given_set_current_onto_a_jump_then_followed_without_using_a_repeat():
    wp = lambda seq: mis.MissionItem(seq=seq, frame=REL, command=mis.CMD_WAYPOINT, x=1, y=1, z=5.0)  # noqa: E731
    m = mis.Mission()
    m.replace([wp(0), wp(1), jump(2, 0, 1), wp(3)])
    m.resume()
    assert m.set_current(2) is None and m.current == 0 and m.jumps == {}
    assert _fly_order(m, m.item()) == [0, 1, 0, 1, 3]


def test_the_navigator_is_told_once_when_the_mission_starts_from_its_beginning_not_on_a_jump_back():
    wp = lambda seq: mis.MissionItem(seq=seq, frame=REL, command=mis.CMD_WAYPOINT, x=1, y=1, z=5.0)  # noqa: E731
    m = mis.Mission()
    m.replace([wp(0), jump(1, 0, 1), wp(2)])
    assert m.take_from_start() and not m.take_from_start()
    m.resume()
    assert m.advance().seq == 0 and not m.take_from_start()  # jumped back to 0: the same flight goes on
    m.advance(), m.advance()
    assert m.complete and m.resume().seq == 0 and m.take_from_start()  # flown again from the start


def test_given_a_zero_hold_waypoint_jumped_to_thousands_of_times_then_passed_over_steps_not_a_recursion():
    """A waypoint where the vehicle is, and DO_JUMP back to it 2000 times: both valid items. At most
    core.MISSION_ITEMS_PER_STEP items pass in one control step (it used to recurse once per item: RecursionError,
    and no lockstep reply for that payload); the jumps run out over the next steps and the mission goes on."""
    from services.autopilot.core import MISSION_ITEMS_PER_STEP
    from services.common.plan import MissionItem
    from tests.autopilot.test_flight import airborne
    lp = airborne(alt=10.0)
    lat, lon, alt = lp.ap.est.global_position()
    wp = MissionItem(seq=0, frame=5, command=mis.CMD_WAYPOINT, x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=alt)
    jump = MissionItem(seq=1, frame=2, command=mis.CMD_JUMP, param1=0, param2=2000)
    end = MissionItem(seq=2, frame=5, command=mis.CMD_WAYPOINT, x=wp.x, y=wp.y, z=alt, param1=1e6)  # wait there
    lp.ap.set_mission([wp, jump, end])
    assert lp.ap.start_mission()[0] is Result.ACCEPTED
    lp.run(0.02)  # a few control steps: fewer items than the jumps
    assert lp.ap.mission.current in (0, 1)
    assert 2000 // (MISSION_ITEMS_PER_STEP * 5) > 1  # (the test is meaningful: more steps than one are needed)
    assert lp.run(30.0, lambda l: l.ap.mission.current == 2), "the jumps never ran out"
    assert lp.ap.cmd.state is State.MISSION


def test_an_item_with_autocontinue_0_is_reported_reached_and_held_until_the_mission_is_moved_on():
    lp = converged()
    lp.ap.set_mission([mis.MissionItem(seq=0, frame=REL, command=mis.CMD_TAKEOFF, z=5.0),
                       dataclasses.replace(item_at(lp, 1, 10.0, 0.0, 5.0), autocontinue=0),  # PX4: stop there
                       item_at(lp, 2, 10.0, 10.0, 5.0)])
    lp.ap.arm()
    lp.ap.start_mission()
    assert lp.run(40, lambda l: 1 in l.ap.mission.reached)
    lp.run(10.0)
    m = lp.ap.mission
    assert m.current == 1 and not m.complete and m.reached.count(1) == 1 and 2 not in m.reached
    assert math.dist(lp.quad.pos[:2], (10.0, 0.0)) < 0.6 and lp.ap.cmd.state is State.MISSION
    assert lp.ap.set_mission_current(2)[0] is Result.ACCEPTED  # the operator moves it on
    assert lp.run(30, lambda l: l.ap.mission.complete)
    lp.run(3.0)
    assert math.dist(lp.quad.pos[:2], (10.0, 10.0)) < 0.6


def test_a_download_ended_by_its_ack_during_an_upload_of_another_list_does_not_cancel_the_upload(rig):
    items = [item_at(rig, 0, 5.0, 5.0, 5.0), item_at(rig, 1, 10.0, 5.0, 5.0)]
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2))
    rig.send(mav_item(items[0]))
    # meanwhile the ground station downloads the rally points and ends that with MISSION_ACK ACCEPTED
    rig.send(mavlink.MAVLink_mission_request_list_message(1, 1, mavlink.MAV_MISSION_TYPE_RALLY))
    rig.send(mavlink.MAVLink_mission_ack_message(1, 1, mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_RALLY))
    rig.send(mavlink.MAVLink_mission_ack_message(1, 1, mavlink.MAV_MISSION_ERROR, mavlink.MAV_MISSION_TYPE_FENCE))
    assert rig.mi.missions.upload is not None
    out = rig.send(mav_item(items[1]))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_ACCEPTED]
    assert [key(i) for i in rig.ap.mission.items] == [key(i) for i in items]


def test_a_mission_count_from_another_ground_station_during_an_upload_is_refused_and_the_upload_goes_on(rig):
    items = [item_at(rig, 0, 5.0, 5.0, 5.0), item_at(rig, 1, 10.0, 5.0, 5.0)]
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2))
    rig.send(mav_item(items[0]))
    other = mavdefs.MavEndpoint(254, 190)
    out = other.parse(b"".join(rig.mi.handle_mavlink(other.pack(mavlink.MAVLink_mission_count_message(1, 1, 1)))))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_ERROR]
    assert not _types(out, "MISSION_REQUEST_INT")
    out = rig.send(mav_item(items[1]))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_ACCEPTED]
    assert [key(i) for i in rig.ap.mission.items] == [key(i) for i in items]


def test_a_clear_all_from_another_ground_station_during_an_upload_is_refused_and_the_upload_goes_on(rig):
    old = [item_at(rig, 0, 1.0, 1.0, 5.0)]
    upload(rig, old)
    items = [item_at(rig, 0, 5.0, 5.0, 5.0), item_at(rig, 1, 10.0, 5.0, 5.0)]
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2))
    rig.send(mav_item(items[0]))
    other = mavdefs.MavEndpoint(254, 190)
    out = other.parse(b"".join(rig.mi.handle_mavlink(
        other.pack(mavlink.MAVLink_mission_clear_all_message(1, 1, mavlink.MAV_MISSION_TYPE_ALL)))))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_ERROR]
    assert [key(i) for i in rig.ap.mission.items] == [key(i) for i in old] and rig.mi.missions.upload is not None
    out = rig.send(mav_item(items[1]))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_ACCEPTED]
    assert [key(i) for i in rig.ap.mission.items] == [key(i) for i in items]

"""Uploaded geofences: item checks, shapes, the MAVLink fence protocol and the breach in closed loop."""

from __future__ import annotations

import math

import pytest

from services.autopilot import fence
from services.autopilot import mission as mis
from services.autopilot.commander import Result, State
from services.autopilot.control import Setpoint
from services.autopilot.core import Autopilot
from services.common import mavlink as mavdefs
from services.common.mavlink import mavlink
from services.common.plan import MissionItem
from tests.autopilot.test_flight import airborne, stream
from tests.autopilot.test_mission import _types, converged, item_at, key, mav_item, upload

FENCE = mavlink.MAV_MISSION_TYPE_FENCE
GLOBAL_INT = 5
ORIGIN = (47.397742, 8.545594)


def vertex(seq, north, east, command=fence.CMD_POLYGON_INCLUSION, count=4.0, origin=ORIGIN) -> MissionItem:
    lat, lon = mavdefs.gps_from_ned(north, east, *origin)
    return MissionItem(seq=seq, frame=GLOBAL_INT, command=command, param1=count,
                       x=int(round(lat * 1e7)), y=int(round(lon * 1e7)))


def square(first, half, command=fence.CMD_POLYGON_INCLUSION, centre=(0.0, 0.0), origin=ORIGIN) -> list:
    n, e = centre
    corners = [(n - half, e - half), (n - half, e + half), (n + half, e + half), (n + half, e - half)]
    return [vertex(first + i, cn, ce, command, 4.0, origin) for i, (cn, ce) in enumerate(corners)]


def circle(seq, north, east, radius, command=fence.CMD_CIRCLE_EXCLUSION, origin=ORIGIN) -> MissionItem:
    return vertex(seq, north, east, command, radius, origin)


def dataclass_replace(it: MissionItem, **kw) -> MissionItem:
    return MissionItem(**{**it.__dict__, **kw})


def local(items) -> fence.LocalFence:
    shapes, bad = fence.shapes_of(items)
    assert bad is None
    return fence.LocalFence(shapes, *ORIGIN)


# -- pure: items and shapes --------------------------------------------------------------------------
@pytest.mark.parametrize("change, code, words", [
    ({"seq": 3}, mavlink.MAV_MISSION_INVALID_SEQUENCE, "expected"),
    ({"command": mis.CMD_WAYPOINT}, mavlink.MAV_MISSION_UNSUPPORTED, "not a fence command"),
    ({"frame": 1}, mavlink.MAV_MISSION_UNSUPPORTED_FRAME, "frame 1"),
    ({"x": 950_000_000}, mavlink.MAV_MISSION_INVALID_PARAM5_X, "latitude"),
    ({"x": 0, "y": 0}, mavlink.MAV_MISSION_INVALID_PARAM5_X, "latitude"),
    ({"y": 1_900_000_000}, mavlink.MAV_MISSION_INVALID_PARAM6_Y, "longitude"),
    ({"param1": 2.0}, mavlink.MAV_MISSION_INVALID_PARAM1, "vertex count"),
    ({"param1": 3.5}, mavlink.MAV_MISSION_INVALID_PARAM1, "vertex count"),
    ({"param1": math.nan}, mavlink.MAV_MISSION_INVALID_PARAM1, "vertex count"),
    ({"command": fence.CMD_CIRCLE_INCLUSION, "param1": 0.0}, mavlink.MAV_MISSION_INVALID_PARAM1, "radius"),
    ({"command": fence.CMD_CIRCLE_EXCLUSION, "param1": -5.0}, mavlink.MAV_MISSION_INVALID_PARAM1, "radius"),
    ({"command": fence.CMD_CIRCLE_EXCLUSION, "param1": math.inf}, mavlink.MAV_MISSION_INVALID_PARAM1, "radius"),
])
def test_given_a_bad_fence_item_when_checked_then_its_mission_result_and_reason(change, code, words):
    good = vertex(0, 10.0, 10.0)
    assert fence.check_item(good, 0) is None
    res = fence.check_item(dataclass_replace(good, **change), 0)
    assert res is not None and res[0] == code and words in res[1]


def test_given_polygons_circles_and_a_return_point_then_shapes_in_order_and_bad_groupings_refused():
    ret = dataclass_replace(vertex(0, 0.0, 0.0), command=fence.CMD_RETURN_POINT, param1=0.0)
    items = [ret] + square(1, 50.0) + [circle(5, 20.0, 0.0, 8.0)]
    shapes, bad = fence.shapes_of(items)
    assert bad is None
    assert [(s.command, s.seq, len(s.vertices)) for s in shapes] == [
        (fence.CMD_POLYGON_INCLUSION, 1, 4), (fence.CMD_CIRCLE_EXCLUSION, 5, 1)]
    assert shapes[1].radius_m == 8.0
    # three vertices of a polygon that says four
    short = square(0, 50.0)[:3] + [circle(3, 20.0, 0.0, 8.0)]
    assert fence.shapes_of(short)[1][0] == mavlink.MAV_MISSION_INVALID_PARAM1
    assert fence.shapes_of(square(0, 50.0)[:3])[1][0] == mavlink.MAV_MISSION_INVALID_PARAM1
    # two polygons' vertices interleaved
    mixed = square(0, 50.0)
    mixed[2] = dataclass_replace(mixed[2], command=fence.CMD_POLYGON_EXCLUSION)
    assert "4 vertices" in fence.shapes_of(mixed)[1][1]
    two_returns = [ret, dataclass_replace(ret, seq=1)]
    assert "second return point" in fence.shapes_of(two_returns)[1][1]


def test_inside_an_inclusion_and_outside_every_exclusion_as_px4():
    f = local(square(0, 50.0) + [circle(4, 20.0, 0.0, 8.0)])
    assert f.violated(0.0, 0.0) is None
    assert f.violated(49.0, -49.0) is None
    out = f.violated(51.0, 0.0)
    assert out is not None and out.command == fence.CMD_POLYGON_INCLUSION and out.seq == 0
    hole = f.violated(20.0, 7.0)
    assert hole is not None and hole.command == fence.CMD_CIRCLE_EXCLUSION and "fence item 4" in hole.name
    assert f.violated(20.0, 8.5) is None
    # two inclusion shapes: their union (inside one is enough), outside both is a violation
    g = local(square(0, 50.0) + square(4, 50.0, centre=(60.0, 0.0)))
    assert g.violated(30.0, 0.0) is None and g.violated(0.0, 0.0) is None and g.violated(90.0, 0.0) is None
    assert g.violated(130.0, 0.0).seq == 0 and g.violated(0.0, 60.0).seq == 0
    # a concave (L-shaped) exclusion polygon
    ell = [(0, 0), (0, 30), (10, 30), (10, 10), (30, 10), (30, 0)]
    h = local([vertex(i, n, e, fence.CMD_POLYGON_EXCLUSION, 6.0) for i, (n, e) in enumerate(ell)])
    assert h.violated(5.0, 20.0) is not None and h.violated(20.0, 5.0) is not None
    assert h.violated(20.0, 20.0) is None and h.violated(-1.0, 5.0) is None


def test_without_drops_only_the_shapes_a_point_violates():
    f = local(square(0, 50.0) + [circle(4, 0.0, 0.0, 5.0), circle(5, 30.0, 0.0, 5.0)])
    kept, dropped = f.without(0.0, 0.0)
    assert [s.seq for s in dropped] == [4]
    assert [s.seq for s in kept.shapes] == [0, 5]
    assert kept.violated(30.0, 0.0) is not None and kept.violated(0.0, 0.0) is None
    same, none = kept.without(0.0, 0.0)
    assert same is kept and none == []


# -- the MAVLink fence protocol ----------------------------------------------------------------------
def fence_items(rig) -> list:
    o = (rig.ap.est.origin_lat_deg, rig.ap.est.origin_lon_deg)
    ret = dataclass_replace(vertex(0, 0.0, 0.0, origin=o), command=fence.CMD_RETURN_POINT, param1=0.0, z=30.0)
    return [ret] + square(1, 60.0, origin=o) + [circle(5, 30.0, 0.0, 10.0, origin=o)]


def fence_item_msg(it: MissionItem, target=1):
    return mav_item(it, target, FENCE)


def upload_fence(rig, items) -> list:
    return upload(rig, items, FENCE)


def test_given_a_fence_upload_then_acked_stored_downloaded_the_same_and_the_mission_untouched(rig):
    mission = [item_at(rig, 0, 5.0, 5.0, 5.0)]
    upload(rig, mission)
    items = fence_items(rig)
    out = upload_fence(rig, items)
    assert [(a.type, a.mission_type) for a in _types(out, "MISSION_ACK")] == [(mavlink.MAV_MISSION_ACCEPTED, FENCE)]
    assert [key(i) for i in rig.ap.fence_items] == [key(i) for i in items]
    assert [key(i) for i in rig.ap.mission.items] == [key(i) for i in mission]
    out = rig.send(mavlink.MAVLink_mission_request_list_message(1, 1, FENCE))
    assert [(c.count, c.mission_type) for c in _types(out, "MISSION_COUNT")] == [(len(items), FENCE)]
    got = []
    for seq in range(len(items)):
        got += _types(rig.send(mavlink.MAVLink_mission_request_int_message(1, 1, seq, FENCE)), "MISSION_ITEM_INT")
    assert [(g.seq, g.command, g.x, g.y, g.param1, g.mission_type, g.current) for g in got] == \
        [(i.seq, i.command, i.x, i.y, i.param1, FENCE, 0) for i in items]
    # the lost final ACK: the last item again is acknowledged again
    again = rig.send(fence_item_msg(items[-1]))
    assert [(a.type, a.mission_type) for a in _types(again, "MISSION_ACK")] == [(mavlink.MAV_MISSION_ACCEPTED, FENCE)]
    # clearing the fence leaves the mission; clearing all clears both
    rig.send(mavlink.MAVLink_mission_clear_all_message(1, 1, FENCE))
    assert rig.ap.fence_items == [] and len(rig.ap.mission.items) == 1
    upload_fence(rig, items)
    rig.send(mavlink.MAVLink_mission_clear_all_message(1, 1, mavlink.MAV_MISSION_TYPE_ALL))
    assert rig.ap.fence_items == [] and rig.ap.mission.items == ()


def test_given_a_bad_fence_upload_then_refused_with_its_result_and_the_old_fence_kept(rig):
    items = fence_items(rig)
    upload_fence(rig, items)
    bad = square(0, 40.0, origin=(rig.ap.est.origin_lat_deg, rig.ap.est.origin_lon_deg))[:3]
    out = upload_fence(rig, bad)  # a polygon of 4 vertices with 3
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_INVALID_PARAM1]
    assert any("4 vertices" in s.text for s in _types(out, "STATUSTEXT"))
    out = rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2, FENCE))
    out = rig.send(fence_item_msg(dataclass_replace(items[1], seq=0, param1=2.0)))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_INVALID_PARAM1]
    out = rig.send(mavlink.MAVLink_mission_count_message(1, 1, fence.MAX_FENCE_ITEMS + 1, FENCE))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_NO_SPACE]
    assert [key(i) for i in rig.ap.fence_items] == [key(i) for i in items]
    assert rig.mi.missions.upload is None


# -- the fence in closed loop ------------------------------------------------------------------------
def origin_of(lp) -> tuple[float, float]:
    return (lp.ap.est.origin_lat_deg, lp.ap.est.origin_lon_deg)


def test_given_an_exclusion_circle_ahead_when_flying_into_it_then_held_outside_with_the_reason():
    lp = airborne()
    lp.ap.set_fence([circle(0, 30.0, 0.0, 10.0, origin=origin_of(lp))])
    sp = Setpoint(vel=(4.0, 0.0, 0.0))
    stream(lp, sp, 0.3)
    assert lp.ap.offboard()[0] is Result.ACCEPTED
    assert stream(lp, sp, 15.0, until=lambda l: l.ap.cmd.state is State.HOLD)
    assert any("geofence" in e[1] and "exclusion circle (fence item 0)" in e[1] for e in lp.ap.cmd.events)
    lp.run(3.0)
    n, e = lp.ap.est.pos[0], lp.ap.est.pos[1]
    assert math.hypot(n - 30.0, e) > 10.0 - 1.0  # the braking point was tested: it stops at the edge


def test_given_a_fence_that_does_not_contain_home_then_that_shape_is_not_applied_and_said_so():
    lp = converged()
    o = origin_of(lp)
    lp.ap.set_fence(square(0, 20.0, centre=(100.0, 0.0), origin=o) + [circle(4, 60.0, 0.0, 5.0, origin=o)])
    lp.ap.supervise()
    texts = [t for _, t in lp.ap.cmd.events]
    assert any("doesn't contain Home position" in t and "inclusion polygon (fence item 0)" in t for t in texts)
    assert lp.ap.health.inside_geofence  # the polygon was dropped; the circle stays
    assert lp.ap.arm()[0] is Result.ACCEPTED
    # what the vehicle reports applying (VehicleFence, for the safety monitor): the circle only; before the
    # estimator has an origin, nothing (it applies nothing yet, and has dropped nothing)
    bare = Autopilot()
    bare.set_fence(lp.ap.fence_items)
    assert bare.applied_fence() == ([], [])
    applied, dropped = lp.ap.applied_fence()
    assert [s.seq for s in applied] == [4] and [s.seq for s in dropped] == [0]
    lp.ap.set_fence([])
    assert lp.ap.applied_fence() == ([], [])


def test_each_fence_change_is_counted_once_with_or_without_an_origin():
    """Autopilot.fence_changes tells the adapter to publish VehicleFence again: one change, one count."""
    lp = converged()
    o = origin_of(lp)
    for ap in (lp.ap, Autopilot()):  # the estimator has an origin (the fence is projected at once), or not yet
        before = ap.fence_changes
        ap.set_fence([circle(0, 30.0, 0.0, 10.0, origin=o)])
        assert ap.fence_changes == before + 1
        ap.set_fence([])
        assert ap.fence_changes == before + 2


def test_given_a_mission_item_inside_an_exclusion_zone_then_the_mission_is_refused():
    lp = converged()
    o = origin_of(lp)
    lp.ap.set_fence([circle(0, 30.0, 0.0, 10.0, origin=o)])
    lp.ap.set_mission([item_at(lp, 0, 32.0, 2.0, 10.0)])
    res, why = lp.ap.start_mission()
    assert res is Result.DENIED and "item 0" in why and "exclusion circle" in why
    lp.ap.set_mission([item_at(lp, 0, 0.0, 30.0, 10.0)])
    assert lp.ap.mission_check() is None


def test_given_a_mission_upload_in_progress_when_a_fence_count_comes_then_refused_busy_and_the_upload_goes_on(rig):
    items = [item_at(rig, 0, 5.0, 5.0, 5.0), item_at(rig, 1, 8.0, 5.0, 5.0)]
    out = rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2))
    out = rig.send(mavlink.MAVLink_mission_item_int_message(1, 1, 0, items[0].frame, items[0].command, 0, 1, 0, 0,
                                                            0, math.nan, items[0].x, items[0].y, items[0].z))
    assert [r.seq for r in _types(out, "MISSION_REQUEST_INT")] == [1]
    busy = rig.send(mavlink.MAVLink_mission_count_message(1, 1, 0, FENCE))
    assert [(a.type, a.mission_type) for a in _types(busy, "MISSION_ACK")] == [(mavlink.MAV_MISSION_ERROR, FENCE)]
    out = rig.send(mavlink.MAVLink_mission_item_int_message(1, 1, 1, items[1].frame, items[1].command, 0, 1, 0, 0,
                                                            0, math.nan, items[1].x, items[1].y, items[1].z))
    assert [a.type for a in _types(out, "MISSION_ACK")] == [mavlink.MAV_MISSION_ACCEPTED]
    assert [key(i) for i in rig.ap.mission.items] == [key(i) for i in items]


def test_given_items_that_make_no_fence_then_shapes_of_and_set_fence_refuse_them_without_hanging():
    zero = vertex(0, 10.0, 10.0, count=0.0)
    assert fence.shapes_of([zero])[1][0] == mavlink.MAV_MISSION_INVALID_PARAM1
    assert fence.shapes_of([vertex(0, 1.0, 1.0, count=math.nan)])[1][0] == mavlink.MAV_MISSION_INVALID_PARAM1
    lp = converged()
    with pytest.raises(ValueError, match="4 vertices"):
        lp.ap.set_fence(square(0, 50.0, origin=origin_of(lp))[:3])
    assert lp.ap.fence_items == []


def test_given_gf_action_changed_then_which_shapes_apply_is_decided_again():
    lp = airborne()
    sp = Setpoint(pos=(20.0, 0.0, -10.0))
    stream(lp, sp, 0.3)
    assert lp.ap.offboard()[0] is Result.ACCEPTED
    stream(lp, sp, 10.0)  # 20 m from home
    assert lp.ap.est.pos[0] > 18.0
    lp.ap.set_param("GF_ACTION", 0.0)  # no breach action: a no-fly circle around the flying vehicle is kept
    lp.ap.set_fence([circle(0, lp.ap.est.pos[0], lp.ap.est.pos[1], 5.0, origin=origin_of(lp))])
    assert [s.seq for s in lp.ap._local_fence().shapes] == [0]
    lp.ap.set_param("GF_ACTION", 2.0)  # hold: a fence that the vehicle violates now is not applied
    assert lp.ap._local_fence().shapes == []
    assert any("doesn't contain current vehicle position" in t for _, t in lp.ap.cmd.events)
    stream(lp, sp, 1.0)
    assert lp.ap.cmd.state is State.OFFBOARD and lp.ap.health.inside_geofence  # no breach failsafe


def test_several_inclusion_shapes_are_their_union_as_in_px4():
    """PX4's Geofence::isInsidePolygonOrCircle: inside ANY inclusion shape (and outside every exclusion)."""
    f = local([circle(0, 0.0, 0.0, 30.0, fence.CMD_CIRCLE_INCLUSION), circle(1, 0.0, 20.0, 30.0, fence.CMD_CIRCLE_INCLUSION),
               circle(2, 0.0, 10.0, 3.0)])
    assert f.violated(0.0, 45.0) is None and f.violated(0.0, -25.0) is None  # in one of the two
    assert f.violated(0.0, 60.0).seq == 0  # in neither: the first inclusion shape is named
    assert f.violated(0.0, 10.0).seq == 2  # in both, but in the exclusion circle
    same, dropped = f.without(0.0, 45.0)  # home in one inclusion circle only: nothing dropped
    assert same is f and dropped == []
    kept, dropped = f.without(0.0, 60.0)  # home in neither: both inclusion circles go
    assert [s.seq for s in dropped] == [0, 1] and [s.seq for s in kept.shapes] == [2]


def test_the_adapter_publishes_the_applied_fence_once_the_first_gps_fix_decides_it():
    """A fence loaded (or uploaded) before the estimator has an origin applies nothing yet; when the sim
    path sets the origin and the drop rule runs, VehicleFence goes out at once (not a housekeeping period
    later), without the shape that home violates."""
    import queue as _queue

    from services.autopilot.adapter import AutopilotAdapter, AutopilotSettings
    from services.common import codec, keys
    from services.common.messages import VehicleFence
    from services.common.zenoh_settings import ZenohSettings
    from tests.autopilot.test_mavlink_iface import gps, sensor

    class _Sample:
        def __init__(self, data, key):
            self.payload, self.key_expr = type("P", (), {"to_bytes": lambda _self: data})(), key

    got: _queue.Queue = _queue.Queue()
    with ZenohSettings(mode="peer", connect=[], listen=[]).open() as session:
        a = AutopilotAdapter(session, AutopilotSettings(vehicle_id=0, udp=False, run="fz"))
        a.bind_run("fz")
        sub = session.declare_subscriber(keys.uav_key("fz", 0, "fence"),
                                         lambda s: got.put(codec.decode(VehicleFence, s.payload.to_bytes())))
        try:
            a.ap.set_fence(square(0, 20.0, centre=(100.0, 0.0)) + [circle(4, 60.0, 0.0, 5.0)])  # polygon misses home
            a._publish_fence(again=True)
            first = got.get(timeout=5)
            assert first.shapes == [] and first.not_applied_seqs == []  # no origin: nothing applies yet
            t = 1_000_000
            while not a.ap.est.origin_set:
                data = sensor(t) + (gps(t) if (t // 4000) % 25 == 0 else b"")
                a._on_sensor(_Sample(data, keys.uav_key("fz", 0, "sim_sensor")))
                t += 4000
            for _ in range(30):  # the next geofence test (every 25 steps) decides it
                a._on_sensor(_Sample(sensor(t), keys.uav_key("fz", 0, "sim_sensor")))
                t += 4000
            decided = got.get(timeout=5)
            assert [s.seq for s in decided.shapes] == [4] and decided.not_applied_seqs == [0]
        finally:
            sub.undeclare()
            a.close()

"""The monitor checks the uploaded fence shapes each vehicle's autopilot applies (VehicleFence), on truth."""

import pytest

from services.common import mavlink as mav
from services.common.messages import FenceShape, VehicleFence
from services.safety.core import MonitorConfig, SafetyMonitor

from .helpers import world


def latlon(x_east_m, y_north_m):
    return mav.gps_from_ned(y_north_m, x_east_m)  # the world origin


def fence(uav, *shapes, run="r1"):
    return VehicleFence(run_id=run, uav_id=uav, shapes=list(shapes))


def fly(m, xs, uav=0, y=0.0, z=10.0, dt=0.1):
    events, actions = [], []
    for k, x in enumerate(xs):
        out = m.world_state(world(k * dt, [(uav, (x, y, z), (0, 0, 0))]), k * dt)
        events += out.events
        actions += out.actions
    return events, actions


def test_a_vehicle_inside_an_exclusion_circle_is_a_geofence_breach_that_ends_past_the_margin():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, clear_margin_m=0.5, clear_hold_s=0.3), "r1")
    # a 10 m no-fly circle 30 m east of the world origin, applied by vehicle 0 only
    assert m.vehicle_fence(fence(0, FenceShape(kind="exclusion", seq=2, vertices_deg=[latlon(30, 0)], radius_m=10)))
    # vehicle 0 flies east into it, then back out; 19.8 m (inside the 0.5 m band) does not clear it yet
    xs = [0, 15, 21, 25, 21, 19.8, 19.8, 19.8, 19.8, 19.8, 19, 19, 19, 19, 19, 19]
    events, actions = fly(m, xs)
    assert [(e.kind, e.phase, round(e.t_sim_s, 1)) for e in events] == [("geofence", "start", 0.2),
                                                                         ("geofence", "end", 1.3)]
    assert "inside the exclusion circle (fence item 2)" in events[0].detail
    assert [(a.kind, a.uav_ids) for a in actions] == [("hold", [0])]  # the default on_geofence
    # the same positions for another vehicle, which has no such fence: nothing
    assert fly(SafetyMonitor(MonitorConfig(require_heartbeat=False), "r1"), xs, uav=1) == ([], [])


def test_outside_an_inclusion_polygon_is_a_breach_and_an_emptied_fence_ends_the_episode():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, clear_hold_s=0.2), "r1")
    square = [latlon(-20, -20), latlon(20, -20), latlon(20, 20), latlon(-20, 20)]
    m.vehicle_fence(fence(0, FenceShape(kind="inclusion", seq=0, vertices_deg=square)))
    assert m.fence_breach(0, (0, 0, 10)) == ""
    assert m.fence_breach(0, (19.8, 0, 10), margin_m=0.5).startswith("within 0.5 m of the edge")
    assert m.fence_breach(0, (0, 25, 10)) == "outside the inclusion polygon (fence item 0)"
    events, _ = fly(m, [0, 10, 25, 30, 30])
    assert [(e.kind, e.phase) for e in events] == [("geofence", "start")]
    # the operator clears the fence: still at 30 m, the episode ends after the hold time
    assert m.vehicle_fence(fence(0))
    assert not m.vehicle_fence(fence(0))  # no change
    more, _ = fly(m, [30] * 5)
    assert [(e.kind, e.phase) for e in more] == [("geofence", "end")]
    assert m.snapshot()["fence_shapes"] == {}


def test_the_world_box_still_applies_with_an_uploaded_fence():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, geofence_xy_m=50), "r1")
    m.vehicle_fence(fence(0, FenceShape(kind="exclusion", seq=0, vertices_deg=[latlon(0, 30)], radius_m=5)))
    assert m.fence_breach(0, (60, 0, 10)).startswith("|x|=60.0 m > 50 m")
    assert m.snapshot()["fence_shapes"] == {"0": 1}


@pytest.mark.parametrize("shape, why", [
    (dict(kind="keepout", seq=0, vertices_deg=[(47.0, 8.0)], radius_m=5), "kind"),
    (dict(kind="exclusion", seq=0, vertices_deg=[(47.0, 8.0), (47.1, 8.0)], radius_m=5), "one vertex"),
    (dict(kind="inclusion", seq=0, vertices_deg=[(47.0, 8.0), (47.1, 8.0)]), "3 to 64 vertices"),
    (dict(kind="inclusion", seq=0, vertices_deg=[(float("nan"), 8.0)], radius_m=5), "latitude/longitude"),
    (dict(kind="inclusion", seq=0, vertices_deg=[(47.0, 8.0)], radius_m=float("nan")), "radius_m"),
])
def test_malformed_fence_shapes_are_rejected_by_the_codec_with_the_reason(shape, why):
    from services.common import codec
    good = codec.encode(fence(0, FenceShape(kind="inclusion", seq=0, vertices_deg=[(47.0, 8.0)], radius_m=5)))
    assert codec.decode(VehicleFence, good).shapes[0].radius_m == 5.0
    bad = codec.encode(VehicleFence(run_id="r1", uav_id=0, shapes=[FenceShape(**shape)]))
    with pytest.raises(codec.DecodeError, match=why):
        codec.decode(VehicleFence, bad)


def test_several_inclusion_circles_are_their_union_and_the_margin_holds_inside_the_union():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False), "r1")
    m.vehicle_fence(fence(0, FenceShape(kind="inclusion", seq=0, vertices_deg=[latlon(0, 0)], radius_m=30),
                          FenceShape(kind="inclusion", seq=1, vertices_deg=[latlon(20, 0)], radius_m=30)))
    assert m.fence_breach(0, (45, 0, 10)) == "" and m.fence_breach(0, (-25, 0, 10)) == ""
    assert m.fence_breach(0, (60, 0, 10)) == "outside the inclusion circle (fence item 0)"
    assert m.fence_breach(0, (49.8, 0, 10), margin_m=0.5) != ""  # 0.2 m inside the union's edge
    assert m.fence_breach(0, (29.8, 0, 10), margin_m=0.5) == ""  # near circle 0's edge, deep inside circle 1


def test_the_seam_of_two_adjacent_inclusion_polygons_is_not_an_edge():
    """Hovering on the shared edge of two squares is deep inside their union: the episode must end there."""
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, clear_hold_s=0.2), "r1")
    west = [latlon(-20, -20), latlon(0, -20), latlon(0, 20), latlon(-20, 20)]
    east = [latlon(0, -20), latlon(20, -20), latlon(20, 20), latlon(0, 20)]
    m.vehicle_fence(fence(0, FenceShape(kind="inclusion", seq=0, vertices_deg=west),
                          FenceShape(kind="inclusion", seq=4, vertices_deg=east)))
    assert m.fence_breach(0, (0.2, 0, 10), margin_m=0.5) == ""
    assert m.fence_breach(0, (19.8, 0, 10), margin_m=0.5) != ""  # the union's real edge
    events, _ = fly(m, [10, 22, 22, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2])
    assert [(e.kind, e.phase) for e in events] == [("geofence", "start"), ("geofence", "end")]

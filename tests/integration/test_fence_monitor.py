"""Real processes: an autopilot publishes the fence it applies, and the safety monitor checks it on truth.

hub + physics + 1 autopilot + ``skylane safety``. A ground station (this test, over Zenoh MAVLink) sets
GF_ACTION to 0 (the autopilot only warns, as PX4 with GF_ACTION=0) and uploads a no-fly circle 12 m east of
the vehicle; it takes off and flies east in OFFBOARD. The autopilot does not stop it, the independent
monitor does: a geofence event naming the circle, and its HOLD command obeyed.
"""

import math
import queue
import threading

import pytest

from services.common import codec, keys
from services.common import mavlink as mavdefs
from services.common.mavclient import ZenohMavClient
from services.common.mavlink import PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_AUTO_LOITER, mavlink, px4_mode_parts
from services.common.messages import SafetyEvent, VehicleFence
from services.common.plan import MissionItem
from services.deploy.harness import local_stack

pytestmark = pytest.mark.integration
VELOCITY_ONLY = 0b0000_1101_1100_0111  # vx, vy, vz used (PX4 type_mask)


def test_the_monitor_holds_a_vehicle_whose_autopilot_only_warns_inside_an_uploaded_no_fly_circle(world_watch):
    with local_stack(drones=1, clock="realtime", services=("physics", "autopilots", "safety")) as stack:
        run, session = stack.cfg.run, stack.session
        ww = world_watch(session, run)
        fences: queue.Queue = queue.Queue()
        events: queue.Queue = queue.Queue()
        subs = [session.declare_subscriber(keys.uav_key(run, 0, "fence"),
                                           lambda s: fences.put(codec.decode(VehicleFence, s.payload.to_bytes()))),
                session.declare_subscriber(keys.run_key(run, "safety_event"),
                                           lambda s: events.put(codec.decode(SafetyEvent, s.payload.to_bytes())))]
        c = ZenohMavClient(session, run, 0)
        stop = threading.Event()
        vel = [0.0, 0.0, 0.0]

        def stream():  # the offboard setpoint stream PX4 requires, at 20 Hz
            while not stop.is_set():
                c.send(mavlink.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0, 0, 0, *vel, 0, 0, 0, 0, 0))
                stop.wait(0.05)

        th = threading.Thread(target=stream, daemon=True)
        try:
            # the first VehicleFence (every second): nothing uploaded yet
            assert fences.get(timeout=30).shapes == []
            gp = c.wait_message("GLOBAL_POSITION_INT", 30, lambda m: m.lat != 0)
            assert gp is not None
            lat, lon = mavdefs.gps_from_ned(0.0, 12.0, gp.lat * 1e-7, gp.lon * 1e-7)
            with c.tap("PARAM_VALUE") as values:  # every PARAM_VALUE from before the PARAM_SET goes out
                c.send(mavlink.MAVLink_param_set_message(1, 1, b"GF_ACTION", 0.0, mavlink.MAV_PARAM_TYPE_INT32))
                v = values.get(timeout=10)
                while v.param_id != "GF_ACTION":
                    v = values.get(timeout=10)
            assert v.param_value == 0.0
            circle = MissionItem(seq=0, frame=mavlink.MAV_FRAME_GLOBAL_INT, command=mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
                                 param1=5.0, x=int(round(lat * 1e7)), y=int(round(lon * 1e7)))
            result, why = c.upload_mission([circle], mavlink.MAV_MISSION_TYPE_FENCE)
            assert result == mavlink.MAV_MISSION_ACCEPTED, why
            got = fences.get(timeout=10)  # on the change, not a second later
            while not got.shapes:
                got = fences.get(timeout=10)
            assert [(s.kind, s.seq, s.radius_m) for s in got.shapes] == [("exclusion", 0, 5.0)]
            assert got.shapes[0].vertices_deg[0] == pytest.approx((lat, lon), abs=1e-7)
            # take off, then east at 3 m/s in OFFBOARD
            assert c.arm()
            z0 = ww.last.vehicles[0].pos_enu_m[2]
            ack, why = c.command_until_accepted(20, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 5.0)
            assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, why
            assert ww.wait(lambda ws: ws.vehicles[0].pos_enu_m[2] - z0 > 4.0, 60), "never climbed"
            th.start()
            ack, why = c.command_until_accepted(10, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                PX4_MAIN_OFFBOARD)
            # (the first setpoints may not be there yet: TEMPORARILY_REJECTED, as PX4, and asked again)
            assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, why
            x0 = ww.last.vehicles[0].pos_enu_m[0]
            vel[1] = 3.0  # NED: east
            ev = events.get(timeout=60)
            while ev.kind != "geofence":
                ev = events.get(timeout=60)
            assert ev.phase == "start" and ev.uav_ids == [0] and ev.action == "hold"
            assert "inside the exclusion circle (fence item 0)" in ev.detail
            assert ww.last.vehicles[0].pos_enu_m[0] > x0 + 5.0  # it flew into the circle (12 - 5 m east)
            # the autopilot obeys the monitor: AUTO.LOITER, and it stops although the stream goes on
            hb = c.wait_message("HEARTBEAT", 10, lambda m: px4_mode_parts(m.custom_mode) == (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER))
            assert hb is not None
            assert ww.wait(lambda ws: math.hypot(*ws.vehicles[0].vel_enu_mps[:2]) < 0.5, 30), "did not stop"
        finally:
            stop.set()
            if th.is_alive():
                th.join(2)
            c.close()
            for s in subs:
                s.undeclare()

"""The simulation core end to end: hub, physics and autopilots as separate processes over Zenoh."""

import math
import os
import threading
import time

import pytest

from services.common.mavclient import ZenohMavClient
from services.common.mavlink import PX4_MAIN_OFFBOARD, mavlink, px4_mode_parts
from services.deploy.harness import local_stack

pytestmark = pytest.mark.integration

VELOCITY_ONLY = 0b0000_1101_1100_0111  # PX4 type_mask: velocity setpoint, ignore the rest


def command_until_accepted(conn, target_system: int, cmd: int, *params: float, timeout_s: float = 30.0) -> bool:
    """COMMAND_LONG over a pymavlink connection, again every second until ACCEPTED (arming, for one, waits
    for the estimator to converge)."""
    p = list(params) + [0.0] * (7 - len(params))
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        conn.mav.command_long_send(target_system, 1, cmd, 0, *p)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        if ack is not None and ack.command == cmd and ack.result == mavlink.MAV_RESULT_ACCEPTED:
            return True
    return False


def test_stack_comes_up_with_every_vehicle_on_the_ground_and_live(world_watch):
    with local_stack(drones=3, clock="realtime") as stack:
        assert set(stack.children) == {"hub", "physics", "autopilot-0", "autopilot-1", "autopilot-2"}
        ww = world_watch(stack.session, stack.cfg.run)
        assert ww.wait(lambda ws: len(ws.vehicles) == 3 and all(v.alive for v in ws.vehicles), 30)
        t0 = ww.last.t_sim_s
        assert ww.wait(lambda ws: ws.t_sim_s > t0 + 1.0, 30)
        for v in ww.last.vehicles:
            assert abs(v.pos_enu_m[2]) < 0.5, f"vehicle {v.uav_id} not resting on the ground: {v.pos_enu_m}"
            assert not v.collided
            assert math.hypot(*v.vel_enu_mps) < 0.2
        # physics' proximity sensor reaches MAVLink clients: vehicle 2's autopilot sends its readings on
        client = ZenohMavClient(stack.session, stack.cfg.run, 2)
        try:
            m = client.wait_message("OBSTACLE_DISTANCE", 10.0)
            assert m is not None and m.get_srcSystem() == 3
            assert m.increment_f == 22.5 and m.max_distance == 3000 and m.frame == mavlink.MAV_FRAME_BODY_FRD
            assert all(0 <= d <= 3001 for d in m.distances[:16]) and set(m.distances[16:]) == {65535}
        finally:
            client.close()


@pytest.mark.parametrize("clock, physics_args", [
    ("lockstep", []), ("realtime", ["--realtime-batch", "2"]),
    ("lockstep", ["--gps-bias-xy-m", "1", "--gps-bias-z-m", "2"])], ids=["lockstep", "realtime-batch2", "gps-error"])
def test_takeoff_then_hold_altitude_within_half_a_metre_in_wind(world_watch, clock, physics_args):
    """Also in real time with sensor frames batched by two (commands held for two steps), and with a GPS that
    wanders about PX4 SITL's 1 m horizontally and 2 m vertically (the altitude is the baro's): within 0.5 m."""
    target = 10.0
    with local_stack(drones=1, clock=clock, extra={"physics": physics_args}) as stack:
        ww = world_watch(stack.session, stack.cfg.run)
        client = ZenohMavClient(stack.session, stack.cfg.run, 0)
        try:
            assert ww.wait(lambda ws: ws.vehicles and ws.vehicles[0].alive, 30)
            assert ww.last.wind_enu_mps[0] == pytest.approx(2.5, abs=0.01), "default world wind is 2.5 m/s along X"
            # the take-off altitude is above home, as on PX4: home is where the vehicle rests, its centre of
            # mass 0.35 m above the ground, so heights are measured from there
            z0 = ww.last.vehicles[0].pos_enu_m[2]
            assert 0.0 < z0 < 0.5
            assert client.arm()
            client.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, target)
            assert ww.wait(lambda ws: ws.vehicles[0].pos_enu_m[2] - z0 > target - 0.5, 120), "never reached altitude"
            t_reached = ww.last.t_sim_s
            assert ww.wait(lambda ws: ws.t_sim_s > t_reached + 5.0, 120)  # settle
            t_hold = ww.last.t_sim_s
            assert ww.wait(lambda ws: ws.t_sim_s > t_hold + 15.0, 180)
            with ww.cond:
                zs = [ws.vehicles[0].pos_enu_m[2] - z0 for ws in ww.history if ws.t_sim_s >= t_hold]
            assert len(zs) > 100
            assert max(abs(z - target) for z in zs) <= 0.5, f"altitude above home left 10 +- 0.5 m: {min(zs):.2f}..{max(zs):.2f}"
            assert not ww.last.vehicles[0].collided
        finally:
            client.close()


def test_pymavlink_over_udp_arms_switches_to_offboard_and_moves_the_vehicle(world_watch):
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    with local_stack(drones=2, clock="realtime", udp=True) as stack:
        ww = world_watch(stack.session, stack.cfg.run)
        port = stack.cfg.udp_offboard_base + 1  # vehicle 1, as PX4 SITL instance 1
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                          dialect="common")
        stop = threading.Event()
        vel = [0.0, 0.0, 0.0]

        def stream():  # an offboard setpoint stream at 20 Hz, as PX4 requires before OFFBOARD
            while not stop.is_set():
                conn.mav.set_position_target_local_ned_send(0, 2, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY,
                                                            0, 0, 0, vel[0], vel[1], vel[2], 0, 0, 0, 0, 0)
                stop.wait(0.05)

        th = None
        try:
            hb = conn.wait_heartbeat(timeout=30)
            assert hb is not None and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
            assert conn.target_system == 2
            assert ww.wait(lambda ws: len(ws.vehicles) == 2 and ws.vehicles[1].alive, 30)
            start = ww.last.vehicles[1].pos_enu_m
            th = threading.Thread(target=stream, daemon=True)
            th.start()

            def command(cmd, *p):
                return command_until_accepted(conn, 2, cmd, *p)

            assert command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_OFFBOARD)
            assert command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
            assert hb is not None and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert px4_mode_parts(hb.custom_mode)[0] == PX4_MAIN_OFFBOARD
            vel[2] = -2.0  # climb (NED: z down)
            assert ww.wait(lambda ws: ws.vehicles[1].pos_enu_m[2] > start[2] + 4.0, 30), "did not climb"
            vel[:] = [2.0, 0.0, 0.0]  # north at 2 m/s
            assert ww.wait(lambda ws: ws.vehicles[1].pos_enu_m[1] > start[1] + 4.0, 30), "did not fly north"
            assert not ww.last.vehicles[1].collided
            # the other vehicle was not touched
            assert ww.last.vehicles[0].pos_enu_m[2] < 0.5
        finally:
            stop.set()
            if th:
                th.join(2)
            conn.close()


def test_pymavlink_over_udp_uploads_a_mission_and_the_vehicle_flies_it_in_auto_mission(world_watch):
    """A ground station's geofence, rally point and mission uploads (MISSION_COUNT / MISSION_REQUEST_INT / MISSION_ITEM_INT /
    MISSION_ACK), AUTO.MISSION, arming: take off to 6 m, fly 2 m east (the start street), land there,
    auto-disarm."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from services.common.mavlink import PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION, gps_from_ned

    with local_stack(drones=1, clock="realtime", udp=True) as stack:
        ww = world_watch(stack.session, stack.cfg.run)
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{stack.cfg.udp_offboard_base}", source_system=255,
                                          source_component=190, dialect="common")
        try:
            assert conn.wait_heartbeat(timeout=30) is not None
            assert ww.wait(lambda ws: ws.vehicles and ws.vehicles[0].alive, 30)
            gp = conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=30)
            assert gp is not None
            start = ww.last.vehicles[0].pos_enu_m
            lat, lon = gps_from_ned(0.0, 2.0, gp.lat * 1e-7, gp.lon * 1e-7)
            rel = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            items = [(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 6.0),
                     (mavlink.MAV_CMD_NAV_WAYPOINT, int(lat * 1e7), int(lon * 1e7), 6.0),
                     (mavlink.MAV_CMD_NAV_LAND, int(lat * 1e7), int(lon * 1e7), 0.0)]

            def upload(items, mission_type=mavlink.MAV_MISSION_TYPE_MISSION):
                """(cmd, lat, lon, alt, param1) items; returns the final MISSION_ACK and the seqs requested."""
                conn.mav.mission_count_send(1, 1, len(items), mission_type)
                sent, deadline = [], time.monotonic() + 30
                while time.monotonic() < deadline:
                    m = conn.recv_match(type=["MISSION_REQUEST_INT", "MISSION_ACK"], blocking=True, timeout=1.0)
                    if m is None or m.mission_type != mission_type:
                        continue
                    if m.get_type() == "MISSION_ACK":
                        return m, sent
                    cmd, x, y, z, p1 = items[m.seq]
                    conn.mav.mission_item_int_send(1, 1, m.seq, rel, cmd, 0, 1, p1, 0, 0, math.nan, x, y, z,
                                                   mission_type)
                    sent.append(m.seq)
                return None, sent

            # a geofence first (MAV_MISSION_TYPE_FENCE): 40 m around the start, a 5 m no-fly circle 20 m south
            fence = mavlink.MAV_MISSION_TYPE_FENCE
            south = gps_from_ned(-20.0, 0.0, gp.lat * 1e-7, gp.lon * 1e-7)
            fence_items = [(mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, gp.lat, gp.lon, 0.0, 40.0),
                           (mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, int(south[0] * 1e7), int(south[1] * 1e7),
                            0.0, 5.0)]
            ack, sent = upload(fence_items, fence)
            assert ack is not None and ack.type == mavlink.MAV_MISSION_ACCEPTED, ack
            assert sent == [0, 1]
            conn.mav.mission_request_list_send(1, 1, fence)
            count = conn.recv_match(type="MISSION_COUNT", blocking=True, timeout=10)
            assert count is not None and (count.count, count.mission_type) == (2, fence)
            # and a rally point 30 m north (RTL would land there from the north; the mission lands itself)
            north = gps_from_ned(30.0, 0.0, gp.lat * 1e-7, gp.lon * 1e-7)
            ack, sent = upload([(mavlink.MAV_CMD_NAV_RALLY_POINT, int(north[0] * 1e7), int(north[1] * 1e7), 0.0, 0.0)],
                               mavlink.MAV_MISSION_TYPE_RALLY)
            assert ack is not None and ack.type == mavlink.MAV_MISSION_ACCEPTED, ack
            ack, sent = upload([(*it, 0.0) for it in items])
            assert ack is not None and ack.type == mavlink.MAV_MISSION_ACCEPTED, ack
            assert sent == [0, 1, 2]

            def command(cmd, *p):
                return command_until_accepted(conn, 1, cmd, *p)

            assert command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_AUTO,
                           PX4_SUB_AUTO_MISSION)
            assert command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # arming in mission mode starts it
            assert ww.wait(lambda ws: ws.vehicles[0].pos_enu_m[2] - start[2] > 5.0, 60), "did not take off"
            reached, top, disarmed = [], [], False
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline:
                m = conn.recv_match(type=["MISSION_ITEM_REACHED", "HEARTBEAT"], blocking=True, timeout=1.0)
                if m is not None and m.get_type() == "MISSION_ITEM_REACHED" and m.seq not in reached:
                    reached.append(m.seq)
                    top.append(ww.last.vehicles[0].pos_enu_m)
                if m is not None and m.get_type() == "HEARTBEAT" and reached == [0, 1, 2] \
                        and not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
                    disarmed = True
                    break
            assert reached == [0, 1, 2], reached
            assert disarmed, "never auto-disarmed after the landing"
            end = ww.last.vehicles[0].pos_enu_m
            assert abs(top[1][0] - (start[0] + 2.0)) < 1.3 and abs(top[1][1] - start[1]) < 1.3  # the waypoint
            assert abs(end[0] - (start[0] + 2.0)) < 1.0 and abs(end[1] - start[1]) < 1.0  # landed there
            assert end[2] < 0.5 and not ww.last.vehicles[0].collided
        finally:
            conn.close()


def test_lockstep_goes_on_after_one_autopilot_is_killed(world_watch):
    with local_stack(drones=3, clock="lockstep") as stack:
        ww = world_watch(stack.session, stack.cfg.run)
        assert ww.wait(lambda ws: len(ws.vehicles) == 3 and all(v.alive for v in ws.vehicles), 30)
        t0 = ww.last.t_sim_s
        assert ww.wait(lambda ws: ws.t_sim_s > t0 + 2.0, 60), "lockstep did not advance with all autopilots"
        stack.children["autopilot-1"].kill()  # SIGKILL: no goodbye
        assert ww.wait(lambda ws: not ws.vehicles[1].alive, 30), "killed autopilot never declared lost"
        t1 = ww.last.t_sim_s
        assert ww.wait(lambda ws: ws.t_sim_s > t1 + 5.0, 60), "lockstep stalled after losing an autopilot"
        assert ww.last.vehicles[0].alive and ww.last.vehicles[2].alive


def test_skylane_mission_cli_uploads_a_qgc_plan_over_zenoh_starts_it_and_downloads_it(world_watch, tmp_path):
    """`skylane mission` as its own process, over Zenoh only (no UDP): a QGroundControl .plan (take off
    to 6 m, 2 m east, land there; a geofence and a rally point with it), started (MISSION_START arms),
    then mission, fence and rally points downloaded back as WPL."""
    import json
    import subprocess
    import sys

    from services.common.mavlink import gps_from_ned

    with local_stack(drones=1, clock="realtime") as stack:
        ww = world_watch(stack.session, stack.cfg.run)
        client = ZenohMavClient(stack.session, stack.cfg.run, 0)
        try:
            assert ww.wait(lambda ws: ws.vehicles and ws.vehicles[0].alive, 30)
            gp = client.wait_message("GLOBAL_POSITION_INT", 30)
            assert gp is not None
            start = ww.last.vehicles[0].pos_enu_m
        finally:
            client.close()
        lat, lon = gps_from_ned(0.0, 2.0, gp.lat * 1e-7, gp.lon * 1e-7)
        item = lambda cmd, frame, p: {"type": "SimpleItem", "command": cmd, "frame": frame,  # noqa: E731
                                      "autoContinue": True, "params": p}
        home = (gp.lat * 1e-7, gp.lon * 1e-7)
        corners = [gps_from_ned(n, e, *home) for n, e in ((-30, -30), (-30, 30), (30, 30), (30, -30))]
        no_fly = gps_from_ned(-15.0, 0.0, *home)
        rally_pt = gps_from_ned(20.0, 0.0, *home)
        doc = {"fileType": "Plan", "version": 1, "mission": {"items": [
            item(22, 3, [0, 0, 0, None, 0, 0, 6]),
            item(16, 3, [0, 0, 0, None, lat, lon, 6]),
            item(21, 3, [0, 0, 0, None, lat, lon, 0])]},
            "geoFence": {"version": 2, "polygons": [{"inclusion": True, "polygon": [list(c) for c in corners]}],
                         "circles": [{"inclusion": False, "circle": {"center": list(no_fly), "radius": 5.0}}]},
            "rallyPoints": {"version": 2, "points": [[*rally_pt, 0.0]]}}
        f = tmp_path / "east.plan"
        f.write_text(json.dumps(doc))
        cli = [sys.executable, "-m", "services.cli", "mission"]
        zargs = ["--uav", "0", "--run", stack.cfg.run, "--connect", stack.cfg.hub_listen[0]]
        up = subprocess.run(cli + ["upload", str(f), "--start"] + zargs, capture_output=True, text=True, timeout=60)
        assert up.returncode == 0, up.stderr
        assert "geofence of 5 items uploaded" in up.stdout and "1 rally points uploaded" in up.stdout
        assert "3 items uploaded" in up.stdout and "mission started" in up.stdout
        assert ww.wait(lambda ws: ws.vehicles[0].pos_enu_m[2] - start[2] > 5.0, 60), "did not take off"
        assert ww.wait(lambda ws: ws.vehicles[0].pos_enu_m[2] < 0.5 and ws.vehicles[0].pos_enu_m[0] > start[0] + 1.0,
                       90), "did not land 2 m east"
        end = ww.last.vehicles[0].pos_enu_m
        assert abs(end[0] - (start[0] + 2.0)) < 1.0 and abs(end[1] - start[1]) < 1.0
        down = subprocess.run(cli + ["download"] + zargs, capture_output=True, text=True, timeout=60)
        assert down.returncode == 0, down.stderr
        rows = [r.split("\t") for r in down.stdout.strip().splitlines()]
        assert rows[0] == ["QGC WPL 110"] and [r[3] for r in rows[1:]] == ["22", "16", "21"]
        assert abs(float(rows[2][8]) - lat) < 1e-6
        fence_rows = subprocess.run(cli + ["download", "--type", "fence"] + zargs, capture_output=True, text=True,
                                    timeout=60)
        assert fence_rows.returncode == 0, fence_rows.stderr
        assert [r.split("\t")[3] for r in fence_rows.stdout.strip().splitlines()[1:]] == ["5001"] * 4 + ["5004"]
        rally_rows = subprocess.run(cli + ["download", "--type", "rally"] + zargs, capture_output=True, text=True,
                                    timeout=60)
        assert [r.split("\t")[3] for r in rally_rows.stdout.strip().splitlines()[1:]] == ["5100"]
        cleared = subprocess.run(cli + ["clear", "--type", "all"] + zargs, capture_output=True, text=True, timeout=60)
        assert cleared.returncode == 0 and "all cleared" in cleared.stdout, cleared.stderr
        after = subprocess.run(cli + ["download", "--type", "fence"] + zargs, capture_output=True, text=True,
                               timeout=60)
        assert after.stdout.strip().splitlines() == ["QGC WPL 110"]
        bad = tmp_path / "bad.plan"
        bad.write_text(json.dumps({"fileType": "Plan", "mission": {"items": [item(16, 1, [0] * 7)]}}))
        refused = subprocess.run(cli + ["upload", str(bad)] + zargs, capture_output=True, text=True, timeout=60)
        assert refused.returncode == 1 and "UNSUPPORTED_FRAME" in refused.stderr and "frame 1" in refused.stderr
        # a good mission, then a fence the vehicle refuses (a 200 km circle): it says what it already replaced
        wide = dict(doc, geoFence={"version": 2, "polygons": [],
                                   "circles": [{"inclusion": True, "circle": {"center": list(home), "radius": 2e5}}]})
        bad2 = tmp_path / "wide.plan"
        bad2.write_text(json.dumps(wide))
        partial = subprocess.run(cli + ["upload", str(bad2)] + zargs, capture_output=True, text=True, timeout=60)
        assert partial.returncode == 1 and "INVALID_PARAM1" in partial.stderr, partial.stderr
        assert "mission already replaced" in partial.stderr and "mission of 3 items uploaded" in partial.stdout


def test_physics_gps_bias_flags_reach_the_autopilots_gps():
    """`skylane physics --gps-bias-xy-m 4 --gps-bias-z-m 1` (no scenario gps: the default run): HIL_GPS says so in
    its accuracy, which the autopilot passes on in GPS_RAW_INT (eph/epv 401/112 cm; 30/50 without)."""
    with local_stack(drones=1, clock="realtime", extra={"physics": ["--gps-bias-xy-m", "4", "--gps-bias-z-m", "1"]}) \
            as stack:
        client = ZenohMavClient(stack.session, stack.cfg.run, 0)
        try:
            m = client.wait_message("GPS_RAW_INT", 30.0)
            assert m is not None and (m.eph, m.epv) == (401, 112), m
        finally:
            client.close()

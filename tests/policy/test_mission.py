"""Mission state machine: every transition driven by MAVLink telemetry built with pymavlink."""

import math

import pytest

from services.common.mavlink import MavEndpoint, mavlink
from services.common.messages import CollisionEvent, EstopCommand
from services.common.scenario import parse_scenario
from services.policy import link, mission as M
from services.policy.controller import VelocityCommand
from services.policy.fleet import Fleet
from tests.policy.fake_vehicle import AUTO_LAND, AUTO_LOITER, OFFBOARD, POSCTL, FakeVehicle, fly

START = (10.0, -5.0, 0.0)
ROUTE = [[10.0, -5.0, 10.0], [40.0, -5.0, 10.0], [40.0, 20.0, 10.0]]


def scenario(**drone):
    d = {"start_enu_m": list(START), "waypoints_enu_m": ROUTE, "speed_mps": 5.0}
    d.update(drone)
    return parse_scenario({"name": "t", "duration_s": 120.0, "drones": [d]})


def make_fleet(**kw):
    return Fleet("r1", scenario(**kw))


def phase(fleet, i=0):
    return fleet.missions[i].phase


# ---------------------------------------------------------------------------- hand-built telemetry
AP = MavEndpoint(1, 1)  # the autopilot of uav 0


def hb(custom_mode=POSCTL, armed=False):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return AP.pack(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                                     custom_mode, mavlink.MAV_STATE_STANDBY, 3))


def lpn(t_s, pos=(0.0, 0.0, 0.0)):
    return AP.pack(mavlink.MAVLink_local_position_ned_message(int(round(t_s * 1000)), *pos, 0.0, 0.0, 0.0))


def ack(command, result):
    return AP.pack(mavlink.MAVLink_command_ack_message(command, result, 0, 0, 255, 190))


def parsed(fleet, data):
    out, _ = fleet.on_mavlink(0, data)
    return MavEndpoint(1, 1).parse(out)


def test_idle_until_heartbeat_then_streams_before_requesting_offboard():
    f = make_fleet()
    # given position estimates but no HEARTBEAT: no setpoints, still idle
    for k in range(10):
        assert [m.get_type() for m in parsed(f, lpn(k * 0.02))] in ([], ["HEARTBEAT"])
    assert phase(f) == "idle"
    # when the autopilot's HEARTBEAT arrives, setpoints stream, one per LOCAL_POSITION_NED
    parsed(f, hb())
    sent = []
    t = 0.2
    while not any(m.get_type() == "COMMAND_LONG" for _, m in sent) and t < 5:
        t += 0.02
        sent += [(t, m) for m in parsed(f, lpn(t))]
    assert phase(f) == "arming"
    sps = [(tt, m) for tt, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    cmd_t, cmd = next((tt, m) for tt, m in sent if m.get_type() == "COMMAND_LONG")
    # then DO_SET_MODE OFFBOARD only after >= 1 s and >= 3 setpoints of streaming
    assert cmd.command == mavlink.MAV_CMD_DO_SET_MODE
    assert (cmd.param1, cmd.param2, cmd.param3) == (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    before = [tt for tt, _ in sps if tt <= cmd_t]
    assert len(before) >= M.OFFBOARD_PRESTREAM_MIN_SETPOINTS
    assert cmd_t - before[0] >= M.OFFBOARD_PRESTREAM_S - 1e-9
    lpns = round((t - 0.2) / 0.02)
    assert len(sps) == lpns  # exactly one setpoint per position estimate
    # and the stream holds still (zero velocity) while on the ground
    assert all((m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0) for _, m in sps)


def drive_to_offboard_request(f):
    parsed(f, hb())
    t = 0.0
    while f.missions[0].step != "offboard":
        t += 0.02
        parsed(f, lpn(t))
    return t


def test_denied_offboard_is_retried_after_the_retry_delay_then_arms():
    f = make_fleet()
    t = drive_to_offboard_request(f)
    # when the autopilot denies the mode change, nothing is re-sent before COMMAND_RETRY_DELAY_S
    parsed(f, ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_DENIED))
    resent = []
    t0 = t
    while not resent:
        t += 0.02
        resent = [m for m in parsed(f, lpn(t)) if m.get_type() == "COMMAND_LONG"]
    assert t - t0 >= M.COMMAND_RETRY_DELAY_S - 1e-9
    assert resent[0].command == mavlink.MAV_CMD_DO_SET_MODE and resent[0].confirmation == 1
    assert "DENIED" in f.missions[0].detail
    # when it is accepted and the HEARTBEAT shows OFFBOARD, the mission arms
    parsed(f, ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_ACCEPTED))
    out = parsed(f, hb(OFFBOARD))
    assert [m.command for m in out if m.get_type() == "COMMAND_LONG"] == [mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
    # then armed + OFFBOARD in the HEARTBEAT starts the climb
    parsed(f, hb(OFFBOARD, armed=True))
    assert phase(f) == "takeoff"
    sp = [m for m in parsed(f, lpn(t + 0.02)) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"][0]
    assert sp.vz < 0 and abs(sp.vx) < 1e-9 and abs(sp.vy) < 1e-9  # straight up (NED: -z)


def test_offboard_denied_every_time_fails_after_max_attempts():
    f, v = make_fleet(), FakeVehicle(0, deny_offboard=1000)
    fly(f, {0: v}, 60)
    assert phase(f) == "failed"
    assert f.missions[0].detail == (f"OFFBOARD: gave up after {M.COMMAND_MAX_ATTEMPTS} attempts (MAV_RESULT_DENIED)")
    assert len(v.commands(mavlink.MAV_CMD_DO_SET_MODE)) == M.COMMAND_MAX_ATTEMPTS
    assert v.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == []  # never armed
    assert not f.missions[0].streaming


def test_missing_acks_are_resent_with_a_rising_confirmation_then_fail():
    f, v = make_fleet(), FakeVehicle(0, ignore_commands=True)
    fly(f, {0: v}, 60)
    cmds = v.commands(mavlink.MAV_CMD_DO_SET_MODE)
    assert [m.confirmation for _, m in cmds] == list(range(M.COMMAND_MAX_ATTEMPTS))
    gaps = [b[0] - a[0] for a, b in zip(cmds, cmds[1:])]
    assert all(g == pytest.approx(M.COMMAND_ACK_TIMEOUT_S, abs=0.03) for g in gaps)
    assert phase(f) == "failed" and "no COMMAND_ACK" in f.missions[0].detail


def test_full_mission_with_a_fake_vehicle_lands_after_the_last_waypoint():
    f, v = make_fleet(), FakeVehicle(0, deny_offboard=2, deny_arm=1)
    phases = [phase(f)]
    t = 0.0
    while not f.finished and t < 120:
        t = t + fly(f, {0: v}, 0.02)
        p = phase(f)
        if not phases or phases[-1] != p:
            phases.append(p)
    assert phases == ["idle", "arming", "takeoff", "enroute", "landing", "done"]
    m = f.missions[0]
    assert m.success and m.waypoint_index == 3
    assert len(v.commands(mavlink.MAV_CMD_DO_SET_MODE)) == 3  # 2 denied + 1 accepted
    assert len(v.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)) == 2  # 1 temporarily rejected
    lands = v.commands(mavlink.MAV_CMD_NAV_LAND)
    assert len(lands) == 1
    # LAND was sent once the last waypoint (local NED) was within the acceptance radius
    last = (25.0, 30.0, -10.0)  # ENU (40, 20, 10) from start (10, -5, 0)
    land_t = lands[0][0]
    assert math.dist(v.land_cmd_pos, last) <= 2.0  # the acceptance radius
    assert v.on_ground and m.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert math.hypot(v.pos[0] - last[0], v.pos[1] - last[1]) <= 2.0 + 0.5
    # no setpoint after the autopilot took over the landing (mode AUTO.LAND seen in its HEARTBEAT)
    sp_times = [tt for tt, _ in v.received("SET_POSITION_TARGET_LOCAL_NED")]
    assert max(sp_times) <= land_t + 1.0 + 0.05
    # a GCS heartbeat every second of telemetry time
    hbs = v.received("HEARTBEAT")
    assert len(hbs) == pytest.approx(t / M.GCS_HEARTBEAT_PERIOD_S, abs=2)
    assert all(h.type == mavlink.MAV_TYPE_GCS for _, h in hbs)


def test_arming_not_ready_is_retried_without_using_up_attempts_then_times_out():
    # given an autopilot whose arming checks pass only after 8 TEMPORARILY_REJECTED answers (estimator converging)
    f, v = make_fleet(), FakeVehicle(0, deny_arm=M.COMMAND_MAX_ATTEMPTS + 3)
    fly(f, {0: v}, 120)
    assert f.missions[0].success  # more than COMMAND_MAX_ATTEMPTS sends, still fine
    assert len(v.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)) == M.COMMAND_MAX_ATTEMPTS + 4
    # given one that is never ready: failed after COMMAND_NOT_READY_TIMEOUT_S
    f, v = make_fleet(), FakeVehicle(0, deny_arm=10_000)
    fly(f, {0: v}, 120)
    assert f.missions[0].detail == (f"ARM: still MAV_RESULT_TEMPORARILY_REJECTED after "
                                    f"{M.COMMAND_NOT_READY_TIMEOUT_S:g} s")
    sends = v.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    assert sends[-1][0] - sends[0][0] == pytest.approx(M.COMMAND_NOT_READY_TIMEOUT_S, abs=M.COMMAND_RETRY_DELAY_S + 0.1)


def test_a_vehicle_spawned_away_from_the_scenario_start_is_not_flown():
    # given GPS telemetry that puts the vehicle 2 m from its scenario start: flown
    f, v = make_fleet(), FakeVehicle(0, gps_start_enu_m=(START[0] + 1.2, START[1] - 1.6, 0.0))
    fly(f, {0: v}, 120)
    assert f.missions[0].success
    assert f.missions[0].gps_start_enu_m == pytest.approx((START[0] + 1.2, START[1] - 1.6), abs=0.05)
    # given a vehicle the physics spawned 30 m east of its scenario start: refused before arming
    f, v = make_fleet(), FakeVehicle(0, gps_start_enu_m=(START[0] + 30.0, START[1], 0.0))
    fly(f, {0: v}, 60)
    m = f.missions[0]
    assert m.phase == "failed" and "30.0 m from the scenario start_enu_m" in m.detail
    assert v.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == [] and not v.armed


def test_speed_is_capped_at_the_autopilot_limit():
    f, v = make_fleet(speed_mps=15.0), FakeVehicle(0)
    fly(f, {0: v}, 120)
    assert f.missions[0].success
    assert v.max_speed_cmd <= 12.0 + 1e-6


def test_a_vehicle_that_cannot_fly_the_leg_fails_on_timeout_and_is_landed():
    f, v = make_fleet(), FakeVehicle(0, horizontal_gain=0.0)  # climbs, but never moves sideways
    fly(f, {0: v}, 200)
    m = f.missions[0]
    assert m.phase == "failed" and m.detail.startswith("enroute timed out")
    leg = 30.0  # first leg after the climb: (10,-5) -> (40,-5)
    limit = M.TIMEOUT_MARGIN_S + M.TIMEOUT_FACTOR * leg / 5.0
    assert m.detail == f"enroute timed out after {limit:.0f} s"
    assert len(v.commands(mavlink.MAV_CMD_NAV_LAND)) == 1  # best-effort land


def test_mission_fails_when_it_exceeds_the_scenario_duration():
    sc = parse_scenario({"name": "t", "duration_s": 10.0,
                         "drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 10], [90, 0, 10]]}]})
    f = Fleet("r1", sc)
    fly(f, {0: FakeVehicle(0)}, 30)
    assert phase(f) == "failed" and "duration_s=10" in f.missions[0].detail


def test_collision_fails_the_mission_but_ground_contact_before_the_climb_does_not():
    f, v = make_fleet(), FakeVehicle(0)
    fly(f, {0: v}, 60, until=lambda: phase(f) == "arming")
    f.on_collision(CollisionEvent("r1", 0.0, 0, "ground", START))
    assert phase(f) == "arming"
    fly(f, {0: v}, 60, until=lambda: phase(f) == "takeoff")
    # physics reports ground contact only at a crash speed: in the climb it is a crash (a drop)
    f.on_collision(CollisionEvent("r1", 0.0, 0, "ground", START))
    assert phase(f) == "failed" and f.missions[0].detail == "collision with ground" and not f.missions[0].success
    f, v = make_fleet(), FakeVehicle(0)
    fly(f, {0: v}, 60, until=lambda: phase(f) == "enroute")
    _, out = f.on_collision(CollisionEvent("r1", 0.0, 0, "building_3", START))
    assert phase(f) == "failed" and f.missions[0].detail == "collision with building_3"
    assert [m.command for m in MavEndpoint(1, 1).parse(out)] == [mavlink.MAV_CMD_NAV_LAND]
    assert not f.missions[0].success


def test_estop_aborts_and_stops_setpoints():
    sc = parse_scenario({"name": "t", "drones": [
        {"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 10], [50, 0, 10]]},
        {"start_enu_m": [0, 10, 0], "waypoints_enu_m": [[0, 10, 10], [50, 10, 10]]}]})
    f = Fleet("r1", sc)
    vs = {0: FakeVehicle(0), 1: FakeVehicle(1)}
    fly(f, vs, 60, until=lambda: phase(f, 0) == "enroute" and phase(f, 1) == "enroute")
    # an e-stop naming only uav 1
    assert f.on_estop(EstopCommand("r1", "req-1", 0.0, uav_ids=[1], reason="test")) == [1]
    n0, n1 = vs[0].sp_count, vs[1].sp_count
    fly(f, vs, 2.0, until=lambda: False)
    assert phase(f, 1) == "aborted" and f.missions[1].detail == "e-stop: test"
    assert vs[1].sp_count == n1  # not one more setpoint
    assert vs[0].sp_count > n0 and phase(f, 0) == "enroute"
    # an e-stop with no ids aborts everyone
    f.on_estop(EstopCommand("r1", "req-2", 0.0))
    assert phase(f, 0) == "aborted" and f.finished
    # the service must not leave (dropping the GCS link) while they are in the air
    assert not f.safe_to_leave
    hbs = len(vs[0].received("HEARTBEAT"))
    for v in vs.values():
        v.mode = AUTO_LAND  # the autopilots land them
    fly(f, vs, 60, until=lambda: f.safe_to_leave)
    assert f.safe_to_leave and all(v.on_ground for v in vs.values())
    assert len(vs[0].received("HEARTBEAT")) > hbs  # the GCS heartbeat went on meanwhile


@pytest.mark.parametrize("mode, name", [(AUTO_LAND, "AUTO.LAND"), (AUTO_LOITER, "AUTO.LOITER")])
def test_leaving_offboard_in_flight_aborts_stops_streaming_and_leaves_that_mode_in_charge(mode, name):
    """A safety monitor's hold (AUTO.LOITER) or a failsafe's landing took over: the policy must not
    land it on top (a hold that became a landing) nor stream on."""
    f, v = make_fleet(), FakeVehicle(0)
    fly(f, {0: v}, 60, until=lambda: phase(f) == "enroute")
    v.mode = mode
    commands = len(v.received("COMMAND_LONG"))
    fly(f, {0: v}, 2.0, until=lambda: phase(f) != "enroute")
    setpoints = len(v.received("SET_POSITION_TARGET_LOCAL_NED"))
    fly(f, {0: v}, 2.0)
    m = f.missions[0]
    assert phase(f) == "aborted" and name in m.detail and not m.success, m.detail
    assert len(v.received("COMMAND_LONG")) == commands  # no NAV_LAND on top
    assert len(v.received("SET_POSITION_TARGET_LOCAL_NED")) == setpoints  # streaming stopped
    assert v.mode == mode


def test_emitted_frames_parse_with_ids_frame_and_type_mask():
    sc = parse_scenario({"name": "t", "drones": [
        {"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 10]]},
        {"start_enu_m": [5, 0, 0], "waypoints_enu_m": [[5, 0, 10]]},
        {"start_enu_m": [9, 0, 0], "waypoints_enu_m": [[9, 0, 10]]}]})
    f = Fleet("r1", sc)
    v = FakeVehicle(2)
    seen = []
    t = 0.0
    while len({m.get_type() for m in seen}) < 3 and t < 10:
        t += 0.02
        out, n = f.on_mavlink(2, v.step(0.02))
        assert n >= 1
        seen += MavEndpoint(3, 1).parse(out)
        v.receive(out)
    sps = [m for m in seen if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    cmds = [m for m in seen if m.get_type() == "COMMAND_LONG"]
    hbs = [m for m in seen if m.get_type() == "HEARTBEAT"]
    assert sps and cmds and hbs
    for m in seen:
        assert (m.get_srcSystem(), m.get_srcComponent()) == (255, 190)
    for m in sps + cmds:
        assert (m.target_system, m.target_component) == (3, 1)
    for m in sps:
        assert m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
        assert m.type_mask == link.VELOCITY_YAW_TYPE_MASK == 0b0000_1001_1100_0111
        assert not m.type_mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        assert m.type_mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    assert hbs[0].type == mavlink.MAV_TYPE_GCS


def test_frames_from_another_system_and_garbage_are_dropped():
    f = make_fleet()
    other = MavEndpoint(7, 1)
    foreign = other.pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    out, n = f.on_mavlink(0, foreign + b"\xfd\x09garbage-bytes")
    assert (out, n) == (b"", 0)
    assert f.links[0].foreign == 1
    assert phase(f) == "idle"



@pytest.mark.parametrize("cut", [1, 5, 11, -1])
def test_a_frame_cut_short_at_the_end_of_a_payload_is_a_bad_frame_and_never_eats_the_next_payload(cut):
    """A payload is whole frames: what is left of a truncated one is dropped (counted), not completed from the
    next payload's bytes (a lone 0xFD once swallowed the next ~250 bytes of telemetry, uncounted)."""
    f = make_fleet()
    hb = MavEndpoint(1, 1).pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    assert f.on_mavlink(0, hb[:cut]) == (b"", 0)
    assert f.links[0].bad_frames == 1
    assert f.on_mavlink(0, hb)[1] == 1 and f.on_mavlink(0, hb + hb)[1] == 2
    assert f.links[0].bad_frames == 1

class _LandAtOnce:
    """A stand-in learned controller: sees every vehicle, reports its route finished right away."""

    def __init__(self):
        self.calls = []

    def waypoint_count(self, uav_id):
        return 1

    def act(self, observations, uav_ids):
        self.calls.append((sorted(observations), list(uav_ids)))
        return {i: VelocityCommand((0.0, 0.0, 0.0), 0.0, 1, True) for i in uav_ids}


def test_any_controller_plugs_into_the_fleet():
    sc = parse_scenario({"name": "t", "drones": [
        {"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 8], [50, 0, 8]]},
        {"start_enu_m": [0, 10, 0], "waypoints_enu_m": [[0, 10, 8], [50, 10, 8]]}]})
    ctl = _LandAtOnce()
    f = Fleet("r1", sc, controller=ctl)
    vs = {0: FakeVehicle(0), 1: FakeVehicle(1)}
    fly(f, vs, 120)
    assert [m.phase for m in f.missions.values()] == ["done", "done"]
    assert all(m.success for m in f.missions.values())  # its own route definition: 1 of 1
    # it was asked one vehicle at a time, with the observations of both
    assert ctl.calls and all(len(ids) == 1 for _, ids in ctl.calls)
    assert any(obs == [0, 1] for obs, _ in ctl.calls)
    assert all(math.hypot(v.pos[0], v.pos[1]) < 1.0 for v in vs.values())  # landed where it climbed


def test_an_estop_after_a_collision_keeps_the_collision_as_the_missions_outcome():
    """The safety default on_collision=estop: the e-stop follows the collision; the failure stays the reason."""
    f, v = make_fleet(), FakeVehicle(0)
    fly(f, {0: v}, 60, until=lambda: phase(f) == "enroute")
    f.on_collision(CollisionEvent("r1", 0.0, 0, "building_3", START))
    assert f.on_estop(EstopCommand("r1", "req-1", 0.0, reason="collision uav 0")) == []
    assert phase(f) == "failed" and f.missions[0].detail == "collision with building_3"


@pytest.mark.parametrize("drone", [
    {"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 30]], "speed_mps": 0.5},  # a slow climb
    {"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 110], [0, 0, 10]], "speed_mps": 10.0},  # a fast descent
])
def test_phase_timeouts_allow_for_the_speeds_the_vehicle_is_really_commanded(drone):
    """A climb is flown at min(speed, MAX_CLIMB_MPS) and a descending leg at most MAX_DESCENT_MPS: a perfect
    vehicle flying them must not time out (it did: timed at 2.5 m/s, and at speed_mps)."""
    f = Fleet("r1", parse_scenario({"name": "t", "duration_s": 600.0, "geofence_xy_m": 200, "drones": [drone]}))
    v = FakeVehicle(0)
    fly(f, {0: v}, 600, dt=0.05, until=lambda: f.finished)
    assert f.missions[0].success, f.missions[0].detail
    assert M.leg_time_s((0, 0, -110), (0, 0, -10), 10.0) == pytest.approx(100 / M.MAX_DESCENT_MPS)


def test_a_live_vehicle_that_never_gets_a_position_fails_after_the_duration_and_says_why():
    f = make_fleet()
    m = f.missions[0]
    end = m.duration_s + 5
    t = 0.0
    parsed(f, hb())
    assert m.detail == "waiting for a position estimate (LOCAL_POSITION_NED)"  # not "for HEARTBEAT" any more
    while t < end and not f.finished:  # HEARTBEAT and time-stamped ATTITUDE, never LOCAL_POSITION_NED
        parsed(f, hb() + AP.pack(mavlink.MAVLink_attitude_message(int(t * 1000), 0, 0, 0, 0, 0, 0)))
        t += 1.0
    assert m.step == "failed" and "waiting for a position estimate" in m.detail


def test_a_run_announcement_nested_too_deep_is_rejected_not_a_crash_of_the_service():
    """A 6 KB scenario_json of nested arrays raised RecursionError out of the policy's main loop (it exited,
    and every drone it flew lost its GCS link)."""
    from services.common.messages import RunAnnounce
    from services.common.zenoh_settings import ZenohSettings
    from services.policy.service import PolicyService

    with ZenohSettings(mode="peer", connect=[], listen=[]).open() as session:
        svc = PolicyService(session)
        deep = '{"name": "x", "drones": ' + "[" * 3000 + "]" * 3000 + "}"
        svc.handle_announce(RunAnnounce(run_id="r9", state="running", scenario_json=deep, t_wall_s=0.0))
        assert svc.run_id is None and svc.rejects.total == 1
        svc.close()


def test_a_stop_announced_after_every_drone_succeeded_records_the_run_as_a_success():
    """The control plane stops a run once every drone is done; that "stopped" may reach the policy before its
    own check of the fleet: the run was still a success (``--exit-when-done`` exits 0)."""
    from services.common.messages import RunAnnounce
    from services.common.zenoh_settings import ZenohSettings
    from services.policy.service import PolicyService

    scenario = parse_scenario({"name": "one", "drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 5, 5]]}]})
    with ZenohSettings(mode="peer", connect=[], listen=[]).open() as session:
        svc = PolicyService(session)
        try:
            svc.handle_announce(RunAnnounce(run_id="r1", state="running", scenario_json=scenario.to_json(),
                                            t_wall_s=0.0))
            m = svc.fleet.missions[0]
            m.step, m.waypoint_index = "done", m.waypoint_count  # flown to the end
            assert svc.fleet.finished and svc.fleet.all_succeeded
            svc.handle_announce(RunAnnounce(run_id="r1", state="stopped", scenario_json="", t_wall_s=1.0))
            assert svc.run_id is None and svc.runs_finished == [("r1", True)]
        finally:
            svc.close()



def test_a_late_announce_of_a_stopped_run_does_not_fly_it_again():
    """The reply to the startup query may reach the policy after the stop announce: "running" of a run that
    is over must not bind a new fleet (run ids are never reused); a new run is still flown."""
    from services.common.messages import RunAnnounce
    from services.common.zenoh_settings import ZenohSettings
    from services.policy.service import PolicyService

    js = scenario().to_json()
    with ZenohSettings(mode="peer", connect=[], listen=[]).open() as session:
        svc = PolicyService(session)
        try:
            svc.handle_announce(RunAnnounce(run_id="r1", state="running", scenario_json=js, t_wall_s=0.0))
            svc.handle_announce(RunAnnounce(run_id="r1", state="stopped", scenario_json=js, t_wall_s=1.0))
            for state in ("running", "starting"):
                svc.handle_announce(RunAnnounce(run_id="r1", state=state, scenario_json=js, t_wall_s=0.5))
                assert svc.run_id is None and svc.fleet is None
            assert svc.runs_finished == [("r1", False)]
            svc.handle_announce(RunAnnounce(run_id="r2", state="starting", scenario_json=js, t_wall_s=2.0))
            assert svc.run_id == "r2" and svc.fleet.missions[0].step == "wait_link"
        finally:
            svc.close()

def _two_drones() -> Fleet:
    d = {"waypoints_enu_m": ROUTE, "speed_mps": 5.0}
    return Fleet("r1", parse_scenario({"name": "t2", "duration_s": 120.0, "drones": [
        {**d, "start_enu_m": list(START)}, {**d, "start_enu_m": [START[0] + 20.0, START[1], 0.0],
                                            "waypoints_enu_m": [[w[0] + 20.0, w[1], w[2]] for w in ROUTE]}]}))


def test_a_vehicle_that_goes_silent_fails_with_link_lost_while_the_others_fly_on():
    f = _two_drones()
    vs = {i: FakeVehicle(i) for i in f.missions}
    fly(f, vs, 60, until=lambda: all(m.step == "enroute" for m in f.missions.values()))
    vs.pop(1)  # its autopilot dies
    fly(f, vs, M.LINK_LOST_S + 3.0, until=lambda: f.missions[1].finished)
    m = f.missions[1]
    assert m.step == "failed" and "link lost" in m.detail
    assert f.missions[0].step in ("enroute", "land", "done")  # the others go on


def test_a_vehicle_never_heard_from_fails_after_duration_s():
    f = _two_drones()
    vs = {0: FakeVehicle(0)}  # vehicles 1.. never answer
    fly(f, vs, f.scenario.duration_s + 5.0, until=lambda: f.missions[1].finished)
    assert f.missions[1].step == "failed" and "no telemetry" in f.missions[1].detail


def test_an_estop_or_collision_naming_another_run_on_this_runs_keys_is_rejected_and_changes_nothing():
    import types

    from services.common import codec, keys
    from services.common.messages import RunAnnounce
    from services.common.zenoh_settings import ZenohSettings
    from services.policy.service import PolicyService

    def sample(key, msg):
        return types.SimpleNamespace(key_expr=key, payload=types.SimpleNamespace(to_bytes=lambda: codec.encode(msg)))

    with ZenohSettings(mode="peer", connect=[], listen=[]).open() as session:
        svc = PolicyService(session)
        try:
            svc.handle_announce(RunAnnounce(run_id="r1", state="running", scenario_json=scenario().to_json(),
                                            t_wall_s=0.0))
            b = svc._binding
            estop_key, coll_key = keys.run_key("r1", "safety_estop"), keys.run_key("r1", "world_collision")
            svc._estop_cb(b)(sample(estop_key, EstopCommand(run_id="r2", request_id="x", t_wall_s=0.0)))
            svc._collision_cb(b)(sample(coll_key, CollisionEvent("r2", 5.0, 0, "building_1", (0.0, 0.0, 5.0))))
            m = svc.fleet.missions[0]
            assert not m.finished and m.step == "wait_link"
            assert svc.rejects.by_key == {estop_key: 1, coll_key: 1}
            svc._estop_cb(b)(sample(estop_key, EstopCommand(run_id="r1", request_id="y", t_wall_s=0.0)))
            assert m.finished and svc.rejects.total == 2
        finally:
            svc.close()

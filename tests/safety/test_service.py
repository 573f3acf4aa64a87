"""Real processes: hub + ``skylane safety``; this test is a Zenoh client driving it with WorldStates."""

import math
import queue
import time

import msgpack
import pytest

from services.common import codec, keys
from services.common.mavlink import PX4_MAIN_AUTO, MavEndpoint, mavlink
from services.common.messages import EstopCommand, RunAnnounce, SafetyEvent, SafetyMetrics, SafetyStatus
from services.common.procs import LivelinessWatch, ServiceProcess, free_port
from services.common.scenario import DroneSpec, SafetySpec, Scenario
from services.common.zenoh_settings import ZenohSettings
from services.safety.commands import CMD_ATTEMPTS

from .helpers import head_on, status_view, world

pytestmark = pytest.mark.integration
WAIT_S = 20.0


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    logs = tmp_path_factory.mktemp("safety-logs")
    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = ServiceProcess("hub", ["hub", "--listen", ep], log_dir=logs)
    procs = [hub]
    session = ZenohSettings(connect=[ep], connect_timeout_ms=-1).open()
    watch = LivelinessWatch(session)
    # a stand-in control plane that serves the current run, as services/control does on @ctl/control/run
    current = RunAnnounce(run_id="t1", state="running", scenario_json=Scenario(
        name="current", geofence_xy_m=80.0, drones=[DroneSpec(start_enu_m=(10 * i, 0, 0), waypoints_enu_m=[(5, 0, 5)])
                                                    for i in range(2)]  # uavs 0 and 1, as the tests fly
    ).to_json(), t_wall_s=0.0)
    served = session.declare_queryable(keys.ctl_key("control", "run"),
                                       lambda q: q.reply(keys.ctl_key("control", "run"), codec.encode(current)))
    try:
        assert watch.wait_for({keys.liveliness_key("hub", "main")}, WAIT_S), "hub did not come up"
        safety = ServiceProcess("safety", ["safety", "--run", "t1", "--on-loss-of-separation", "estop",
                                           "--no-require-heartbeat", "--connect", ep], log_dir=logs)
        procs.append(safety)
        assert watch.wait_for({keys.liveliness_key("safety", "main")}, WAIT_S), (logs / "safety.log").read_text()
        yield session, safety, logs
        assert safety.stop() == 0, (logs / "safety.log").read_text()  # SIGINT -> clean exit 0
        assert watch.wait_gone(keys.liveliness_key("safety", "main"), 5.0)
    finally:
        served.undeclare()
        watch.close()
        session.close()
        for p in reversed(procs):
            p.stop()


def collect(session, key, cls):
    q = queue.Queue()
    sub = session.declare_subscriber(key, lambda s: q.put(codec.decode(cls, s.payload.to_bytes())))
    return q, sub


def status(session) -> dict:
    """The status reply, decoded (and so validated) as the SafetyStatus wire message; returned as a dict
    with its JSON parts parsed, for short assertions."""
    for reply in session.get(keys.ctl_key("safety", "status"), timeout=5.0):
        if reply.ok is not None:
            return status_view(codec.decode(SafetyStatus, reply.ok.payload.to_bytes()))
    raise AssertionError("no status reply")



def wait_status(session, pred, timeout=WAIT_S):
    """Poll the status queryable until ``pred(status)`` (each poll is a round trip; no fixed sleeps)."""
    deadline = time.monotonic() + timeout
    while True:
        st = status(session)
        if pred(st) or time.monotonic() > deadline:
            return st


def wait_for(q, pred, what, timeout=WAIT_S):
    seen = []
    while True:
        try:
            item = q.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"timed out waiting for {what}; got {seen}") from None
        seen.append(item)
        if pred(item):
            return item


def test_late_start_takes_the_current_run_from_the_control_plane(stack):
    session, safety, logs = stack
    st = wait_status(session, lambda st: st["counters"]["run_changes"])
    assert st["run_id"] == "t1" and st["config"]["geofence_xy_m"] == 80.0
    assert st["config"]["on_loss_of_separation"] == "estop"  # the explicit CLI flag wins over the scenario


def test_converging_drones_give_conflict_then_los_then_estop_and_garbage_is_counted(stack):
    session, safety, logs = stack
    events, s1 = collect(session, keys.run_key("t1", "safety_event"), SafetyEvent)
    estops, s2 = collect(session, keys.run_key("t1", "safety_estop"), EstopCommand)
    metrics, s3 = collect(session, keys.run_key("t1", "safety_metrics"), SafetyMetrics)
    pub = session.declare_publisher(keys.run_key("t1", "world_state"))
    try:
        # malformed payloads first: not msgpack, and msgpack of the wrong shape
        pub.put(b"\xc1\x00not msgpack")
        pub.put(msgpack.packb({"run_id": "t1", "t_sim_s": "soon"}))
        # two drones 40 m apart closing at 10 m/s, 0.1 s of sim per frame
        for k in range(60):
            pub.put(codec.encode(head_on(k * 0.1, gap0=40.0)))
        conflict = wait_for(events, lambda e: e.kind != "stale", "the first event")
        assert (conflict.kind, conflict.uav_ids, conflict.action) == ("conflict", [0, 1], "none")
        assert conflict.t_cpa_s == pytest.approx(4.0, abs=0.05) and conflict.distance_m < 1.0
        los = wait_for(events, lambda e: e.kind == "loss_of_separation", "loss_of_separation")
        assert los.phase == "start" and los.action == "estop" and los.distance_m < 5.0
        assert los.t_sim_s == pytest.approx(3.6, abs=0.05)
        stop = wait_for(estops, lambda e: True, "an EstopCommand")
        assert (stop.run_id, stop.uav_ids, stop.behaviour, stop.pause_physics) == ("t1", [], "hover", True)
        assert "loss_of_separation" in stop.reason
        # nobody acknowledges it here (no physics, no autopilot): the same request is sent again, CMD_ATTEMPTS
        # times in all, then counted as unacknowledged
        again = [wait_for(estops, lambda e: True, "the e-stop sent again") for _ in range(CMD_ATTEMPTS - 1)]
        assert {e.request_id for e in again} == {stop.request_id}
        m = wait_for(metrics, lambda m: '"counted_samples": ' in m.summary_json, "live metrics")
        assert m.run_id == "t1"
        # still alive, and it counted the two bad payloads
        st = status(session)
        assert safety.alive()
        assert st["rejects"]["total"] >= 2 and st["rejects"]["by_key"][keys.run_key("t1", "world_state")] >= 2
        assert st["counters"]["world_states"] >= 1 and st["counters"]["estops"] == 1
        deadline = time.monotonic() + 10
        while st["counters"]["estops_unacked"] != 1 and time.monotonic() < deadline:
            time.sleep(0.1)  # polling the status the monitor serves, not waiting for readiness
            st = status(session)
        assert st["counters"]["estops_unacked"] == 1
        assert st["monitor"]["estop_latched"] is True
        assert st["metrics"]["min_distance_m"] < 5.0
    finally:
        for d in (s1, s2, s3, pub):
            d.undeclare()


def test_run_announce_rebinds_and_takes_the_scenario_safety_spec(stack):
    session, safety, logs = stack
    scenario = Scenario(name="announce", drones=[DroneSpec(start_enu_m=(10 * i, 0, 0), waypoints_enu_m=[(10, 0, 10)])
                                                 for i in range(3)],  # uav 2 is in the run
                        geofence_xy_m=50.0, safety=SafetySpec(on_geofence="land", estop_behaviour="land"))
    announce = session.declare_publisher(keys.run_announce_key())
    announce.put(b"\x93garbage")  # not a RunAnnounce: counted, ignored
    announce.put(codec.encode(RunAnnounce(run_id="bad run", state="starting", scenario_json="", t_wall_s=0.0)))
    announce.put(codec.encode(RunAnnounce(run_id="t2", state="starting", scenario_json=scenario.to_json(),
                                          t_wall_s=0.0)))
    st = wait_status(session, lambda st: st["run_id"] == "t2")
    assert st["rejects"]["by_key"][keys.run_announce_key()] == 2
    assert st["run_id"] == "t2" and st["config"]["geofence_xy_m"] == 50.0 and st["config"]["on_geofence"] == "land"
    assert st["config"]["on_loss_of_separation"] == "estop"  # the explicit CLI flag still wins
    assert st["monitor"]["estop_latched"] is False and st["metrics"]["samples"] == 0

    cmds = queue.Queue()
    rx = MavEndpoint(1)
    cmd_sub = session.declare_subscriber(keys.uav_key("t2", 2, "mavlink_in"),
                                         lambda s: [cmds.put(m) for m in rx.parse(s.payload.to_bytes())])
    events, ev_sub = collect(session, keys.run_key("t2", "safety_event"), SafetyEvent)
    pub = session.declare_publisher(keys.run_key("t2", "world_state"))
    out = session.declare_publisher(keys.uav_key("t2", 2, "mavlink_out"))
    ap = MavEndpoint(3)  # uav 2's autopilot: system id 3
    try:
        # uav 2 flies out through the 50 m fence
        out.put(ap.pack(ap.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4)))
        for k in range(30):
            pub.put(codec.encode(world(k * 0.1, [(2, (45 + k, 0, 20), (10, 0, 0))], run="t2")))
        fence = wait_for(events, lambda e: e.kind == "geofence", "a geofence event")
        assert (fence.uav_ids, fence.action, fence.phase) == ([2], "land", "start")
        land = wait_for(cmds, lambda m: m.get_type() == "COMMAND_LONG", "COMMAND_LONG on mavlink_in")
        assert (land.command, land.target_system, land.target_component) == (mavlink.MAV_CMD_NAV_LAND, 3, 1)
        assert math.isnan(land.param5) and math.isnan(land.param6)
        # the autopilot acknowledges: no more retries
        out.put(ap.pack(ap.mav.command_ack_encode(mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_RESULT_ACCEPTED)))
        st = wait_status(session, lambda st: st["counters"]["commands_acked"])
        assert st["counters"]["commands_acked"] == 1 and st["pending_commands"] == 0
        assert st["counters"]["heartbeats"] >= 1
        # the control plane stops the run: same run, staleness off, nothing re-bound
        announce.put(codec.encode(RunAnnounce(run_id="t2", state="stopped", scenario_json=scenario.to_json(),
                                              t_wall_s=1.0)))
        st = wait_status(session, lambda st: st["monitor"]["stopped"])
        assert st["monitor"]["stopped"] and st["run_id"] == "t2" and st["counters"]["run_changes"] == 2
    finally:
        for d in (cmd_sub, ev_sub, pub, out, announce):
            d.undeclare()


def test_hold_command_is_px4_auto_loiter():
    from services.safety.commands import hold_command, scan_frames

    tx, rx = MavEndpoint(245, 191), MavEndpoint(1)
    frame = tx.pack(hold_command(tx, 4))
    hb = tx.pack(tx.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    (msg,) = rx.parse(frame)
    assert (msg.command, msg.target_system, msg.param1, msg.param2, msg.param3) == (
        mavlink.MAV_CMD_DO_SET_MODE, 5, 1.0, float(PX4_MAIN_AUTO), 3.0)
    frames, err = scan_frames(frame + hb + frame)
    assert err == "" and [(f.msgid, f.system_id) for f in frames] == [(0, 245)]
    assert frames[0].start == len(frame) and frames[0].end == len(frame) + len(hb)
    frames, err = scan_frames(hb + b"\x00junk")
    assert [f.msgid for f in frames] == [0] and "start marker" in err
    assert "truncated" in scan_frames(hb[:-3])[1]

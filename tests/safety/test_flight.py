"""Slow end to end: hub + physics + 2 autopilots + ``skylane safety``; two drones take off and the
monitor's hold and land commands are obeyed by the real autopilots.

Safety: a 1000 m separation with on_loss_of_separation=land, so any two airborne drones are "in
loss of separation". Taking off to 10 m, both cross 1 m (both airborne -> loss_of_separation ->
NAV_LAND to each, acknowledged), and the test checks the autopilots really land.
"""

import queue
import time

import pytest

from services.common import codec, keys
from services.common.mavclient import ZenohMavClient
from services.common.mavlink import mavlink
from services.common.messages import SafetyEvent, SafetyStatus, WorldState
from services.common.procs import LivelinessWatch, ServiceProcess, free_port
from services.common.zenoh_settings import ZenohSettings
from tests.safety.helpers import status_view

pytestmark = [pytest.mark.slow, pytest.mark.integration]
RUN = "fly"


def _until(pred, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(0.1)  # polling a condition on received telemetry, not waiting for readiness
    raise AssertionError(f"timed out: {what}")


def test_real_autopilots_obey_the_monitors_land_command(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    z = ["--connect", ep]
    procs = [ServiceProcess("hub", ["hub", "--listen", ep], log_dir=tmp_path)]
    session = ZenohSettings(connect=[ep], connect_timeout_ms=-1).open()
    watch = LivelinessWatch(session)
    latest: dict = {}
    events: queue.Queue = queue.Queue()
    subs = [session.declare_subscriber(keys.run_key(RUN, "world_state"),
                                       lambda s: latest.update(ws=codec.decode(WorldState, s.payload.to_bytes()))),
            session.declare_subscriber(keys.run_key(RUN, "safety_event"),
                                       lambda s: events.put(codec.decode(SafetyEvent, s.payload.to_bytes())))]
    clients = []
    try:
        assert watch.wait_for({keys.liveliness_key("hub", "main")}, 30)
        procs.append(ServiceProcess("physics", ["physics", "--drones", "2", "--run", RUN, "--clock", "realtime", *z],
                                    log_dir=tmp_path))
        for i in range(2):
            procs.append(ServiceProcess(f"autopilot-{i}", ["autopilot", "--id", str(i), "--run", RUN, "--no-udp", *z],
                                        log_dir=tmp_path))
        procs.append(ServiceProcess("safety", ["safety", "--run", RUN, "--separation-m", "1000",
                                               "--on-loss-of-separation", "land", "--on-conflict", "none", *z],
                                    log_dir=tmp_path))
        live = {keys.liveliness_key("physics", "main"), keys.liveliness_key("autopilot", "0"),
                keys.liveliness_key("autopilot", "1"), keys.liveliness_key("safety", "main")}
        assert watch.wait_for(live, 90), f"not live: {live - watch.alive()}"
        clients = [ZenohMavClient(session, RUN, i) for i in range(2)]

        def arm_and_takeoff(c):
            mark = c.mark()
            c.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            ack = c.wait_message("COMMAND_ACK", 2.0, lambda m: m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                 since=mark)
            if ack is None or ack.result != mavlink.MAV_RESULT_ACCEPTED:
                return False
            mark = c.mark()
            c.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, *([float("nan")] * 6), 10.0)
            ack = c.wait_message("COMMAND_ACK", 2.0, lambda m: m.command == mavlink.MAV_CMD_NAV_TAKEOFF, since=mark)
            return ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED

        for c in clients:
            _until(lambda: arm_and_takeoff(c), 60, f"uav {c.uav_id} arms and takes off")

        los = events.get(timeout=60)
        while los.kind != "loss_of_separation":
            los = events.get(timeout=60)
        assert los.phase == "start" and los.action == "land" and los.uav_ids == [0, 1]
        # both autopilots switch to landing (MAV_LANDED_STATE_LANDING = 4) and come down
        for c in clients:
            _until(lambda: c.last.get("EXTENDED_SYS_STATE") is not None
                   and c.last["EXTENDED_SYS_STATE"].landed_state in (mavlink.MAV_LANDED_STATE_LANDING,
                                                                      mavlink.MAV_LANDED_STATE_ON_GROUND),
                   30, f"uav {c.uav_id} lands")
        _until(lambda: all(v.pos_enu_m[2] < 1.0 for v in latest["ws"].vehicles), 60, "both drones on the ground")
        reply = next(iter(session.get(keys.ctl_key("safety", "status"), timeout=5.0)))
        st = status_view(codec.decode(SafetyStatus, reply.ok.payload.to_bytes()))
        assert st["counters"]["commands_acked"] == 2 and st["counters"]["commands_failed"] == 0
        assert st["counters"]["heartbeats"] > 0 and st["monitor"]["event_counts"]["stale"] == 0
    finally:
        for c in clients:
            c.close()
        for s in subs:
            s.undeclare()
        watch.close()
        session.close()
        codes = {p.name: p.stop() for p in reversed(procs)}
    assert codes["safety"] == 0, (tmp_path / "safety.log").read_text()

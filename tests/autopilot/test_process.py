"""Real processes: `skylane hub` + `skylane autopilot`, driven over Zenoh (HIL) and UDP (pymavlink)."""

from __future__ import annotations

import queue
import signal
import time

import pytest

from services.common import mavlink as _mavdefs  # noqa: F401  (sets MAVLINK20 before pymavlink.mavutil)
from services.common import codec, keys
from services.common.mavlink import MavEndpoint, mavlink
from services.common.messages import AutopilotStatus, EstopAck, EstopCommand
from services.common.procs import LivelinessWatch, ServiceProcess, free_port, free_udp_port
from services.common.zenoh_settings import ZenohSettings

from pymavlink import mavutil  # noqa: E402

pytestmark = pytest.mark.integration
RUN = "aptest"


@pytest.fixture
def stack(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    hub = ServiceProcess("hub", ["hub", "--listen", ep], log_dir=tmp_path)
    offboard, local, gcs = free_udp_port(), free_udp_port(), free_udp_port()
    ap = None
    session = None
    watch = None
    try:
        settings = ZenohSettings(connect=[ep], connect_timeout_ms=-1)
        session = settings.open()
        watch = LivelinessWatch(session, keys.liveliness_wildcard())
        ap = ServiceProcess("autopilot", ["autopilot", "--id", "0", "--run", RUN, "--connect", ep,
                                          "--udp-offboard-port", str(offboard), "--udp-local-port", str(local),
                                          "--udp-gcs-port", str(gcs), "--log-level", "DEBUG"], log_dir=tmp_path)
        assert watch.wait_for({keys.liveliness_key("autopilot", "0")}, 60), "autopilot never became live"
        yield {"session": session, "ap": ap, "offboard": offboard, "local": local, "tmp": tmp_path}
    finally:
        if watch is not None:
            watch.close()
        if ap is not None and ap.alive():
            ap.stop()
        if session is not None:
            session.close()
        hub.stop()


def _sensor_frame(ep: MavEndpoint, t_us: int) -> bytes:
    return ep.pack(mavlink.MAVLink_hil_sensor_message(
        t_us, 0.0, 0.0, -9.80665, 0.0, 0.0, 0.0, 0.21, 0.0, 0.42, 955.0, 0.0, 500.0, 15.0, 0x1FFF, 0))


def test_given_running_autopilot_when_fed_hil_and_mavlink_then_it_answers_and_exits_cleanly(stack):
    session = stack["session"]
    replies: queue.Queue = queue.Queue()
    rx = MavEndpoint(200, 1)
    sub = session.declare_subscriber(keys.uav_key(RUN, 0, "sim_actuator"),
                                     lambda s: replies.put(s.payload.to_bytes()))
    acks: queue.Queue = queue.Queue()
    ack_sub = session.declare_subscriber(keys.run_key(RUN, "safety_estop_ack"),
                                         lambda s: acks.put(codec.decode(EstopAck, s.payload.to_bytes())))
    pub = session.declare_publisher(keys.uav_key(RUN, 0, "sim_sensor"))
    tx = MavEndpoint(0, 0)
    try:
        # when: HIL_SENSOR frames arrive, then each is answered with the same time_usec
        # (the subscriber may need a moment to be routed: resend the first frame until answered)
        t_us = 1_000_000
        deadline = time.monotonic() + 30
        got = None
        while got is None and time.monotonic() < deadline:
            pub.put(_sensor_frame(tx, t_us))
            try:
                got = replies.get(timeout=0.5)
            except queue.Empty:
                pass
        assert got is not None, "no HIL_ACTUATOR_CONTROLS reply"
        while not replies.empty():
            replies.get_nowait()
        for k in range(1, 101):
            t = t_us + 4000 * k
            pub.put(_sensor_frame(tx, t))
            msgs = rx.parse(replies.get(timeout=10))
            assert len(msgs) == 1 and msgs[0].get_type() == "HIL_ACTUATOR_CONTROLS"
            m = msgs[0]
            assert m.time_usec == t
            assert m.flags == 1
            assert list(m.controls[:4]) == [0.0] * 4  # disarmed: zeros
            assert not m.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED

        # and a pymavlink offboard client on the offboard port sees PX4 heartbeats
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{stack['offboard']}", source_system=255,
                                          source_component=190)
        try:
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=15)
            assert hb is not None, "no HEARTBEAT on the offboard port"
            assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
            assert hb.type == mavlink.MAV_TYPE_QUADROTOR
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert hb.get_srcSystem() == 1
            # when: a normal arm (estimator not converged on this synthetic stream) -> rejected
            conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            assert ack is not None and ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
            assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            # when: a force arm -> accepted, and the next actuator reply is armed
            conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
            assert ack.target_system == 255 and ack.target_component == 190
            # when: a GCS downloads the parameters and sets one (what QGroundControl does on connect)
            conn.mav.param_request_list_send(1, 1)
            first = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=10)
            assert first is not None and first.param_index == 0
            got = {first.param_id}
            while len(got) < first.param_count:
                v = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=10)
                assert v is not None, f"only {len(got)} of {first.param_count} parameters arrived"
                got.add(v.param_id)
            assert "MPC_XY_CRUISE" in got
            conn.param_set_send("MPC_XY_CRUISE", 7.0)
            v = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=10)
            assert v is not None and v.param_id == "MPC_XY_CRUISE" and v.param_value == 7.0
        finally:
            conn.close()
        pub.put(_sensor_frame(tx, t_us + 4000 * 200))
        m = rx.parse(replies.get(timeout=10))[0]
        assert m.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED

        # when: malformed payloads arrive, then they are rejected and the process keeps answering
        pub.put(b"\x00garbage")
        pub.put(_sensor_frame(tx, t_us + 4000 * 201)[:-3])
        pub.put(_sensor_frame(tx, t_us + 4000 * 202))
        m = rx.parse(replies.get(timeout=10))[0]
        assert m.time_usec == t_us + 4000 * 202

        # when: an e-stop for every vehicle, then the autopilot acknowledges it
        estop_pub = session.declare_publisher(keys.run_key(RUN, "safety_estop"))
        estop_pub.put(codec.encode(EstopCommand(run_id=RUN, request_id="r1", t_wall_s=time.time(), behaviour="land")))
        ack = acks.get(timeout=10)
        assert ack.source == "autopilot-0" and ack.uav_id == 0 and ack.request_id == "r1"
        estop_pub.undeclare()
    finally:
        sub.undeclare()
        ack_sub.undeclare()
        pub.undeclare()
    # then: SIGINT exits 0
    assert stack["ap"].stop(grace_s=15) == 0
    log = (stack["tmp"] / "autopilot.log").read_text()
    assert "rejected payload" in log
    assert "autopilot 0 stopped" in log


def test_given_running_autopilot_when_a_new_run_is_announced_then_it_rebinds_and_resets(stack):
    from services.common.messages import RunAnnounce

    session = stack["session"]
    rx = MavEndpoint(200, 1)
    tx = MavEndpoint(0, 0)
    new_run = "aptest2"
    replies: queue.Queue = queue.Queue()
    old_replies: queue.Queue = queue.Queue()
    sub_new = session.declare_subscriber(keys.uav_key(new_run, 0, "sim_actuator"),
                                         lambda s: replies.put(s.payload.to_bytes()))
    sub_old = session.declare_subscriber(keys.uav_key(RUN, 0, "sim_actuator"),
                                         lambda s: old_replies.put(s.payload.to_bytes()))
    pub_new = session.declare_publisher(keys.uav_key(new_run, 0, "sim_sensor"))
    pub_old = session.declare_publisher(keys.uav_key(RUN, 0, "sim_sensor"))
    ann_pub = session.declare_publisher(keys.run_announce_key())
    try:
        # given: answering on the old run
        deadline = time.monotonic() + 30
        while old_replies.empty() and time.monotonic() < deadline:
            pub_old.put(_sensor_frame(tx, 1_000_000))
            time.sleep(0.05)
        assert not old_replies.empty()
        # when: the control plane announces a new running run (re-sent until the autopilot follows)
        ann = codec.encode(RunAnnounce(run_id=new_run, state="running", scenario_json="{}", t_wall_s=time.time()))
        got = None
        deadline = time.monotonic() + 30
        t = 2_000_000
        while got is None and time.monotonic() < deadline:
            ann_pub.put(ann)
            pub_new.put(_sensor_frame(tx, t))
            try:
                got = rx.parse(replies.get(timeout=0.3))[0]
            except queue.Empty:
                t += 4000
        # then: it answers under the new run id, disarmed (reset)
        assert got is not None and got.time_usec == t
        assert not got.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        while not old_replies.empty():
            old_replies.get_nowait()
        pub_old.put(_sensor_frame(tx, 9_000_000))
        pub_new.put(_sensor_frame(tx, t + 4000))
        assert rx.parse(replies.get(timeout=10))[0].time_usec == t + 4000
        with pytest.raises(queue.Empty):
            old_replies.get(timeout=0.5)  # the old run's keys are undeclared
        # when: malformed msgpack arrives on the announce and e-stop keys, then rejected, no crash
        ann_pub.put(b"\xc1not msgpack")
        estop = session.declare_publisher(keys.run_key(new_run, "safety_estop"))
        estop.put(codec.encode(RunAnnounce(run_id="x", state="running", scenario_json="", t_wall_s=0.0)))
        pub_new.put(_sensor_frame(tx, t + 8000))
        assert rx.parse(replies.get(timeout=10))[0].time_usec == t + 8000
        estop.undeclare()
    finally:
        for d in (sub_new, sub_old, pub_new, pub_old, ann_pub):
            d.undeclare()
    # then: SIGTERM exits 0 as well
    proc = stack["ap"].proc
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=15) == 0
    log = (stack["tmp"] / "autopilot.log").read_text()
    assert log.count("rejected payload") >= 2 and "autopilot 0 stopped" in log


def _autopilot_status(session, key: str) -> list[AutopilotStatus]:
    return [codec.decode(AutopilotStatus, r.ok.payload.to_bytes()) for r in session.get(key, timeout=5.0)
            if r.ok is not None]


def test_given_running_autopilot_when_malformed_payloads_arrive_then_its_status_query_counts_them(stack):
    session = stack["session"]
    every = keys.ctl_vehicle_wildcard("autopilot", "status")
    # given: the autopilot answers a status query of every autopilot with its own
    (st0,) = _autopilot_status(session, every)
    assert (st0.uav_id, st0.run_id, st0.mode, st0.armed, st0.rejects_total) == (0, RUN, "disarmed", False, 0), st0
    # when: it steps, then garbage arrives on its sensor and command keys, and a malformed e-stop
    sensor_key, in_key, estop_key = (keys.uav_key(RUN, 0, "sim_sensor"), keys.uav_key(RUN, 0, "mavlink_in"),
                                     keys.run_key(RUN, "safety_estop"))
    tx = MavEndpoint(0, 0)
    t_us = 1_000_000
    deadline = time.monotonic() + 30
    while (st1 := _autopilot_status(session, keys.ctl_vehicle_key("autopilot", 0, "status"))[0]).steps < 3:
        assert time.monotonic() < deadline, f"the autopilot never stepped: {st1}"  # (routing may take a moment)
        session.put(sensor_key, _sensor_frame(tx, t_us))
        t_us += 4000
    assert st1.rejects_total == 0 and st1.sim_payloads >= st1.steps, st1
    session.put(sensor_key, b"\x00garbage")
    session.put(sensor_key, _sensor_frame(tx, t_us)[:-3])
    session.put(in_key, _sensor_frame(tx, t_us)[:-1])  # a frame cut short
    session.put(estop_key, b"\x93not an e-stop")
    want = {sensor_key: 2, in_key: 1, estop_key: 1}
    deadline = time.monotonic() + 15
    while True:  # then: its status counts each
        (st,) = _autopilot_status(session, keys.ctl_vehicle_key("autopilot", 0, "status"))
        if st.rejects_by_key == want or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert st.rejects_by_key == want and st.rejects_total == 4, st
    assert st.sim_payloads >= st1.sim_payloads + 2 and st.link_counts["bad_frames"] == 3, st
    assert st.t_sim_s > 1.0 and st.steps >= 3, st
    # and a status query with a garbage payload is answered as well, without a crash
    replies = list(session.get(every, payload=b"\xc1\x81\x01garbage", timeout=5.0))
    assert [codec.decode(AutopilotStatus, r.ok.payload.to_bytes()).uav_id for r in replies] == [0]
    # then: SIGINT exits 0, and the reject count it logs is the one it answered
    assert stack["ap"].stop(grace_s=15) == 0
    log = (stack["tmp"] / "autopilot.log").read_text()
    assert "autopilot 0 stopped" in log and "rejects 4" in log and "Traceback" not in log


def test_given_a_params_file_when_a_parameter_is_set_then_saved_and_in_force_after_a_restart(tmp_path):
    """As PX4 SITL keeps parameters.bson: --params-file is loaded at start and rewritten on each accepted
    PARAM_SET (its values plus those set over MAVLink: not --param overrides, not the world's geofence);
    a bad file stops the start with the parameter named."""
    import json

    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = ServiceProcess("hub", ["hub", "--listen", ep], log_dir=tmp_path)
    pfile = tmp_path / "params" / "autopilot-0.json"
    pfile.parent.mkdir()
    pfile.write_text(json.dumps({"MPC_XY_CRUISE": 6.5}))
    session = ZenohSettings(connect=[ep], connect_timeout_ms=-1).open()
    watch = LivelinessWatch(session, keys.liveliness_wildcard())

    def start(name):
        offboard = free_udp_port()
        ap = ServiceProcess(name, ["autopilot", "--id", "0", "--run", RUN, "--connect", ep, "--params-file", str(pfile),
                                   "--param", "MPC_TKO_SPEED=2.0",
                                   "--udp-offboard-port", str(offboard), "--udp-local-port", str(free_udp_port()),
                                   "--udp-gcs-port", "0"], log_dir=tmp_path)
        assert watch.wait_for({keys.liveliness_key("autopilot", "0")}, 60), "autopilot never became live"
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{offboard}", source_system=255, source_component=190)
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=15) is not None
        return ap, conn

    def read(conn, name):
        conn.param_fetch_one(name)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            v = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1)
            if v is not None and v.param_id == name:
                return v.param_value
        raise AssertionError(f"no PARAM_VALUE for {name}")

    try:
        ap, conn = start("autopilot-a")
        try:
            assert read(conn, "MPC_XY_CRUISE") == 6.5  # from the file
            conn.param_set_send("MPC_XY_VEL_MAX", 9.0)
            deadline = time.monotonic() + 10
            while json.loads(pfile.read_text()).get("MPC_XY_VEL_MAX") != 9.0:
                assert time.monotonic() < deadline, f"not saved: {pfile.read_text()}"
                time.sleep(0.05)
            assert json.loads(pfile.read_text()) == {"_format": 2, "MPC_XY_CRUISE": 6.5, "MPC_XY_VEL_MAX": 9.0}
        finally:
            conn.close()
        assert ap.stop(grace_s=15) == 0
        assert watch.wait_gone(keys.liveliness_key("autopilot", "0"), 10)
        ap, conn = start("autopilot-b")  # again, with the same file
        try:
            assert read(conn, "MPC_XY_VEL_MAX") == 9.0 and read(conn, "MPC_XY_CRUISE") == 6.5
        finally:
            conn.close()
        assert ap.stop(grace_s=15) == 0
        pfile.write_text(json.dumps({"MPC_XY_VEL_MAX": 999.0}))
        bad = ServiceProcess("autopilot-c", ["autopilot", "--id", "0", "--run", RUN, "--connect", ep, "--no-udp",
                                             "--params-file", str(pfile)], log_dir=tmp_path)
        assert bad.proc.wait(timeout=30) == 2
        bad.stop()
        assert "MPC_XY_VEL_MAX=999.0 outside" in (tmp_path / "autopilot-c.log").read_text()
    finally:
        watch.close()
        session.close()
        hub.stop()

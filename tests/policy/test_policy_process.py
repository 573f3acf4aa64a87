"""Real processes: a hub + ``skylane policy``, with the test playing three MAVLink vehicles over Zenoh."""

import json
import time

import pytest

from services.common import codec, keys, procs
from services.common.messages import EstopCommand, PolicyStatus, RunAnnounce
from services.common.scenario import load_scenario
from services.common.zenoh_settings import ZenohSettings
from tests.policy.zenoh_vehicles import ProgressWatch, ZenohVehicles

pytestmark = pytest.mark.integration


@pytest.fixture
def hub(tmp_path):
    port = procs.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    p = procs.ServiceProcess("hub", ["hub", "--listen", endpoint], log_dir=tmp_path)
    settings = ZenohSettings(connect=[endpoint], connect_timeout_ms=-1)
    session = settings.open()
    watch = procs.LivelinessWatch(session)
    assert watch.wait_for({keys.liveliness_key("hub", "main")}, 30), "hub did not come up"
    yield endpoint, session, watch
    watch.close()
    session.close()
    assert p.stop() == 0


def start_policy(tmp_path, endpoint, *args, name="policy"):
    return procs.ServiceProcess(name, ["policy", "--connect", endpoint, "--log-level", "INFO", *args],
                                log_dir=tmp_path)


def log_of(tmp_path, name="policy"):
    return (tmp_path / f"{name}.log").read_text()


def test_demo_mission_flies_to_done_and_exits(hub, tmp_path):
    endpoint, session, watch = hub
    run = "poltest1"
    progress = ProgressWatch(session, run)
    vehicles = ZenohVehicles(session, run, 3)
    pol = start_policy(tmp_path, endpoint, "--scenario", "demo", "--run", run, "--exit-when-done")
    try:
        assert watch.wait_for({keys.liveliness_key("policy", "main")}, 30), log_of(tmp_path)
        assert progress.wait(lambda last: len(last) == 3, 10), "no MissionProgress before the vehicles start"
        assert all(p.phase == "idle" for p in progress.last.values())
        vehicles.start()
        ok = progress.wait(lambda last: len(last) == 3 and all(p.phase == "done" for p in last.values()), 120)
        assert ok, f"{progress.last}\n{log_of(tmp_path)[-3000:]}"
        assert pol.proc.wait(timeout=20) == 0  # --exit-when-done, every drone succeeded
    finally:
        vehicles.close()
        pol.stop()
        progress.close()
    sc = load_scenario("demo")
    for i in range(3):
        last = progress.last[i]
        assert last.success and last.waypoint_index == last.waypoint_count == len(sc.drones[i].waypoints_enu_m)
        assert progress.phases(i) == ["idle", "arming", "takeoff", "enroute", "landing", "done"]
        v = vehicles.vehicles[i]
        assert v.on_ground and v.max_speed_cmd <= sc.drones[i].speed_mps + 1e-6
    assert vehicles.t > 40  # sim seconds flown (the demo is a 1-2 minute mission)
    assert "rejected" not in log_of(tmp_path)


def test_announced_run_is_flown_and_estop_aborts_it(hub, tmp_path):
    endpoint, session, watch = hub
    run = "poltest2"
    progress = ProgressWatch(session, run)
    vehicles = ZenohVehicles(session, run, 3)
    pol = start_policy(tmp_path, endpoint)  # long-running: waits for a run announcement
    announce = session.declare_publisher(keys.run_announce_key())
    estop = session.declare_publisher(keys.run_key(run, "safety_estop"))
    try:
        assert watch.wait_for({keys.liveliness_key("policy", "main")}, 30), log_of(tmp_path)
        # a malformed announcement is rejected, not fatal
        announce.put(b"\x93not-an-announce")
        sc = load_scenario("dense")
        ann = RunAnnounce(run_id=run, state="running", scenario_json=sc.to_json(), t_wall_s=time.time())
        deadline = time.monotonic() + 20
        while not progress.wait(lambda last: len(last) == 3, 0.5):  # re-announce until it is bound
            assert time.monotonic() < deadline, log_of(tmp_path)
            announce.put(codec.encode(ann))
        # garbage on a vehicle's MAVLink key is rejected (logged, counted), not fatal
        session.put(keys.uav_key(run, 0, "mavlink_out"), b"not mavlink at all")
        vehicles.start()
        assert progress.wait(lambda last: all(p.phase == "enroute" for p in last.values()), 60), progress.last
        estop.put(codec.encode(EstopCommand(run_id=run, request_id="t-1", t_wall_s=time.time(), reason="test")))
        assert progress.wait(lambda last: all(p.phase == "aborted" for p in last.values()), 10), progress.last
        deadline = time.monotonic() + 10

        def sim_wait(dt):  # until the test-side vehicles' sim time advanced by dt
            t0 = vehicles.t
            while vehicles.t < t0 + dt:
                assert time.monotonic() < deadline
                time.sleep(0.05)

        sim_wait(0.2)  # a setpoint sent just before the e-stop may still be in flight on another key
        counts = [v.sp_count for v in vehicles.vehicles.values()]
        sim_wait(1.0)  # one more sim second
        assert [v.sp_count for v in vehicles.vehicles.values()] == counts  # no setpoint after the e-stop
        assert pol.alive()  # long-running mode stays up
        # the run is announced stopped, a new run is flown: the service stays up and rebinds
        announce.put(codec.encode(RunAnnounce(run_id=run, state="stopped", scenario_json=sc.to_json(),
                                              t_wall_s=time.time())))
        run3 = "poltest3"
        progress3 = ProgressWatch(session, run3)
        ann3 = RunAnnounce(run_id=run3, state="starting", scenario_json=json.dumps(json.loads(sc.to_json())),
                           t_wall_s=time.time())
        deadline = time.monotonic() + 20
        while not progress3.wait(lambda last: len(last) == 3, 0.5):
            assert time.monotonic() < deadline, log_of(tmp_path)
            announce.put(codec.encode(ann3))
        assert all(p.phase == "idle" for p in progress3.last.values())
        progress3.close()
    finally:
        vehicles.close()
        code = pol.stop()
        announce.undeclare()
        estop.undeclare()
        progress.close()
    assert code == 0  # SIGINT -> clean exit
    text = log_of(tmp_path)
    assert f"rejected payload on {keys.run_announce_key()}" in text
    assert f"rejected payload on {keys.uav_key(run, 0, 'mavlink_out')} (1 so far): 1 bad MAVLink 2 frame(s)" in text
    assert "flying run poltest3" in text


def policy_status(session, payload: bytes | None = None) -> PolicyStatus:
    oks = [r.ok for r in session.get(keys.ctl_key("policy", "status"), payload=payload, timeout=5.0) if r.ok is not None]
    assert len(oks) == 1, oks
    return codec.decode(PolicyStatus, oks[0].payload.to_bytes())


def test_the_policy_status_query_counts_the_malformed_payloads_it_rejected(hub, tmp_path):
    endpoint, session, watch = hub
    run = "poltest4"
    pol = start_policy(tmp_path, endpoint, "--scenario", "demo", "--run", run)
    try:
        assert watch.wait_for({keys.liveliness_key("policy", "main")}, 30), log_of(tmp_path)
        st0 = policy_status(session)
        assert (st0.run_id, st0.rejects_total, st0.rejects_by_key) == (run, 0, {}), st0
        assert [(p.uav_id, p.phase) for p in st0.progress] == [(0, "idle"), (1, "idle"), (2, "idle")], st0
        # when: garbage on keys it subscribes to (a vehicle's MAVLink, the e-stop, the announcement)
        out_key, estop_key = keys.uav_key(run, 1, "mavlink_out"), keys.run_key(run, "safety_estop")
        want = {out_key: 1, estop_key: 2, keys.run_announce_key(): 1}
        deadline = time.monotonic() + 20
        while True:  # (re-sent until it is routed: each key counted once, from the first payload that arrived)
            st = policy_status(session)
            if all(st.rejects_by_key.get(k, 0) >= n for k, n in want.items()) or time.monotonic() > deadline:
                break
            for k, n in want.items():
                if st.rejects_by_key.get(k, 0) < n:
                    session.put(k, b"\xfd\x05not mavlink" if k == out_key else b"\x93\x01")
            time.sleep(0.2)
        # then: its status counts them, by key
        assert all(st.rejects_by_key.get(k, 0) >= n for k, n in want.items()), st
        assert st.rejects_total == sum(st.rejects_by_key.values()) and st.run_id == run, st
        before = st.rejects_by_key[estop_key]
        session.put(estop_key, codec.encode(EstopCommand(run_id="other", request_id="x", t_wall_s=time.time())))
        deadline = time.monotonic() + 10
        while (st := policy_status(session)).rejects_by_key[estop_key] == before:  # another run's e-stop, rejected
            assert time.monotonic() < deadline, st
            time.sleep(0.1)
        assert all(p.phase == "idle" for p in st.progress), st  # and nothing aborted
        # a status query with a garbage payload is answered too, and crashes nothing
        assert policy_status(session, b"\xc1\x81\x01garbage").run_id == run
        assert pol.alive()
    finally:
        code = pol.stop()
    assert code == 0  # SIGINT -> clean exit
    assert "Traceback" not in log_of(tmp_path)


def test_bad_scenario_fails_at_start_naming_the_field(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\ndrones:\n  - start_enu_m: [0, 0, 0]\n    waypoints_enu_m: [[0, 0, -5]]\n")
    p = procs.ServiceProcess("policy-bad", ["policy", "--scenario", str(bad), "--connect", "tcp/127.0.0.1:9"],
                             log_dir=tmp_path)
    assert p.proc.wait(timeout=30) == 2
    assert "drones.0.waypoints_enu_m" in log_of(tmp_path, "policy-bad")

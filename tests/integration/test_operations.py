"""Operations end to end: the deploy launcher's stack, a dense run over REST, telemetry over the
WebSocket, e-stop, stop, and the run's MCAP recording."""

import io
import json
import math
import os
import subprocess
import sys
import threading
import time

import httpx
import pytest
from mcap.reader import make_reader
from websockets.sync.client import connect as ws_connect

from services.common import codec, keys
from services.common.mavclient import ZenohMavClient
from services.common.messages import Clock
from services.deploy.config import SERVICES
from services.deploy.harness import local_stack

pytestmark = pytest.mark.integration
TOKEN = "test-token-" + os.urandom(4).hex()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    os.environ["SKYLANE_API_TOKEN"] = TOKEN
    with local_stack(drones=3, clock="realtime", services=SERVICES, work_dir=tmp_path_factory.mktemp("ops")) as s:
        yield s


@pytest.fixture(scope="module")
def http(stack):
    with httpx.Client(base_url=f"http://127.0.0.1:{stack.cfg.control_port}", timeout=30.0) as c:
        yield c


AUTH = {"Authorization": f"Bearer {TOKEN}"}


def test_mutating_calls_without_a_token_get_401(http):
    for path, body in [("/runs", {"scenario": "dense"}), ("/estop", None), ("/runs/x/stop", None),
                       ("/runs/x/estop", None), ("/runs/x/resume", None)]:
        assert http.post(path, json=body).status_code == 401, path
        assert http.post(path, json=body, headers={"Authorization": "Bearer wrong"}).status_code == 401, path


def test_invalid_scenario_gets_422_naming_the_field(http):
    bad = {"name": "bad", "drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 10], [0, 0, -3]]}]}
    r = http.post("/runs", json={"scenario": bad}, headers=AUTH)
    assert r.status_code == 422
    assert "drones.0.waypoints_enu_m" in r.text
    r = http.post("/runs", json={"scenario": "no-such-scenario"}, headers=AUTH)
    assert r.status_code == 422 and "no-such-scenario" in r.text


def test_a_start_inside_a_building_is_422_from_physics(http):
    """The control plane cannot know a generated world's buildings; physics refuses the start and the
    client gets a 422 naming the drone's start (not a 502), and the slot is free again."""
    bad = {"name": "in-a-building", "drones": [{"start_enu_m": [0, -52.5, 0], "waypoints_enu_m": [[0, -30, 10]]}]}
    r = http.post("/runs", json={"scenario": bad}, headers=AUTH)
    assert r.status_code == 422, r.text
    (d,) = r.json()["detail"]
    assert d["field"] == "drones.0.start_enu_m" and "inside or touching building_2" in d["msg"], d
    assert http.get("/runs").json()["active"] is None


def test_services_are_listed_from_liveliness(http):
    r = http.get("/services")
    assert r.status_code == 200
    text = json.dumps(r.json())
    for name in ("physics", "autopilot", "safety", "recorder", "policy", "control"):
        assert name in text


def test_dense_run_watch_estop_stop_and_download_the_recording(stack, http):
    r = http.post("/runs", json={"scenario": "dense"}, headers=AUTH)
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]

    # watch it over the WebSocket until every drone is airborne
    url = f"ws://127.0.0.1:{stack.cfg.control_port}/runs/{run_id}/telemetry"
    kinds, airborne = set(), False
    with ws_connect(url, open_timeout=10) as ws:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not airborne:
            frame = json.loads(ws.recv(timeout=30))
            kinds.add(frame["type"])
            if frame["type"] == "world_state":
                vs = frame["vehicles"]
                airborne = len(vs) == 3 and all(v["pos_enu_m"][2] > 4.0 for v in vs)
    assert airborne, f"drones never all airborne; frame types seen {kinds}"

    # e-stop: every autopilot and the physics acknowledge
    r = http.post(f"/runs/{run_id}/estop", json={"behaviour": "hover"}, headers=AUTH)
    assert r.status_code == 200, r.text
    res = r.json()
    assert res["missing"] == [], res
    assert set(res["acked"]) >= {"physics", "autopilot-0", "autopilot-1", "autopilot-2"}
    assert res["latency_ms"] is not None and res["latency_ms"] < 1000

    # the physics is paused: the clock says so and sim time stands still
    clocks = []
    cond = threading.Condition()

    def on_clock(sample):
        with cond:
            clocks.append(codec.decode(Clock, sample.payload.to_bytes()))
            cond.notify_all()

    session = stack.session
    sub = session.declare_subscriber(keys.run_key(run_id, "clock"), on_clock)
    try:
        with cond:
            assert cond.wait_for(lambda: len(clocks) >= 3, 10), f"no clock while paused: {http.get(f'/runs/{run_id}').json()}"
        assert all(c.paused for c in clocks[-3:])
        assert clocks[-1].t_sim_s == clocks[-3].t_sim_s
        view = http.get(f"/runs/{run_id}").json()
        assert view["paused"] is True

        # every vehicle halts: resumed, they brake to a hover where they were
        r = http.post(f"/runs/{run_id}/resume", headers=AUTH)
        assert r.status_code == 200, r.text
        assert r.json()["paused"] is False
        with cond:
            n = len(clocks)
            assert cond.wait_for(lambda: len(clocks) > n and not clocks[-1].paused, 10), "physics did not resume"
        clients = [ZenohMavClient(session, run_id, i) for i in range(3)]
        try:
            for c in clients:
                assert c.wait_for(lambda cl: "LOCAL_POSITION_NED" in cl.last, 10)
            t_end = time.monotonic() + 20
            speeds = None
            while time.monotonic() < t_end:
                time.sleep(0.5)  # sample cadence while braking
                speeds = [math.sqrt(c.last["LOCAL_POSITION_NED"].vx ** 2 + c.last["LOCAL_POSITION_NED"].vy ** 2 +
                                    c.last["LOCAL_POSITION_NED"].vz ** 2) for c in clients]
                if max(speeds) < 0.3:
                    break
            assert max(speeds) < 0.3, f"vehicles did not brake to a hover: speeds {speeds}"
            assert all(-c.last["LOCAL_POSITION_NED"].z > 3.0 for c in clients), "a vehicle fell or landed"
        finally:
            for c in clients:
                c.close()
    finally:
        sub.undeclare()

    # stop, then the summary and the recording
    r = http.post(f"/runs/{run_id}/stop", headers=AUTH)
    assert r.status_code == 200, r.text
    assert http.get(f"/runs/{run_id}").json()["state"] == "stopped"
    summary = http.get(f"/runs/{run_id}/metrics").json()["summary"]
    assert summary["drones"] == 3 and summary["collisions"] == 0

    deadline, rec = time.monotonic() + 30, None
    while time.monotonic() < deadline:
        rec = http.get(f"/runs/{run_id}/recording")
        if rec.status_code == 200:
            break
        time.sleep(0.5)  # the recorder finalises the file after the stop announcement
    assert rec is not None and rec.status_code == 200, rec.text if rec else None
    reader = make_reader(io.BytesIO(rec.content))
    summ = reader.get_summary()
    topics = {ch.topic: ch for ch in summ.channels.values()}
    counts = {summ.channels[cid].topic: n for cid, n in summ.statistics.channel_message_counts.items()}
    for i in range(3):
        for ch in ("sim_sensor", "sim_actuator", "mavlink_out", "mavlink_in"):
            key = keys.uav_key(run_id, i, ch)
            assert counts.get(key, 0) > 0, f"nothing recorded on {key}"
            assert topics[key].message_encoding == "mavlink2"
    ws_key = keys.run_key(run_id, "world_state")
    assert topics[ws_key].message_encoding == "json" and summ.schemas[topics[ws_key].schema_id].encoding == "jsonschema"
    sim_s = clocks[-1].t_sim_s
    assert counts[ws_key] >= 0.9 * 50 * sim_s, (counts[ws_key], sim_s)  # 50 Hz world state, nothing lost
    meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(meta["scenario"]["scenario_json"])["name"] == "dense"
    assert int(meta["counts"]["total_dropped"]) == 0
    # the stack's own traffic is valid: no payload contradicts its key, every MAVLink frame has a good CRC
    assert int(meta["counts"]["total_rejected"]) == 0, \
        {k: v for k, v in meta["counts"].items() if not k.startswith("total_") and json.loads(v)["rejected"]}


def test_another_run_starts_on_the_same_services_and_is_flown(stack, http, world_watch):
    """No service restarts between runs: a second run rebinds physics, autopilots and policy."""
    pids = {n: c.pid for n, c in stack.children.items()}
    r = http.post("/runs", json={"scenario": "sparse"}, headers=AUTH)
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    ww = world_watch(stack.session, run_id)
    assert ww.wait(lambda ws: len(ws.vehicles) == 3 and all(v.pos_enu_m[2] > 3.0 for v in ws.vehicles), 120), \
        "the second run's drones never took off"
    view = http.get(f"/runs/{run_id}").json()
    assert view["state"] == "running"
    assert all(p["phase"] in ("takeoff", "enroute") for p in view["progress"].values()), view["progress"]
    assert http.post(f"/runs/{run_id}/stop", headers=AUTH).status_code == 200
    assert http.get(f"/runs/{run_id}").json()["state"] == "stopped"
    assert {n: c.pid for n, c in stack.children.items()} == pids
    assert all(c.alive() for c in stack.children.values())


def test_a_scenarios_gps_error_reaches_the_vehicles_gps(stack, http, world_watch):
    """``scenario.gps`` over REST: physics' HIL_GPS wanders off the truth by the bias (white noise alone stays
    within ~1 m) and says so in its accuracy, which the autopilot passes on in GPS_RAW_INT."""
    from services.common.mavlink import ned_from_gps
    from services.common.scenario import load_scenario

    sc = load_scenario("sparse").model_dump(mode="json")
    sc.update(name="sparse-gps", gps={"bias_xy_m": 4.0, "bias_z_m": 0.0, "bias_tau_s": 5.0})
    r = http.post("/runs", json={"scenario": sc}, headers=AUTH)
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    ww = world_watch(stack.session, run_id)
    client = ZenohMavClient(stack.session, run_id, 0)
    try:
        errors, last = [], -1
        deadline = time.monotonic() + 60
        while len(errors) < 60 and time.monotonic() < deadline:  # 12 s of 5 Hz GPS_RAW_INT
            m = client.wait_message("GPS_RAW_INT", 5.0, where=lambda m: m.time_usec > last)
            if m is None:
                continue
            last = m.time_usec
            assert m.eph == round(100 * math.hypot(0.3, 4.0)), m  # the white noise and the bias
            with ww.cond:
                truth = min(ww.history, key=lambda ws: abs(ws.t_sim_s - m.time_usec * 1e-6), default=None)
            if truth is None or abs(truth.t_sim_s - m.time_usec * 1e-6) > 0.03:
                continue
            north, east = ned_from_gps(m.lat * 1e-7, m.lon * 1e-7)
            x, y, _ = truth.vehicles[0].pos_enu_m
            errors.append(math.hypot(north - y, east - x))
        assert len(errors) >= 40, f"only {len(errors)} GPS fixes matched to the truth"
        assert max(errors) > 2.0, f"the GPS never wandered off: errors {min(errors):.2f}..{max(errors):.2f} m"
    finally:
        client.close()
        assert http.post(f"/runs/{run_id}/stop", headers=AUTH).status_code == 200


def test_every_service_reports_its_status_through_the_control_plane(stack, http, world_watch):
    """GET /services/status during a run: physics, safety, recorder, policy and every autopilot answer their
    status queryable, each about the run being flown."""
    r = http.post("/runs", json={"scenario": "sparse"}, headers=AUTH)
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    ww = world_watch(stack.session, run_id)
    try:
        assert ww.wait(lambda ws: len(ws.vehicles) == 3 and all(v.pos_enu_m[2] > 3.0 for v in ws.vehicles), 120), \
            "the run's drones never took off"

        def bound(body) -> bool:  # the services bind to a run when they see its announcement
            svc, aps = body["services"], body["autopilots"]
            return (all(svc[n]["answered"] for n in ("physics", "safety", "recorder", "policy"))
                    and set(aps) == {"0", "1", "2"} and all(a["answered"] for a in aps.values())
                    and svc["recorder"]["status"]["run_id"] == run_id
                    and svc["policy"]["status"]["run_id"] == run_id
                    and all(a["status"]["run_id"] == run_id for a in aps.values()))

        deadline, body = time.monotonic() + 30, None
        while time.monotonic() < deadline:
            t0 = time.monotonic()
            r = http.get("/services/status")
            elapsed = time.monotonic() - t0
            assert r.status_code == 200, r.text
            assert elapsed < 3.0, f"GET /services/status took {elapsed:.2f} s"
            body = r.json()
            if bound(body):
                break
            time.sleep(0.5)  # poll cadence while the services bind
        assert body is not None and bound(body), json.dumps(body, indent=1)[:4000]
        assert body["not_answered"] == [], body["not_answered"]
        # `skylane status` prints the same, a row per service, and exits 0 (every service answered)
        cli = subprocess.run([sys.executable, "-m", "services.cli", "status", "--url",
                              f"http://127.0.0.1:{stack.cfg.control_port}"], capture_output=True, text=True, timeout=60)
        assert cli.returncode == 0, cli.stdout + cli.stderr
        table = {line.split()[0]: line.split() for line in cli.stdout.splitlines()[2:-1]}
        assert set(table) == {"physics", "safety", "recorder", "policy", "control", "autopilot/0", "autopilot/1",
                              "autopilot/2"}, cli.stdout
        assert all(row[1:3] == ["yes", "yes"] for row in table.values()), cli.stdout
        assert table["physics"][3] == run_id and "running" in table["physics"], cli.stdout
        assert body["unattributed"] == []
        svc, aps = body["services"], body["autopilots"]

        phys = svc["physics"]
        assert phys["live"] and phys["key"] == keys.ctl_key("physics", "status")
        p = phys["status"]
        assert p["ok"] is True and p["state"] == "running" and p["run_id"] == run_id, p
        assert p["t_sim_s"] > 1.0 and p["step"] > 0
        assert sorted(v["uav_id"] for v in p["vehicles"]) == [0, 1, 2]
        assert all(v["alive"] for v in p["vehicles"]), p["vehicles"]

        assert svc["safety"]["live"] and svc["safety"]["status"]["service"] == "safety"
        assert svc["safety"]["status"]["run_id"] == run_id
        assert svc["recorder"]["live"] and svc["recorder"]["status"]["state"] == "recording"
        assert run_id in svc["recorder"]["status"]["file"], svc["recorder"]["status"]["file"]
        pol = svc["policy"]["status"]
        assert svc["policy"]["live"] and sorted(m["uav_id"] for m in pol["progress"]) == [0, 1, 2]

        for vid, entry in aps.items():
            assert entry["live"] and entry["key"] == keys.ctl_vehicle_key("autopilot", int(vid), "status")
            st = entry["status"]
            assert st["uav_id"] == int(vid), entry
            assert st["steps"] > 0 and st["t_sim_s"] > 0.0, st
            assert st["armed"] is True and st["mode"] in ("takeoff", "offboard", "mission", "hold"), st

        # the sum is over every service that answered, the control plane included
        per_service = [e["rejects"] for e in (*svc.values(), *aps.values())]
        assert body["rejects_total"] == sum(per_service)
        assert svc["control"]["rejects"] == http.get("/healthz").json()["rejected_payloads"]
    finally:
        assert http.post(f"/runs/{run_id}/stop", headers=AUTH).status_code == 200

    # stopped: physics says so too
    body = http.get("/services/status").json()
    assert body["services"]["physics"]["answered"] and body["services"]["physics"]["status"]["state"] == "idle", \
        body["services"]["physics"]

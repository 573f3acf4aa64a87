"""The REST API under TestClient, its Zenoh session a real client of a real hub process.

The test plays physics and the autopilots (services.control.standin) and publishes what they would.
"""

from __future__ import annotations

import json
import threading
import time

import msgpack
import pytest
import zenoh
from prometheus_client.parser import text_string_to_metric_families

from services.common import codec, keys
from services.common.messages import (Clock, EstopAck, MissionProgress, PhysicsReply, RunAnnounce, SafetyEvent,
                                      VehicleState, WorldState)
from services.common.scenario import MAX_WAYPOINTS, load_scenario
from services.control.routers.estop import MAX_UAV_ID

from .conftest import AUTH, TOKEN, wait_until

pytestmark = pytest.mark.integration

INLINE = {"name": "inline", "duration_s": 30.0, "drones": [
    {"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 20, 12]]},
    {"start_enu_m": [10, 0, 0], "waypoints_enu_m": [[10, 20, 12]]},
]}


def _start(client, scenario="dense") -> str:
    r = client.post("/runs", json={"scenario": scenario}, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()["run_id"]


def _vs(uav, pos):
    return VehicleState(uav_id=uav, t_sim_s=0.0, pos_enu_m=pos, vel_enu_mps=(0.0, 0.0, 0.0),
                        quat_wxyz=(1.0, 0.0, 0.0, 0.0), ang_vel_flu_radps=(0.0, 0.0, 0.0),
                        motor_cmd=(0.5, 0.5, 0.5, 0.5), airspeed_mps=0.0, collided=False, alive=True)


def _world(run, k, n=3):
    return WorldState(run_id=run, t_sim_s=k * 0.02, step=k * 5, wind_enu_mps=(2.5, 0.0, 0.0),
                      vehicles=[_vs(i, (i * 4.0, k * 0.1, 12.0)) for i in range(n)])


# -- security and validation ----------------------------------------------------------------------
MUTATING = [("post", "/runs", {"scenario": "dense"}), ("post", "/runs/some-run/stop", None),
            ("post", "/estop", None), ("post", "/runs/some-run/estop", None)]


@pytest.mark.parametrize("method,path,body", MUTATING)
def test_every_mutating_endpoint_needs_the_bearer_token(client, method, path, body):
    for headers in ({}, {"Authorization": "Bearer wrong-token-xxxx"}, {"Authorization": f"Basic {TOKEN}"},
                    {"Authorization": TOKEN}):
        r = client.request(method.upper(), path, json=body, headers=headers)
        assert r.status_code == 401, (headers, r.status_code, r.text)
        assert r.headers.get("www-authenticate") == "Bearer"
    assert client.get("/runs").json()["runs"] == []  # nothing happened


def test_invalid_inline_scenario_is_422_naming_the_field(client):
    bad = json.loads(json.dumps(INLINE))
    bad["drones"][0]["waypoints_enu_m"] = []
    r = client.post("/runs", json={"scenario": bad}, headers=AUTH)
    assert r.status_code == 422, r.text
    fields = [d["field"] for d in r.json()["detail"]]
    assert "drones.0.waypoints_enu_m" in fields
    assert r.json()["detail"][0]["loc"] == ["body", "scenario", "drones", "0", "waypoints_enu_m"]

    bad = json.loads(json.dumps(INLINE))
    bad["drones"][1]["start_enu_m"] = [500, 0, 0]
    r = client.post("/runs", json={"scenario": bad}, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "drones.1.start_enu_m"


@pytest.mark.parametrize("body,loc", [
    ({}, ["body", "scenario"]),
    ({"scenario": 5}, ["body", "scenario"]),
    ({"scenario": "dense", "extra": 1}, ["body", "extra"]),
])
def test_malformed_body_is_422_naming_the_field(client, body, loc):
    r = client.post("/runs", json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    assert any(d["loc"][:len(loc)] == loc for d in r.json()["detail"]), r.json()


def test_not_json_body_is_422_not_500(client):
    r = client.post("/runs", content=b"{not json", headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422


@pytest.mark.parametrize("path,body", [
    ("/runs", b'{"scenario": NaN}'),
    ("/estop", b'{"uav_ids": [NaN]}'),
    ("/estop", b'{"reason": Infinity}'),
    ("/estop", b'{"pause_physics": -Infinity}'),
])
def test_nan_or_infinity_in_a_body_is_422_not_500(client, path, body):
    r = client.post(path, content=body, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["detail"] and all(d["input"] is None for d in r.json()["detail"] if "input" in d
                                      and not isinstance(d["input"], (dict, list))), r.json()


def test_an_estop_of_more_vehicles_than_a_run_can_have_is_422(client):
    r = client.post("/estop", json={"uav_ids": list(range(101))}, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "uav_ids"], r.text


def test_unknown_builtin_name_is_422_and_paths_are_not_loaded(client, tmp_path):
    for name in ("no-such", str(tmp_path / "x.yaml"), "../deploy/scenarios/dense"):
        r = client.post("/runs", json={"scenario": name}, headers=AUTH)
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["field"] == "scenario" and "dense" in r.json()["detail"][0]["msg"]


def test_unknown_run_is_404(client):
    for path in ("/runs/nope", "/runs/nope/metrics", "/runs/nope/recording"):
        assert client.get(path).status_code == 404, path
    assert client.post("/runs/nope/stop", headers=AUTH).status_code == 404
    assert client.post("/runs/nope/estop", headers=AUTH).status_code == 404
    with client.websocket_connect("/runs/nope/telemetry") as ws:
        with pytest.raises(Exception) as err:
            ws.receive_json()
        assert getattr(err.value, "code", None) == 4404


def test_estop_body_is_validated(client, standin):
    standin()
    run = _start(client)
    r = client.post(f"/runs/{run}/estop", json={"behaviour": "crash"}, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "behaviour"]
    r = client.post(f"/runs/{run}/estop", json={"uav_ids": [7]}, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "uav_ids"]


def test_estop_uav_ids_outside_the_id_range_are_422_even_with_no_run(client):
    for ids in ([2**64], [-1], [MAX_UAV_ID + 1], [0, -5]):
        r = client.post("/estop", json={"uav_ids": ids}, headers=AUTH)
        assert r.status_code == 422, (ids, r.status_code, r.text)
        assert r.json()["detail"][0]["loc"][:2] == ["body", "uav_ids"]
    keys.check_uav_id(MAX_UAV_ID)  # the bound is the keyspace's
    with pytest.raises(keys.KeyError_):
        keys.check_uav_id(MAX_UAV_ID + 1)


def test_a_scenario_too_big_for_its_announcement_is_422_before_physics_is_asked(client, standin):
    s = standin()
    wp = [12.345678901234567, 45.678901234567891, 15.123456789012345]  # 100 x 1000 of them: ~6 MB of JSON
    big = {"name": "big", "drones": [{"start_enu_m": [i % 10 * 5, i // 10 * 5, 0], "waypoints_enu_m": [wp] * MAX_WAYPOINTS}
                                     for i in range(100)]}  # starts 5 m apart: valid but for its size
    r = client.post("/runs", json={"scenario": big}, headers=AUTH)
    assert r.status_code == 422, r.text[:300]
    detail = r.json()["detail"][0]
    assert detail["field"] == "scenario" and str(codec.MAX_PAYLOAD_BYTES) in detail["msg"]
    assert s.starts == [] and client.get("/runs").json()["runs"] == []  # nothing started


def test_docs_and_openapi(client):
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    for path in ("/runs", "/runs/{run_id}", "/runs/{run_id}/stop", "/estop", "/runs/{run_id}/estop",
                 "/runs/{run_id}/metrics", "/runs/{run_id}/recording", "/services", "/healthz", "/metrics"):
        assert path in spec["paths"], path


# -- run lifecycle ----------------------------------------------------------------------------------
def test_run_lifecycle_over_zenoh(client, standin, zsession):
    s = standin()
    announces = []
    sub = zsession.declare_subscriber(keys.run_announce_key(),
                                      lambda smp: announces.append(codec.decode(RunAnnounce, smp.payload.to_bytes())))
    try:
        run = _start(client, "dense")
        # physics got the run id and the full scenario
        assert s.starts[-1]["run_id"] == run
        assert s.starts[-1]["scenario"] == load_scenario("dense").model_dump(mode="json")
        wait_until(lambda: any(a.run_id == run and a.state == "running" for a in announces), what="announce")
        assert json.loads(announces[-1].scenario_json)["name"] == "dense"
        # a late joiner gets the current run from the queryable
        replies = list(zsession.get(keys.ctl_key("control", "run"), timeout=2.0))
        late = codec.decode(RunAnnounce, replies[0].ok.payload.to_bytes())
        assert (late.run_id, late.state) == (run, "running")
        # one run at a time
        r = client.post("/runs", json={"scenario": "sparse"}, headers=AUTH)
        assert r.status_code == 409 and run in r.json()["detail"]
        # clock -> sim time and RTF
        clock_pub = zsession.declare_publisher(keys.run_key(run, "clock"))
        clock_pub.put(codec.encode(Clock(run_id=run, t_sim_s=12.5, step=3125, t_wall_s=0.0, rtf=0.98,
                                         mode="realtime", paused=False)))
        view = wait_until(lambda: (v := client.get(f"/runs/{run}").json())["t_sim_s"] == 12.5 and v, what="clock")
        assert view["state"] == "running" and view["rtf"] == pytest.approx(0.98) and view["scenario"] == "dense"
        listing = client.get("/runs").json()
        assert listing["active"] == run and [x["run_id"] for x in listing["runs"]] == [run]
        # every drone finishes -> the run ends by itself, physics is told to stop
        prog_pub = zsession.declare_publisher(keys.run_key(run, "mission_progress"))
        for uav in range(3):
            prog_pub.put(codec.encode(MissionProgress(run_id=run, t_sim_s=30.0, uav_id=uav, phase="done",
                                                      waypoint_index=2, waypoint_count=2, success=uav != 1)))
        view = wait_until(lambda: (v := client.get(f"/runs/{run}").json())["state"] == "stopped" and v, what="stop")
        assert view["end_reason"] == "missions_finished"
        assert s.stops and s.stops[-1]["run_id"] == run
        wait_until(lambda: any(a.run_id == run and a.state == "stopped" for a in announces), what="stopped announce")
        summary = client.get(f"/runs/{run}/metrics").json()
        assert summary["final"] is True and summary["summary"]["successes"] == 2
        # ... and another run starts without restarting anything
        run2 = _start(client, INLINE)
        assert run2 != run and s.starts[-1]["run_id"] == run2
        r = client.post(f"/runs/{run2}/stop", headers=AUTH)
        assert r.status_code == 200 and r.json()["state"] == "stopped" and r.json()["end_reason"] == "stop_requested"
        assert client.post(f"/runs/{run2}/stop", headers=AUTH).json()["state"] == "stopped"  # idempotent
        assert s.stops[-1]["run_id"] == run2
        clock_pub.undeclare()
        prog_pub.undeclare()
    finally:
        sub.undeclare()


def test_run_ends_when_sim_time_passes_the_duration(client, standin, zsession):
    standin()
    run = _start(client, INLINE)  # duration 30 s
    pub = zsession.declare_publisher(keys.run_key(run, "clock"))
    pub.put(codec.encode(Clock(run_id=run, t_sim_s=30.5, step=1, t_wall_s=0.0, rtf=1.0, mode="lockstep",
                               paused=False)))
    view = wait_until(lambda: (v := client.get(f"/runs/{run}").json())["state"] == "stopped" and v, what="stop")
    assert view["end_reason"] == "duration_elapsed"
    pub.undeclare()


def test_no_physics_is_504_and_refusal_is_502(client, standin):
    r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
    assert r.status_code == 504 and "physics" in r.json()["detail"]
    s = standin(start_reply={"ok": False, "error": "world failed to load"})
    r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
    assert r.status_code == 502 and "world failed to load" in r.json()["detail"]
    runs = client.get("/runs").json()
    assert runs["active"] is None and [x["state"] for x in runs["runs"]] == ["failed", "failed"]
    # a reply that is not a valid PhysicsReply is a 502 naming the field, not a started run
    s.start_reply = {"ok": True, "drones": "three"}
    r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
    assert r.status_code == 502 and "PhysicsReply.drones: expected an integer" in r.json()["detail"]
    s.start_reply = {"ok": True, "error": ""}
    _start(client)


def test_a_scenario_physics_refuses_is_422_naming_the_field(client, standin):
    """Only physics knows the buildings of the world it generates: its refusal of the scenario itself
    (invalid) is the client's fault, a 422 shaped as the control plane's own, and frees the slot."""
    err = "scenario.drones.1.start_enu_m: [0.0, -52.5, 0.0] is inside or touching building_2"
    s = standin(start_reply={"ok": False, "error": err, "invalid": True})
    r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
    assert r.status_code == 422, r.text
    (d,) = r.json()["detail"]
    assert d["field"] == "drones.1.start_enu_m" and d["loc"] == ["body", "scenario", "drones", "1", "start_enu_m"]
    assert d["msg"] == "[0.0, -52.5, 0.0] is inside or touching building_2"
    runs = client.get("/runs").json()
    assert runs["active"] is None and runs["runs"][0]["state"] == "failed" and err in runs["runs"][0]["error"]
    s.start_reply = {"ok": False, "error": "start: payload must be a map", "invalid": True}  # no field in it
    r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "scenario", r.text
    assert r.json()["detail"][0]["msg"] == "start: payload must be a map"
    s.start_reply = {"ok": True, "error": ""}
    _start(client)


# -- e-stop -------------------------------------------------------------------------------------------
def test_estop_collects_every_acknowledgement(client, standin):
    s = standin()
    run = _start(client)
    assert s.wait_bound(run)
    r = client.post(f"/runs/{run}/estop", headers=AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["complete"] is True and body["missing"] == []
    assert sorted(body["acked"]) == ["autopilot-0", "autopilot-1", "autopilot-2", "physics"]
    assert body["run_id"] == run and body["behaviour"] == "hover"  # dense: safety.estop_behaviour
    assert 0 < body["latency_ms"] < 500 and body["latency_ms"] == max(body["ack_latency_ms"].values())
    cmds = [c for _, c in s.estops if c.request_id == body["request_id"]]
    assert len(cmds) == 4 and all(c.pause_physics and c.uav_ids == [] for c in cmds)
    # POST /estop (every vehicle) reaches the active run; the body picks the behaviour
    r = client.post("/estop", json={"behaviour": "land", "reason": "test"}, headers=AUTH)
    body = r.json()
    assert body["complete"] and body["run_id"] == run and body["behaviour"] == "land"
    assert {c.behaviour for _, c in s.estops if c.request_id == body["request_id"]} == {"land"}
    # who acked is on the run
    assert client.get(f"/runs/{run}").json()["estops"][-1]["request_id"] == body["request_id"]


def test_estop_reports_who_did_not_acknowledge(client, standin, settings):
    s = standin(silent={"autopilot-2"})
    run = _start(client)
    assert s.wait_bound(run)
    r = client.post(f"/runs/{run}/estop", headers=AUTH)
    body = r.json()
    assert r.status_code == 200 and body["complete"] is False
    assert body["missing"] == ["autopilot-2"] and body["latency_ms"] is None
    assert sorted(body["acked"]) == ["autopilot-0", "autopilot-1", "physics"]
    # only some vehicles, without pausing physics: only their autopilots are expected
    r = client.post(f"/runs/{run}/estop", json={"uav_ids": [0, 1], "pause_physics": False}, headers=AUTH)
    body = r.json()
    assert body["complete"] and body["expected"] == ["autopilot-0", "autopilot-1"]


def _metric_values(client) -> dict:
    fams = text_string_to_metric_families(client.get("/metrics").text)
    return {(s.name, tuple(sorted(s.labels.items()))): s.value for f in fams for s in f.samples}


def test_an_estop_with_nobody_to_acknowledge_is_not_complete(client):
    """No live autopilot or physics: it was answered complete with a latency of 0 ms."""
    r = client.post("/estop", headers=AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["run_id"] == keys.DEFAULT_RUN and body["expected"] == []
    assert body["complete"] is False and body["latency_ms"] is None
    assert "nobody was expected" in body["detail"] and body["pending_run_id"] is None
    value = _metric_values(client)
    assert value[("skylane_control_estops_total", (("outcome", "incomplete"),))] == 1
    assert value.get(("skylane_control_estops_total", (("outcome", "complete"),)), 0) == 0
    assert value[("skylane_control_estop_latency_seconds_count", ())] == 0


@pytest.mark.parametrize("answer,status", [("refuse", 502), ("silent", 504)])
def test_a_stop_physics_does_not_confirm_is_a_502_or_504_and_frees_the_slot(client, zsession, answer, status):
    """It was a 200 "stopped" (with an error field): clients could not tell physics still simulated."""
    def on_stop(q):
        if answer == "refuse":
            q.reply(keys.ctl_key("physics", "stop"), codec.encode(PhysicsReply(ok=False, error="busy, still simulating")))

    decl = [zsession.declare_queryable(keys.ctl_key("physics", "start"),
                                       lambda q: q.reply(q.key_expr, codec.encode(PhysicsReply(ok=True))))]
    if answer == "refuse":  # "silent": no stop queryable, nobody answers
        decl.append(zsession.declare_queryable(keys.ctl_key("physics", "stop"), on_stop))
    try:
        run = _start(client)
        r = client.post(f"/runs/{run}/stop", headers=AUTH)
        assert r.status_code == status, r.text
        detail = r.json()["detail"]
        assert run in detail and "did not confirm" in detail
        assert ("busy, still simulating" if answer == "refuse" else "did not answer") in detail
        # the bookkeeping is done all the same: stopped here, the slot free for the next run
        view = client.get(f"/runs/{run}").json()
        assert view["state"] == "stopped" and view["end_reason"] == "stop_requested" and view["error"]
        assert client.get("/runs").json()["active"] is None
        _start(client)
    finally:
        for d in decl:
            d.undeclare()


def test_estop_ignores_malformed_acks_and_counts_them(client, standin, zsession):
    s = standin()
    run = _start(client)
    assert s.wait_bound(run)
    pub = zsession.declare_publisher(keys.run_key(run, "safety_estop_ack"))
    pub.put(b"\xc1garbage")
    pub.put(msgpack.packb({"run_id": run, "request_id": 3}))
    pub.put(codec.encode(EstopAck(run_id=run, request_id="not-a-request", source="physics", t_wall_s=0.0)))
    wait_until(lambda: client.get("/healthz").json()["rejected_payloads"] >= 2, what="rejects")
    assert client.post(f"/runs/{run}/estop", headers=AUTH).json()["complete"] is True
    pub.undeclare()


# -- services, telemetry, recording, metrics ------------------------------------------------------------
def test_services_reflect_liveliness_tokens(client, zsession):
    key = keys.liveliness_key("testsvc", "42")
    assert "testsvc" not in client.get("/services").json()["services"]
    token = zsession.liveliness().declare_token(key)
    got = wait_until(lambda: "testsvc" in (v := client.get("/services").json())["services"] and v, what="token")
    assert got["services"]["testsvc"] == ["42"] and key in got["tokens"]
    # the real hub and the app itself hold theirs too
    wait_until(lambda: {"hub", "control"} <= set(client.get("/services").json()["services"]), what="hub, control")
    token.undeclare()
    wait_until(lambda: "testsvc" not in client.get("/services").json()["services"], what="token gone")


def test_telemetry_websocket_streams_downsampled_world_state_and_events(client, standin, zsession):
    standin()
    run = _start(client)
    ws_pub = zsession.declare_publisher(keys.run_key(run, "world_state"),
                                        congestion_control=zenoh.CongestionControl.BLOCK)  # no drops in the burst
    ev_pub = zsession.declare_publisher(keys.run_key(run, "safety_event"))
    stop = threading.Event()
    published = []

    def publish():  # 50 Hz, like physics
        k = 0
        while not stop.is_set():
            ws_pub.put(codec.encode(_world(run, k)))
            published.append(k)
            k += 1
            stop.wait(0.02)

    def marker(kind):
        ev_pub.put(codec.encode(SafetyEvent(run_id=run, t_sim_s=1.0, kind=kind, uav_ids=[0, 1],
                                            severity="warning", detail="cpa 3 m in 4 s", distance_m=3.0)))

    def read_until_event(kind):
        got = []
        while not (got and got[-1]["type"] == "safety_event" and got[-1]["kind"] == kind):
            got.append(ws.receive_json())
        return got

    with client.websocket_connect(f"/runs/{run}/telemetry") as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and hello["run"]["run_id"] == run
        thread = threading.Thread(target=publish)
        thread.start()
        frames = []
        try:
            while sum(f["type"] == "world_state" for f in frames) < 5:
                frames.append(ws.receive_json())
        finally:
            stop.set()
            thread.join()
        marker("conflict")
        frames += read_until_event("conflict")
        # a burst of 200 samples within a fraction of a second: at most a few get through at 10 Hz
        n_before = client.get(f"/runs/{run}/metrics").json()["summary"]["samples"]
        t0 = time.monotonic()
        for k in range(200):
            ws_pub.put(codec.encode(_world(run, 1000 + k)))  # t_sim 20-24 s: inside the duration
        burst_s = time.monotonic() - t0
        wait_until(lambda: client.get(f"/runs/{run}/metrics").json()["summary"]["samples"] == n_before + 200,
                   what="the burst reaching the control plane")
        marker("geofence")
        burst = [f for f in read_until_event("geofence") if f["type"] == "world_state"]
        # clock frames: at 1 Hz, and at once when physics pauses (an e-stop)
        clock_pub = zsession.declare_publisher(keys.run_key(run, "clock"))
        for paused in (False, True):
            clock_pub.put(codec.encode(Clock(run_id=run, t_sim_s=24.0, step=6000, t_wall_s=0.0, rtf=0.99,
                                             mode="realtime", paused=paused)))
        clocks = []
        while not (clocks and clocks[-1]["paused"]):
            f = ws.receive_json()
            if f["type"] == "clock":
                clocks.append(f)
        assert clocks[-1]["rtf"] == pytest.approx(0.99) and clocks[-1]["t_sim_s"] == 24.0
        clock_pub.undeclare()
        client.post(f"/runs/{run}/stop", headers=AUTH)
        while frames[-1].get("type") != "run_state":
            frames.append(ws.receive_json())
        assert frames[-1]["state"] == "stopped"
    worlds = [f for f in frames if f["type"] == "world_state"]
    assert worlds[0]["run_id"] == run and len(worlds[0]["vehicles"]) == 3
    assert worlds[0]["vehicles"][1]["pos_enu_m"][0] == 4.0
    assert len(burst) <= 2 + 10 * (burst_s + 0.2), (len(burst), burst_s)  # the 200 were downsampled
    ev = next(f for f in frames if f["type"] == "safety_event")
    assert ev["kind"] == "conflict" and ev["uav_ids"] == [0, 1] and ev["t_cpa_s"] is None  # NaN -> null
    ws_pub.undeclare()
    ev_pub.undeclare()
    bus = client.app.state.bus  # the stopped run, its socket closed: no per-run state is left behind
    wait_until(lambda: run not in bus._listeners, what="the socket's listener removed")
    assert run not in bus._limiters and run not in bus._clock_limiters and run not in bus._run_subs


def test_recording_is_served_from_the_recordings_dir(client, standin, settings):
    standin()
    run = _start(client)
    r = client.get(f"/runs/{run}/recording")
    assert r.status_code == 404 and str(settings.recordings_dir) in r.json()["detail"]
    settings.recordings_dir.mkdir(parents=True)
    data = b"\x89MCAP0\r\n" + bytes(range(256)) * 10
    part = settings.recordings_dir / f"{run}.mcap.part"
    part.write_bytes(data)
    r = client.get(f"/runs/{run}/recording")  # still running: being written
    assert r.status_code == 409 and r.headers["retry-after"] == "1"
    client.post(f"/runs/{run}/stop", headers=AUTH)
    # the recorder renames the file when it sees the run stop: the request waits for that
    renamer = threading.Timer(0.3, part.rename, args=(settings.recordings_dir / f"{run}.mcap",))
    renamer.start()
    r = client.get(f"/runs/{run}/recording")
    renamer.join()
    assert r.status_code == 200 and r.content == data
    assert r.headers["content-type"] == "application/octet-stream"


def test_prometheus_metrics_parse_and_count(client, standin, zsession):
    s = standin()
    run = _start(client)
    assert s.wait_bound(run)
    client.post("/estop", headers=AUTH)
    zsession.put(keys.run_key(run, "world_state"), b"not msgpack")
    wait_until(lambda: client.get("/healthz").json()["rejected_payloads"] >= 1, what="reject")
    wait_until(lambda: len(client.get("/services").json()["services"].get("autopilot", [])) == 3, what="tokens")
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    fams = {f.name: f for f in text_string_to_metric_families(r.text)}
    value = {(s.name, tuple(sorted(s.labels.items()))): s.value for f in fams.values() for s in f.samples}
    assert value[("skylane_control_runs_started_total", ())] == 1
    assert value[("skylane_control_estops_total", (("outcome", "complete"),))] == 1
    assert value[("skylane_control_estop_latency_seconds_count", ())] == 1
    assert value[("skylane_control_rejected_payloads_total", (("channel", "world_state"),))] == 1
    assert value[("skylane_control_services_alive", (("service", "autopilot"),))] == 3
    assert value[("skylane_control_run_active", ())] == 1


@pytest.mark.parametrize("answer", ["garbage", "no-ok", "reply_err"])
def test_malformed_physics_replies_are_502_and_free_the_slot(client, zsession, answer):
    def on_query(q):
        if answer == "reply_err":
            q.reply_err(msgpack.packb({"error": "busy"}))
        else:
            q.reply(keys.ctl_key("physics", "start"), b"\xc1" if answer == "garbage" else msgpack.packb({"x": 1}))

    qbl = zsession.declare_queryable(keys.ctl_key("physics", "start"), on_query)
    try:
        r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
        assert r.status_code == 502 and "physics" in r.json()["detail"], r.text
        assert client.get("/runs").json()["active"] is None
    finally:
        qbl.undeclare()


def test_estop_with_no_known_run_reaches_the_run_physics_simulates(client, standin):
    """After a control-plane restart it knows no run: the e-stop goes to the run physics reports."""
    standin(current_run="orphan-run")
    wait_until(lambda: client.get("/services").json()["services"].get("autopilot") == ["0", "1", "2"],
               what="the autopilots' tokens")  # who is expected to acknowledge comes from liveliness
    body = client.post("/estop", headers=AUTH).json()
    assert body["run_id"] == "orphan-run" and body["complete"], body
    assert sorted(body["acked"]) == ["autopilot-0", "autopilot-1", "autopilot-2", "physics"]


def test_estop_after_a_start_that_failed_reaches_the_run_physics_still_simulates(client, standin):
    """Physics refused the start: it goes on with its run before, and the e-stop must reach that one."""
    standin(current_run="default", start_reply={"ok": False, "error": "refused"})
    wait_until(lambda: client.get("/services").json()["services"].get("autopilot") == ["0", "1", "2"],
               what="the autopilots' tokens")
    r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
    assert r.status_code == 502, r.text
    body = client.post("/estop", headers=AUTH).json()
    assert body["run_id"] == "default" and body["complete"], body
    assert sorted(body["acked"]) == ["autopilot-0", "autopilot-1", "autopilot-2", "physics"]

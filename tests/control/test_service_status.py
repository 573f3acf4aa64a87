"""GET /services/status under TestClient, its Zenoh session a real client of a real hub process.

The stand-in plays physics and the autopilots; the test's own queryables play the other services, answering
good statuses, garbage, statuses that contradict their key, or error replies.
"""

from __future__ import annotations

import time

import msgpack
import pytest

from services.common import codec, keys
from services.common.messages import AutopilotStatus, PolicyStatus, SafetyStatus

from .conftest import AUTH, wait_until

pytestmark = pytest.mark.integration


def _safety(rejects: int) -> SafetyStatus:
    return SafetyStatus(run_id="default", counters={"world_states": 1}, rejects_total=rejects,
                        rejects_by_key={"k": rejects}, estop_acks={}, pending_commands=0, monitor_json="{}",
                        config_json="{}", metrics_json="{}")


def _autopilot(uav_id: int) -> AutopilotStatus:
    return AutopilotStatus(uav_id=uav_id, run_id="default", steps=1, sim_payloads=1, rejects_total=0,
                           rejects_by_key={}, mode="idle", armed=False)


def _answering(zsession, key: str, payload: bytes | None, error: bytes | None = None):
    def on_query(q):
        if error is not None:
            q.reply_err(error)
        else:
            q.reply(key, payload)
    return zsession.declare_queryable(key, on_query)


def test_every_status_is_decoded_and_garbage_is_reported_and_counted(client, standin, zsession):
    s = standin(drones=2)
    run = client.post("/runs", json={"scenario": "dense"}, headers=AUTH).json()["run_id"]
    assert s.wait_bound(run)
    wait_until(lambda: set(client.get("/services").json()["services"].get("autopilot", [])) >= {"0", "1"},
               what="the stand-in autopilots' tokens")
    before = client.get("/healthz").json()["rejected_payloads"]
    decl = [
        _answering(zsession, keys.ctl_key("safety", "status"), codec.encode(_safety(2))),
        _answering(zsession, keys.ctl_key("recorder", "status"), b"\xc1garbage"),
        _answering(zsession, keys.ctl_key("policy", "status"), msgpack.packb({"run_id": run})),  # fields missing
        # vehicle 5's key, vehicle 6's status; vehicle 7 refuses
        _answering(zsession, keys.ctl_vehicle_key("autopilot", 5, "status"), codec.encode(_autopilot(6))),
        _answering(zsession, keys.ctl_vehicle_key("autopilot", 7, "status"), None, msgpack.packb({"error": "busy"})),
    ]
    try:
        t0 = time.monotonic()
        r = client.get("/services/status")
        elapsed = time.monotonic() - t0
    finally:
        for d in decl:
            d.undeclare()
    assert r.status_code == 200, r.text
    body = r.json()
    svc = body["services"]

    phys = svc["physics"]
    assert phys["answered"] and phys["live"] and phys["key"] == keys.ctl_key("physics", "status")
    assert phys["status"]["state"] == "running" and phys["status"]["run_id"] == run

    assert svc["safety"]["answered"] and svc["safety"]["rejects"] == 2
    assert svc["safety"]["status"]["counters"] == {"world_states": 1}
    assert svc["safety"]["live"] is False  # the test holds no liveliness token for it

    assert svc["recorder"] == {"answered": False, "live": False, "key": keys.ctl_key("recorder", "status"),
                               "error": svc["recorder"]["error"]}
    assert "not msgpack" in svc["recorder"]["error"], svc["recorder"]
    assert not svc["policy"]["answered"] and "missing field" in svc["policy"]["error"], svc["policy"]

    aps = body["autopilots"]
    assert set(aps) == {"0", "1", "5"}, aps
    for i in ("0", "1"):
        assert aps[i]["answered"] and aps[i]["live"], aps[i]
        assert aps[i]["status"]["uav_id"] == int(i) and aps[i]["status"]["run_id"] == run
        assert aps[i]["key"] == keys.ctl_vehicle_key("autopilot", int(i), "status")
    assert not aps["5"]["answered"] and "uav_id 6" in aps["5"]["error"], aps["5"]
    # an error reply carries no key (it cannot be told whose it is): listed aside, and no reject
    (stray,) = body["unattributed"]
    assert stray["key"] == keys.ctl_vehicle_wildcard("autopilot", "status") and "busy" in stray["error"], stray

    # three malformed replies (recorder, policy, autopilot 5), counted, none a 500; an error reply is no reject
    control = svc["control"]
    assert control["answered"] and control["rejects"] == before + 3, control
    assert client.get("/healthz").json()["rejected_payloads"] == before + 3
    assert set(control["status"]["rejects_by_key"]) >= {keys.ctl_key("recorder", "status"),
                                                         keys.ctl_key("policy", "status"),
                                                         keys.ctl_vehicle_key("autopilot", 5, "status")}
    assert body["rejects_total"] == 2 + control["rejects"] + sum(aps[i]["rejects"] for i in ("0", "1"))
    assert set(body["not_answered"]) >= {"recorder", "policy", "autopilot/5"}
    assert "physics" not in body["not_answered"] and "autopilot/0" not in body["not_answered"]
    assert elapsed < 2.0, elapsed


def test_services_that_hold_the_query_unanswered_take_one_timeout_not_one_each(client, zsession):
    held = []  # a query is finished when its object is dropped: keeping it unanswered makes the querier wait
    silent = [zsession.declare_queryable(key, held.append) for key in (
        *(keys.ctl_key(name, "status") for name in ("physics", "safety", "recorder", "policy")),
        keys.ctl_vehicle_key("autopilot", 3, "status"))]
    token = zsession.liveliness().declare_token(keys.liveliness_key("autopilot", "3"))
    try:
        wait_until(lambda: "3" in client.get("/services").json()["services"].get("autopilot", []),
                   what="autopilot 3's token")
        t0 = time.monotonic()
        r = client.get("/services/status")
        elapsed = time.monotonic() - t0
        asked = len(held)
    finally:
        token.undeclare()
        for d in silent:
            d.undeclare()
        held.clear()
    assert r.status_code == 200, r.text
    body = r.json()
    assert asked == 5  # every service was asked
    for name in ("physics", "safety", "recorder", "policy"):
        entry = body["services"][name]
        assert entry["answered"] is False and entry["live"] is False, entry
        assert "no answer within" in entry["error"], entry
    # a live autopilot that does not answer is listed as such
    ap = body["autopilots"]["3"]
    assert ap["answered"] is False and ap["live"] is True and "no answer within" in ap["error"], ap
    assert body["rejects_total"] == body["services"]["control"]["rejects"]
    assert set(body["not_answered"]) == {"physics", "safety", "recorder", "policy", "autopilot/3"}
    assert body["timeout_s"] <= 2.0
    assert elapsed < body["timeout_s"] + 1.0, f"{elapsed:.2f} s: the queries were waited for one after the other"


def test_nobody_there_answers_at_once(client):
    t0 = time.monotonic()
    body = client.get("/services/status").json()
    assert time.monotonic() - t0 < 2.0
    assert body["autopilots"] == {} and body["unattributed"] == []
    assert all(not body["services"][n]["answered"] for n in ("physics", "safety", "recorder", "policy"))

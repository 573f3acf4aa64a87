"""Physics holds a start or stop query past the control plane's deadline: Zenoh then ends the query
with an error reply of its own, ``Timeout``. That is "physics did not answer" (504), not a refusal (502);
an error reply physics itself sends stays a refusal.

Physics is the stand-in (a real Zenoh queryable) holding the query unanswered; the deadlines are
shortened through the settings, so nothing sleeps for long.
"""

from __future__ import annotations

from pathlib import Path

import msgpack
import pytest

from services.common import keys
from services.control.settings import ControlSettings

from .conftest import AUTH, TOKEN

pytestmark = pytest.mark.integration

TIMEOUT_S = 0.3


@pytest.fixture
def settings(tmp_path: Path) -> ControlSettings:  # the `client` fixture's settings, with short physics deadlines
    return ControlSettings(token=TOKEN, recordings_dir=tmp_path / "recordings", estop_timeout_s=0.5,
                           start_timeout_s=TIMEOUT_S, stop_timeout_s=TIMEOUT_S)


def test_a_start_physics_holds_past_the_deadline_is_504_not_a_refusal(client, standin):
    s = standin(hold={"start"})
    r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
    assert r.status_code == 504, r.text
    detail = r.json()["detail"]
    assert f"physics did not answer 'start' within {TIMEOUT_S:g} s" in detail and "timed out" in detail, detail
    assert "refused" not in detail
    assert len(s.held) == 1  # physics got it, and held it
    runs = client.get("/runs").json()
    assert runs["active"] is None and runs["runs"][0]["state"] == "failed"
    # as for no answer at all: physics may still carry the start out, so it is told to stop that run
    assert [x.get("run_id") for x in s.stops] == [runs["runs"][0]["run_id"]]
    s.hold.clear()  # the slot is free: the next start goes through
    r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
    assert r.status_code == 201, r.text


def test_a_stop_physics_holds_past_the_deadline_is_504_not_a_refusal(client, standin):
    s = standin(hold={"stop"})
    r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
    assert r.status_code == 201, r.text
    run = r.json()["run_id"]
    r = client.post(f"/runs/{run}/stop", headers=AUTH)
    assert r.status_code == 504, r.text
    detail = r.json()["detail"]
    assert "did not confirm" in detail and f"physics did not answer 'stop' within {TIMEOUT_S:g} s" in detail
    assert "timed out" in detail and "refused" not in detail, detail
    assert client.get("/runs").json()["active"] is None  # stopped here all the same


@pytest.mark.parametrize("payload,error", [(msgpack.packb({"error": "busy"}), "busy"),
                                           (b"Timeout while loading the world", "Timeout while loading the world")])
def test_an_error_reply_physics_sends_is_still_a_refusal_502(client, zsession, payload, error):
    qbl = zsession.declare_queryable(keys.ctl_key("physics", "start"), lambda q: q.reply_err(payload))
    try:
        r = client.post("/runs", json={"scenario": "dense"}, headers=AUTH)
        assert r.status_code == 502, r.text
        assert r.json()["detail"] == f"physics refused 'start': {error}"
        assert client.get("/runs").json()["active"] is None
    finally:
        qbl.undeclare()

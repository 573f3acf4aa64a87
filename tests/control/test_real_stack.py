"""The control plane against the real physics server and autopilots (slow: four extra processes).

Checks the contracts with the services as they are: physics starts/stops runs on our queries and
publishes the clock; the autopilots follow RunAnnounce and acknowledge e-stops; two runs back to back.
"""

from __future__ import annotations

import time

import msgpack
import pytest

from services.common import keys
from services.common.procs import LivelinessWatch, ServiceProcess

from .conftest import AUTH, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.integration]
DRONES = 3


@pytest.fixture
def vehicles(hub, zsession, tmp_path):
    procs = [ServiceProcess("physics", ["physics", "--drones", str(DRONES), "--clock", "realtime", "--idle",
                                        "--connect", hub, "--log-level", "WARNING"], tmp_path)]
    procs += [ServiceProcess(f"autopilot-{i}", ["autopilot", "--id", str(i), "--no-udp", "--connect", hub,
                                                "--log-level", "WARNING"], tmp_path) for i in range(DRONES)]
    watch = LivelinessWatch(zsession)
    try:
        wanted = {keys.liveliness_key("physics", "main")} | {keys.liveliness_key("autopilot", str(i))
                                                              for i in range(DRONES)}
        assert watch.wait_for(wanted, 60), f"not live: {wanted - watch.alive()}"
        yield procs
    finally:
        watch.close()
        for p in reversed(procs):
            assert p.stop() == 0, f"{p.name} did not exit cleanly"


def _estop_until_complete(client, run, timeout_s=20.0):
    """The autopilots bind to a run when they see its announcement: retry until all of them ack."""
    deadline = time.monotonic() + timeout_s
    while True:
        body = client.post(f"/runs/{run}/estop", headers=AUTH).json()
        if body["complete"] or time.monotonic() > deadline:
            return body


def _physics_status(zsession):
    reply = list(zsession.get(keys.ctl_key("physics", "status"), timeout=5.0))[0]
    return msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)


def test_two_runs_back_to_back_with_the_real_services(client, vehicles, zsession):
    for scenario in ("dense", "sparse"):
        r = client.post("/runs", json={"scenario": scenario}, headers=AUTH)
        assert r.status_code == 201, r.text
        run = r.json()["run_id"]
        view = wait_until(lambda: (v := client.get(f"/runs/{run}").json())["t_sim_s"] > 0.5 and v,
                          timeout_s=30, what="the physics clock")
        assert view["state"] == "running" and view["rtf"] is not None
        body = _estop_until_complete(client, run)
        assert body["complete"], body
        assert sorted(body["acked"]) == ["autopilot-0", "autopilot-1", "autopilot-2", "physics"]
        assert _physics_status(zsession)["paused"] is True
        summary = client.get(f"/runs/{run}/metrics").json()["summary"]
        assert summary["samples"] > 0 and summary["drones"] == DRONES
        assert client.post(f"/runs/{run}/stop", headers=AUTH).json()["state"] == "stopped"
        assert _physics_status(zsession)["state"] == "idle"

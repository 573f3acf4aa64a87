"""What happens while a run is starting: a stop, the control plane closing, a start that fails.

Physics is played by queryables whose start answer the test holds until it releases it, so the
control plane is deterministically in the middle of a start.
"""

from __future__ import annotations

import queue
import threading

import msgpack
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from services.common import codec, keys, messages
from services.common.messages import EstopAck, EstopCommand, PhysicsReply, RunAnnounce
from services.common.scenario import load_scenario
from services.common.zenoh_settings import ZenohSettings
from services.control import core
from services.control.bus import ControlBus, StartError
from services.control.main import create_app
from services.control.prom import ControlMetrics
from services.control.settings import ControlSettings

from .conftest import AUTH, TOKEN, wait_until

pytestmark = pytest.mark.integration


class HeldPhysics:
    """Physics' start and stop queryables; a start is answered only when the test calls ``release``."""

    def __init__(self, session):
        self.starts: queue.Queue = queue.Queue()
        self.stops: list[dict] = []
        self._decl = [session.declare_queryable(keys.ctl_key("physics", "start"), self.starts.put),
                      session.declare_queryable(keys.ctl_key("physics", "stop"), self._on_stop)]

    def _on_stop(self, q) -> None:
        self.stops.append(msgpack.unpackb(q.payload.to_bytes()))
        q.reply(keys.ctl_key("physics", "stop"), codec.encode(PhysicsReply(ok=True)))

    def release(self, ok: bool = True, error: str = "") -> None:
        q = self.starts.get(timeout=10)
        q.reply(keys.ctl_key("physics", "start"), codec.encode(PhysicsReply(ok=ok, error=error)))
        q.drop()

    def close(self) -> None:
        for d in self._decl:
            d.undeclare()


@pytest.fixture
def physics(zsession):
    p = HeldPhysics(zsession)
    yield p
    p.close()


def _settings(tmp_path) -> ControlSettings:
    return ControlSettings(token=TOKEN, recordings_dir=tmp_path, start_timeout_s=10.0, stop_timeout_s=2.0)


@pytest.fixture
def client(hub, tmp_path):
    with TestClient(create_app(_settings(tmp_path), ZenohSettings(connect=[hub]).open)) as c:
        yield c


def _post_in_thread(client, path: str, out: dict, name: str, **kw) -> threading.Thread:
    t = threading.Thread(target=lambda: out.update({name: client.post(path, headers=AUTH, **kw)}))
    t.start()
    return t


def test_a_stop_while_the_run_starts_stops_it_as_soon_as_physics_started_it(client, physics, zsession):
    announces = []
    sub = zsession.declare_subscriber(keys.run_announce_key(),
                                      lambda s: announces.append(codec.decode(RunAnnounce, s.payload.to_bytes())))
    try:
        res: dict = {}
        start = _post_in_thread(client, "/runs", res, "start", json={"scenario": "dense"})
        run = wait_until(lambda: client.get("/runs").json()["active"], what="the run starting")
        stop = _post_in_thread(client, f"/runs/{run}/stop", res, "stop")
        view = wait_until(lambda: (v := client.get(f"/runs/{run}").json()).get("stop_requested") and v,
                          what="the stop request kept while starting")
        assert view["state"] == "starting" and physics.stops == []
        physics.release()
        start.join(20)
        stop.join(20)
        # the stop answered once it had taken effect, and says so; so does the start
        assert res["stop"].status_code == 200, res["stop"].text
        assert (res["stop"].json()["state"], res["stop"].json()["end_reason"]) == ("stopped", "stop_requested")
        assert res["start"].status_code == 201 and res["start"].json()["state"] == "stopped"
        assert [s["run_id"] for s in physics.stops] == [run]  # physics was told to stop the run it started
        assert client.get("/runs").json()["active"] is None
        wait_until(lambda: [(a.run_id, a.state) for a in announces][-1:] == [(run, "stopped")], what="announce")
    finally:
        sub.undeclare()


class RunResponders:
    """Physics and the autopilots of one run: record its e-stop commands and acknowledge them."""

    def __init__(self, session, run_id: str, drones: int = 3):
        self.commands: list[EstopCommand] = []
        self._ack = session.declare_publisher(keys.run_key(run_id, "safety_estop_ack"))
        self._sub = session.declare_subscriber(keys.run_key(run_id, "safety_estop"), self._on_estop)
        self._drones = drones

    def _on_estop(self, sample) -> None:
        cmd = codec.decode(EstopCommand, sample.payload.to_bytes())
        self.commands.append(cmd)
        sources = [messages.estop_autopilot_source(i) for i in (cmd.uav_ids or range(self._drones))]
        for source in sources + ([messages.ESTOP_PHYSICS_SOURCE] if cmd.pause_physics else []):
            self._ack.put(codec.encode(EstopAck(run_id=cmd.run_id, request_id=cmd.request_id, source=source,
                                                t_wall_s=0.0)))

    def close(self) -> None:
        self._sub.undeclare()
        self._ack.undeclare()


@pytest.mark.parametrize("path", ["/estop", "/runs/{run}/estop"])
def test_an_estop_while_the_run_starts_estops_it_as_soon_as_physics_started_it(client, physics, zsession, path):
    """It went only to the run physics still simulated (the default one): the new run came up un-stopped."""
    res: dict = {}
    start = _post_in_thread(client, "/runs", res, "start", json={"scenario": "dense"})
    run = wait_until(lambda: client.get("/runs").json()["active"], what="the run starting")
    responders = RunResponders(zsession, run)
    try:
        body = {"behaviour": "land", "uav_ids": [1, 2], "pause_physics": True, "reason": "operator"}
        r = client.post(path.format(run=run), json=body, headers=AUTH)
        assert r.status_code == 200, r.text
        assert r.json()["pending_run_id"] == run  # the answer says the starting run will be e-stopped
        if path == "/estop":  # sent, as before, to what physics simulates now (nobody: the default run)
            assert r.json()["run_id"] == keys.DEFAULT_RUN and r.json()["complete"] is False
        assert client.get(f"/runs/{run}").json()["estops_pending"] == 1
        before = len(responders.commands)  # a /runs/{run}/estop also went out on the run's key at once
        physics.release()
        start.join(20)
        assert res["start"].status_code == 201, res["start"].text
        # published before the start answered, the same e-stop, and recorded like any e-stop
        cmds = responders.commands[before:]
        assert [(c.run_id, c.behaviour, c.uav_ids, c.pause_physics, c.reason) for c in cmds] == [
            (run, "land", [1, 2], True, "operator")]
        started = res["start"].json()
        assert started["state"] == "running" and started["estops_pending"] == 0
        assert [(e["request_id"], e["complete"]) for e in started["estops"]][-1:] == [(cmds[0].request_id, True)]
        assert client.get(f"/runs/{run}").json()["estops"][-1]["request_id"] == cmds[0].request_id
    finally:
        responders.close()


def test_an_estop_kept_for_a_start_that_fails_is_dropped(client, physics):
    res: dict = {}
    start = _post_in_thread(client, "/runs", res, "start", json={"scenario": "dense"})
    run = wait_until(lambda: client.get("/runs").json()["active"], what="the run starting")
    assert client.post("/estop", headers=AUTH).json()["pending_run_id"] == run
    physics.release(ok=False, error="world failed to load")
    start.join(20)
    view = client.get(f"/runs/{run}").json()
    assert res["start"].status_code == 502 and view["state"] == "failed"
    assert view["estops_pending"] == 0 and view["estops"] == []


def test_closing_while_a_run_starts_stops_that_run_and_leaves_none_active(hub, physics, tmp_path):
    with ZenohSettings(connect=[hub]).open() as session:
        bus = ControlBus(session, _settings(tmp_path), ControlMetrics())
        bus.start()
        res: dict = {}

        def start() -> None:
            try:
                res["view"] = bus.start_run(load_scenario("dense"))
            except Exception as exc:  # what the API would answer with a 500
                res["error"] = exc

        starter = threading.Thread(target=start)
        starter.start()
        try:
            run = wait_until(lambda: bus.book.active_id, what="the run starting")
            closer = threading.Thread(target=bus.close)
            closer.start()
            wait_until(lambda: getattr(bus.book.get(run), "stop_requested", None) == core.END_SHUTDOWN,
                       what="close keeping a stop for the start")
            physics.release()
            starter.join(20)
            closer.join(20)
            assert not starter.is_alive() and not closer.is_alive()
            assert "error" not in res, res
            assert (res["view"]["state"], res["view"]["end_reason"]) == ("stopped", core.END_SHUTDOWN)
            assert [s["run_id"] for s in physics.stops] == [run]
            assert bus.book.active_id is None
            with pytest.raises(StartError) as err:  # closed: no new run
                bus.start_run(load_scenario("dense"))
            assert err.value.status == 503
        finally:
            bus.close()
            starter.join(20)


def test_the_telemetry_socket_reports_a_start_that_failed_and_closes(client, physics):
    res: dict = {}
    start = _post_in_thread(client, "/runs", res, "start", json={"scenario": "dense"})
    run = wait_until(lambda: client.get("/runs").json()["active"], what="the run starting")
    frames: queue.Queue = queue.Queue()
    with client.websocket_connect(f"/runs/{run}/telemetry") as ws:
        def read() -> None:
            try:
                while True:
                    frames.put(ws.receive_json())
            except Exception as exc:
                frames.put(exc)

        threading.Thread(target=read, daemon=True).start()
        assert frames.get(timeout=10)["run"]["state"] == "starting"
        physics.release(ok=False, error="world failed to load")
        frame = frames.get(timeout=10)
        assert (frame["type"], frame["run_id"], frame["state"]) == ("run_state", run, "failed")
        assert "world failed to load" in frame["error"]
        closed = frames.get(timeout=10)
        assert isinstance(closed, WebSocketDisconnect) and closed.code == 1000
    start.join(20)
    assert res["start"].status_code == 502

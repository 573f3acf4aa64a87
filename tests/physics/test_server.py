"""Real processes: `skylane hub` + `skylane physics`, a test-side Zenoh client as the autopilots."""

from __future__ import annotations

import threading
import time

import msgpack
import pytest

from services.common import codec, keys, messages, procs
from services.common.mavlink import mavlink
from services.common.zenoh_settings import ZenohSettings
from services.physics.adapter import IDLE_CLOCK_S
from services.physics import hil, world as world_mod

from .fake_autopilot import FakeAutopilots

pytestmark = pytest.mark.integration


class Stack:
    def __init__(self, tmp_path, *physics_args: str):
        self.ep = f"tcp/127.0.0.1:{procs.free_port()}"
        self.hub = procs.ServiceProcess("hub", ["hub", "--listen", self.ep], log_dir=tmp_path)
        self.session = ZenohSettings(connect=[self.ep], connect_timeout_ms=-1).open()
        self.watch = procs.LivelinessWatch(self.session)
        assert self.watch.wait_for({keys.liveliness_key("hub", "main")}, 30)
        self.physics = None
        self.tmp = tmp_path
        self.start_physics(*physics_args)

    def start_physics(self, *args: str, name: str = "physics"):
        self.physics = procs.ServiceProcess(name, ["physics", "--connect", self.ep, *args], log_dir=self.tmp)
        assert self.watch.wait_for({keys.liveliness_key("physics", "main")}, 60), self.log(name)

    def stop_physics(self) -> int:
        code = self.physics.stop()
        assert self.watch.wait_gone(keys.liveliness_key("physics", "main"), 10)
        return code

    def log(self, name="physics") -> str:
        p = self.tmp / f"{name}.log"
        return p.read_text() if p.exists() else ""

    def query(self, verb: str, payload: dict | None = None, timeout: float = 20.0) -> dict:
        kw = {"payload": msgpack.packb(payload)} if payload is not None else {}
        replies = list(self.session.get(keys.ctl_key("physics", verb), timeout=timeout, **kw))
        assert replies, f"no reply to {verb}"
        raw = replies[0].ok.payload.to_bytes()
        # every reply is a valid typed message (codec.decode raises with the field otherwise)
        codec.decode(messages.PhysicsStatus if verb == "status" else messages.PhysicsReply, raw)
        return msgpack.unpackb(raw, raw=False)

    def wait_status(self, pred, timeout=30.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            st = self.query("status")
            if pred(st) or time.monotonic() > deadline:
                return st
            time.sleep(0.05)

    def close(self):
        codes = []
        if self.physics:
            codes.append(self.physics.stop())
        self.watch.close()
        self.session.close()
        codes.append(self.hub.stop())
        return codes


# lockstep threading variants, which must all behave the same: the last reply's callback steps with one
# wildcard actuator subscriber (default), or with one subscriber (callback thread) per vehicle, so that
# several threads compete for the claim; or the main thread steps
VARIANTS = {"callback": (), "callback-per-vehicle": ("--actuator-sub", "per-vehicle"),
            "main-per-vehicle": ("--step-in-main", "--actuator-sub", "per-vehicle")}
OTHER = {"callback": "main-per-vehicle", "callback-per-vehicle": "callback", "main-per-vehicle": "callback"}


@pytest.fixture(params=sorted(VARIANTS))
def stack(tmp_path, request):
    s = Stack(tmp_path, "--drones", "2", "--seed", "3", "--wait-for", "2", *VARIANTS[request.param])
    s.variant = VARIANTS[request.param]
    s.variant_name = request.param
    yield s
    codes = s.close()
    assert codes == [0, 0], s.log()


class Collect:
    def __init__(self, session, key, cls):
        self.items = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(key, self._cb)
        self.cls = cls

    def _cb(self, sample):
        with self.cond:
            self.items.append(codec.decode(self.cls, sample.payload.to_bytes()))
            self.cond.notify_all()

    def wait(self, pred, timeout=20.0):
        with self.cond:
            return self.cond.wait_for(lambda: pred(self.items), timeout)

    def close(self):
        self.sub.undeclare()


def test_lockstep_steps_only_when_answered(stack):
    st = stack.query("status")
    assert st["state"] == "running" and st["step"] == 0 and st["clock"] == "lockstep"
    # one autopilot alone does not start the run (--wait-for 2)
    ap = FakeAutopilots(stack.session, "default", [0, 1], answer_limit=200)
    try:
        st = stack.wait_status(lambda s: s["step"] >= 200 and not any(v["alive"] for v in s["vehicles"]))
        # 200 answers per vehicle = exactly 200 steps; then both stop answering, are lost, and time stops
        assert st["step"] == 200 and st["t_sim_s"] == pytest.approx(0.8)
        assert sorted(ap.sensors[0]) == [k * 4000 for k in range(201)]
        time.sleep(2.2 * IDLE_CLOCK_S)  # longer than the idle nudge: nothing may revive or step
        assert stack.query("status")["step"] == 200
    finally:
        ap.close()
    assert "lost" in stack.log()


def test_telemetry_malformed_payloads_and_lost_vehicle(stack):
    clock = Collect(stack.session, keys.run_key("default", "clock"), messages.Clock)
    world = Collect(stack.session, keys.run_key("default", "world_state"), messages.WorldState)
    ap = FakeAutopilots(stack.session, "default", [0, 1])
    try:
        assert world.wait(lambda xs: len(xs) >= 50)
        ws = world.items[-1]
        assert ws.run_id == "default" and len(ws.vehicles) == 2 and ws.wind_enu_mps[0] == 2.5
        assert all(v.alive for v in ws.vehicles) and ws.vehicles[0].pos_enu_m[2] > 0.35  # climbing
        steps = [x.step for x in world.items]
        assert all(b - a == 5 for a, b in zip(steps, steps[1:]))  # 50 Hz of sim time at 250 Hz
        assert clock.wait(lambda xs: any(c.rtf > 0 for c in xs))
        # garbage on the actuator key is counted, not fatal
        for bad in (b"", b"\x00" * 10, b"not mavlink at all", b"\xfd" * 40):
            ap.put_raw(0, bad)
        st = stack.wait_status(lambda s: s["rejects"] >= 4)
        assert st["rejects"] >= 4 and stack.physics.alive()
        if "per-vehicle" not in stack.variant:  # one wildcard subscriber: a vehicle that is not in this run is rejected, counted
            stray = keys.uav_key("default", 7, "sim_actuator")
            stack.session.put(stray, b"\xfd")
            st = stack.wait_status(lambda s: s["rejects_by_key"].get(stray, 0) >= 1)
            assert st["rejects_by_key"][stray] == 1
        step = st["step"]
        assert stack.wait_status(lambda s: s["step"] > step + 100)["step"] > step + 100
        # vehicle 1's token goes: it is lost, vehicle 0 goes on
        ap.drop_token(1)
        n = len(world.items)
        assert world.wait(lambda xs: len(xs) > n + 20 and not xs[-1].vehicles[1].alive)
        assert world.items[-1].vehicles[0].alive
    finally:
        ap.close()
        clock.close()
        world.close()


def test_control_pause_resume_stop_start_and_estop(stack):
    ap = FakeAutopilots(stack.session, "default", [0, 1])
    acks = Collect(stack.session, keys.run_key("default", "safety_estop_ack"), messages.EstopAck)
    try:
        assert stack.wait_status(lambda s: s["step"] > 50)["step"] > 50
        assert stack.query("pause")["paused"] is True
        s1 = stack.query("status")["step"]
        time.sleep(2.2 * IDLE_CLOCK_S)  # longer than the idle nudge: nothing may revive or step
        s2 = stack.query("status")
        assert s2["step"] == s1 and s2["state"] == "paused"
        assert stack.query("resume")["paused"] is False
        assert stack.wait_status(lambda s: s["step"] > s1 + 50)["step"] > s1 + 50
        # e-stop with pause_physics: paused and acknowledged by physics
        pub = stack.session.declare_publisher(keys.run_key("default", "safety_estop"))
        pub.put(codec.encode(messages.EstopCommand(run_id="default", request_id="req-1", t_wall_s=time.time())))
        assert acks.wait(lambda xs: any(a.source == "physics" and a.request_id == "req-1" for a in xs))
        assert stack.query("status")["paused"] is True
        pub.undeclare()
        stack.query("resume")
        # stop: idle, nothing on run keys
        r = stack.query("stop", {"run_id": "default"})
        assert r["ok"] is True
        assert stack.query("status")["state"] == "idle"
        # start another run without restarting the process
        r = stack.query("start", {"run_id": "second", "scenario": {
            "world": {"rows": 2, "cols": 2, "spacing_m": 40.0}, "drones": [{"start_enu_m": [0.0, 0.0, 0.0]}],
            "clock": "realtime", "wind_mps": 1.0, "seed": 1}})
        assert r["ok"] is True and r["run_id"] == "second" and r["drones"] == 1
        clock = Collect(stack.session, keys.run_key("second", "clock"), messages.Clock)
        assert clock.wait(lambda xs: len(xs) >= 10 and xs[-1].t_sim_s > 0.1)
        assert clock.items[-1].mode == "realtime" and clock.items[-1].run_id == "second"
        clock.close()
        bad = stack.query("start", {"run_id": "third", "scenario": {"clock": "warp"}})
        assert bad["ok"] is False and "scenario.clock" in bad["error"]
        assert bad["invalid"] is True  # the scenario's fault: the control plane answers a 422
        assert stack.query("status")["run_id"] == "second"
    finally:
        acks.close()
        ap.close()


def _record(stack, run, n_steps):
    ap = FakeAutopilots(stack.session, run, [0, 1], answer_limit=n_steps)
    try:
        st = stack.wait_status(lambda s: s["step"] >= n_steps, timeout=60)
        assert st["step"] >= n_steps
        with ap.lock:
            return {i: [ap.sensors[i][k * 4000] for k in range(n_steps)] for i in (0, 1)}
    finally:
        ap.close()


# determinism holds while every autopilot answers: a vehicle declared lost (its motors cut) flies another path,
# and the default 0.5 s lockstep timeout passed once under the full suite's load on 2 cores
NO_LOSS = ("--lockstep-timeout-s", "30")


def test_lockstep_is_deterministic_for_a_seed(stack):
    assert stack.stop_physics() == 0
    stack.start_physics("--drones", "2", "--seed", "3", "--wait-for", "2", *NO_LOSS, *stack.variant)
    a = _record(stack, "default", 400)
    # the same scenario again in the same process (a new run), then in a fresh process
    starts = world_mod.start_positions(world_mod.generate(world_mod.WorldParams(seed=3)), 2)
    scenario = {"world": {"seed": 3}, "drones": [{"start_enu_m": list(s)} for s in starts],
                "clock": "lockstep", "seed": 3}
    r = stack.query("start", {"run_id": "again", "scenario": scenario})
    assert r["ok"], r
    b = _record(stack, "again", 400)
    assert a == b
    assert stack.stop_physics() == 0
    # a fresh process that steps in the other thread: the same steps, bit for bit
    other = VARIANTS[OTHER[stack.variant_name]]
    stack.start_physics("--drones", "2", "--seed", "3", "--wait-for", "2", *NO_LOSS, *other, name="physics2")
    c = _record(stack, "default", 400)
    assert a == c
    # a different seed: different noise
    r = stack.query("start", {"run_id": "other", "scenario": {**scenario, "seed": 4}})
    assert r["ok"], r
    d = _record(stack, "other", 50)
    assert d[0][1:] != a[0][1:50]


@pytest.mark.parametrize("variant", [(), ("--realtime-callbacks",), ("--realtime-batch", "2")],
                         ids=["fifo", "callbacks", "batch2"])
def test_realtime_follows_the_wall_clock_and_holds_commands(tmp_path, variant):
    s = Stack(tmp_path, "--drones", "1", "--clock", "realtime", "--world", "deploy/worlds/default.sdf", *variant)
    try:
        clock = Collect(s.session, keys.run_key("default", "clock"), messages.Clock)
        ap = FakeAutopilots(s.session, "default", [0], answer_limit=25)  # answers 0.1 s worth, then holds
        states = Collect(s.session, keys.uav_key("default", 0, "state"), messages.VehicleState)
        t0 = time.monotonic()
        assert clock.wait(lambda xs: len(xs) > 5 and xs[-1].t_sim_s - xs[0].t_sim_s >= 2.0, timeout=30)
        wall = time.monotonic() - t0
        c = clock.items[-1]
        assert c.mode == "realtime" and not c.paused
        assert 0.6 < c.rtf < 1.2, c.rtf
        assert c.t_sim_s <= wall + 0.5  # never ahead of the wall clock
        # the last command (climb) is held after the autopilot stops answering, until it is declared lost
        assert states.wait(lambda xs: any(v.pos_enu_m[2] > 0.36 for v in xs))
        assert states.wait(lambda xs: not xs[-1].alive)
        if "--realtime-batch" in variant:  # each payload: the frames of two consecutive steps, in order
            mav = mavlink.MAVLink(None)
            for payload in list(ap.sensors[0].values())[:10]:
                ts = [m.time_usec for m in mav.parse_buffer(payload) if m.get_type() == "HIL_SENSOR"]
                assert len(ts) == 2 and ts[1] - ts[0] == 4000, ts
        ap.close()
        states.close()
        clock.close()
    finally:
        assert s.close() == [0, 0], s.log()


def test_vehicle_lost_by_timeout_comes_back_when_it_answers_again(stack):
    ap = FakeAutopilots(stack.session, "default", [0, 1])
    try:
        assert stack.wait_status(lambda s: s["step"] > 50)["step"] > 50
        with ap.lock:
            ap.paused = True  # both stop answering, tokens stay
        st = stack.wait_status(lambda s: not any(v["alive"] for v in s["vehicles"]))
        assert not any(v["alive"] for v in st["vehicles"])
        step = st["step"]
        time.sleep(2.2 * IDLE_CLOCK_S)  # longer than the idle nudge: nothing may revive or step
        assert stack.query("status")["step"] == step
        with ap.lock:
            ap.paused = False  # the pending step is offered again at the idle rate; answering revives them
        st = stack.wait_status(lambda s: s["step"] > step + 50 and all(v["alive"] for v in s["vehicles"]))
        assert st["step"] > step + 50 and all(v["alive"] for v in st["vehicles"])
    finally:
        ap.close()


def test_realtime_pause_survives_a_flood_of_commands_and_resumes_with_every_vehicle_alive(tmp_path):
    """Paused, nothing drains the actuator commands: a FIFO that filled blocked Zenoh's delivering thread
    (no status, no resume ever again); and a pause longer than the lost timeout declared every vehicle
    lost on resume (motors cut for a round trip)."""
    s = Stack(tmp_path, "--drones", "1", "--clock", "realtime", "--world", "deploy/worlds/default.sdf")
    states = Collect(s.session, keys.uav_key("default", 0, "state"), messages.VehicleState)
    ap = FakeAutopilots(s.session, "default", [0])
    try:
        assert states.wait(lambda xs: len(xs) > 5 and xs[-1].alive)
        assert s.query("pause")["paused"] is True
        flood = s.session.declare_publisher(keys.uav_key("default", 0, "sim_actuator"))
        pk = hil.HilPacker(1, 1)
        for i in range(3000):  # a publisher not paced by the sensor frames (a foreign or buggy one)
            flood.put(hil.pack_actuator(pk, i, (0.5,) * 4))
        time.sleep(1.0)  # longer than the 0.5 s lost timeout
        assert s.query("status")["state"] == "paused"
        n = len(states.items)
        assert s.query("resume")["paused"] is False
        assert states.wait(lambda xs: len(xs) > n + 10)
        assert all(v.alive for v in states.items[n:]), [v.alive for v in states.items[n:]]
        flood.undeclare()
    finally:
        ap.close()
        states.close()
        assert s.close() == [0, 0], s.log()

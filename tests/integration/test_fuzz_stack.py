"""The whole stack under malformed input, in the middle of a run: every key a service subscribes to gets garbage
(empty, random bytes, msgpack of the wrong shape, messages with one field broken, corrupt MAVLink 2 frames) and
every queryable garbage queries. Each payload must be rejected (logged with its reason, counted), and none may
crash or stall a service or change what the run does: afterwards every service is up with its liveliness token,
the run goes on as before, and the reject counters each service exposes went up by what was sent."""

import collections
import dataclasses
import json
import math
import os
import random
import re
import threading
import time

import httpx
import msgpack
import pytest
import zenoh

from services.common import codec, keys, messages
from services.common.mavclient import ZenohMavClient
from services.common.mavlink import mavlink
from services.common.messages import (AutopilotStatus, Clock, CollisionEvent, EstopAck, EstopCommand, MissionProgress,
                                      PhysicsReply, PhysicsStatus, PolicyStatus, RecorderStatus, RunAnnounce,
                                      SafetyEvent, SafetyMetrics, SafetyStatus, SetpointTrace, VehicleFence,
                                      VehicleState, WorldState)
from services.common.scenario import load_scenario
from services.deploy.config import SERVICES
from services.deploy.harness import local_stack
from services.physics.adapter import VERBS as PHYSICS_VERBS
from services.recorder import channels

pytestmark = pytest.mark.integration
TOKEN = "test-token-" + os.urandom(4).hex()
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DRONES = 2
OTHER_UAV = DRONES + 3  # a vehicle id that is not in the run: the wildcard subscribers see its keys
NAN, INF = math.nan, math.inf
LONG = "x" * 100_000
SAMPLE = 12  # payloads per key on the keys only the recorder, or a second instance of the same code, reads


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# -- payloads -------------------------------------------------------------------------------------

def generic_payloads(rng: random.Random) -> list[bytes]:
    """Garbage for any key: empty, random bytes, msgpack that is no message at all."""
    return [
        b"",
        *(rng.randbytes(n) for n in (1, 13, 64, 700)),
        bytes([0xFD]) + rng.randbytes(40),  # random bytes after a MAVLink 2 start marker
        pack(None), pack(True), pack(2**64 - 1), pack(-2**63), pack(NAN), pack(INF), pack(LONG), pack(b"\0" * 64),
        pack([1, 2.5, "a", None]), pack({}), pack({"a": [1, {"b": None}]}),
        b"\x81\x01\x02",  # a map with an integer key
        b"\x91" * 3000 + b"\xc0",  # 3000 nested arrays
        pack(msgpack.ExtType(7, b"ext")),
        pack({"run_id": "r", "t_sim_s": 1.0, "x": LONG})[:-9],  # truncated
    ]


def _wrong(value):
    """A value of another msgpack type than ``value``'s."""
    if isinstance(value, bool):
        return "yes"
    if isinstance(value, (int, float)):
        return str(value)
    if isinstance(value, str):
        return 7
    if isinstance(value, (list, tuple)):
        return {"0": value[0]} if value else "[]"
    return [value]


def mutations(template: dict, fields: dict) -> list[dict]:
    """``template`` (a wire map) with one field at a time broken: a wrong type, missing, an infinite, NaN or
    negative float, a float where an integer belongs, a huge or negative integer, a very long string, an array
    one short, with an infinite element or all NaN."""
    out = []
    for name, value in template.items():
        out.append({**template, name: _wrong(value)})
        f = fields[name]
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            out.append({k: v for k, v in template.items() if k != name})
        if isinstance(value, bool):
            continue
        if isinstance(value, float):
            out += [{**template, name: x} for x in (INF, -INF, NAN, -1.0)]
        elif isinstance(value, int):
            out += [{**template, name: x} for x in (0.5, 2**64 - 1, -2**63, -1)]
        elif isinstance(value, str):
            out.append({**template, name: LONG})
        elif isinstance(value, (list, tuple)) and value and isinstance(value[0], float):
            out += [{**template, name: list(value)[:-1]}, {**template, name: [INF, *list(value)[1:]]},
                    {**template, name: [NAN] * len(value)}]
    return out


# their t_sim_s is a sim time (>= 0)
SIM_TIMED = (WorldState, CollisionEvent, MissionProgress, SafetyEvent, SafetyMetrics)
SAFETY_EVENT_ENUMS = {"kind": ("conflict", "loss_of_separation", "geofence", "collision", "stale"),
                      "severity": ("info", "warning", "critical"), "action": ("none", "hold", "land", "estop"),
                      "phase": ("start", "end")}  # a SafetyEvent's field -> what the safety monitor publishes
SAFETY_EVENT_DEFAULTS = {"action": "none", "phase": "start"}


def rule_problem(cls, wire: dict) -> str | None:
    """Why a wire map that is well typed is still no message by the keyspace's rules: a run id or vehicle id
    that keys.py refuses (an EstopAck's uav_id may also be -1: physics' ack is no vehicle's), a sim time that is
    none (``messages.sim_time_problem``), an e-stop behaviour other than hover or land, a SafetyEvent kind,
    severity, action or phase the safety monitor does not publish, an announced scenario that is not one."""
    try:
        if "run_id" in wire:
            keys.check_chunk(wire["run_id"], "run_id")
        ids = [*wire.get("uav_ids", ()), *(v["uav_id"] for v in wire.get("vehicles", ()))]
        if "uav_id" in wire and not (cls is EstopAck and wire["uav_id"] == -1):
            ids.append(wire["uav_id"])
        for i in ids:
            keys.check_uav_id(i)
    except keys.KeyError_ as exc:
        return str(exc)
    if cls in SIM_TIMED and (why := messages.sim_time_problem(wire["t_sim_s"])):
        return why
    if cls is EstopCommand and wire.get("behaviour", "hover") not in ("hover", "land"):
        return "no e-stop behaviour"
    if cls is SafetyEvent:
        for name, allowed in SAFETY_EVENT_ENUMS.items():
            if wire.get(name, SAFETY_EVENT_DEFAULTS.get(name)) not in allowed:
                return f"no SafetyEvent {name}"
    if cls is RunAnnounce and wire["scenario_json"][:1] != "{":
        return "scenario_json is no scenario"
    return None


def message_payloads(msg: messages.Message, nested: dict[str, messages.Message]) -> list[bytes]:
    """The malformed ones among the mutations of ``msg``'s wire map and of the first element of its message-list
    fields (``nested``), with the fields as a list and a message-list entry twice: those ``codec.decode``
    rejects, and those well typed but malformed by ``rule_problem``. (Well-formed messages with odd values,
    e.g. a NaN position or an e-stop with a long reason, are messages: they are not sent.)"""
    cls = type(msg)
    template = msgpack.unpackb(codec.encode(msg), raw=False)
    variants = [list(template.values()), *mutations(template, {f.name: f for f in dataclasses.fields(cls)})]
    for name, sub in nested.items():
        sub_t = msgpack.unpackb(codec.encode(sub), raw=False)
        sub_fields = {f.name: f for f in dataclasses.fields(type(sub))}
        variants += [{**template, name: [m]} for m in mutations(sub_t, sub_fields)]
        variants.append({**template, name: [sub_t, sub_t]})
    bad = []
    for v in variants:
        p = pack(v)
        try:
            codec.decode(cls, p)
        except codec.DecodeError:
            bad.append(p)
            continue
        if rule_problem(cls, v):
            bad.append(p)
    return bad


def templates(run: str, uav: int, scenario_json: str) -> dict[str, tuple[messages.Message, dict]]:
    """A valid message of every msgpack channel: channel -> (message, its message-list fields)."""
    now = time.time()
    vs = VehicleState(uav_id=uav, t_sim_s=1.0, pos_enu_m=(1.0, 2.0, 3.0), vel_enu_mps=(0.5, 0.0, 0.0),
                      quat_wxyz=(1.0, 0.0, 0.0, 0.0), ang_vel_flu_radps=(0.0, 0.0, 0.0), motor_cmd=(0.5, 0.5, 0.5, 0.5),
                      airspeed_mps=0.5, collided=False, alive=True)
    shape = messages.FenceShape(kind="inclusion", seq=0,
                                vertices_deg=[(47.397, 8.545), (47.398, 8.545), (47.398, 8.546)])
    return {
        "world_state": (WorldState(run_id=run, t_sim_s=1.0, step=250, wind_enu_mps=(1.0, 0.0, 0.0), vehicles=[vs]),
                        {"vehicles": vs}),
        "world_collision": (CollisionEvent(run_id=run, t_sim_s=1.0, uav_id=uav, other="building_1",
                                           pos_enu_m=(1.0, 2.0, 3.0)), {}),
        "clock": (Clock(run_id=run, t_sim_s=1.0, step=250, t_wall_s=now, rtf=1.0, mode="realtime", paused=False), {}),
        "safety_event": (SafetyEvent(run_id=run, t_sim_s=1.0, kind="conflict", uav_ids=[uav], severity="warning",
                                     detail="fuzz"), {}),
        "safety_metrics": (SafetyMetrics(run_id=run, t_sim_s=1.0, summary_json="{}"), {}),
        "safety_estop": (EstopCommand(run_id=run, request_id="fuzz", t_wall_s=now, uav_ids=[uav]), {}),
        "safety_estop_ack": (EstopAck(run_id=run, request_id="fuzz", source="physics", t_wall_s=now), {}),
        "mission_progress": (MissionProgress(run_id=run, t_sim_s=1.0, uav_id=uav, phase="enroute", waypoint_index=1,
                                             waypoint_count=2, success=False), {}),
        "state": (vs, {}),
        "fence": (VehicleFence(run_id=run, uav_id=uav, shapes=[shape]), {"shapes": shape}),
        "setpoint_trace": (SetpointTrace(run_id=run, uav_id=uav, t_applied_mono_ns=1, setpoints_applied=1,
                                         vel_ned_mps=(0.0, 0.0, 0.0)), {}),
        "announce": (RunAnnounce(run_id=run, state="running", scenario_json=scenario_json, t_wall_s=now), {}),
    }


def frame(msg, system: int, component: int = 1) -> bytes:
    return msg.pack(mavlink.MAVLink(None, srcSystem=system, srcComponent=component))


def corrupt_frames(good: bytes, rng: random.Random) -> list[bytes]:
    """A valid MAVLink 2 frame made invalid: cut short, its CRC or a payload byte flipped, a wrong start
    marker, a length, message id or signature flag that does not fit its bytes, and such frames back to back."""
    def with_byte(i: int, v: int) -> bytes:
        b = bytearray(good)
        b[i] = v
        return bytes(b)

    bad = [good[:1], good[:5], good[:11], good[:len(good) // 2], good[:-1],
           with_byte(-1, good[-1] ^ 0xFF), with_byte(12, good[12] ^ 0x55), with_byte(0, 0xFE), with_byte(1, 255),
           with_byte(1, max(0, good[1] - 3)), with_byte(7, 0xF7), with_byte(2, good[2] | 1),
           with_byte(2, good[2] | 1) + rng.randbytes(13), good[:-1] + good, with_byte(-2, good[-2] ^ 1) * 3]
    for p in bad:  # garbage indeed: no frame of it passes pymavlink's CRC check
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        valid = [m for m in (parser.parse_buffer(p) or [])
                 if m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN_")]  # (no CRC to check)
        assert not valid, f"fuzz payload {p.hex()} holds a valid frame: {valid}"
    return bad


def mavlink_payloads(uav: int, rng: random.Random) -> dict[str, list[bytes]]:
    """Corrupt payloads per MAVLink channel, made from the frames the channel carries."""
    sysid = uav + 1
    good = {
        "sim_sensor": frame(mavlink.MAVLink_hil_sensor_message(10_000, 0.0, 0.0, -9.8, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4,
                                                               1013.0, 0.0, 0.0, 20.0, 0x1FFF), sysid),
        "sim_actuator": frame(mavlink.MAVLink_hil_actuator_controls_message(10_000, [0.9] * 16, 129, 1), sysid),
        "mavlink_in": frame(mavlink.MAVLink_command_long_message(sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                                 1.0, 0, 0, 0, 0, 0, 0), 255, 190),
        "mavlink_out": frame(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                               0, 0, mavlink.MAV_STATE_STANDBY, 3), sysid),
    }
    return {ch: corrupt_frames(f, rng) for ch, f in good.items()}


UAV_MAVLINK = ("sim_sensor", "sim_actuator", "mavlink_in", "mavlink_out")
RECORDER_ONLY = ("state", "setpoint_trace", "safety_metrics")  # nobody else subscribes to them


def put_plan(run: str, rng: random.Random, scenario_json: str) -> list[tuple[str, bytes]]:
    """(key, payload) for every key a service subscribes to: vehicle 0's keys and the run-wide ones in full;
    vehicle 1's and the recorder-only keys sampled (the same code reads them); the wildcard subscribers' keys
    of a vehicle not in the run; a policy key (the recorder takes every key of the run); the announcement."""
    generic = generic_payloads(rng)
    plan = []

    def add(key: str, channel: str, uav: int, sample: bool = False) -> None:
        if channel in UAV_MAVLINK:
            payloads = generic + mavlink_payloads(uav, rng)[channel]
        else:
            payloads = generic + message_payloads(*templates(run, uav, scenario_json)[channel])
        if sample or channel in RECORDER_ONLY:
            payloads = rng.sample(payloads, SAMPLE)
        plan.extend((key, p) for p in payloads)

    for ch in (*UAV_MAVLINK, "fence", "state", "setpoint_trace"):
        add(keys.uav_key(run, 0, ch), ch, 0)
    for ch in (*UAV_MAVLINK, "fence"):
        add(keys.uav_key(run, 1, ch), ch, 1, sample=True)
    for ch in ("sim_actuator", "mavlink_out", "fence"):  # physics', safety's wildcard subscribers
        add(keys.uav_key(run, OTHER_UAV, ch), ch, OTHER_UAV, sample=True)
    for ch in keys.RUN_CHANNELS:
        add(keys.run_key(run, ch), ch, 0)
    add(keys.run_announce_key(), "announce", 0)
    plan.extend((keys.policy_key(run, "fuzz", "leaf"), p) for p in generic)
    rng.shuffle(plan)
    return plan


def fuzz_puts(session, plan: list[tuple[str, bytes]]) -> None:
    tokens = [session.liveliness().declare_token(keys.liveliness_key("autopilot", name))
              for name in ("x", "01", str(keys.MAX_UAV_ID))]  # no vehicle's token: physics takes none of them
    for key, payload in plan:
        session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
    for t in tokens:
        t.undeclare()


GARBAGE_QUERIES = 7  # fuzz_queries' payloads that are no msgpack map


def fuzz_queries(session, run: str, rng: random.Random) -> int:
    """Garbage queries on every queryable (none asks for anything that changes the run); each is answered,
    the control requests with a refusal. Returns how many were asked."""
    garbage = [rng.randbytes(16), b"\x81\x01\x02", pack(None), pack([1, 2]), pack("stop"), pack(7), pack(LONG)]
    assert len(garbage) == GARBAGE_QUERIES
    f = "fuzz-run"
    bad_starts = [{}, {"run_id": 5}, {"run_id": "x" * 65}, {"run_id": f, "scenario": [1]},
                  *({"run_id": f, "scenario": sc} for sc in (
                      {"seed": -1}, {"clock": "sometimes"}, {"world": [1]}, {"world": {"rows": "four"}},
                      {"world": {"rows": 10**9}}, {"world": {"file": 5}}, {"world": {"file": "/nonexistent/w.sdf"}},
                      {"world": {"bogus": 1}}, {"world": {"spacing_m": NAN}},
                      {"world": {"seed": 2**64 - 1, "randomize": "y"}},
                      {"randomization": [1]}, {"randomization": {"tree_count": "ab"}},
                      {"randomization": {"wind_mps": [NAN, 1.0]}}, {"geofence_xy_m": INF}, {"wind_mps": "calm"},
                      {"drones": "two"}, {"drones": []}, {"drones": [5]}, {"drones": [{"start_enu_m": [0, 0]}]},
                      {"drones": [{"start_enu_m": [NAN, 0.0, 0.0]}]},
                      {"drones": [{"start_enu_m": [0.0, 0.0, 0.0]}] * 2},
                      {"gusts": "yes"}))]
    bad_stops = [{"run_id": 5}, {"run_id": [run]}, {"run_id": f}, {"run_id": LONG}]
    failures, n = [], 0

    def ask(key: str, payload: bytes, check) -> None:
        nonlocal n
        n += 1
        replies = list(session.get(key, payload=payload, timeout=10.0))
        why = check(replies[0]) if replies else "no reply"
        if why:
            failures.append(f"{key}: {why} (query {payload[:60]!r})")

    def refused(reply) -> str:
        if reply.ok is None:
            return ""
        try:
            r = codec.decode(PhysicsReply, reply.ok.payload.to_bytes())
        except codec.DecodeError as exc:
            return f"undecodable reply: {exc}"
        return f"accepted: {r}" if r.ok else ""

    def answers(cls):
        def check(reply) -> str:
            if reply.ok is None:
                return f"error reply {reply.err.payload.to_bytes()[:200]!r}"
            data = reply.ok.payload.to_bytes()
            for c in (cls, PhysicsReply):  # physics answers a request it cannot read with a refusal
                try:
                    codec.decode(c, data)
                    return ""
                except codec.DecodeError:
                    pass
            return f"reply is no {cls.__name__}: {data[:200]!r}"
        return check

    for key, cls in ((keys.ctl_key("physics", "status"), PhysicsStatus),
                     (keys.ctl_key("safety", "status"), SafetyStatus),
                     (keys.ctl_key("recorder", "status"), RecorderStatus),
                     (keys.ctl_key("policy", "status"), PolicyStatus),
                     *((keys.ctl_vehicle_key("autopilot", i, "status"), AutopilotStatus) for i in range(DRONES)),
                     (keys.ctl_key("control", "run"), RunAnnounce)):
        for p in (b"", *garbage):
            ask(key, p, answers(cls))
    for verb in PHYSICS_VERBS:
        if verb != "status":
            extra = bad_starts if verb == "start" else bad_stops if verb == "stop" else []
            for p in (*garbage, *map(pack, extra)):
                ask(keys.ctl_key("physics", verb), p, refused)
    assert not failures, "\n".join(failures)
    return n


# -- the stack ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    os.environ["SKYLANE_API_TOKEN"] = TOKEN
    with local_stack(drones=DRONES, clock="realtime", services=SERVICES,
                     work_dir=tmp_path_factory.mktemp("fuzz")) as s:
        yield s


def two_drone_scenario() -> dict:
    sc = load_scenario("sparse").model_dump(mode="json")
    sc["name"] = "fuzz"
    sc["drones"] = sc["drones"][:DRONES]
    return sc


def query(session, key: str, cls):
    oks = [r.ok for r in session.get(key, timeout=5.0) if r.ok is not None]
    assert oks, f"no reply on {key}"
    return codec.decode(cls, oks[0].payload.to_bytes())


def status(session, service: str, cls):
    return query(session, keys.ctl_key(service, "status"), cls)


def autopilot_statuses(session) -> dict[int, AutopilotStatus]:
    """Every autopilot's status, by vehicle id, from one query of them all."""
    got = {}
    for r in session.get(keys.ctl_vehicle_wildcard("autopilot", "status"), target=zenoh.QueryTarget.ALL, timeout=5.0):
        assert r.ok is not None, r.err.payload.to_bytes()
        st = codec.decode(AutopilotStatus, r.ok.payload.to_bytes())
        assert str(r.ok.key_expr) == keys.ctl_vehicle_key("autopilot", st.uav_id, "status") and st.uav_id not in got
        got[st.uav_id] = st
    return got


class Watch:
    """The run's clock and world state, and every liveliness token that went away."""

    def __init__(self, session, run_id: str):
        self.cond = threading.Condition()
        self.last: dict[type, object] = {}
        self.gone: list[str] = []
        self._subs = [session.declare_subscriber(keys.run_key(run_id, "clock"), self._on(Clock)),
                      session.declare_subscriber(keys.run_key(run_id, "world_state"), self._on(WorldState)),
                      session.liveliness().declare_subscriber(keys.liveliness_wildcard(), self._on_live)]

    def _on(self, cls):
        def cb(sample):
            try:
                msg = codec.decode(cls, sample.payload.to_bytes())
            except codec.DecodeError:
                return  # our own fuzz
            with self.cond:
                self.last[cls] = msg
                self.cond.notify_all()
        return cb

    def _on_live(self, sample):
        if sample.kind == zenoh.SampleKind.DELETE:
            with self.cond:
                self.gone.append(str(sample.key_expr))

    def wait(self, cls, predicate, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: cls in self.last and predicate(self.last[cls]), timeout_s)

    def close(self):
        for s in self._subs:
            s.undeclare()


def control_rejects(http) -> tuple[int, dict[str, float]]:
    """The control plane's rejects: the total (/healthz) and by channel (/metrics)."""
    total = http.get("/healthz").json()["rejected_payloads"]
    by_channel = {m.group(1): float(m.group(2)) for m in re.finditer(
        r'^skylane_control_rejected_payloads_total\{channel="([^"]+)"\} (\S+)$', http.get("/metrics").text, re.M)}
    return total, by_channel


def wait_until(predicate, timeout_s: float, what):
    """Poll a status query (or a log file) until ``predicate()`` is truthy; returns its value."""
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, f"timed out waiting for {what() if callable(what) else what}"
        time.sleep(0.1)
    return value


def undecodable(cls, plan, key: str) -> int:
    """How many of ``plan``'s payloads on ``key`` ``codec.decode`` rejects as ``cls``."""
    n = 0
    for k, p in plan:
        if k == key:
            try:
                codec.decode(cls, p)
            except codec.DecodeError:
                n += 1
    return n


def contradicts_key(spec, payload: bytes) -> bool:
    """Whether a message ``codec.decode`` takes names another run than its key, or on a vehicle's key another
    vehicle."""
    msg = codec.decode(spec.cls, payload)
    if getattr(msg, "run_id", spec.run) != spec.run:
        return True
    return spec.uav_id is not None and (getattr(msg, "uav_id", spec.uav_id) != spec.uav_id
                                        or any(i != spec.uav_id for i in getattr(msg, "uav_ids", ())))


def recorder_verdicts(plan) -> dict[str, int]:
    """Per key, the payloads the recorder must store as rejected: on a typed channel those ``codec.decode``
    rejects and those that contradict their key, on a MAVLink one those that are not whole frames with good CRCs
    (every one sent: ``corrupt_frames`` holds no valid frame)."""
    out = collections.Counter()
    for key in {k for k, _ in plan}:
        spec = channels.spec_for_key(key)
        if spec.kind == "mavlink":
            out[key] = sum(channels.mavlink2_problem(p) is not None for k, p in plan if k == key)
        elif spec.kind == "json":
            out[key] = undecodable(spec.cls, plan, key) + sum(
                contradicts_key(spec, p) for k, p in plan if k == key and not undecodable(spec.cls, [(k, p)], k))
    return out


def test_malformed_payloads_on_every_key_are_rejected_and_the_run_goes_on(stack):
    session = stack.session
    rng = random.Random(20240601)
    live = {s.ready_key for s in stack.specs if s.ready_key}
    with httpx.Client(base_url=f"http://127.0.0.1:{stack.cfg.control_port}", timeout=30.0) as http:
        r = http.post("/runs", json={"scenario": two_drone_scenario()}, headers=AUTH)
        assert r.status_code == 201, r.text
        run = r.json()["run_id"]
        watch = Watch(session, run)
        try:
            # every service has bound the run's keys: the run is flown
            wait_until(lambda: status(session, "safety", SafetyStatus).run_id == run, 30, "safety to bind the run")
            wait_until(lambda: status(session, "recorder", RecorderStatus).subscribed_run == run, 30,
                       "the recorder to bind the run")
            wait_until(lambda: all(v.alive for v in status(session, "physics", PhysicsStatus).vehicles), 30,
                       "every autopilot to answer on the run's keys")
            wait_until(lambda: len(http.get(f"/runs/{run}").json()["progress"]) == DRONES, 30,
                       "the policy to fly the run")
            wait_until(lambda: status(session, "policy", PolicyStatus).run_id == run, 30, "the policy to bind the run")
            wait_until(lambda: [(i, st.run_id) for i, st in sorted(autopilot_statuses(session).items())] ==
                       [(i, run) for i in range(DRONES)], 30, "every autopilot to bind the run")
            assert stack.watch.wait_for(live, 10), stack.watch.alive()
            announce = query(session, keys.ctl_key("control", "run"), RunAnnounce)
            assert (announce.run_id, announce.state) == (run, "running")
            physics0 = status(session, "physics", PhysicsStatus)
            safety0 = status(session, "safety", SafetyStatus)
            recorder0 = status(session, "recorder", RecorderStatus)
            policy0 = status(session, "policy", PolicyStatus)
            autopilots0 = autopilot_statuses(session)
            control0, by_channel0 = control_rejects(http)

            plan = put_plan(run, rng, announce.scenario_json)
            sent = collections.Counter(k for k, _ in plan)
            fuzz_puts(session, plan)
            fuzz_queries(session, run, rng)

            # the run goes on: physics steps, paused by nobody, and every vehicle's autopilot answers it
            t_end = watch.last[Clock].t_sim_s
            assert watch.wait(Clock, lambda c: c.t_sim_s > t_end + 2.0 and not c.paused, 20), watch.last[Clock]
            assert watch.wait(WorldState, lambda ws: ws.t_sim_s > t_end + 2.0 and len(ws.vehicles) == DRONES
                              and all(v.alive for v in ws.vehicles), 5), watch.last[WorldState]
            physics = status(session, "physics", PhysicsStatus)
            assert (physics.state, physics.run_id, physics.paused) == ("running", run, False), physics
            assert all(v.alive and v.replies > v0.replies
                       for v, v0 in zip(physics.vehicles, physics0.vehicles)), physics
            for i in range(DRONES):  # and still sends its telemetry
                client = ZenohMavClient(session, run, i)
                try:
                    assert client.wait_message("ATTITUDE", 10) is not None, f"no telemetry from vehicle {i}"
                finally:
                    client.close()
            view = http.get(f"/runs/{run}").json()
            assert (view["state"], view["paused"], view["estops"]) == ("running", False, []), view
            assert all(p["phase"] in ("arming", "takeoff", "enroute") for p in view["progress"].values()), view
            summary = http.get(f"/runs/{run}/metrics").json()["summary"]
            assert (summary["drones"], summary["collisions"]) == (DRONES, 0), summary

            # every service is up, its token there, and none went away meanwhile
            assert all(c.alive() for c in stack.children.values()), \
                {n: c.proc.returncode for n, c in stack.children.items()}
            assert stack.watch.wait_for(live, 10), stack.watch.alive()
            gone = [k for k in watch.gone if any(zenoh.KeyExpr(k).intersects(zenoh.KeyExpr(w)) for w in live)]
            assert not gone, gone

            # what each service counts: physics and safety one reject per payload on each key they decode
            def physics_rejects(ks):
                return {k: physics.rejects_by_key.get(k, 0) - physics0.rejects_by_key.get(k, 0) for k in ks}
            ctl = [keys.ctl_key("physics", verb) for verb in PHYSICS_VERBS]
            estop = keys.run_key(run, "safety_estop")
            assert physics_rejects([*ctl, estop]) == {**dict.fromkeys(ctl, GARBAGE_QUERIES), estop: sent[estop]}
            actuators = physics_rejects([keys.uav_key(run, i, "sim_actuator") for i in (0, 1, OTHER_UAV)])
            assert all(0 < n <= sent[k] for k, n in actuators.items()), actuators  # (a ring: a stall may drop some)

            def safety_counts():
                s = status(session, "safety", SafetyStatus)
                return s, {k: s.rejects_by_key.get(k, 0) - safety0.rejects_by_key.get(k, 0) for k in safety_keys}
            safety_keys = [*(keys.run_key(run, ch) for ch in ("world_state", "world_collision", "clock",
                                                            "mission_progress", "safety_estop_ack")),
                           *(keys.uav_key(run, i, "fence") for i in (0, 1, OTHER_UAV)), keys.run_announce_key()]
            want = {k: sent[k] for k in safety_keys}
            safety, _ = wait_until(lambda: (c := safety_counts())[1] == want and c, 15,
                                   lambda: f"safety's rejects {safety_counts()[1]} to be {want}")
            for i in (0, 1, OTHER_UAV):
                key = keys.uav_key(run, i, "mavlink_out")  # (one payload can hold a bad frame and a cut one)
                assert safety.rejects_by_key.get(key, 0) > safety0.rejects_by_key.get(key, 0), key
            # not reset, rebound, e-stopped or commanding (a stale episode under load is no fault of the fuzz)
            assert safety.run_id == run and all(safety.counters[k] == safety0.counters[k] for k in (
                "run_changes", "estops", "commands_sent")), safety.counters
            metrics = json.loads(safety.metrics_json)
            assert (metrics["drones"], metrics["collisions"]) == (DRONES, 0), metrics

            # the recorder: each payload as its channel's rule says, the others written; its run and file go on
            verdicts = recorder_verdicts(plan)

            def recorder_counts():
                s = status(session, "recorder", RecorderStatus)
                return s, {k: s.channels.get(k, {}).get("rejected", 0) for k in sent}
            want = {k: verdicts[k] for k in sent}
            recorder, _ = wait_until(lambda: (c := recorder_counts())[1] == want and c, 15,
                                     lambda: f"the recorder's rejects {recorder_counts()[1]} to be {want}")
            assert all(verdicts[k] > 0 for k in sent if channels.spec_for_key(k).kind != "raw"), verdicts
            assert recorder.rejected_announces - recorder0.rejected_announces == \
                undecodable(RunAnnounce, plan, keys.run_announce_key())  # (it ignores a repeat of the run's announce)
            assert (recorder.state, recorder.run_id, recorder.subscribed_run) == ("recording", run, run), recorder
            assert recorder.errors == recorder0.errors and recorder.dropped_total == 0, recorder

            # the control plane: one reject per payload on the channels it decodes
            control, by_channel = control_rejects(http)
            control_channels = ("world_state", "clock", "mission_progress", "world_collision", "safety_event")
            assert {ch: by_channel.get(ch, 0) - by_channel0.get(ch, 0) for ch in control_channels} == \
                {ch: sent[keys.run_key(run, ch)] for ch in control_channels}
            assert by_channel.get("safety_estop_ack", 0) > by_channel0.get("safety_estop_ack", 0)
            assert control > control0

            # the autopilots: one reject per payload on their sensor key (but an empty one: it holds no frame), their
            # e-stop key, and the announcements they cannot decode (they ignore the scenario); on the command key at
            # least one (a payload of several bad frames can count less, pymavlink skipping to the next start marker)
            nonempty = collections.Counter(k for k, p in plan if p)
            estop_key, announce_key = keys.run_key(run, "safety_estop"), keys.run_announce_key()

            def autopilot_counts():
                now = autopilot_statuses(session)
                return now, {(i, k): n - autopilots0[i].rejects_by_key.get(k, 0)
                             for i in now for k, n in now[i].rejects_by_key.items()
                             if n > autopilots0[i].rejects_by_key.get(k, 0)}
            want = {**{(i, keys.uav_key(run, i, "sim_sensor")): nonempty[keys.uav_key(run, i, "sim_sensor")]
                       for i in range(DRONES)},
                    **{(i, estop_key): sent[estop_key] for i in range(DRONES)},
                    **{(i, announce_key): undecodable(RunAnnounce, plan, announce_key) for i in range(DRONES)}}
            autopilots, counts = wait_until(
                lambda: (c := autopilot_counts()) and all(c[1].get(k) == n for k, n in want.items()) and c, 15,
                lambda: f"the autopilots' rejects {autopilot_counts()[1]} to include {want}")
            for i in range(DRONES):
                key = keys.uav_key(run, i, "mavlink_in")
                assert 0 < counts.get((i, key), 0) <= sent[key], (key, counts)
                assert set(k for j, k in counts if j == i) <= {keys.uav_key(run, i, "sim_sensor"), key, estop_key,
                                                               announce_key}, counts  # nothing else rejected
                ap, ap0 = autopilots[i], autopilots0[i]
                assert ap.rejects_total - ap0.rejects_total == sum(n for (j, _), n in counts.items() if j == i), ap
                # still flying the run: not reset, not e-stopped, stepping
                assert ap.run_id == run and ap.failsafe != "estop" and ap.steps > ap0.steps, ap

            # the policy: one reject per payload on the e-stop and collision keys and per announcement it cannot
            # decode; on each vehicle's mavlink_out at least one (a payload can hold a bad frame and a foreign one)
            def policy_counts():
                s = status(session, "policy", PolicyStatus)
                return s, {k: n - policy0.rejects_by_key.get(k, 0) for k, n in s.rejects_by_key.items()
                           if n > policy0.rejects_by_key.get(k, 0)}
            collision_key = keys.run_key(run, "world_collision")
            want = {estop_key: sent[estop_key], collision_key: sent[collision_key],
                    announce_key: undecodable(RunAnnounce, plan, announce_key)}
            policy, counts = wait_until(lambda: (c := policy_counts()) and all(c[1].get(k) == n for k, n in want.items())
                                        and c, 15, lambda: f"the policy's rejects {policy_counts()[1]} to include {want}")
            out_keys = [keys.uav_key(run, i, "mavlink_out") for i in range(DRONES)]
            assert all(counts.get(k, 0) > 0 for k in out_keys), counts
            assert set(counts) <= {*want, *out_keys}, counts  # nothing else rejected
            assert policy.rejects_total - policy0.rejects_total == sum(counts.values()), policy
            assert policy.run_id == run and len(policy.progress) == DRONES, policy  # still flying the run: nothing
            assert not any(p.phase in ("failed", "aborted") for p in policy.progress), policy  # failed or aborted

            # and each service logs each key's first reject with its reason
            def logged(name, wanted):
                text = (stack.log_dir / f"{name}.log").read_text(errors="replace")
                return all(f"rejected payload on {k} " in text for k in wanted)
            for i in range(DRONES):
                wanted = [keys.uav_key(run, i, "sim_sensor"), keys.uav_key(run, i, "mavlink_in"), estop_key,
                          announce_key]
                wait_until(lambda: logged(f"autopilot-{i}", wanted), 10, f"autopilot-{i}'s rejects in its log")
            wanted = [*out_keys, estop_key, collision_key, announce_key]
            wait_until(lambda: logged("policy", wanted), 10, "the policy's rejects in its log")
            for name in stack.children:  # a reason, never a traceback
                text = (stack.log_dir / f"{name}.log").read_text(errors="replace")
                assert "Traceback" not in text, f"{name}:\n{text[max(0, text.index('Traceback') - 500):][:3000]}"
        finally:
            watch.close()
        r = http.post(f"/runs/{run}/stop", headers=AUTH)
        assert r.status_code == 200 and r.json()["state"] == "stopped", r.text

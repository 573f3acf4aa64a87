"""The safety adapter's e-stop sending, on a recording stand-in session (its publishers only record puts:
what is tested is when the adapter sends, which a real Zenoh session would only make slower to observe)."""

from services.common import codec, keys
from services.common.messages import EstopAck, EstopCommand
from services.safety import adapter as safety_adapter
from services.safety.adapter import SafetyAdapter
from services.safety.core import Action, Output
from services.safety.settings import SafetySettings


class _Pub:
    def __init__(self, key, puts, qos):
        self.key, self.puts, self.qos = key, puts, qos

    def put(self, data):
        self.puts.append((self.key, data))

    def undeclare(self):
        pass


class _Decl:
    def undeclare(self):
        pass


class RecordingSession:
    def __init__(self):
        self.puts, self.publishers = [], {}

    def declare_publisher(self, key, **qos):
        pub = self.publishers[str(key)] = _Pub(str(key), self.puts, qos)
        return pub

    def declare_subscriber(self, key, cb):
        return _Decl()

    def declare_queryable(self, key, cb):
        return _Decl()


def estops(session):
    return [codec.decode(EstopCommand, d) for k, d in session.puts if k == keys.run_key("r1", "safety_estop")]


def test_the_estop_is_sent_again_until_acknowledged_and_never_after_a_resume(monkeypatch):
    clock = [1000.0]
    monkeypatch.setattr(safety_adapter.time, "monotonic", lambda: clock[0])
    s = RecordingSession()
    a = SafetyAdapter(s, SafetySettings(run="r1"))
    qos = s.publishers[keys.run_key("r1", "safety_estop")].qos
    assert {k: str(v) for k, v in qos.items()} == {"congestion_control": "CongestionControl.BLOCK",
                                                   "priority": "Priority.REAL_TIME", "express": "True"}
    a._ensure_vehicle(0)
    a._ensure_vehicle(1)
    a.monitor.estop_latched = True  # as the core latches it when it asks for an e-stop
    a._handle(Output(actions=[Action("estop", [], "collision: uav 1", "hover", True)]))
    first = estops(s)
    assert len(first) == 1 and first[0].pause_physics
    req = first[0].request_id
    for src in ("physics", "autopilot-0"):  # autopilot-1 never answers
        a._inbox.put(("estop_ack", keys.run_key("r1", "safety_estop_ack"),
                      codec.encode(EstopAck(run_id="r1", request_id=req, source=src, t_wall_s=0.0))))
    a._drain()
    clock[0] += 0.6
    a._retry_commands(clock[0])
    assert [e.request_id for e in estops(s)] == [req, req]  # sent again: autopilot-1 is missing
    a.monitor.clock(True, clock[0])  # paused by it ...
    a.monitor.clock(False, clock[0] + 0.1)  # ... and resumed by the operator: the e-stop is over
    for _ in range(10):
        clock[0] += 0.6
        a._retry_commands(clock[0])
    assert len(estops(s)) == 2  # not a single send after the resume (each would pause physics again)
    assert a.counters["estops_unacked"] == 0


def test_an_ack_addressed_to_another_client_does_not_settle_the_monitors_command(monkeypatch):
    from services.common.mavlink import mavlink
    from services.safety import commands
    clock = [1000.0]
    monkeypatch.setattr(safety_adapter.time, "monotonic", lambda: clock[0])
    a = SafetyAdapter(RecordingSession(), SafetySettings(run="r1"))
    a._ensure_vehicle(0)
    a._handle(Output(actions=[Action("hold", [0], "conflict", "", False)]))
    (key,) = list(a._pending)
    cmd = key[1]
    # the policy's own command of the same id, refused: its ACK goes to 255/190, on the same key
    a._command_ack(0, mavlink.MAVLink_command_ack_message(cmd, mavlink.MAV_RESULT_DENIED, 0, 0, 255, 190))
    assert key in a._pending and a.counters["commands_failed"] == 0
    a._command_ack(0, mavlink.MAVLink_command_ack_message(cmd, mavlink.MAV_RESULT_ACCEPTED, 0, 0,
                                                          commands.SAFETY_SYSTEM_ID, commands.SAFETY_COMPONENT_ID))
    assert key not in a._pending and a.counters["commands_acked"] == 1


def test_world_states_dropped_from_a_full_backlog_are_reported_in_the_run_summary():
    from types import SimpleNamespace
    from services.recorder import synthetic
    a = SafetyAdapter(RecordingSession(), SafetySettings(run="r1"))
    payload = codec.encode(synthetic.world_state("r1", 1))
    sample = SimpleNamespace(key_expr=keys.run_key("r1", "world_state"),
                             payload=SimpleNamespace(to_bytes=lambda: payload))
    for _ in range(safety_adapter.WS_BACKLOG + 5):
        a._on_world_state(sample)  # nobody drains: a main loop far behind
    a._drain()
    s = a.metrics.summary()
    assert s.samples_dropped == 5 and s.samples >= 1
    assert "5 more dropped unseen" in s.format_table()

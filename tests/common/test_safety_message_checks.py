"""SafetyEvent, SafetyMetrics and EstopAck check their run id, vehicle ids, sim time and enumerations, as every
other message naming a run or vehicles does: ``codec.decode`` rejects them with a reason naming the field, and
``check_plain`` (the recorder's fast path) gives the same verdict."""

import math

import msgpack
import pytest

from services.common import codec, keys, messages
from services.common.messages import EstopAck, SafetyEvent, SafetyMetrics


def _plain(wire: dict) -> dict:
    """The plain form ``check_plain`` gets: the wire map with NaN as None."""
    return {k: None if isinstance(v, float) and v != v else v for k, v in wire.items()}


def _wire(msg) -> dict:
    return msgpack.unpackb(codec.encode(msg), raw=False)


GOOD = {
    "SafetyEvent": SafetyEvent(run_id="r-1", t_sim_s=1.5, kind="conflict", uav_ids=[0, 1], severity="warning",
                               detail="cpa 3 m in 4 s", distance_m=3.0, t_cpa_s=4.0, action="hold", phase="start"),
    "SafetyMetrics": SafetyMetrics(run_id="r-1", t_sim_s=1.5, summary_json="{}"),
    "EstopAck": EstopAck(run_id="r-1", request_id="req", source="autopilot-3", t_wall_s=1.7e9, uav_id=3),
}

BAD = [
    ("SafetyEvent", {"uav_ids": [-1]}, "SafetyEvent: uav id -1"),
    ("SafetyEvent", {"uav_ids": [0, 2**64 - 1]}, "SafetyEvent: uav id 18446744073709551615"),
    ("SafetyEvent", {"uav_ids": [10_000]}, "SafetyEvent: uav id 10000"),
    ("SafetyEvent", {"run_id": "a/b"}, "SafetyEvent: run_id 'a/b'"),
    ("SafetyEvent", {"run_id": ""}, "SafetyEvent: run_id ''"),
    ("SafetyEvent", {"run_id": "x" * 65}, "SafetyEvent: run_id 'xxx"),
    ("SafetyEvent", {"t_sim_s": math.nan}, "SafetyEvent: t_sim_s nan is not a time"),
    ("SafetyEvent", {"t_sim_s": -1.0}, "SafetyEvent: t_sim_s -1.0 is not a time"),
    ("SafetyEvent", {"kind": "meteor"}, "SafetyEvent: kind 'meteor' is not one of"),
    ("SafetyEvent", {"severity": "fatal"}, "SafetyEvent: severity 'fatal' is not one of"),
    ("SafetyEvent", {"action": "explode"}, "SafetyEvent: action 'explode' is not one of"),
    ("SafetyEvent", {"phase": "middle"}, "SafetyEvent: phase 'middle' is not one of"),
    ("SafetyMetrics", {"run_id": "a/b"}, "SafetyMetrics: run_id 'a/b'"),
    ("SafetyMetrics", {"run_id": ""}, "SafetyMetrics: run_id ''"),
    ("SafetyMetrics", {"t_sim_s": math.nan}, "SafetyMetrics: t_sim_s nan is not a time"),
    ("SafetyMetrics", {"t_sim_s": -0.5}, "SafetyMetrics: t_sim_s -0.5 is not a time"),
    ("EstopAck", {"uav_id": 10_000}, "EstopAck: uav id 10000"),
    ("EstopAck", {"uav_id": 2**64 - 1}, "EstopAck: uav id 18446744073709551615"),
    ("EstopAck", {"uav_id": -2}, "EstopAck: uav id -2"),
    ("EstopAck", {"uav_id": -2**63}, "EstopAck: uav id -9223372036854775808"),
    ("EstopAck", {"run_id": "a/b"}, "EstopAck: run_id 'a/b'"),
    ("EstopAck", {"run_id": ""}, "EstopAck: run_id ''"),
]


@pytest.mark.parametrize("name", sorted(GOOD))
def test_a_valid_message_still_decodes(name):
    msg = GOOD[name]
    assert codec.decode(type(msg), codec.encode(msg)) == msg
    assert msg.check() is None and type(msg).check_plain(_plain(_wire(msg))) is None


@pytest.mark.parametrize("name, over, reason", BAD)
def test_a_broken_field_is_rejected_with_a_reason_naming_it(name, over, reason):
    cls = type(GOOD[name])
    wire = {**_wire(GOOD[name]), **over}
    with pytest.raises(codec.DecodeError, match=reason):
        codec.decode(cls, msgpack.packb(wire))
    assert cls.check_plain(_plain(wire)) is not None  # the recorder's fast path: the same verdict


def test_the_defaults_are_valid():
    """What a minimal payload leaves out: a SafetyEvent's action none, phase start, NaN distance and CPA time; an
    EstopAck's uav_id -1 (physics' ack: no vehicle)."""
    ev = codec.decode(SafetyEvent, msgpack.packb({"run_id": "r", "t_sim_s": 0.0, "kind": "stale", "uav_ids": [0],
                                                  "severity": "warning", "detail": ""}))
    assert (ev.action, ev.phase) == ("none", "start") and math.isnan(ev.distance_m) and math.isnan(ev.t_cpa_s)
    ack = codec.decode(EstopAck, msgpack.packb({"run_id": "r", "request_id": "q", "source": "physics",
                                                "t_wall_s": 0.0}))
    assert ack.uav_id == messages.ESTOP_ACK_NO_UAV == -1
    assert codec.decode(EstopAck, codec.encode(EstopAck("r", "q", messages.estop_autopilot_source(9999), 0.0,
                                                        keys.MAX_UAV_ID))).uav_id == 9999


def test_every_event_the_safety_monitor_can_publish_is_accepted():
    """The enumerations are the safety service's own: every kind, its severities (and "info" of an episode's end),
    every action, both phases."""
    from services.safety import core

    assert set(core.KINDS) == set(messages.SAFETY_EVENT_KINDS)
    assert set(core.SEVERITY.values()) | {"info"} <= set(messages.SAFETY_SEVERITIES)
    assert set(core.ACTIONS) == set(messages.SAFETY_ACTIONS)
    for kind in core.KINDS:
        for severity in (core.SEVERITY[kind], "info"):
            for action in core.ACTIONS:
                for phase in messages.SAFETY_PHASES:
                    ev = SafetyEvent("r", 0.0, kind, [0, 9999], severity, "", 2.5, 1.0, action=action, phase=phase)
                    assert codec.decode(SafetyEvent, codec.encode(ev)) == ev
                    assert SafetyEvent.check_plain(_plain(_wire(ev))) is None


def test_a_safety_event_of_no_vehicle_is_still_a_message():
    """uav_ids is not checked for arity: the monitor always names one or two, but an empty list names no vehicle
    outside the keyspace (the recorder's tests store one)."""
    ev = SafetyEvent("r", 2.0, "stale", [], "info", "", 0.0, 0.0)
    assert codec.decode(SafetyEvent, codec.encode(ev)) == ev

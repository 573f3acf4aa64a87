"""The msgpack codec: round trips, and every malformed payload is rejected with a reason."""

import logging
import math

import msgpack
import pytest

from services.common import codec
from services.common.messages import ALL_MESSAGES, Clock, EstopCommand, VehicleState, WorldState


def _vehicle(i=0):
    return VehicleState(uav_id=i, t_sim_s=1.5, pos_enu_m=(1.0, 2.0, 3.0), vel_enu_mps=(0.0, 0.5, -0.1),
                        quat_wxyz=(1.0, 0.0, 0.0, 0.0), ang_vel_flu_radps=(0.0, 0.0, 0.1),
                        motor_cmd=(0.5, 0.5, 0.5, 0.5), airspeed_mps=2.5, collided=False, alive=True)


def test_nested_message_round_trips():
    ws = WorldState(run_id="r", t_sim_s=1.5, step=375, wind_enu_mps=(2.5, 0.0, 0.0),
                    vehicles=[_vehicle(0), _vehicle(1)])
    assert codec.decode(WorldState, codec.encode(ws)) == ws


def test_defaults_fill_missing_optional_fields():
    raw = msgpack.packb({"run_id": "r", "request_id": "x", "t_wall_s": 1.0})
    cmd = codec.decode(EstopCommand, raw)
    assert cmd.uav_ids == [] and cmd.behaviour == "hover" and cmd.pause_physics is True


def _clock_dict(**over):
    d = {"run_id": "r", "t_sim_s": 1.0, "step": 250, "t_wall_s": 0.0, "rtf": 1.0, "mode": "realtime", "paused": False}
    d.update(over)
    return d


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1", "not msgpack"),
    (msgpack.packb([1, 2, 3]), "expected a map"),
    (msgpack.packb({k: v for k, v in _clock_dict().items() if k != "step"}), "Clock.step: missing field"),
    (msgpack.packb(_clock_dict(step="250")), "Clock.step: expected an integer"),
    (msgpack.packb(_clock_dict(step=True)), "Clock.step: expected an integer"),
    (msgpack.packb(_clock_dict(rtf=float("inf"))), "Clock.rtf: infinite"),
    (msgpack.packb(_clock_dict(paused=1)), "Clock.paused: expected a boolean"),
    (msgpack.packb(_clock_dict(mode=3)), "Clock.mode: expected a string"),
])
def test_malformed_payloads_are_rejected_with_the_field(payload, reason):
    with pytest.raises(codec.DecodeError, match=reason):
        codec.decode(Clock, payload)


def test_wrong_array_length_names_the_path():
    bad = codec._to_wire(_vehicle())
    bad["pos_enu_m"] = [1.0, 2.0]
    with pytest.raises(codec.DecodeError, match=r"VehicleState.pos_enu_m: expected an array of 3"):
        codec.decode(VehicleState, msgpack.packb(bad))
    ws = {"run_id": "r", "t_sim_s": 0.0, "step": 0, "wind_enu_mps": [0, 0, 0], "vehicles": [bad]}
    with pytest.raises(codec.DecodeError, match=r"WorldState.vehicles\[0\].pos_enu_m"):
        codec.decode(WorldState, msgpack.packb(ws))


def test_nan_is_allowed_as_not_set():
    out = codec.decode(Clock, msgpack.packb(_clock_dict(rtf=float("nan"))))
    assert math.isnan(out.rtf)


def test_oversized_payload_rejected():
    with pytest.raises(codec.DecodeError, match="exceeds"):
        codec.decode(Clock, b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1))


def test_rejects_counts_and_logs(caplog):
    rejects = codec.Rejects(logging.getLogger("t"))
    with caplog.at_level(logging.WARNING):
        assert rejects.decode(Clock, "k1", b"\xc1") is None
        assert rejects.decode(Clock, "k1", msgpack.packb({})) is None
        assert rejects.decode(Clock, "k2", codec.encode(Clock(**_clock_dict()))) is not None
    assert rejects.total == 2 and rejects.by_key == {"k1": 2}
    assert "rejected payload on k1" in caplog.text


def test_rejects_count_a_bounded_number_of_keys_by_name(caplog):
    """A wildcard subscriber can see any number of keys: past max_keys they share one counter."""
    rejects = codec.Rejects(logging.getLogger("t"), max_keys=3)
    with caplog.at_level(logging.WARNING):
        for i in range(10):
            rejects.reject(f"uav/{i}", "not a vehicle of this run")
        rejects.reject("uav/0", "bad CRC")
    assert rejects.total == 11
    assert rejects.by_key == {"uav/0": 2, "uav/1": 1, "uav/2": 1, codec.Rejects.OTHER_KEYS: 7}
    assert "rejected payload on uav/3 (1 so far)" in caplog.text  # the first overflow is logged, with its key


def test_a_reject_reason_quoting_a_huge_value_is_logged_cut_short(caplog):
    """A 100 kB run id in a payload: the reason names it, the log line does not carry all of it."""
    rejects = codec.Rejects(logging.getLogger("t"))
    with caplog.at_level(logging.WARNING):
        assert rejects.decode(Clock, "k", codec.encode(Clock(**{**_clock_dict(), "run_id": "r" * 100_000}))) is None
    (rec,) = caplog.records
    assert "run_id" in rec.getMessage() and len(rec.getMessage()) < 1000, len(rec.getMessage())
    assert "characters)" in rec.getMessage() and rejects.total == 1


@pytest.mark.parametrize("name", sorted(ALL_MESSAGES))
def test_every_message_has_a_json_schema(name):
    schema = codec.json_schema(ALL_MESSAGES[name])
    assert schema["title"] == name and schema["type"] == "object" and schema["properties"]


@pytest.mark.parametrize("over, reason", [
    ({"run_id": "a/b"}, "RunAnnounce: run_id"),
    ({"run_id": ""}, "RunAnnounce: run_id"),
    ({"state": "paused"}, "RunAnnounce: state 'paused'"),
])
def test_run_announce_with_bad_run_id_or_state_is_rejected(over, reason):
    from services.common.messages import RunAnnounce

    good = {"run_id": "r-1", "state": "running", "scenario_json": "{}", "t_wall_s": 0.0}
    assert codec.decode(RunAnnounce, msgpack.packb(good)).run_id == "r-1"
    with pytest.raises(codec.DecodeError, match=reason):
        codec.decode(RunAnnounce, msgpack.packb({**good, **over}))


def test_string_keyed_maps_round_trip_and_bad_ones_name_the_field():
    from services.common.messages import PhysicsStatus, VehicleLinkStatus

    st = PhysicsStatus(ok=True, state="running", run_id="r1", vehicles=[VehicleLinkStatus(0, True, 7)],
                       rejects_by_key={"skylane/@v1/r1/uav/7/sim/actuator": 2})
    assert codec.decode(PhysicsStatus, codec.encode(st)) == st
    wire = msgpack.unpackb(codec.encode(st), raw=False)
    with pytest.raises(codec.DecodeError, match=r"PhysicsStatus.rejects_by_key\['k'\]: expected an integer"):
        codec.decode(PhysicsStatus, msgpack.packb({**wire, "rejects_by_key": {"k": "two"}}))
    with pytest.raises(codec.DecodeError, match="not msgpack: ValueError: int is not allowed for map key"):
        codec.decode(PhysicsStatus, msgpack.packb({**wire, "rejects_by_key": {3: 1}}))  # strict_map_key
    with pytest.raises(codec.DecodeError, match="PhysicsStatus.rejects_by_key: expected a map"):
        codec.decode(PhysicsStatus, msgpack.packb({**wire, "rejects_by_key": [1]}))
    with pytest.raises(codec.DecodeError, match="PhysicsStatus: state: 'warp' is not one of"):
        codec.decode(PhysicsStatus, msgpack.packb({**wire, "state": "warp"}))
    assert codec.json_schema(PhysicsStatus)["properties"]["rejects_by_key"] == {
        "type": "object", "additionalProperties": {"type": "integer"}}


def test_recorder_status_roundtrips_and_rejects_a_bad_state_or_count():
    from services.common.messages import RecordedFile, RecorderStatus

    st = RecorderStatus(state="recording", queue_depth=3, queue_max=100, run_id="r1", file="out/r1.mcap.part",
                        totals={"written": 5}, channels={"skylane/@v1/r1/clock": {"received": 5, "written": 5}},
                        closed_files=[RecordedFile("r0", "out/r0.mcap")], subscribed_run="r1")
    assert codec.decode(RecorderStatus, codec.encode(st)) == st
    wire = msgpack.unpackb(codec.encode(st))
    with pytest.raises(codec.DecodeError, match="state 'paused'"):
        codec.decode(RecorderStatus, msgpack.packb({**wire, "state": "paused"}))
    with pytest.raises(codec.DecodeError, match=r"channels\['skylane/@v1/r1/clock'\]\['written'\]: expected an integer"):
        codec.decode(RecorderStatus, msgpack.packb({**wire, "channels": {"skylane/@v1/r1/clock": {"written": "5"}}}))


def _wire_of(msg):
    return msgpack.unpackb(codec.encode(msg), raw=False)


@pytest.mark.parametrize("name, over, reason", [
    ("WorldState", {"run_id": "a/b"}, "WorldState: run_id 'a/b'"),
    ("WorldState", {"vehicles": [{"uav_id": 2**64 - 1}]}, "WorldState: uav id 18446744073709551615"),
    ("WorldState", {"vehicles": [{"uav_id": -1}]}, "WorldState: uav id -1"),
    ("CollisionEvent", {"uav_id": 2**64 - 1}, "CollisionEvent: uav id 18446744073709551615"),
    ("CollisionEvent", {"run_id": "x" * 65}, "CollisionEvent: run_id 'xxx"),
    ("MissionProgress", {"uav_id": -2**63}, "MissionProgress: uav id -9223372036854775808"),
    ("MissionProgress", {"t_sim_s": math.nan}, "MissionProgress: t_sim_s nan is not a time"),
    ("MissionProgress", {"run_id": ""}, "MissionProgress: run_id ''"),
    ("EstopCommand", {"behaviour": "fly"}, "EstopCommand: behaviour 'fly' is not one of"),
    ("EstopCommand", {"uav_ids": [0, 10_000]}, "EstopCommand: uav id 10000"),
    ("EstopCommand", {"run_id": "x" * 65}, "EstopCommand: run_id 'xxx"),
])
def test_run_and_vehicle_ids_outside_the_keyspace_and_unknown_estop_behaviours_are_rejected(name, over, reason):
    """What the services act on names a run and vehicles as keys.py does: a collision of vehicle 2**64 - 1 is no
    collision to e-stop the run for, nor a vehicle to add to the run's metrics; an e-stop is a hover or a landing."""
    from services.common.messages import CollisionEvent, MissionProgress

    good = {"WorldState": WorldState(run_id="r", t_sim_s=1.5, step=375, wind_enu_mps=(2.5, 0.0, 0.0),
                                     vehicles=[_vehicle(0)]),
            "CollisionEvent": CollisionEvent("r", 1.5, 0, "building_3", (1.0, 2.0, 3.0)),
            "MissionProgress": MissionProgress("r", 1.5, 0, "enroute", 1, 2, False),
            "EstopCommand": EstopCommand("r", "req", 0.0, [0, 1], "land")}[name]
    cls = type(good)
    wire = _wire_of(good)
    assert codec.decode(cls, msgpack.packb(wire)) == good
    if "vehicles" in over:
        over = {"vehicles": [{**wire["vehicles"][0], **over["vehicles"][0]}]}
    with pytest.raises(codec.DecodeError, match=reason):
        codec.decode(cls, msgpack.packb({**wire, **over}))


@pytest.mark.parametrize("over, reason", [
    ({"t_sim_s": float("nan")}, "Clock: t_sim_s nan is not a time"),
    ({"t_sim_s": -1.0}, "Clock: t_sim_s -1.0 is not a time"),
    ({"run_id": "a/b"}, "Clock: run_id"),
])
def test_a_clock_with_no_sim_time_or_no_run_id_is_rejected(over, reason):
    with pytest.raises(codec.DecodeError, match=reason):
        codec.decode(Clock, msgpack.packb(_clock_dict(**over)))
    plain = {**_clock_dict(**over)}
    plain["t_sim_s"] = None if plain["t_sim_s"] != plain["t_sim_s"] else plain["t_sim_s"]  # NaN as None
    assert Clock.check_plain(plain) is not None  # the recorder's fast path: the same verdict
    assert Clock.check_plain(_clock_dict()) is None and Clock(**_clock_dict()).check() is None


def _autopilot_status(**over):
    from services.common.messages import AutopilotStatus

    return AutopilotStatus(**{"uav_id": 2, "run_id": "r1", "steps": 250, "sim_payloads": 251, "rejects_total": 3,
                              "rejects_by_key": {"skylane/@v1/r1/uav/2/sim/sensor": 2, "udp:offboard": 1},
                              "mode": "offboard", "armed": True, "failsafe": "", "t_sim_s": 1.0,
                              "link_counts": {"hil_sensor": 250, "bad_frames": 2}, "udp_send_errors": 0, **over})


def _policy_status(**over):
    from services.common.messages import MissionProgress, PolicyStatus

    return PolicyStatus(**{"run_id": "r1", "rejects_total": 1, "rejects_by_key": {"skylane/@v1/@ctl/run": 1},
                           "progress": [MissionProgress("r1", 2.5, 0, "enroute", 1, 3, False, "to waypoint 1")],
                           "counters": {"frames_in": 10, "setpoints_out": 4}, "runs_finished": {"r0": True}, **over})


def test_the_autopilot_and_policy_status_replies_round_trip_and_are_registered():
    from services.common.messages import AutopilotStatus, PolicyStatus

    for msg in (_autopilot_status(), _policy_status(), _policy_status(run_id="", progress=[], counters={})):
        cls = type(msg)
        assert ALL_MESSAGES[cls.__name__] is cls
        assert codec.decode(cls, codec.encode(msg)) == msg
    # the defaults fill what an older reply leaves out
    minimal = {"uav_id": 0, "run_id": "default", "steps": 0, "sim_payloads": 0, "rejects_total": 0,
               "rejects_by_key": {}, "mode": "disarmed", "armed": False}
    st = codec.decode(AutopilotStatus, msgpack.packb(minimal))
    assert (st.failsafe, st.t_sim_s, st.link_counts, st.udp_send_errors) == ("", 0.0, {}, 0)
    st = codec.decode(PolicyStatus, msgpack.packb({"run_id": "", "rejects_total": 0, "rejects_by_key": {}}))
    assert (st.progress, st.counters, st.runs_finished) == ([], {}, {})


def test_the_autopilot_modes_are_the_commanders_states():
    from services.autopilot.commander import State
    from services.common.messages import AUTOPILOT_MODES

    assert set(AUTOPILOT_MODES) == {s.value for s in State}


@pytest.mark.parametrize("over, reason", [
    ({"mode": "flying"}, "mode 'flying' is not one of"),
    ({"uav_id": 10_000}, "uav id 10000"),
    ({"uav_id": -1}, "uav id -1"),
    ({"run_id": "a/b"}, "run_id 'a/b'"),
    ({"run_id": ""}, "run_id ''"),
    ({"steps": -1}, "must be counts >= 0"),
    ({"link_counts": {"hil_sensor": -5}}, "must be counts >= 0"),
    ({"rejects_total": -1}, "rejects_total and rejects_by_key must be counts"),
    ({"rejects_by_key": {"k": -1}}, "rejects_total and rejects_by_key must be counts"),
    ({"t_sim_s": -1.0}, "t_sim_s -1.0 is not a time"),
    ({"t_sim_s": math.nan}, "t_sim_s nan is not a time"),
    ({"armed": 1}, "armed: expected a boolean"),
    ({"rejects_by_key": {"k": "1"}}, r"rejects_by_key\['k'\]: expected an integer"),
])
def test_a_malformed_autopilot_status_is_rejected_with_the_reason(over, reason):
    from services.common.messages import AutopilotStatus

    with pytest.raises(codec.DecodeError, match=reason):
        codec.decode(AutopilotStatus, msgpack.packb({**_wire_of(_autopilot_status()), **over}))


@pytest.mark.parametrize("over, reason", [
    ({"run_id": "a/b"}, "run_id 'a/b'"),
    ({"rejects_total": -1}, "rejects_total and rejects_by_key must be counts"),
    ({"rejects_by_key": {"k": -2}}, "rejects_total and rejects_by_key must be counts"),
    ({"counters": {"frames_in": -1}}, "counters must be counts"),
    ({"progress": [{"run_id": "r1", "t_sim_s": 1.0, "uav_id": 10_000, "phase": "idle", "waypoint_index": 0,
                    "waypoint_count": 1, "success": False}]}, "uav id 10000"),
    ({"runs_finished": {"r0": "yes"}}, r"runs_finished\['r0'\]: expected a boolean"),
    ({"rejects_by_key": [1]}, "rejects_by_key: expected a map"),
])
def test_a_malformed_policy_status_is_rejected_with_the_reason(over, reason):
    from services.common.messages import PolicyStatus

    with pytest.raises(codec.DecodeError, match=reason):
        codec.decode(PolicyStatus, msgpack.packb({**_wire_of(_policy_status()), **over}))


def test_rejects_snapshot_is_the_total_and_a_copy_of_the_counts_by_key():
    r = codec.Rejects(logging.getLogger("test"))
    r.reject("a", "x")
    r.reject("a", "x")
    r.reject("b", "y")
    total, by_key = r.snapshot()
    assert (total, by_key) == (3, {"a": 2, "b": 1})
    r.reject("b", "y")
    assert by_key == {"a": 2, "b": 1} and r.snapshot() == (4, {"a": 2, "b": 2})  # a copy

"""The lockstep fast path: struct-packed frames equal pymavlink's, the reply goes out before telemetry."""

from __future__ import annotations

import math
import threading

import pytest

from services.autopilot import fastmav
from services.autopilot.adapter import AutopilotAdapter, AutopilotSettings
from services.autopilot.core import Autopilot
from services.autopilot.mavlink_iface import MavlinkInterface
from services.common import mavlink as mavdefs
from services.common.mavlink import MavEndpoint, mavlink
from tests.autopilot.sim6dof import Quad

NAN = float("nan")


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _f32(v: float) -> float:
    import struct
    return struct.unpack("<f", struct.pack("<f", v))[0]


ATTITUDE_CASES = [
    (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # all zero: the payload truncates to one byte
    (123_456, 0.1, -0.2, 3.1, 0.0, 0.0, 0.0),  # trailing zero rates truncated
    (0xFFFFFFFF, -3.14159, 1.5, -0.7, 12.5, -7.25, 1e-7),
    (42, NAN, 0.5, -0.5, NAN, 0.0, -0.0),
]
LOCAL_CASES = [
    (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    (10, 5.25, -3.5, -10.0, 0.0, 0.0, 0.0),
    (99_999, -1234.5, 987.25, 0.001, -12.0, 1.5, -0.25),
]
GLOBAL_CASES = [
    (0, 0, 0, 0, 0, 0, 0, 0, 0),
    (1000, 473_977_418, 85_455_939, 488_000, 10_000, 0, 0, 0, 0),
    (5, -335_000_000, -1_799_999_999, -1000, -500, -32767, 32767, -150, 35_999),
    (7, 1, -1, 2, -2, 3, -3, 4, 65535),
]


@pytest.mark.parametrize("name, make, cases", [
    ("attitude", mavlink.MAVLink_attitude_message, ATTITUDE_CASES),
    ("local_position_ned", mavlink.MAVLink_local_position_ned_message, LOCAL_CASES),
    ("global_position_int", mavlink.MAVLink_global_position_int_message, GLOBAL_CASES),
])
def test_given_fast_telemetry_packer_when_parsed_by_pymavlink_then_same_fields_and_bytes(name, make, cases):
    ref = MavEndpoint(7)  # pymavlink's packer
    fast_ep = MavEndpoint(7)
    fast = fastmav.TelemetryPacker(fast_ep.mav)
    rx = MavEndpoint(255, 190)
    for k, args in enumerate(cases * 2):
        frame = getattr(fast, name)(*args)
        assert frame == ref.pack(make(*args))
        (m,) = rx.parse(frame)
        assert rx.bad_frames == 0
        assert m.get_srcSystem() == 7 and m.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
        assert m.get_seq() == k % 256 and fast_ep.mav.seq == (k + 1) % 256
        fields = m.get_fieldnames()
        assert len(fields) == len(args)
        for field, v in zip(fields, args):
            got = getattr(m, field)
            want = _f32(v) if isinstance(v, float) else v
            assert _same(got, want), (name, field, got, want)


def test_given_fast_telemetry_packer_when_sequence_wraps_then_it_shares_pymavlink_numbering():
    ep = MavEndpoint(3)
    fast = fastmav.TelemetryPacker(ep.mav)
    rx = MavEndpoint(255, 190)
    seqs = []
    for k in range(300):
        frame = fast.attitude(k, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6) if k % 2 else ep.pack(
            mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
        (m,) = rx.parse(frame)
        seqs.append(m.get_seq())
    assert seqs == [k % 256 for k in range(300)]


def test_given_signing_link_when_fast_packer_used_then_pymavlink_packs_it():
    ep = MavEndpoint(3)
    ep.mav.signing.sign_outgoing = True
    ep.mav.signing.secret_key = bytes(32)
    ep.mav.signing.link_id = 0
    ep.mav.signing.timestamp = 1
    frame = fastmav.TelemetryPacker(ep.mav).attitude(1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED and ep.mav.seq == 1


def test_given_a_received_payload_when_forwarded_then_pymavlinks_frame_as_this_system_signed_or_not():
    """TelemetryPacker.forward re-frames a payload from the simulator (OBSTACLE_DISTANCE) as this system:
    byte for byte what pymavlink packs, the sequence shared with the other streams; signed on a signing link."""
    from services.physics.hil import HilPacker

    src = HilPacker(1, 0).obstacles(123_456, [5.0, float("inf")] * 8, 30.0)
    payload = src[10:-2]
    msg = MavEndpoint(0, 0).parse(src)[0]
    ep, ref = MavEndpoint(3), MavEndpoint(3)
    fast = fastmav.TelemetryPacker(ep.mav)
    for _ in range(3):
        assert fast.forward(mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, payload, msg.crc_extra) == ref.pack(msg)
    assert ep.mav.seq == 3
    sig = MavEndpoint(3)
    sig.mav.signing.sign_outgoing = True
    sig.mav.signing.secret_key = bytes(32)
    sig.mav.signing.link_id = 0
    sig.mav.signing.timestamp = 1
    frame = fastmav.TelemetryPacker(sig.mav).forward(mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, payload, msg.crc_extra)
    assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED and sig.mav.seq == 1
    rx = MavEndpoint(255, 190)
    (m,) = rx.parse(frame)
    assert m.get_type() == "OBSTACLE_DISTANCE" and list(m.distances) == list(msg.distances)


def test_given_motor_packer_when_compared_with_generic_packer_then_same_frames_and_fields():
    a, b = fastmav.FramePacker(9), fastmav.FramePacker(9)
    rx = MavEndpoint(255, 190)
    for k, (m, mode) in enumerate([((0.0, 0.0, 0.0, 0.0), 1), ((0.05,) * 4, 129), ((1.0, 0.0, 0.5, 0.25), 129),
                                   ((0.123456, 0.9, 0.0, 1.0), 1)] * 70):
        fast = b.motors(1_000_000 + 4000 * k, *m, mode)
        assert fast == a.hil_actuator_controls(1_000_000 + 4000 * k, m + (0.0,) * 12, mode, 1)
        (msg,) = rx.parse(fast)
        assert rx.bad_frames == 0 and msg.get_seq() == k % 256
        assert msg.time_usec == 1_000_000 + 4000 * k and msg.mode == mode and msg.flags == 1
        assert list(msg.controls) == [_f32(v) for v in m] + [0.0] * 12


def test_given_split_sim_step_when_flown_then_identical_to_handle_sim():
    """sim_reply + sim_after (the adapter's order) produce the same replies, telemetry and diagnostics
    as handle_sim in one go, through take-off and hold on the closed-loop model."""
    gcs = MavEndpoint(255, 190)
    rigs = []
    for _ in range(2):
        ap = Autopilot()
        rigs.append((ap, MavlinkInterface(ap, 0), Quad(noise=1.0, seed=5), MavEndpoint(0, 0)))
    outs = [[], []]
    t = 1_000_000
    for k in range(250 * 9):
        if k == 1000:
            for _ap, mi, _q, _ep in rigs:
                mi.handle_mavlink(gcs.pack(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
                mi.handle_mavlink(gcs.pack(mavlink.MAVLink_command_long_message(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, NAN)))
        for i, (ap, mi, quad, ep) in enumerate(rigs):
            d = quad.hil_payload(ep, t, k)
            if i == 0:
                rep, tele, err = mi.handle_sim(d)
            else:
                rep, err = mi.sim_reply(d)
                tele = mi.sim_after()
            assert err is None and len(rep) == 1
            outs[i].append((rep, tele))
            (m,) = ep.parse(rep[0])
            quad.step(m.controls[:4], 0.004)
        t += 4000
    assert outs[0] == outs[1]
    assert rigs[0][1].counts == rigs[1][1].counts and rigs[1][1].counts["hil_sensor"] == 250 * 9
    assert rigs[0][1].truth.summary() == rigs[1][1].truth.summary()
    assert rigs[1][1].truth.n > 100
    assert rigs[1][0].cmd.state.value == "hold" and rigs[1][0].est.pos[2] < -2.0  # it flew


def test_given_sim_reply_when_called_then_telemetry_waits_for_sim_after():
    ap = Autopilot()
    mi = MavlinkInterface(ap, 0)
    ep = MavEndpoint(0, 0)
    m = mavdefs.WORLD_MAG_NED_GAUSS
    d = ep.pack(mavlink.MAVLink_hil_sensor_message(1_000_000, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, *m, 955.0, 0.0, 500.0,
                                                   15.0, 0x1FFF, 0))
    rep, err = mi.sim_reply(d)
    assert err is None and len(rep) == 1
    assert mi.counts["hil_sensor"] == 0  # counted after the reply
    tele = mi.sim_after()
    assert mi.counts["hil_sensor"] == 1 and mi.counts["sim_payloads"] == 1
    kinds = [x.get_type() for x in MavEndpoint(255, 190).parse(b"".join(tele))]
    assert "HEARTBEAT" in kinds and "ATTITUDE" in kinds
    assert mi.sim_after() == []  # nothing new
    rep, err = mi.sim_reply(b"\xfdgarbage")
    assert rep == [] and err and mi.counts["bad_frames"] == 1


class _Sample:
    def __init__(self, data: bytes, key: str = "test/uav/0/sim/sensor"):
        self.payload = self
        self._data = data
        self.key_expr = key

    def to_bytes(self) -> bytes:
        return self._data


class _Pub:
    def __init__(self, name: str, log: list, probe=None):
        self.name, self.log, self.probe = name, log, probe

    def put(self, data: bytes) -> None:
        self.log.append((self.name, bytes(data), self.probe() if self.probe else None))


def _offline_adapter(probe: bool = False) -> tuple[AutopilotAdapter, list]:
    """An adapter with no Zenoh session whose two publishers append (name, ...) to the returned log;
    ``probe``: the actuator put also records (HIL_SENSORs counted, steps) at that moment."""
    adapter = AutopilotAdapter(None, AutopilotSettings(vehicle_id=0, udp=False))
    log: list = []
    adapter._act_pub = _Pub("actuator", log, probe=(lambda: (adapter.iface.counts["hil_sensor"], adapter.steps))
                            if probe else None)
    adapter._out_pub = _Pub("mavlink_out", log)
    return adapter, log


def test_given_adapter_when_sensor_arrives_then_reply_is_put_before_telemetry_and_counters():
    adapter, log = _offline_adapter(probe=True)
    ep = MavEndpoint(0, 0)
    m = mavdefs.WORLD_MAG_NED_GAUSS
    for k in range(3):
        adapter._on_sensor(_Sample(ep.pack(mavlink.MAVLink_hil_sensor_message(
            1_000_000 + 4000 * k, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, *m, 955.0, 0.0, 500.0, 15.0, 0x1FFF, 0))))
    assert [x[0] for x in log[:2]] == ["actuator", "mavlink_out"]  # reply first, then the telemetry
    acts = [x for x in log if x[0] == "actuator"]
    assert [x[2] for x in acts] == [(0, 0), (1, 1), (2, 2)]  # counters move only after the put
    rx = MavEndpoint(255, 190)
    assert [msg.time_usec for x in acts for msg in rx.parse(x[1])] == [1_000_000, 1_004_000, 1_008_000]
    assert adapter.steps == 3 and adapter.iface.counts["hil_sensor"] == 3
    # a bad payload: rejected, nothing put
    n = len(log)
    adapter._on_sensor(_Sample(b"\xfdnot mavlink"))
    assert len(log) == n and adapter.rejects.total == 1


def test_given_adapter_when_no_sim_payload_since_last_housekeeping_then_wall_clock_heartbeat():
    adapter, log = _offline_adapter()
    rx = MavEndpoint(255, 190)

    def heartbeats() -> int:
        n = sum(1 for x in log if x[0] == "mavlink_out" for msg in rx.parse(x[1]) if msg.get_type() == "HEARTBEAT")
        log.clear()
        return n

    adapter.housekeeping()  # nothing ever arrived: paused
    assert heartbeats() == 1
    m = mavdefs.WORLD_MAG_NED_GAUSS
    adapter._on_sensor(_Sample(MavEndpoint(0, 0).pack(mavlink.MAVLink_hil_sensor_message(
        1_000_000, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, *m, 955.0, 0.0, 500.0, 15.0, 0x1FFF, 0))))
    assert heartbeats() == 1  # the sim's own (first telemetry)
    adapter.housekeeping()  # a payload since the last call: running, no extra heartbeat
    assert heartbeats() == 0
    adapter.housekeeping()  # none since: paused again
    assert heartbeats() == 1


def test_given_adapter_lock_when_held_by_a_client_then_sensor_waits_for_it():
    """Every link feeds the core under one lock: a sensor callback cannot step while a command is applied."""
    adapter, log = _offline_adapter()
    m = mavdefs.WORLD_MAG_NED_GAUSS
    sample = _Sample(MavEndpoint(0, 0).pack(mavlink.MAVLink_hil_sensor_message(
        1_000_000, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, *m, 955.0, 0.0, 500.0, 15.0, 0x1FFF, 0)))
    with adapter.lock:
        th = threading.Thread(target=adapter._on_sensor, args=(sample,))
        th.start()
        th.join(0.2)
        assert th.is_alive() and log == []
    th.join(5.0)
    assert not th.is_alive() and log[0][0] == "actuator"


def test_given_sim_payloads_when_split_fast_then_same_as_split_frames_including_errors():
    ep = MavEndpoint(0, 0)
    m = mavdefs.WORLD_MAG_NED_GAUSS
    sensor = ep.pack(mavlink.MAVLink_hil_sensor_message(5, 0.1, 0.0, -9.8, 0.0, 0.0, 0.0, *m, 955.0, 0.0, 500.0, 15.0,
                                                        0x1FFF, 0))
    gps = ep.pack(mavlink.MAVLink_hil_gps_message(5, 3, 473_977_418, 85_455_939, 488_000, 80, 65535, 0, 1, 2, 3,
                                                  65535, 12))
    bad_crc = sensor[:-1] + bytes(((sensor[-1] + 1) & 0xFF,))
    unknown = bytearray(sensor)
    unknown[7:10] = (0xFE, 0xFE, 0x00)
    cases = [sensor, gps, sensor + gps, gps + sensor, sensor[:-3], bad_crc, bytes(unknown), b"\x00" + sensor,
             sensor + b"\xfd", b"", b"\xfd\x01"]
    for data in cases:
        try:
            want = [(f[0], f[3]) for f in fastmav.split_frames(data)]
        except fastmav.FrameError as exc:
            with pytest.raises(fastmav.FrameError) as got:
                fastmav.split_payloads(data)
            assert str(got.value) == str(exc)
        else:
            assert fastmav.split_payloads(data) == want
    assert fastmav.split_payloads(sensor)[0][0] == mavlink.MAVLINK_MSG_ID_HIL_SENSOR


def test_given_vehicle_reset_between_reply_and_telemetry_when_sensor_handled_then_stale_telemetry_dropped():
    adapter, log = _offline_adapter()
    old = adapter.iface
    sim_reply = old.sim_reply

    def reply_then_reset(data):
        out = sim_reply(data)
        adapter.iface = MavlinkInterface(adapter.ap, 0)  # as apply_announce does, once the lock is free
        return out

    old.sim_reply = reply_then_reset
    m = mavdefs.WORLD_MAG_NED_GAUSS
    adapter._on_sensor(_Sample(MavEndpoint(0, 0).pack(mavlink.MAVLink_hil_sensor_message(
        1_000_000, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, *m, 955.0, 0.0, 500.0, 15.0, 0x1FFF, 0))))
    assert [x[0] for x in log] == ["actuator"] and adapter.steps == 1
    assert adapter.iface.counts["hil_sensor"] == 0


def test_given_adapter_when_an_estop_names_another_run_then_rejected_and_nothing_happens():
    from services.common import codec, keys
    from services.common.messages import EstopCommand

    adapter, log = _offline_adapter()
    adapter.run = "r1"
    adapter._ack_pub = _Pub("ack", log)
    key = keys.run_key("r1", "safety_estop")
    adapter._on_estop(_Sample(codec.encode(EstopCommand(run_id="other", request_id="x", t_wall_s=0.0)), key))
    assert log == [] and adapter.rejects.by_key == {key: 1}
    adapter._on_estop(_Sample(codec.encode(EstopCommand(run_id="r1", request_id="y", t_wall_s=0.0)), key))
    assert [x[0] for x in log][:1] == ["ack"] and adapter.rejects.total == 1

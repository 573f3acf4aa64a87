"""HIL MAVLink: byte-identical to pymavlink, units and fields_updated bits, actuator parsing and rejection."""

import math

import pytest

from services.common import vehicle
from services.common.mavlink import MavEndpoint, mavlink as ml
from services.physics import hil, sensors, world as w
from services.physics.core import CoreConfig, PhysicsCore


@pytest.fixture(scope="module")
def drone():
    c = PhysicsCore(w.generate(), [(-1.0, 5.0, 10.0)], CoreConfig())
    d = c.drones[0]
    d.motor[:] = [0.5] * 4
    for _ in range(26):
        c.set_motor_commands(0, [0.5] * 4)
        c.step()
    yield c, d
    c.close()


def _parse(data):
    return MavEndpoint(1).parse(data)


def test_sensor_frame_is_what_pymavlink_packs(drone):
    c, d = drone
    pk = hil.HilPacker(3, 1)
    mine = pk.sensor(c.time_usec, d)
    ref = ml.MAVLink(None, srcSystem=3, srcComponent=1)
    p, palt, temp = d.baro
    bits = hil.FIELDS_ACCEL | hil.FIELDS_GYRO | (hil.FIELDS_MAG | hil.FIELDS_BARO if d.updated & 2 else 0)
    theirs = ml.MAVLink_hil_sensor_message(c.time_usec, *d.imu, *d.mag, p, 0.0, palt, temp, bits, 0).pack(ref)
    assert mine == theirs


def test_sensor_fields_and_units(drone):
    c, d = drone
    pk = hil.HilPacker(1, 1)
    (m,) = _parse(pk.sensor(c.time_usec, d))
    assert m.get_type() == "HIL_SENSOR" and m.time_usec == c.time_usec == c.step_count * 4000
    assert m.fields_updated & 0x3F == 0x3F
    assert (m.fields_updated & hil.FIELDS_BARO == hil.FIELDS_BARO) == bool(d.updated & 2)
    assert 900 < m.abs_pressure < 1000 and 490 < m.pressure_alt < 510 and 0 < m.temperature < 20
    assert 0.3 < math.sqrt(m.xmag ** 2 + m.ymag ** 2 + m.zmag ** 2) < 0.6
    assert m.zacc < -5  # thrust up: FRD z negative


def test_baro_mag_bits_only_when_updated(drone):
    c, d = drone
    pk = hil.HilPacker(1, 1)
    seen = set()
    for _ in range(10):
        c.step()
        (m,) = _parse(pk.sensor(c.time_usec, d))
        seen.add(m.fields_updated)
    assert seen == {0x3F, 0x3F | hil.FIELDS_MAG | hil.FIELDS_BARO}


def test_gps_and_state_units(drone):
    c, d = drone
    pk = hil.HilPacker(1, 1)
    (g,) = _parse(pk.gps(c.time_usec, d))
    assert g.fix_type == 3 and g.satellites_visible >= 6
    lat, lon, alt, vn, ve, vd = d.gps
    assert g.lat == round(lat * 1e7) and g.lon == round(lon * 1e7) and g.alt == round(alt * 1000)
    assert g.vn == round(vn * 100) and g.vd == round(vd * 100)
    # the accuracy is the spread of the whole error model (white noise and the wandering bias), in cm
    n = d.suite.noise
    assert g.eph == round(100 * math.hypot(n.gps_xy_m, n.gps_bias_xy_m)) == 30
    assert g.epv == round(100 * math.hypot(n.gps_z_m, n.gps_bias_z_m)) == 50
    biased = sensors.SensorSuite(0, 0, sensors.NoiseParams(gps_bias_xy_m=1.0, gps_bias_z_m=2.0))
    assert (biased.gps_eph_cm, biased.gps_epv_cm) == (104, 206)
    (s,) = _parse(pk.state(c.time_usec, d, 47.0, 8.0, 500.0))
    assert s.lat == 470000000 and s.alt == 500000
    q = s.attitude_quaternion
    assert sum(x * x for x in q) == pytest.approx(1.0, abs=1e-6)
    assert q[0] == pytest.approx(1.0, abs=1e-3)  # level and facing north: identity FRD->NED
    assert s.vz == round(-d.vel[2] * 100)
    assert s.zacc == pytest.approx(d.imu[2] * 1000 / 9.80665, abs=1)


def test_obstacle_distance(drone):
    c, d = drone
    pk = hil.HilPacker(1, 1)
    (o,) = _parse(pk.obstacles(c.time_usec, [5.0, math.inf] + [10.0] * 14, 30.0))
    assert o.distances[0] == 500 and o.distances[1] == 3001 and o.distances[16] == 65535
    assert o.increment_f == 22.5 and o.frame == ml.MAV_FRAME_BODY_FRD and o.max_distance == 3000


def test_actuator_roundtrip_and_defaults():
    pk = hil.HilPacker(2, 1)
    parser = hil.ActuatorParser()
    cmd, err = parser.parse(hil.pack_actuator(pk, 123_456, [0.1, 0.2, 0.3, 0.4]))
    assert err is None and cmd.time_usec == 123_456 and cmd.armed and cmd.lockstep
    assert cmd.motors == pytest.approx((0.1, 0.2, 0.3, 0.4), abs=1e-6)
    # pymavlink-packed (e.g. the autopilot's) frames parse too, zero-truncated payloads included
    mav = ml.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = ml.MAVLink_hil_actuator_controls_message(8000, [0.0] * 16, 0, 0)
    cmd, err = parser.parse(msg.pack(mav))
    assert err is None and cmd.motors == (0.0,) * 4 and not cmd.armed and not cmd.lockstep
    # disarmed: motors forced to 0; out of range clamped
    cmd, _ = parser.parse(hil.pack_actuator(pk, 1, [0.5] * 4, armed=False))
    assert cmd.motors == (0.0,) * 4
    cmd, _ = parser.parse(hil.pack_actuator(pk, 1, [1.5, -1, 0.5, 0.5]))
    assert cmd.motors[:2] == (1.0, 0.0)


@pytest.mark.parametrize("payload,reason", [
    (b"", "no HIL_ACTUATOR"), (b"garbage" * 5, "no HIL_ACTUATOR"), (b"\xfd\x05", "no HIL_ACTUATOR"),
])
def test_malformed_actuator_payloads_are_reasons_not_exceptions(payload, reason):
    cmd, err = hil.ActuatorParser().parse(payload)
    assert cmd is None and reason in err


def test_several_replies_in_one_payload_the_last_counts():
    """An autopilot answering a batch of sensor frames puts its replies in one payload."""
    pk = hil.HilPacker(2, 1)
    parser = hil.ActuatorParser()
    two = hil.pack_actuator(pk, 4000, [0.25] * 4) + hil.pack_actuator(pk, 8000, [0.5] * 4)
    cmd, err = parser.parse(two)
    assert err is None and cmd.time_usec == 8000 and cmd.motors == (0.5,) * 4
    mav = ml.MAVLink(None, srcSystem=1, srcComponent=1)  # zero-truncated pymavlink frames too
    trunc = b"".join(ml.MAVLink_hil_actuator_controls_message(t, [0.0] * 16, 0, 1).pack(mav) for t in (4000, 8000))
    cmd, err = parser.parse(trunc)
    assert err is None and cmd.time_usec == 8000 and not cmd.armed
    bad = bytearray(two)
    bad[10] ^= 0xFF  # the first frame's payload
    assert parser.parse(bytes(bad)) == (None, "bad CRC")


def test_bad_crc_and_wrong_message_rejected():
    pk = hil.HilPacker(2, 1)
    good = bytearray(hil.pack_actuator(pk, 1, [0.5] * 4))
    good[-1] ^= 0xFF
    cmd, err = hil.ActuatorParser().parse(bytes(good))
    assert cmd is None and "CRC" in err
    hb = ml.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(ml.MAVLink(None, 1, 1))
    cmd, err = hil.ActuatorParser().parse(hb)
    assert cmd is None and "HEARTBEAT" in err
    nan = hil.pack_actuator(pk, 1, [float("nan")] * 4)
    cmd, err = hil.ActuatorParser().parse(nan)
    assert cmd is None and "NaN" in err


def test_hover_command_order_is_px4s():
    # the autopilot's mixer and physics agree through vehicle.allocation_matrix(); motor 1 is front-right
    assert vehicle.ROTORS[0][0] > 0 and vehicle.ROTORS[0][1] > 0


def _act_payload(time_usec, motors, mode=hil.ARMED):
    return ml.MAVLink_hil_actuator_controls_message.unpacker.pack(time_usec, hil.FLAG_LOCKSTEP, *motors,
                                                                   *([0.0] * 12), mode)


@pytest.mark.parametrize("extra", [b"\x07", bytes(range(1, 40))], ids=["1 byte more", "39 bytes more"])
def test_a_longer_payload_of_a_newer_dialect_is_read_up_to_the_known_fields(extra):
    """MAVLink 2: a receiver ignores payload bytes past the fields it knows (extensions), as pymavlink does."""
    act = ml.MAVLink_hil_actuator_controls_message
    frame = hil.HilPacker(2, 1).frame(act.id, act.crc_extra, _act_payload(4000, [0.25, 0.5, 0.75, 1.0]) + extra)
    assert frame[1] == 81 + len(extra)
    (ref,) = _parse(frame)
    cmd, err = hil.ActuatorParser().parse(frame)
    assert err is None and cmd.time_usec == ref.time_usec == 4000 and cmd.armed and cmd.lockstep
    assert cmd.motors == tuple(ref.controls[:4]) == (0.25, 0.5, 0.75, 1.0)


def test_parse_never_raises_an_unexpected_error_becomes_a_reason(monkeypatch):
    def boom(*_args):
        raise RuntimeError("unforeseen")

    monkeypatch.setattr(hil, "_command", boom)
    cmd, err = hil.ActuatorParser().parse(hil.pack_actuator(hil.HilPacker(1), 4000, (0.5,) * 4))
    assert cmd is None and "RuntimeError: unforeseen" in err


def test_each_payload_is_parsed_on_its_own_a_truncated_one_spoils_nothing():
    """The slow path (here MAVLink 1 framing) keeps no bytes of one payload for the next."""
    m1 = ml.MAVLink(None, 1, 1)
    v1 = ml.MAVLink_hil_actuator_controls_message(8000, [0.75] * 4 + [0.0] * 12, hil.ARMED, 1).pack(
        m1, force_mavlink1=True)
    parser = hil.ActuatorParser()
    cmd, err = parser.parse(hil.pack_actuator(hil.HilPacker(1), 4000, (0.5,) * 4)[:40])
    assert cmd is None and "no HIL_ACTUATOR_CONTROLS" in err
    cmd, err = parser.parse(v1[:20])
    assert cmd is None
    cmd, err = parser.parse(v1)
    assert err is None and cmd.time_usec == 8000 and cmd.motors == (0.75,) * 4


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e30])
def test_gps_and_state_of_a_state_gone_bad_pack_clamped_not_raise(drone, bad):
    """Defence in depth: integer fields of a NaN or infinite state are clamped (NaN: 0), never an exception."""
    import copy

    _c, d = drone
    sick = copy.copy(d)
    sick.pos = sick.vel = (bad,) * 3
    sick.gps = (bad,) * 6
    pk = hil.HilPacker(1, 1)
    (g,) = _parse(pk.gps(1, sick))
    (s,) = _parse(pk.state(1, sick, bad, bad, bad))
    if bad != bad:
        assert (g.lat, g.lon, g.alt, g.vn) == (0, 0, 0, 0) and (s.lat, s.lon, s.alt) == (0, 0, 0)
    else:
        sign = 1 if bad > 0 else -1
        assert (g.lat, g.lon) == (sign * 900_000_000, sign * 1_800_000_000) and (s.lat, s.lon) == (g.lat, g.lon)
        assert g.alt == s.alt == (2 ** 31 - 1 if bad > 0 else -(2 ** 31))


def test_a_vehicle_above_the_baro_model_top_still_gets_its_frames():
    """At 50 km AMSL the ISA formula's base is negative: its power was a complex number, and packing
    HIL_SENSOR raised struct.error (in a lockstep callback: the physics server stopped for every vehicle)."""
    import pybullet as pb

    from services.physics import sensors

    c = PhysicsCore(w.generate(), [(0.0, 0.0, 0.0)], CoreConfig())
    try:
        d = c.drones[0]
        pb.resetBasePositionAndOrientation(d.body, (0, 0, 50_000.0), d.quat, physicsClientId=c.cid)
        for _ in range(c.config.rate_hz // c.config.baro_mag_hz):
            c.step()
        assert d.updated & 2 and all(isinstance(v, float) for v in d.baro)
        (m,) = _parse(hil.HilPacker(1, 1).sensor(c.time_usec, d))
        assert m.abs_pressure == pytest.approx(0.0, abs=0.1) and m.pressure_alt > 44_000
    finally:
        c.close()
    assert sensors.pressure_hpa(sensors.BARO_TOP_M + 1.0) == 0.0
    assert sensors.pressure_altitude_m(-0.01) == pytest.approx(sensors.BARO_TOP_M)
    assert math.isnan(sensors.pressure_hpa(math.nan))


@pytest.mark.parametrize("bad", [1e39, -1e300, math.inf, math.nan])
def test_sensor_and_state_floats_beyond_float32_pack_as_inf_not_raise(drone, bad):
    """A finite double beyond float32's range raised OverflowError in struct.pack('f')."""
    import copy

    _c, d = drone
    sick = copy.copy(d)
    sick.imu, sick.mag, sick.ang_vel_world, sick.vel = (bad,) * 6, (bad,) * 3, (bad,) * 3, (bad,) * 3
    pk = hil.HilPacker(1, 1)
    (m,) = _parse(pk.sensor(1, sick))
    (s,) = _parse(pk.state(1, sick, 0.0, 0.0, 0.0))
    if bad == bad:
        assert m.xacc == math.copysign(math.inf, bad) and m.xmag == math.copysign(math.inf, bad)
    else:
        assert math.isnan(m.xacc)
    assert s.get_type() == "HIL_STATE_QUATERNION"


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_gps_of_an_infinite_position_is_nan_not_a_math_domain_error(bad):
    from services.physics import sensors

    s = sensors.SensorSuite(0, 0)
    lat, lon, *_ = s.gps((bad, bad, bad), (bad, bad, bad))  # raised ValueError: math domain error
    assert math.isnan(lat) and math.isnan(lon)

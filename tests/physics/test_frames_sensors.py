"""Frame conversions (ENU/FLU <-> NED/FRD) and the sensor models."""

import dataclasses
import math

import pytest

from services.common import mavlink as mav
from services.common.vehicle import GRAVITY_MPS2
from services.physics import frames, sensors


def _xyzw(roll, pitch, yaw):
    """pybullet quaternion (FLU->ENU) of ZYX Euler angles in the ENU/FLU convention."""
    w, x, y, z = frames.quat_wxyz_from_euler(roll, pitch, yaw)
    return (x, y, z, w)


def _ned_euler(q_xyzw):
    return frames.euler_from_quat_wxyz(frames.quat_ned_frd(q_xyzw))


def test_vector_conversions():
    assert frames.enu_to_ned((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert frames.ned_to_enu(frames.enu_to_ned((1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)
    assert frames.flu_to_frd((1.0, 2.0, 3.0)) == (1.0, -2.0, -3.0)


@pytest.mark.parametrize("yaw_enu,yaw_ned", [(math.pi / 2, 0.0), (0.0, math.pi / 2), (math.pi, -math.pi / 2),
                                             (-math.pi / 2, math.pi)])
def test_yaw_enu_to_ned(yaw_enu, yaw_ned):
    r, p, y = _ned_euler(_xyzw(0, 0, yaw_enu))
    assert r == pytest.approx(0, abs=1e-9) and p == pytest.approx(0, abs=1e-9)
    assert math.cos(y - yaw_ned) == pytest.approx(1.0)
    assert math.cos(frames.yaw_ned_from_enu(yaw_enu) - yaw_ned) == pytest.approx(1.0)


def test_nose_up_is_positive_pitch_in_frd():
    # FLU: nose up is a negative rotation about +y (left)
    r, p, y = _ned_euler(_xyzw(0, -0.3, math.pi / 2))
    assert p == pytest.approx(0.3) and r == pytest.approx(0, abs=1e-9) and y == pytest.approx(0, abs=1e-9)


def test_right_wing_down_is_positive_roll_in_frd():
    # FLU: right wing down is a positive rotation about +x (forward)
    r, p, y = _ned_euler(_xyzw(0.2, 0, math.pi / 2))
    assert r == pytest.approx(0.2) and p == pytest.approx(0, abs=1e-9)


def test_yawed_90_world_vector_in_body():
    # facing north (ENU yaw 90 deg): a north (world +y) vector is body forward
    rot = frames.rot_from_xyzw(_xyzw(0, 0, math.pi / 2))
    assert sensors.world_to_frd(rot, (0.0, 1.0, 0.0)) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)
    # an east vector is to the right (FRD +y), up is -z
    assert sensors.world_to_frd(rot, (1.0, 0.0, 0.0)) == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)
    assert sensors.world_to_frd(rot, (0.0, 0.0, 1.0)) == pytest.approx((0.0, 0.0, -1.0), abs=1e-12)


def test_quaternion_rotates_like_the_matrix():
    q = _xyzw(0.3, -0.2, 1.1)
    rot = frames.rot_from_xyzw(q)
    qn = frames.quat_ned_frd(q)
    v_frd = (0.3, -1.2, 2.0)
    # rotate FRD->NED with the quaternion: q v q*
    vq = frames.quat_mul(frames.quat_mul(qn, (0.0, *v_frd)), (qn[0], -qn[1], -qn[2], -qn[3]))[1:]
    v_enu = frames.rotate(rot, frames.frd_to_flu(v_frd))
    assert vq == pytest.approx(frames.enu_to_ned(v_enu), abs=1e-12)


def test_at_rest_accel_reads_minus_g_in_frd():
    s = sensors.SensorSuite(0, 0, sensors.NoiseParams.zero())
    rot = frames.rot_from_xyzw(_xyzw(0, 0, 0.7))
    f = sensors.specific_force_enu((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.004)
    ax, ay, az, gx, gy, gz = s.imu(f, rot, (0.0, 0.0, 0.0))
    assert (ax, ay) == pytest.approx((0.0, 0.0), abs=1e-12) and az == pytest.approx(-GRAVITY_MPS2)
    # pitched nose up by 30 deg at rest: the specific force is "up" (+z ENU), which now has a component
    # along the raised nose (+x FRD)
    rot = frames.rot_from_xyzw(_xyzw(0, -math.radians(30), 0))
    ax, ay, az, *_ = s.imu(f, rot, (0.0, 0.0, 0.0))
    assert ax == pytest.approx(GRAVITY_MPS2 * math.sin(math.radians(30)))
    assert az == pytest.approx(-GRAVITY_MPS2 * math.cos(math.radians(30)))


def test_free_fall_reads_zero():
    s = sensors.SensorSuite(0, 0, sensors.NoiseParams.zero())
    f = sensors.specific_force_enu((0.0, 0.0, -GRAVITY_MPS2 * 0.004), (0.0, 0.0, 0.0), 0.004)
    assert s.imu(f, frames.rot_from_xyzw((0, 0, 0, 1)), (0, 0, 0))[:3] == pytest.approx((0, 0, 0), abs=1e-9)


def test_mag_points_north_and_down():
    s = sensors.SensorSuite(0, 0, sensors.NoiseParams.zero())
    north = s.mag(frames.rot_from_xyzw(_xyzw(0, 0, math.pi / 2)))  # facing north
    assert north == pytest.approx(mav.WORLD_MAG_NED_GAUSS)
    east = s.mag(frames.rot_from_xyzw(_xyzw(0, 0, 0)))  # facing east: north is to the left (-y)
    assert east == pytest.approx((0.0, -mav.WORLD_MAG_NED_GAUSS[0], mav.WORLD_MAG_NED_GAUSS[2]), abs=1e-12)


def test_baro_and_gps():
    s = sensors.SensorSuite(0, 0, sensors.NoiseParams.zero())
    p0, alt0, t0 = s.baro(0.0)
    p10, alt10, _ = s.baro(10.0)
    assert 950 < p0 < 960 and alt0 == pytest.approx(mav.WORLD_ORIGIN_ALT_M, abs=1e-6)
    assert alt10 - alt0 == pytest.approx(10.0, abs=1e-6) and p10 < p0
    assert 11 < t0 < 13
    lat, lon, alt, vn, ve, vd = s.gps((30.0, 40.0, 12.0), (1.0, 2.0, 3.0))
    north, east = mav.ned_from_gps(lat, lon)
    assert (north, east) == pytest.approx((40.0, 30.0), abs=1e-6)
    assert alt == pytest.approx(mav.WORLD_ORIGIN_ALT_M + 12.0)
    assert (vn, ve, vd) == (2.0, 1.0, -3.0)
    assert sensors.cog_deg(0.0, 1.0) == pytest.approx(90.0)


def test_noise_is_seeded():
    a = sensors.SensorSuite(3, 1)
    b = sensors.SensorSuite(3, 1)
    c = sensors.SensorSuite(3, 2)
    rot = frames.rot_from_xyzw((0, 0, 0, 1))
    ra = [a.imu((0, 0, 9.8), rot, (0, 0, 0)) for _ in range(5000)]
    rb = [b.imu((0, 0, 9.8), rot, (0, 0, 0)) for _ in range(5000)]
    rc = [c.imu((0, 0, 9.8), rot, (0, 0, 0)) for _ in range(5)]
    assert ra == rb and ra[:5] != rc
    xs = [r[0] for r in ra]
    mean = sum(xs) / len(xs)
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / len(xs))
    assert abs(mean) < 0.01 and std == pytest.approx(sensors.NoiseParams().accel_mps2, rel=0.1)


def test_gps_is_geodetic_from_the_worlds_own_origin():
    """HIL_GPS and HIL_STATE_QUATERNION (the adapter: gps_from_ned from the world's origin) agree for a world
    with its own origin, e.g. one loaded from a file."""
    import dataclasses

    from services.physics import world as w
    from services.physics.core import CoreConfig, PhysicsCore

    s = sensors.SensorSuite(0, 0, sensors.NoiseParams.zero(), 35.0, 52.0, 13.0)
    lat, lon, alt, *_ = s.gps((30.0, 40.0, 12.0), (0.0, 0.0, 0.0))
    assert mav.ned_from_gps(lat, lon, 52.0, 13.0) == pytest.approx((40.0, 30.0), abs=1e-6) and alt == 47.0
    world = dataclasses.replace(w.generate(), origin_lat_deg=52.0, origin_lon_deg=13.0, origin_alt_m=35.0)
    with PhysicsCore(world, [(1.0, 2.0, 0.0)], CoreConfig(noise=sensors.NoiseParams.zero())) as core:
        d = core.drones[0]
        assert d.gps[:2] == pytest.approx(mav.gps_from_ned(d.pos[1], d.pos[0], 52.0, 13.0), abs=1e-9)


@pytest.mark.parametrize("seed, uav", [(-3, 1), (3, -1)])
def test_a_negative_sensor_seed_is_refused(seed, uav):
    """abs(seed) made seeds -3 and 3 the same noise; the run spec refuses negative seeds, and so does this."""
    with pytest.raises(ValueError, match="must be >= 0"):
        sensors.SensorSuite(seed, uav)


# -- GPS position bias: a first-order Gauss-Markov process per axis --------------------------------------------

def _bias_only(**kw) -> sensors.NoiseParams:
    """Only the wandering GPS bias: the GPS error is then exactly the bias."""
    return sensors.NoiseParams(**{**{k: 0.0 for k in sensors.NoiseParams.__dataclass_fields__
                                     if not k.startswith("gps_bias")}, **kw})


def _gps_errors(suite: sensors.SensorSuite, n: int) -> list[tuple[float, float, float]]:
    """(north, east, up) error of ``n`` successive GPS readings of a vehicle at rest at (30, 40, 12) ENU."""
    out = []
    for _ in range(n):
        lat, lon, alt, *_ = suite.gps((30.0, 40.0, 12.0), (0.0, 0.0, 0.0))
        north, east = mav.ned_from_gps(lat, lon)
        out.append((north - 40.0, east - 30.0, alt - mav.WORLD_ORIGIN_ALT_M - 12.0))
    return out


def _std(xs) -> float:
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / len(xs))


def test_gps_bias_starts_at_zero_and_wanders_to_its_stationary_spread():
    """Across 300 vehicles, after 3 correlation times the bias's spread is the stationary one (1 - e^-6 of it),
    and after one GPS period it is only sqrt(1 - a^2) of it: it starts at zero, as PX4 SITL's GPS does."""
    noise = _bias_only(gps_bias_xy_m=1.0, gps_bias_z_m=2.0, gps_bias_tau_s=5.0)
    first, later = [], []
    for uav in range(300):
        errs = _gps_errors(sensors.SensorSuite(7, uav, noise, gps_period_s=0.1), 150)  # 15 s = 3 tau
        first.append(errs[0])
        later.append(errs[-1])
    k = math.sqrt(1.0 - math.exp(-2 * 0.1 / 5.0))  # the first step's share of the stationary spread
    for axis, sigma in ((0, 1.0), (1, 1.0), (2, 2.0)):
        assert _std([e[axis] for e in first]) == pytest.approx(sigma * k, rel=0.2)
        assert _std([e[axis] for e in later]) == pytest.approx(sigma * math.sqrt(1 - math.exp(-6)), rel=0.2)


def test_gps_bias_is_correlated_over_its_correlation_time():
    """The correlation of the bias with itself one correlation time later is e^-1 (a white error's is 0)."""
    tau, period = 2.0, 0.1
    lag = round(tau / period)
    noise = _bias_only(gps_bias_xy_m=1.0, gps_bias_tau_s=tau)
    pairs = []
    for uav in range(40):
        north = [e[0] for e in _gps_errors(sensors.SensorSuite(3, uav, noise, gps_period_s=period), 600)]
        pairs += [(north[i], north[i + lag]) for i in range(100, 600 - lag, 5)]
    xs, ys = [p[0] for p in pairs], [p[1] for p in pairs]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    corr = sum((x - mx) * (y - my) for x, y in pairs) / (len(pairs) * _std(xs) * _std(ys))
    assert corr == pytest.approx(math.exp(-1), abs=0.08)
    next_step = sum(a * b for a, b in zip(north[100:], north[101:])) / sum(a * a for a in north[100:-1])
    assert next_step == pytest.approx(math.exp(-period / tau), abs=0.03)


def test_gps_bias_is_seeded_per_vehicle_and_leaves_the_white_noise_as_it_was():
    on = dataclasses.replace(sensors.NoiseParams(), gps_bias_xy_m=1.0, gps_bias_z_m=2.0)
    a = _gps_errors(sensors.SensorSuite(5, 1, on), 50)
    assert a == _gps_errors(sensors.SensorSuite(5, 1, on), 50)
    assert a != _gps_errors(sensors.SensorSuite(5, 2, on), 50)
    # the bias draws from its own stream: with it off the readings are the white-noise-only ones
    no_bias = sensors.NoiseParams()
    assert (no_bias.gps_bias_xy_m, no_bias.gps_bias_z_m) == (0.0, 0.0)  # off by default
    with_bias = _gps_errors(sensors.SensorSuite(5, 1, on), 50)
    without = _gps_errors(sensors.SensorSuite(5, 1, no_bias), 50)
    suite = sensors.SensorSuite(5, 1, on)
    bias = []
    for _ in range(50):
        suite.gps((30.0, 40.0, 12.0), (0.0, 0.0, 0.0))
        bias.append(tuple(suite.gps_bias_neu_m))
    for w, wo, b in zip(with_bias, without, bias):
        assert w == pytest.approx(tuple(x + y for x, y in zip(wo, b)), abs=1e-6)
    assert max(abs(b[0]) for b in bias) > 0.01


@pytest.mark.parametrize("field,value", [("gps_bias_xy_m", -1.0), ("gps_bias_tau_s", 0.0), ("gps_xy_m", math.nan),
                                         ("baro_hpa", -0.1), ("gps_bias_z_m", True)])
def test_noise_params_refuse_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        sensors.NoiseParams(**{field: value})
    sensors.NoiseParams(accel_bias_mps2=-0.2, gyro_bias_radps=-0.01)  # constant biases may be negative


def test_gps_period_must_be_positive():
    with pytest.raises(ValueError, match="gps_period_s"):
        sensors.SensorSuite(0, 0, gps_period_s=0.0)

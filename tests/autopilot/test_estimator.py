"""Estimator: convergence from noisy sensors, origin at the first fix, attitude under acceleration, robustness."""

from __future__ import annotations

import math

import pytest

from services.autopilot.estimator import Estimator
from services.autopilot.mathx import qto_euler
from services.autopilot.params import Params
from services.common import mavlink as mavdefs
from tests.autopilot.harness import Loop
from tests.autopilot.sim6dof import Quad


def _angle_err(a, b):
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@pytest.mark.parametrize("yaw, seed", [(0.0, 1), (1.2, 2), (-2.8, 3)])
def test_given_noisy_sensors_at_rest_when_fed_then_converges_within_2s_with_small_errors(yaw, seed):
    lp = Loop(noise=1.0, yaw=yaw, seed=seed, world_ne=(30.0, -40.0))
    assert lp.run(2.0, lambda l: l.ap.est.converged), "not converged in 2 s"
    lp.run(3.0)
    e = lp.ap.est
    r, p, y = qto_euler(lp.quad.q)
    assert _angle_err(e.roll, r) < math.radians(1.5) and _angle_err(e.pitch, p) < math.radians(1.5)
    assert _angle_err(e.yaw, y) < math.radians(3)
    assert math.dist(e.pos, lp.quad.pos) < 1.0  # the origin is the (noisy) first fix
    assert math.hypot(*e.vel) < 0.2
    # world position from the GPS reference: the vehicle stands at world ENU (-40, 30)
    x, y_, _ = e.world_enu()
    assert abs(x + 40.0) < 1.0 and abs(y_ - 30.0) < 1.0


def test_given_no_gps_when_fed_then_never_converged():
    lp = Loop(noise=1.0)
    lp.gps_on = False
    lp.run(5.0)
    assert not lp.ap.est.converged and lp.ap.est.att_ok


def test_given_2d_fix_when_fed_then_not_converged_and_origin_unset():
    lp = Loop(noise=1.0)
    lp.gps_fix = 2
    lp.run(5.0)
    assert not lp.ap.est.converged and not lp.ap.est.origin_set


def test_given_gps_lost_when_time_passes_then_converged_drops_after_timeout():
    lp = Loop(noise=1.0)
    lp.converge()
    lp.gps_on = False
    lp.run(0.9)
    assert lp.ap.est.converged
    lp.run(0.3)
    assert not lp.ap.est.converged


def test_given_accelerating_flight_when_estimating_then_attitude_and_velocity_track_truth():
    # given: a converged vehicle flying a 20 m position step (sustained 5 m/s^2 accelerations)
    lp = Loop(noise=1.0, seed=5)
    lp.converge()
    lp.ap.arm()
    lp.ap.takeoff(10.0)
    lp.run(12.0)
    from services.autopilot.control import Setpoint
    worst_tilt = worst_vel = 0.0
    lp.ap.cmd.offboard_setpoint(lp.t_us - 100_000)
    for k in range(int(8 / 0.004)):
        if k % 10 == 0:
            lp.ap.set_offboard_setpoint(Setpoint(pos=(20.0, -10.0, -10.0), yaw=0.5))
        if k == 10:
            assert lp.ap.offboard()[0] == 0
        lp.step()
        e = lp.ap.est
        r, p, _ = qto_euler(lp.quad.q)
        worst_tilt = max(worst_tilt, _angle_err(e.roll, r), _angle_err(e.pitch, p))
        worst_vel = max(worst_vel, math.dist(e.vel, lp.quad.vel))
    assert worst_tilt < math.radians(3)
    assert worst_vel < 0.6
    assert math.dist(lp.ap.est.pos, lp.quad.pos) < 1.0


def test_given_gyro_bias_when_fed_long_enough_then_bias_is_estimated():
    est = Estimator(Params())
    q = Quad()
    bias = (0.02, -0.015, 0.01)
    for k in range(250 * 60):
        acc, gyro, mag, pres = q.sensors()
        est.on_sensor(1_000_000 + 4000 * k, acc, tuple(g + b for g, b in zip(gyro, bias)), mag, pres, 0x1FFF)
    for i in range(3):
        assert est.gyro_bias[i] == pytest.approx(bias[i], abs=0.004)
    assert abs(est.yaw) < math.radians(3) and abs(est.roll) < math.radians(1)


def test_given_sensor_time_gap_when_fed_then_not_integrated_and_no_crash():
    est = Estimator(Params())
    q = Quad()
    acc, gyro, mag, pres = q.sensors()
    est.on_sensor(1_000_000, acc, gyro, mag, pres, 0x1FFF)
    est.on_sensor(1_004_000, acc, (5.0, 0.0, 0.0), mag, pres, 0x1FFF)
    est.on_sensor(9_000_000, acc, (50.0, 0.0, 0.0), mag, pres, 0x1FFF)  # 8 s gap: skipped
    assert abs(est.roll) < 0.05


def test_given_gps_reference_when_projecting_then_ned_and_gps_round_trip():
    for n, e in ((0.0, 0.0), (100.0, -100.0), (-73.2, 41.5)):
        lat, lon = mavdefs.gps_from_ned(n, e)
        n2, e2 = mavdefs.ned_from_gps(lat, lon)
        assert n2 == pytest.approx(n, abs=1e-6) and e2 == pytest.approx(e, abs=1e-6)


def test_given_a_gps_fix_resent_for_the_same_step_when_fed_twice_then_fused_once():
    """Physics re-sends a pending lockstep step's frames (HIL_GPS included) to a slow autopilot."""
    import copy

    lp = Loop(noise=1.0, seed=4)
    lp.converge()
    lp.run(0.5)
    e = lp.ap.est
    fix = (lp.t_us, 3, *lp.quad.gps((5.0, 5.0))[:3], 80, 30, -20, 10, 12)  # a fix that moves the estimate
    once, twice = copy.deepcopy(e), copy.deepcopy(e)
    once.on_gps(*fix)
    twice.on_gps(*fix)
    twice.on_gps(*fix)
    assert (twice.pos, twice.vel, twice.gps_t_us) == (once.pos, once.vel, once.gps_t_us)
    assert once.pos != e.pos  # the fix was fused
    older = (fix[0] - 200_000, *fix[1:])  # an older fix within the replay window: ignored too
    before = (once.pos, once.vel)
    once.on_gps(*older)
    assert (once.pos, once.vel) == before


@pytest.mark.parametrize("learn", [True, False], ids=["bias-learned", "EKF_GPS_HB_K-0"])
def test_given_gps_height_3m_off_the_baro_when_resting_then_the_altitude_stays_the_baros(learn):
    """PX4 with the baro as height reference estimates a GNSS height bias: a GPS altitude 3 m off (a wandering
    GPS error) leaves the altitude where the baro says it is. Without that (EKF_GPS_HB_K 0) GPS height pulls it."""
    params = Params()
    if not learn:
        params.set("EKF_GPS_HB_K", 0.0)
    lp = Loop(params=params, noise=0.0)
    lp.converge()
    on_gps = lp.ap.on_gps
    lp.ap.on_gps = lambda t, fix, lat, lon, alt_mm, *rest: on_gps(t, fix, lat, lon, alt_mm + 3000, *rest)
    lp.run(30.0)
    e = lp.ap.est
    err = abs(e.pos[2] - lp.quad.pos[2])
    if learn:
        assert err < 0.1, f"altitude {err:.2f} m off the truth"
        assert e.gps_hgt_bias_m == pytest.approx(-3.0, abs=0.15)  # NED down: the GPS says 3 m higher
    else:
        assert err > 0.1 and e.gps_hgt_bias_m == 0.0  # pulled about 0.15 m at rest

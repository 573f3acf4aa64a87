"""Control cascade: setpoint validation (PX4's set/NaN combinations), step responses, saturation."""

from __future__ import annotations

import itertools
import math

import pytest

from services.autopilot.control import (AttitudeControl, Cascade, PositionControl, RateControl, Setpoint,
                                        VelocityControl, check_setpoint, thrust_to_attitude)
from services.autopilot.mathx import qfrom_euler, qto_euler
from services.autopilot.mixer import Mixer
from services.autopilot.params import Params
from services.common import vehicle as V
from tests.autopilot.closedloop import DT, fly
from tests.autopilot.sim6dof import Quad

NAN = float("nan")
P = Params()


def _fin(v):
    return v == v


# ---------------------------------------------------------------------------------- validation
def test_given_every_set_nan_combination_of_pos_vel_acc_when_checked_then_valid_iff_px4_rules_hold():
    # given: 2^9 combinations of set / NaN over position, velocity, acceleration (x, y, z)
    vals = {"pos": (1.0, 2.0, -3.0), "vel": (0.5, -0.5, 0.2), "acc": (0.1, 0.1, -0.1)}
    accepted = 0
    for mask in range(512):
        fields = {}
        for gi, g in enumerate(("pos", "vel", "acc")):
            fields[g] = tuple(vals[g][i] if mask & (1 << (gi * 3 + i)) else NAN for i in range(3))
        sp = Setpoint(pos=fields["pos"], vel=fields["vel"], acc=fields["acc"], yaw=0.0)
        # when
        why = check_setpoint(sp, P)
        # then: every axis controlled by something, and x/y always come in pairs (PositionControl::_inputValid)
        every_axis = all(any(_fin(fields[g][i]) for g in fields) for i in range(3))
        pairs = all(_fin(fields[g][0]) == _fin(fields[g][1]) for g in fields)
        assert (why is None) == (every_axis and pairs), (mask, why)
        accepted += why is None
    assert accepted == 7 * 7  # (x,y) pair: 7 non-empty subsets of groups; same for z


@pytest.mark.parametrize("sp, reason", [
    (Setpoint(pos=(math.inf, 0.0, -5.0)), "infinite"),
    (Setpoint(vel=(0.0, 0.0, -math.inf), pos=(0.0, 0.0, NAN)), "infinite"),
    (Setpoint(pos=(0.0, 0.0, -5.0), yaw=math.inf), "infinite"),
    (Setpoint(vel=(13.0, 0.0, 0.0), pos=(NAN, NAN, -5.0)), "horizontal velocity"),
    (Setpoint(vel=(9.0, 9.0, 0.0), pos=(NAN, NAN, -5.0)), "horizontal velocity"),
    (Setpoint(vel=(0.0, 0.0, -3.5), pos=(0.0, 0.0, NAN)), "vertical velocity"),
    (Setpoint(vel=(0.0, 0.0, 2.0), pos=(0.0, 0.0, NAN)), "vertical velocity"),
    (Setpoint(pos=(1e6, 0.0, -5.0)), "position beyond"),
    (Setpoint(pos=(0.0, 0.0, 2e4)), "position beyond"),
    (Setpoint(acc=(6.0, 0.0, 0.0), pos=(NAN, NAN, -5.0)), "horizontal acceleration"),
    (Setpoint(pos=(0.0, 0.0, -5.0), yawspeed=10.0), "yaw rate"),
    (Setpoint(pos=(0.0, 0.0, -5.0), yaw=100.0), "yaw beyond"),
    (Setpoint(), "axis x"),
    (Setpoint(pos=(1.0, NAN, -5.0)), "axis y"),
    (Setpoint(pos=(1.0, NAN, -5.0), vel=(NAN, 1.0, NAN)), "pairs"),
])
def test_given_bad_setpoint_when_checked_then_rejected_with_reason(sp, reason):
    why = check_setpoint(sp, P)
    assert why is not None
    if reason != "pairs":
        assert reason in why


def test_given_limits_when_setpoint_at_limit_then_accepted():
    assert check_setpoint(Setpoint(vel=(12.0, 0.0, -3.0), pos=(NAN, NAN, NAN)), P) is None
    assert check_setpoint(Setpoint(vel=(0.0, 0.0, 1.5), pos=(5.0, 5.0, NAN), yaw=-3.0), P) is None


# ---------------------------------------------------------------------------------- step responses
def test_given_hover_when_altitude_steps_5m_up_then_settles_in_4s_with_under_5pct_overshoot():
    tr = fly(lambda t: Setpoint(pos=(0.0, 0.0, -15.0), yaw=0.0), 8.0)
    alt = [-p[2] for _, p, *_ in tr]
    assert max(alt) - 15.0 < 0.05 * 5.0
    settle = next(t for t, p, *_ in reversed(tr) if abs(-p[2] - 15.0) > 0.1)
    assert settle < 4.0
    # the climb respects MPC_Z_VEL_MAX_UP
    assert max(-v[2] for _, _, v, *_ in tr) <= P.MPC_Z_VEL_MAX_UP * 1.1


def test_given_hover_when_velocity_steps_to_5mps_then_90pct_in_2s_overshoot_under_10pct():
    tr = fly(lambda t: Setpoint(vel=(5.0, 0.0, 0.0), pos=(NAN, NAN, -10.0), yaw=0.0), 6.0)
    vx = [v[0] for _, _, v, *_ in tr]
    t90 = next(t for t, _, v, *_ in tr if v[0] >= 4.5)
    assert t90 < 2.0
    assert max(vx) < 5.5
    assert abs(vx[-1] - 5.0) < 0.2
    # altitude held meanwhile
    assert max(abs(p[2] + 10.0) for _, p, *_ in tr) < 0.5


def test_given_hover_when_position_steps_10m_then_overshoot_under_8pct_and_within_30cm_by_8s():
    tr = fly(lambda t: Setpoint(pos=(10.0, 0.0, -10.0), yaw=0.0), 10.0)
    x = [p[0] for _, p, *_ in tr]
    assert max(x) - 10.0 < 0.8
    assert all(abs(p[0] - 10.0) < 0.3 for t, p, *_ in tr if t >= 8.0)


def test_given_hover_when_yaw_steps_90deg_then_settles_in_2s_without_overshoot():
    tr = fly(lambda t: Setpoint(pos=(0.0, 0.0, -10.0), yaw=math.pi / 2), 4.0)
    yaw = [e[2] for _, _, _, e, *_ in tr]
    assert max(yaw) < math.pi / 2 + 0.05
    assert all(abs(e[2] - math.pi / 2) < 0.03 for t, _, _, e, *_ in tr if t >= 2.0)
    # yaw is de-prioritised: roll/pitch stay small
    assert max(abs(e[0]) + abs(e[1]) for _, _, _, e, *_ in tr) < math.radians(5)


def test_given_level_hover_when_attitude_steps_20deg_roll_then_settles_in_0_5s_overshoot_under_10pct():
    # given: attitude + rate loops alone on the rigid body at hover thrust
    att, rate, mixer = AttitudeControl(P), RateControl(P), Mixer()
    q = Quad(pos=(0.0, 0.0, -50.0))
    q.thrusts = [P.MPC_THR_HOVER * V.MAX_THRUST_N] * 4
    target = math.radians(20)
    att.q_sp = qfrom_euler(target, 0.0, 0.0)
    rolls = []
    for k in range(int(1.5 / DT)):
        att.q = q.q
        rate.rate_sp = att.update(DT)
        rate.rates = tuple(q.w)
        tau = rate.update(DT)
        u = mixer.mix(V.MASS_KG * V.GRAVITY_MPS2, tau)
        rate.saturated = mixer.saturated
        q.step(u, DT)
        rolls.append((k * DT, qto_euler(q.q)[0]))
    assert max(r for _, r in rolls) < target * 1.10
    assert all(abs(r - target) < math.radians(1.0) for t, r in rolls if t >= 0.5)


# ---------------------------------------------------------------------------------- saturation
def test_given_huge_position_error_when_controlled_then_tilt_velocity_and_thrust_stay_limited():
    tr = fly(lambda t: Setpoint(pos=(500.0, 300.0, -60.0), yaw=0.0), 10.0)
    for _, _, v, e, u, _ in tr:
        assert math.hypot(v[0], v[1]) <= P.MPC_XY_VEL_MAX + 0.3
        assert -v[2] <= P.MPC_Z_VEL_MAX_UP * 1.1
        assert math.acos(math.cos(e[0]) * math.cos(e[1])) <= math.radians(P.MPC_TILTMAX_AIR) + 0.05
        assert all(0.0 <= x <= 1.0 for x in u)


def test_given_acceleration_request_beyond_tilt_when_converted_then_tilt_limited_to_tiltmax():
    p = Params(MPC_ACC_HOR_MAX=15.0)
    vc = VelocityControl(p)
    vc.vel_sp = (NAN, NAN, 0.0)
    vc.acc_ff = (14.0, 0.0, NAN)
    tx, ty, tz = vc.update(DT)
    tilt = math.atan2(math.hypot(tx, ty), -tz)
    assert tilt == pytest.approx(math.radians(p.MPC_TILTMAX_AIR), abs=1e-6)
    assert math.sqrt(tx * tx + ty * ty + tz * tz) <= p.MPC_THR_MAX + 1e-9


def test_given_free_fall_request_when_converted_then_thrust_not_below_minimum():
    vc = VelocityControl(P)
    vc.vel_sp = (0.0, 0.0, NAN)
    vc.acc_ff = (NAN, NAN, 3.0)
    vc.vel_sp = (0.0, 0.0, 1.5)
    vc.vel = (0.0, 0.0, -3.0)
    t = vc.update(DT)
    assert math.sqrt(sum(x * x for x in t)) >= P.MPC_THR_MIN - 1e-9


def test_given_saturated_climb_when_integrating_then_vertical_integrator_does_not_wind_up():
    vc = VelocityControl(Params(MPC_THR_MAX=0.5))
    vc.vel_sp = (0.0, 0.0, -3.0)
    vc.vel = (0.0, 0.0, 0.0)
    for _ in range(2500):
        vc.update(DT)
    assert abs(vc.int[2]) < 1e-9


def test_given_position_controller_when_error_large_then_velocity_clamped_and_feedforward_added():
    pc = PositionControl(P)
    pc.pos = (0.0, 0.0, 0.0)
    pc.pos_sp = (100.0, 0.0, -100.0)
    pc.vel_ff = (NAN, NAN, NAN)
    vx, vy, vz = pc.update(DT)
    assert math.hypot(vx, vy) == pytest.approx(P.MPC_XY_VEL_MAX)
    assert vz == pytest.approx(-P.MPC_Z_VEL_MAX_UP)
    pc.pos_sp = (1.0, 0.0, 0.0)
    pc.vel_ff = (0.5, 0.0, NAN)
    vx, _, _ = pc.update(DT)
    assert vx == pytest.approx(0.5 + P.MPC_XY_P)


def test_given_thrust_vector_and_yaw_when_converted_then_attitude_points_body_z_against_thrust():
    for yaw in (0.0, 1.0, -2.5):
        q = thrust_to_attitude((0.1, -0.05, -0.4), yaw)
        r, p, y = qto_euler(q)
        assert y == pytest.approx(yaw, abs=1e-6)
        # body z (down) in NED is opposite to the thrust direction
        from services.autopilot.mathx import qdcm_z
        z = qdcm_z(q)
        n = math.sqrt(0.1 ** 2 + 0.05 ** 2 + 0.4 ** 2)
        assert z[0] == pytest.approx(-0.1 / n, abs=1e-6) and z[2] == pytest.approx(0.4 / n, abs=1e-6)


def test_given_nan_yaw_with_yawspeed_when_cascade_runs_then_yaw_setpoint_integrates():
    c = Cascade(P)
    c.yaw_sp = 0.0
    sp = Setpoint(pos=(0.0, 0.0, -10.0), yawspeed=0.5)
    for _ in range(250):
        c.update(DT, sp, (0.0, 0.0, -10.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
    assert c.yaw_sp == pytest.approx(0.5, abs=1e-6)


def test_given_all_combinations_of_valid_setpoints_when_flown_then_outputs_finite():
    c = Cascade(P)
    vals = {"pos": (1.0, 2.0, -3.0), "vel": (0.5, -0.5, 0.2), "acc": (0.1, 0.1, -0.1)}
    for mask in range(512):
        f = {g: tuple(vals[g][i] if mask & (1 << (gi * 3 + i)) else NAN for i in range(3))
             for gi, g in enumerate(("pos", "vel", "acc"))}
        for yaw, ys in itertools.product((0.3, NAN), (0.2, NAN)):
            sp = Setpoint(pos=f["pos"], vel=f["vel"], acc=f["acc"], yaw=yaw, yawspeed=ys)
            if check_setpoint(sp, P) is not None:
                continue
            thrust, tau = c.update(DT, sp, (0.0, 0.0, -2.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                   (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
            assert math.isfinite(thrust) and all(math.isfinite(t) for t in tau)

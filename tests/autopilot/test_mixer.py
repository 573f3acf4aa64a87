"""Mixer: the inverse of the shared allocation matrix, with PX4's saturation priorities."""

from __future__ import annotations

import random

import pytest

from services.autopilot.mixer import Mixer, invert4
from services.common import vehicle as V


def _matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(4)) for j in range(4)] for i in range(4)]


def test_given_allocation_matrix_when_inverted_then_product_is_identity():
    a = V.allocation_matrix()
    prod = _matmul(a, invert4(a))
    for i in range(4):
        for j in range(4):
            assert prod[i][j] == pytest.approx(1.0 if i == j else 0.0, abs=1e-9)


def test_given_feasible_demands_when_mixed_then_physics_forward_map_reproduces_them():
    m = Mixer()
    rng = random.Random(3)
    for _ in range(200):
        f = rng.uniform(10, 30)
        tau = (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-0.05, 0.05))
        u = m.mix(f, tau)
        assert all(0.0 < x < 1.0 for x in u)
        got = m.achieved(u)
        assert got[0] == pytest.approx(f, abs=1e-6)
        for k in range(3):
            assert got[k + 1] == pytest.approx(tau[k], abs=1e-6)
        assert m.saturated == (False, False, False)


def test_given_positive_roll_torque_when_mixed_then_left_motors_push_harder():
    # FRD: +roll is right side down, so the left rotors (PX4 motors 2 and 3) must push harder
    u = Mixer().mix(V.MASS_KG * V.GRAVITY_MPS2, (0.5, 0.0, 0.0))
    assert u[1] > u[0] and u[2] > u[3]
    # +pitch is nose up: front rotors (motors 1 and 3) harder
    u = Mixer().mix(V.MASS_KG * V.GRAVITY_MPS2, (0.0, 0.5, 0.0))
    assert u[0] > u[1] and u[2] > u[3]
    # +yaw (FRD, clockwise seen from above) comes from the CCW rotors (motors 1 and 2)
    u = Mixer().mix(V.MASS_KG * V.GRAVITY_MPS2, (0.0, 0.0, 0.2))
    assert u[0] > u[2] and u[1] > u[3]


def test_given_large_yaw_demand_when_mixed_then_yaw_is_cut_and_thrust_roll_pitch_kept():
    m = Mixer()
    f, tau = 30.0, (0.4, -0.3, 5.0)
    u = m.mix(f, tau)
    got = m.achieved(u)
    assert got[0] == pytest.approx(f, abs=1e-6)
    assert got[1] == pytest.approx(tau[0], abs=1e-6) and got[2] == pytest.approx(tau[1], abs=1e-6)
    assert 0.0 < got[3] < tau[2]
    assert m.saturated[2] and not m.saturated[0]
    assert all(0.0 <= x <= 1.0 for x in u)


def test_given_full_thrust_and_roll_when_mixed_then_roll_kept_and_thrust_reduced():
    m = Mixer()
    f, tau = 4 * V.MAX_THRUST_N, (1.5, 0.0, 0.0)
    u = m.mix(f, tau)
    got = m.achieved(u)
    assert got[1] == pytest.approx(tau[0], abs=1e-6)
    assert got[0] < f and m.thrust_reduced
    assert max(u) == pytest.approx(1.0)


def test_given_roll_pitch_beyond_motor_range_when_mixed_then_scaled_and_flagged():
    m = Mixer()
    u = m.mix(20.0, (20.0, 20.0, 0.0))
    assert all(0.0 <= x <= 1.0 for x in u)
    assert m.saturated[0] and m.saturated[1]
    got = m.achieved(u)
    assert got[1] > 0 and got[2] > 0 and got[1] == pytest.approx(got[2], rel=1e-6)


def test_given_zero_or_negative_thrust_when_mixed_then_motors_stay_in_range():
    m = Mixer()
    for f in (0.0, -5.0):
        u = m.mix(f, (0.2, -0.2, 0.1))
        assert all(0.0 <= x <= 1.0 for x in u)

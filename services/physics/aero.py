"""Aerodynamic and actuator effects, each its own pure function on plain floats.

Constants come from ``services.common.vehicle``. Body frame FRD, world frame ENU.
"""

from __future__ import annotations

import math
import random

from services.common import vehicle

_ALLOC = vehicle.allocation_matrix()


def motor_lag_alpha(dt_s: float, tau_s: float = vehicle.MOTOR_TAU_S) -> float:
    """Blend factor of the exact discretisation of a first-order lag over ``dt_s``."""
    return 1.0 - math.exp(-dt_s / tau_s) if tau_s > 0 else 1.0


def motor_lag(state: list[float], cmd, alpha: float) -> None:
    """Advance the four motor states (normalised 0..1) towards ``cmd`` in place."""
    for i in range(4):
        state[i] += (cmd[i] - state[i]) * alpha


def rotor_thrusts(u) -> tuple[float, float, float, float]:
    """Per-rotor thrust (N) of normalised motor states (linear model, THR_MDL_FAC = 0)."""
    m = vehicle.MAX_THRUST_N
    return (u[0] * m, u[1] * m, u[2] * m, u[3] * m)


def body_wrench(thrusts) -> tuple[float, float, float, float]:
    """(total thrust N along -z FRD, roll, pitch, yaw torque N m FRD) = allocation_matrix() @ thrusts."""
    t0, t1, t2, t3 = thrusts
    a = _ALLOC
    return (t0 + t1 + t2 + t3,
            a[1][0] * t0 + a[1][1] * t1 + a[1][2] * t2 + a[1][3] * t3,
            a[2][0] * t0 + a[2][1] * t1 + a[2][2] * t2 + a[2][3] * t3,
            a[3][0] * t0 + a[3][1] * t1 + a[3][2] * t2 + a[3][3] * t3)


def drag_force(v_air) -> tuple[float, float, float]:
    """Drag (N, world frame) on the airspeed vector ``v_air`` = ground velocity - wind (m/s).

    Horizontal and vertical parts each linear + quadratic, opposing the airspeed.
    """
    vx, vy, vz = v_air
    vh = math.sqrt(vx * vx + vy * vy)
    kh = vehicle.DRAG_LIN_XY + vehicle.DRAG_QUAD_XY * vh
    kz = vehicle.DRAG_LIN_Z + vehicle.DRAG_QUAD_Z * abs(vz)
    return (-kh * vx, -kh * vy, -kz * vz)


class GustModel:
    """Seeded wind gusts: an Ornstein-Uhlenbeck process per axis (std ``sigma_mps``, correlation ``tau_s``).

    ``sample(dt)`` advances it and returns the gust (m/s, ENU). Vertical std is half the horizontal.
    """

    def __init__(self, seed: int, sigma_mps: float = 1.0, tau_s: float = 2.0):
        self._rng = random.Random(seed)
        self.sigma = sigma_mps
        self.tau = tau_s
        self.g = [0.0, 0.0, 0.0]

    def sample(self, dt_s: float) -> tuple[float, float, float]:
        a = math.exp(-dt_s / self.tau)
        b = self.sigma * math.sqrt(1.0 - a * a)
        g = self.g
        gauss = self._rng.gauss
        g[0] = a * g[0] + b * gauss(0.0, 1.0)
        g[1] = a * g[1] + b * gauss(0.0, 1.0)
        g[2] = a * g[2] + 0.5 * b * gauss(0.0, 1.0)
        return (g[0], g[1], g[2])


def wind_at(steady, gust) -> tuple[float, float, float]:
    """Total wind (m/s, ENU): steady plus gust."""
    return (steady[0] + gust[0], steady[1] + gust[1], steady[2] + gust[2])


# -- rotor wakes near the ground and between vehicles ---------------------------------------------
# Ground effect: Cheeseman & Bennett's 1 / (1 - (R / 4h)^2) on the thrust, h the rotor height above the
# ground plane, clamped at h = R / 2 (x1.33) below which the formula is not meant to hold.
GROUND_EFFECT_MIN_H_M = 0.5 * vehicle.ROTOR_RADIUS_M


def ground_effect(height_m: float) -> float:
    """Thrust multiplier in ground effect (1.0 far from the ground; at most 4/3, at h = R/2)."""
    h = height_m if height_m > GROUND_EFFECT_MIN_H_M else GROUND_EFFECT_MIN_H_M
    k = vehicle.ROTOR_RADIUS_M / (4.0 * h)
    return 1.0 / (1.0 - k * k)


# Downwash: the four rotors as one actuator disc of the same area (momentum theory: induced velocity
# v_h = sqrt(T / (2 rho A)), far wake 2 v_h contracted to a radius R_c = R_eq / sqrt(2)); below it the
# wake spreads as a round jet, radius R_c + WAKE_SPREAD * dz, centre speed falling as R_c / radius
# (momentum flux kept), Gaussian across. The vehicle below feels it as a downward wind in its drag.
_DISC_AREA_M2 = 4.0 * math.pi * vehicle.ROTOR_RADIUS_M ** 2
_WAKE_RC_M = math.sqrt(_DISC_AREA_M2 / math.pi) / math.sqrt(2.0)
WAKE_SPREAD = 0.1  # jet radius growth per metre below the rotors
WAKE_MAX_DZ_M = 20.0  # no wake effect further below than this
WAKE_MIN_MPS = 0.05  # below this the wake is ignored


def wake_speed(thrust_n: float, dz_m: float, r_h_m: float) -> float:
    """Downward air speed (m/s) at ``dz_m`` below and ``r_h_m`` beside a vehicle producing ``thrust_n``."""
    if thrust_n <= 0.0 or not 0.0 < dz_m <= WAKE_MAX_DZ_M:
        return 0.0
    radius = _WAKE_RC_M + WAKE_SPREAD * dz_m
    x = r_h_m / radius
    if x > 3.0:
        return 0.0
    v_far = 2.0 * math.sqrt(thrust_n / (2.0 * vehicle.AIR_DENSITY_KGM3 * _DISC_AREA_M2))
    w = v_far * (_WAKE_RC_M / radius) * math.exp(-x * x)
    return w if w >= WAKE_MIN_MPS else 0.0


def wakes(positions, thrusts) -> list[float]:
    """Per vehicle, the summed downward wake speed (m/s) of every vehicle above it (pure)."""
    n = len(positions)
    out = [0.0] * n
    for i in range(n):
        t = thrusts[i]
        if t <= 0.0:
            continue
        xi, yi, zi = positions[i]
        for j, (xj, yj, zj) in enumerate(positions):
            dz = zi - zj
            if 0.0 < dz <= WAKE_MAX_DZ_M:  # cheap pre-test (most pairs); wake_speed does the rest
                out[j] += wake_speed(t, dz, math.hypot(xi - xj, yi - yj))
    return out

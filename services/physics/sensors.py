"""Sensor models with seeded noise: IMU, barometer, magnetometer, GPS (pure, plain floats).

Outputs are in the units and frames PX4's HIL messages use: body FRD, NED velocities,
geodetic position from the world origin of ``services.common.mavlink``.
Every suite draws from its own ``random.Random`` streams seeded from (seed, uav id), so a run
is reproducible and one sensor's rate does not change another's noise.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from services.common import mavlink as mav
from services.common.vehicle import GRAVITY_MPS2

from .frames import rotate_t

SEA_LEVEL_HPA = 1013.25
SEA_LEVEL_K = 288.15
LAPSE_K_PER_M = 0.0065
_BARO_EXP = 5.25588
# Earth field in ENU (gauss), from the NED constant shared with the autopilot
MAG_ENU_GAUSS = (mav.WORLD_MAG_NED_GAUSS[1], mav.WORLD_MAG_NED_GAUSS[0], -mav.WORLD_MAG_NED_GAUSS[2])


@dataclass(frozen=True)
class NoiseParams:
    """White-noise standard deviations (and constant biases) of each sensor."""

    accel_mps2: float = 0.05
    gyro_radps: float = 0.003
    accel_bias_mps2: float = 0.0
    gyro_bias_radps: float = 0.0
    mag_gauss: float = 0.003
    baro_hpa: float = 0.012  # ~0.1 m of altitude
    temperature_c: float = 0.01
    gps_xy_m: float = 0.3
    gps_z_m: float = 0.5
    gps_vel_mps: float = 0.05
    range_m: float = 0.02

    @classmethod
    def zero(cls) -> "NoiseParams":
        return cls(**{k: 0.0 for k in cls.__dataclass_fields__})


def pressure_hpa(alt_amsl_m: float) -> float:
    """ISA static pressure (hPa) at an altitude above mean sea level."""
    return SEA_LEVEL_HPA * (1.0 - LAPSE_K_PER_M * alt_amsl_m / SEA_LEVEL_K) ** _BARO_EXP


def pressure_altitude_m(p_hpa: float) -> float:
    """Inverse of ``pressure_hpa``."""
    return SEA_LEVEL_K / LAPSE_K_PER_M * (1.0 - (p_hpa / SEA_LEVEL_HPA) ** (1.0 / _BARO_EXP))


def temperature_c(alt_amsl_m: float) -> float:
    return SEA_LEVEL_K - LAPSE_K_PER_M * alt_amsl_m - 273.15


def specific_force_enu(vel_now, vel_prev, dt_s: float):
    """What an accelerometer measures, in world ENU: kinematic acceleration minus gravity."""
    return ((vel_now[0] - vel_prev[0]) / dt_s,
            (vel_now[1] - vel_prev[1]) / dt_s,
            (vel_now[2] - vel_prev[2]) / dt_s + GRAVITY_MPS2)


def world_to_frd(r, v_enu):
    """A world-ENU vector in body FRD, given the body(FLU)->world rotation matrix ``r``."""
    x, y, z = rotate_t(r, v_enu)
    return (x, -y, -z)


class SensorSuite:
    """One vehicle's sensors; call with the true state, get noisy readings."""

    def __init__(self, seed: int, uav_id: int, noise: NoiseParams = NoiseParams(),
                 origin_alt_m: float = mav.WORLD_ORIGIN_ALT_M):
        base = (int(seed) * 1_000_003 + int(uav_id)) * 8
        self._imu = random.Random(base + 1)
        self._mag = random.Random(base + 2)
        self._baro = random.Random(base + 3)
        self._gps = random.Random(base + 4)
        self.range_rng = random.Random(base + 5)
        self.noise = noise
        self.origin_alt_m = origin_alt_m

    def imu(self, f_enu, r, w_frd):
        """(ax, ay, az, gx, gy, gz): accel m/s^2 and gyro rad/s in FRD."""
        n, g = self.noise, self._imu.gauss
        ax, ay, az = world_to_frd(r, f_enu)
        ab, gb = n.accel_bias_mps2, n.gyro_bias_radps
        return (ax + ab + g(0.0, n.accel_mps2), ay + ab + g(0.0, n.accel_mps2), az + ab + g(0.0, n.accel_mps2),
                w_frd[0] + gb + g(0.0, n.gyro_radps), w_frd[1] + gb + g(0.0, n.gyro_radps),
                w_frd[2] + gb + g(0.0, n.gyro_radps))

    def mag(self, r):
        """Magnetic field (gauss) in FRD."""
        s, g = self.noise.mag_gauss, self._mag.gauss
        x, y, z = world_to_frd(r, MAG_ENU_GAUSS)
        return (x + g(0.0, s), y + g(0.0, s), z + g(0.0, s))

    def baro(self, z_enu_m: float):
        """(abs_pressure hPa, pressure_alt m AMSL, temperature degC)."""
        n, g = self.noise, self._baro.gauss
        alt = self.origin_alt_m + z_enu_m
        p = pressure_hpa(alt) + g(0.0, n.baro_hpa)
        return (p, pressure_altitude_m(p), temperature_c(alt) + g(0.0, n.temperature_c))

    def gps(self, pos_enu, vel_enu):
        """(lat deg, lon deg, alt m AMSL, vn, ve, vd m/s)."""
        n, g = self.noise, self._gps.gauss
        north = pos_enu[1] + g(0.0, n.gps_xy_m)
        east = pos_enu[0] + g(0.0, n.gps_xy_m)
        lat, lon = mav.gps_from_ned(north, east)
        alt = self.origin_alt_m + pos_enu[2] + g(0.0, n.gps_z_m)
        sv = n.gps_vel_mps
        return (lat, lon, alt, vel_enu[1] + g(0.0, sv), vel_enu[0] + g(0.0, sv), -vel_enu[2] + g(0.0, sv))


def cog_deg(vn: float, ve: float) -> float:
    """Course over ground in degrees [0, 360)."""
    return math.degrees(math.atan2(ve, vn)) % 360.0

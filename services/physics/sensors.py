"""Sensor models with seeded noise: IMU, barometer, magnetometer, GPS (pure, plain floats).

Outputs are in the units and frames PX4's HIL messages use: body FRD, NED velocities,
geodetic position from the world's origin (default: the one of ``services.common.mavlink``).
Every suite draws from its own seeded ``GaussStream``s seeded from (seed, uav id), so a run
is reproducible and one sensor's rate does not change another's noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common import mavlink as mav
from services.common.vehicle import GRAVITY_MPS2

from .frames import rotate_t

SEA_LEVEL_HPA = 1013.25
SEA_LEVEL_K = 288.15
LAPSE_K_PER_M = 0.0065
_BARO_EXP = 5.25588
# Earth field in ENU (gauss), from the NED constant shared with the autopilot
MAG_ENU_GAUSS = (mav.WORLD_MAG_NED_GAUSS[1], mav.WORLD_MAG_NED_GAUSS[0], -mav.WORLD_MAG_NED_GAUSS[2])


SIGNED_NOISE = ("accel_bias_mps2", "gyro_bias_radps")  # the NoiseParams that may be negative (constant biases)
MAX_GPS_BIAS_M = 50.0  # limits of the wandering GPS bias (also the scenario's, services.common.scenario.GpsSpec)
MAX_GPS_TAU_S = 3600.0


@dataclass(frozen=True)
class NoiseParams:
    """White-noise standard deviations (and constant biases) of each sensor, and the slowly wandering
    error of GPS position.

    GPS position error = white noise (``gps_xy_m``, ``gps_z_m``) + a bias that wanders as a first-order
    Gauss-Markov process per axis: stationary standard deviation ``gps_bias_xy_m`` / ``gps_bias_z_m``,
    correlation time ``gps_bias_tau_s``, zero at the start. It is off by default; 1 m and 2 m are about what
    PX4 SITL's Gazebo GPS plugin wanders by (random walk 2 and 4 (m/s)/sqrt(Hz), decaying by 1/60 per 5 Hz
    sample, i.e. over ~12 s); the 30 s correlation is ours (a receiver's error wanders over tens of seconds).
    With it on, the vehicles fly where their GPS says they are, off their setpoints in truth by about the
    horizontal bias; the altitude stays the baro's (the autopilot learns GPS height's offset from it, as PX4
    does with the baro as height reference)."""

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
    gps_bias_xy_m: float = 0.0  # off by default (physics --gps-bias-xy-m); 1.0 is about PX4 SITL's
    gps_bias_z_m: float = 0.0  # (physics --gps-bias-z-m); 2.0 is about PX4 SITL's
    gps_bias_tau_s: float = 30.0
    range_m: float = 0.02

    @classmethod
    def zero(cls) -> "NoiseParams":
        return cls(**{k: 0.0 for k in cls.__dataclass_fields__ if k != "gps_bias_tau_s"})

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name}: {v!r} is not a finite number")
            if name not in SIGNED_NOISE and v < 0:
                raise ValueError(f"{name}: {v!r} must be >= 0")
        for name in ("gps_bias_xy_m", "gps_bias_z_m"):
            if getattr(self, name) > MAX_GPS_BIAS_M:
                raise ValueError(f"{name}: {getattr(self, name)!r} is more than {MAX_GPS_BIAS_M:g} m")
        if not 0 < self.gps_bias_tau_s <= MAX_GPS_TAU_S:  # a huge tau rounds exp(-T/tau) to 1: a bias stuck at 0
            raise ValueError(f"gps_bias_tau_s: {self.gps_bias_tau_s!r} must be in (0, {MAX_GPS_TAU_S:g}] s")


BARO_TOP_M = SEA_LEVEL_K / LAPSE_K_PER_M  # ~44.3 km: where the model's pressure reaches 0


def pressure_hpa(alt_amsl_m: float) -> float:
    """ISA static pressure (hPa) at an altitude above mean sea level; 0 at and above ``BARO_TOP_M`` (the
    power of a negative base is a complex number, which no MAVLink float field takes)."""
    b = 1.0 - LAPSE_K_PER_M * alt_amsl_m / SEA_LEVEL_K
    if b <= 0.0:  # (NaN passes through as NaN)
        b = 0.0
    return SEA_LEVEL_HPA * b ** _BARO_EXP


def pressure_altitude_m(p_hpa: float) -> float:
    """Inverse of ``pressure_hpa``; a pressure <= 0 (the noise of a reading near 0) is ``BARO_TOP_M``."""
    r = p_hpa / SEA_LEVEL_HPA
    if r <= 0.0:
        r = 0.0
    return SEA_LEVEL_K / LAPSE_K_PER_M * (1.0 - r ** (1.0 / _BARO_EXP))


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


class GaussStream:
    """Standard normal samples from a seeded generator, drawn in blocks (reproducible, ~20x cheaper
    per sample than ``random.gauss`` in the hot loop)."""

    BLOCK = 4096

    def __init__(self, seed: int):
        self._gen = np.random.default_rng(seed)
        self._buf: list[float] = []
        self._i = 0

    def take(self, n: int) -> list[float]:
        i = self._i
        if i + n > len(self._buf):
            self._buf = self._gen.standard_normal(self.BLOCK).tolist()
            i = 0
        self._i = i + n
        return self._buf[i:i + n]


class SensorSuite:
    """One vehicle's sensors; call with the true state, get noisy readings."""

    def __init__(self, seed: int, uav_id: int, noise: NoiseParams = NoiseParams(),
                 origin_alt_m: float = mav.WORLD_ORIGIN_ALT_M, origin_lat_deg: float = mav.WORLD_ORIGIN_LAT_DEG,
                 origin_lon_deg: float = mav.WORLD_ORIGIN_LON_DEG, gps_period_s: float = 0.1):
        """``gps_period_s``: the time between two ``gps`` calls (the GPS bias's step)."""
        if seed < 0 or uav_id < 0:  # numpy refuses negative seed words; say which
            raise ValueError(f"sensor seed {seed} and vehicle id {uav_id} must be >= 0")
        base = [int(seed), int(uav_id)]
        self._imu = GaussStream(base + [1])
        self._mag = GaussStream(base + [2])
        self._baro = GaussStream(base + [3])
        self._gps = GaussStream(base + [4])
        self.ranges = GaussStream(base + [5])
        self._gps_walk = GaussStream(base + [6])  # the bias has its own stream: the white noise is as before
        if not gps_period_s > 0:
            raise ValueError(f"gps_period_s: {gps_period_s!r} must be > 0")
        a = math.exp(-gps_period_s / noise.gps_bias_tau_s)
        self._bias_a = a
        k = math.sqrt(-math.expm1(-2.0 * gps_period_s / noise.gps_bias_tau_s))  # sqrt(1 - a^2), also for a long tau
        self._bias_k = (noise.gps_bias_xy_m * k, noise.gps_bias_xy_m * k, noise.gps_bias_z_m * k)
        self.gps_bias_neu_m = [0.0, 0.0, 0.0]  # north, east, up (m): the wandering part of the GPS error
        # what HIL_GPS reports as its accuracy (cm): the standard deviation of the whole model error
        self.gps_eph_cm = _accuracy_cm(noise.gps_xy_m, noise.gps_bias_xy_m)
        self.gps_epv_cm = _accuracy_cm(noise.gps_z_m, noise.gps_bias_z_m)
        self.noise = noise
        self.origin_alt_m = origin_alt_m
        self.origin_lat_deg, self.origin_lon_deg = origin_lat_deg, origin_lon_deg

    def imu(self, f_enu, r, w_frd):
        """(ax, ay, az, gx, gy, gz): accel m/s^2 and gyro rad/s in FRD."""
        n = self.noise
        z0, z1, z2, z3, z4, z5 = self._imu.take(6)
        ax, ay, az = world_to_frd(r, f_enu)
        ab, gb, sa, sg = n.accel_bias_mps2, n.gyro_bias_radps, n.accel_mps2, n.gyro_radps
        return (ax + ab + sa * z0, ay + ab + sa * z1, az + ab + sa * z2,
                w_frd[0] + gb + sg * z3, w_frd[1] + gb + sg * z4, w_frd[2] + gb + sg * z5)

    def mag(self, r):
        """Magnetic field (gauss) in FRD."""
        s = self.noise.mag_gauss
        z0, z1, z2 = self._mag.take(3)
        x, y, z = world_to_frd(r, MAG_ENU_GAUSS)
        return (x + s * z0, y + s * z1, z + s * z2)

    def baro(self, z_enu_m: float):
        """(abs_pressure hPa, pressure_alt m AMSL, temperature degC)."""
        n = self.noise
        z0, z1 = self._baro.take(2)
        alt = self.origin_alt_m + z_enu_m
        p = pressure_hpa(alt) + n.baro_hpa * z0
        return (p, pressure_altitude_m(p), temperature_c(alt) + n.temperature_c * z1)

    def gps(self, pos_enu, vel_enu):
        """(lat deg, lon deg, alt m AMSL, vn, ve, vd m/s)."""
        n = self.noise
        z0, z1, z2, z3, z4, z5 = self._gps.take(6)
        b, a, (kn, ke, ku) = self.gps_bias_neu_m, self._bias_a, self._bias_k
        w0, w1, w2 = self._gps_walk.take(3)
        b[0] = a * b[0] + kn * w0
        b[1] = a * b[1] + ke * w1
        b[2] = a * b[2] + ku * w2
        north = pos_enu[1] + b[0] + n.gps_xy_m * z0
        east = pos_enu[0] + b[1] + n.gps_xy_m * z1
        lat, lon = geodetic(north, east, self.origin_lat_deg, self.origin_lon_deg)
        alt = self.origin_alt_m + pos_enu[2] + b[2] + n.gps_z_m * z2
        sv = n.gps_vel_mps
        return (lat, lon, alt, vel_enu[1] + sv * z3, vel_enu[0] + sv * z4, -vel_enu[2] + sv * z5)


def _accuracy_cm(white_m: float, bias_m: float) -> int:
    """A HIL_GPS eph/epv (cm, 1 ..65534; 65535 means unknown) for a white error and a stationary bias."""
    return max(1, min(65534, round(100.0 * math.hypot(white_m, bias_m))))


def geodetic(north_m: float, east_m: float, origin_lat_deg: float, origin_lon_deg: float) -> tuple[float, float]:
    """``mav.gps_from_ned``, but NaN (not a math domain error) for a position that is not finite."""
    if math.isfinite(north_m) and math.isfinite(east_m):
        return mav.gps_from_ned(north_m, east_m, origin_lat_deg, origin_lon_deg)
    return (math.nan, math.nan)


def cog_deg(vn: float, ve: float) -> float:
    """Course over ground in degrees [0, 360)."""
    return math.degrees(math.atan2(ve, vn)) % 360.0

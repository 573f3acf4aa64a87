"""A tiny pure-Python rigid-body quadrotor for closed-loop tests, built from services/common/vehicle.py.

NED world, FRD body, quaternion body -> NED. Motor first-order lag, thrust along -z body, the
allocation matrix for torques, quadratic+linear drag, a flat ground at z = 0 (NED, down positive)
with a stiff contact. ``sensors()`` produces HIL_SENSOR-like readings (optionally noisy) and
``gps()`` HIL_GPS-like readings, so the real estimator can be closed in the loop.
"""

from __future__ import annotations

import math
import random

from services.autopilot.mathx import qdcm, qmul, qnormalize, rotate, rotate_t
from services.common import mavlink as mavdefs
from services.common import vehicle as V

G = V.GRAVITY_MPS2


class Quad:
    def __init__(self, pos=(0.0, 0.0, 0.0), yaw=0.0, seed=0, noise=0.0, wall_north_m=None, wall_mu=1.0):
        self.pos = list(pos)
        self.vel = [0.0, 0.0, 0.0]
        self.q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        self.w = [0.0, 0.0, 0.0]
        self.thrusts = [0.0] * 4
        self.t = 0.0
        self.acc_ned = (0.0, 0.0, 0.0)
        self.rng = random.Random(seed)
        self.noise = noise
        self.A = V.allocation_matrix()
        self.wall_north_m = wall_north_m  # a vertical wall at this north coordinate (Coulomb friction)
        self.wall_mu = wall_mu
        self.wall_contact = False

    def step(self, u, dt=0.004, wind=(0.0, 0.0, 0.0)):
        a = dt / (V.MOTOR_TAU_S + dt)
        for i in range(4):
            target = max(0.0, min(1.0, u[i])) * V.MAX_THRUST_N
            self.thrusts[i] += a * (target - self.thrusts[i])
        A, T = self.A, self.thrusts
        f, tx, ty, tz = (sum(A[r][i] * T[i] for i in range(4)) for r in range(4))
        R = qdcm(self.q)
        fn, fe, fd = rotate(R, (0.0, 0.0, -f))
        air = [self.vel[i] - wind[i] for i in range(3)]
        drag = [-(V.DRAG_QUAD_XY * abs(air[0]) + V.DRAG_LIN_XY) * air[0],
                -(V.DRAG_QUAD_XY * abs(air[1]) + V.DRAG_LIN_XY) * air[1],
                -(V.DRAG_QUAD_Z * abs(air[2]) + V.DRAG_LIN_Z) * air[2]]
        m = V.MASS_KG
        acc = [(fn + drag[0]) / m, (fe + drag[1]) / m, (fd + drag[2]) / m + G]
        on_ground = self.pos[2] >= 0.0
        if on_ground and acc[2] > 0.0:
            acc[2] = 0.0
        if on_ground:  # ground friction and levelling
            acc[0] -= 5.0 * self.vel[0]
            acc[1] -= 5.0 * self.vel[1]
        self.wall_contact = False
        if self.wall_north_m is not None and self.pos[0] >= self.wall_north_m and acc[0] > 0.0:
            # pressed on the wall: the normal force stops x, friction resists vertical motion
            self.wall_contact = True
            fric = self.wall_mu * acc[0]
            acc[0] = 0.0
            self.vel[0] = min(self.vel[0], 0.0)
            if abs(self.vel[2]) < 1e-3 and abs(acc[2]) <= fric:
                acc[2] = 0.0
                self.vel[2] = 0.0
            else:
                acc[2] -= math.copysign(fric, self.vel[2] if self.vel[2] else acc[2])
        for i in range(3):
            self.vel[i] += acc[i] * dt
            self.pos[i] += self.vel[i] * dt
        if self.wall_north_m is not None and self.pos[0] > self.wall_north_m:
            self.pos[0] = self.wall_north_m
        if self.pos[2] > 0.0:
            self.pos[2] = 0.0
            if self.vel[2] > 0.0:
                self.vel[2] = 0.0
        self.acc_ned = tuple(acc)
        J = V.INERTIA_KGM2
        w = self.w
        tau = (tx - (w[1] * w[2] * (J[2] - J[1])), ty - (w[2] * w[0] * (J[0] - J[2])),
               tz - (w[0] * w[1] * (J[1] - J[0])))
        for i in range(3):
            w[i] += tau[i] / J[i] * dt
        if on_ground and f < V.MASS_KG * G * 0.9:  # resting on the ground: no rotation
            w[0] = w[1] = w[2] = 0.0
            r, p, y = _euler(self.q)
            self.q = (math.cos(y / 2), 0.0, 0.0, math.sin(y / 2))
        dq = (1.0, 0.5 * w[0] * dt, 0.5 * w[1] * dt, 0.5 * w[2] * dt)
        self.q = qnormalize(qmul(self.q, dq))
        self.t += dt

    def _n(self, s):
        return self.rng.gauss(0.0, s * self.noise) if self.noise else 0.0

    def sensors(self):
        """(acc FRD m/s^2, gyro FRD rad/s, mag FRD gauss, abs pressure hPa)."""
        R = qdcm(self.q)
        an, ae, ad = self.acc_ned
        f = rotate_t(R, (an, ae, ad - G))
        mag = rotate_t(R, mavdefs.WORLD_MAG_NED_GAUSS)
        alt = -self.pos[2] + self._n(0.1)
        p = 1013.25 * (1.0 - alt / 44330.0) ** 5.255
        return ((f[0] + self._n(0.05), f[1] + self._n(0.05), f[2] + self._n(0.05)),
                (self.w[0] + self._n(0.005), self.w[1] + self._n(0.005), self.w[2] + self._n(0.005)),
                (mag[0] + self._n(0.005), mag[1] + self._n(0.005), mag[2] + self._n(0.005)), p)

    def hil_payload(self, ep, t_us: int, k: int, mag_baro_every: int = 1) -> bytes:
        """Step ``k``'s simulator frames as physics sends them: HIL_SENSOR (mag/baro flagged every
        ``mag_baro_every`` steps), HIL_GPS every 25th step, HIL_STATE_QUATERNION first on every 10th (k % 10 == 3)."""
        mavlink = mavdefs.mavlink
        acc, gyro, mag, pres = self.sensors()
        fields = 0x1FFF if k % mag_baro_every == 0 else 0x3F
        d = ep.pack(mavlink.MAVLink_hil_sensor_message(t_us, *acc, *gyro, *mag, pres, 0.0, 0.0, 15.0, fields, 0))
        if k % 25 == 0:
            lat, lon, alt, vn, ve, vd = self.gps()
            d += ep.pack(mavlink.MAVLink_hil_gps_message(t_us, 3, lat, lon, alt, 80, 65535, 0, vn, ve, vd, 65535, 12))
        if k % 10 == 3:
            lat, lon, alt, vn, ve, vd = self.gps()
            d = ep.pack(mavlink.MAVLink_hil_state_quaternion_message(
                t_us, list(self.q), *self.w, lat, lon, alt, vn, ve, vd, 0, 0, 0, 0, 0)) + d
        return d

    def gps(self, world_ne=(0.0, 0.0)):
        """(lat degE7, lon degE7, alt mm, vn, ve, vd cm/s) with the world origin at ``world_ne``."""
        n = self.pos[0] + world_ne[0] + self._n(0.3)
        e = self.pos[1] + world_ne[1] + self._n(0.3)
        lat, lon = mavdefs.gps_from_ned(n, e)
        alt = mavdefs.WORLD_ORIGIN_ALT_M - self.pos[2] + self._n(0.5)
        return (int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                int(round((self.vel[0] + self._n(0.05)) * 100)), int(round((self.vel[1] + self._n(0.05)) * 100)),
                int(round((self.vel[2] + self._n(0.05)) * 100)))


def _euler(q):
    w, x, y, z = q
    return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))

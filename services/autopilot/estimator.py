"""State estimator (pure core): attitude, local NED position/velocity from HIL_SENSOR and HIL_GPS.

Attitude: a Mahony complementary filter. Gyro integration, corrected towards the accelerometer's
specific-force direction (compensated with the GPS-derived acceleration, so sustained accelerations
do not pull the attitude level) and towards the magnetometer heading (yaw only). A gyro-bias
integrator removes slow drift.

Position/velocity: a fixed-gain observer per axis. Prediction with the rotated accelerometer at
every HIL_SENSOR; corrections from GPS (position and velocity, ~10 Hz) and baro (altitude).
The local origin is the first good GPS fix (as PX4's EKF origin: the drone's own start point).

Time is the messages' ``time_usec`` (sim time), never the wall clock.
"""

from __future__ import annotations

import math

from services.autopilot.mathx import NAN, qdcm, qfrom_dcm, qmul, qto_euler
from services.autopilot.params import Params
from services.common import mavlink as mavdefs
from services.common.vehicle import GRAVITY_MPS2

G = GRAVITY_MPS2
GPS_TIMEOUT_US = 1_000_000  # a GPS older than this is lost
GPS_REPLAY_WINDOW_US = 1_000_000  # as the core's SIM_RESTART_US
GPS_MIN_FIX = 3  # 3D fix
GPS_MIN_SATS = 6
GPS_MAX_EPH_M = 5.0
ORIGIN_FIXES = 10  # good fixes averaged into the local origin
ACC_TRUST_BAND = 0.25  # accelerometer tilt correction fades out beyond |f|/g - 1 of this
MAX_SENSOR_DT_S = 0.05  # a larger gap between HIL_SENSORs is not integrated
_sqrt, _atan2, _asin = math.sqrt, math.atan2, math.asin
_PI = math.pi
_TWO_PI = 2.0 * math.pi
_MAG_HEADING = math.atan2(mavdefs.WORLD_MAG_NED_GAUSS[1], mavdefs.WORLD_MAG_NED_GAUSS[0])  # reference heading
# HIL_SENSOR fields_updated bits
FU_ACC, FU_GYRO, FU_MAG, FU_BARO, FU_PALT = 0x007, 0x038, 0x1C0, 0x200, 0x800


def _flat(m) -> tuple:
    return (*m[0], *m[1], *m[2])


def baro_alt_m(abs_pressure_hpa: float) -> float:
    """ISA pressure altitude (m) of a static pressure in hPa."""
    return 44330.0 * (1.0 - (abs_pressure_hpa / 1013.25) ** 0.190295)


class Estimator:
    """Feed ``on_sensor`` with every HIL_SENSOR and ``on_gps`` with every HIL_GPS; read the attributes."""

    def __init__(self, params: Params | None = None):
        self.p = params or Params()
        self.reset()

    def reset(self) -> None:
        self.q = (1.0, 0.0, 0.0, 0.0)
        self._r = _flat(qdcm(self.q))  # qdcm(q) by rows, flat (one 9-tuple per step)
        self.roll = self.pitch = self.yaw = 0.0
        self.rates = (0.0, 0.0, 0.0)  # body FRD, bias-corrected, rad/s
        self.gyro_bias = [0.0, 0.0, 0.0]
        self.pos = [0.0, 0.0, 0.0]  # local NED, m
        self.vel = [0.0, 0.0, 0.0]  # local NED, m/s
        self.acc = (0.0, 0.0, 0.0)  # local NED kinematic acceleration, m/s^2
        self.att_ok = False
        self.origin_set = False
        self.origin_lat_deg = self.origin_lon_deg = self.origin_alt_m = NAN
        self.origin_world_ne = (0.0, 0.0)  # world north/east of the origin, m
        self.origin_world_up_m = 0.0  # origin height above the world ground
        self.t_us = 0  # time of the last HIL_SENSOR
        self.gps_t_us = -1
        self.gps_fix = 0
        self.gps_sats = 0
        self.gps_good_since_us = -1
        self.gps_innov_m = 0.0
        # GPS height minus the estimate, slowly learned (PX4's GNSS height bias with the baro as the height
        # reference, EKF2_HGT_REF): GPS height corrects only around it, so a wandering GPS altitude error
        # does not move the altitude, which the baro carries
        self.gps_hgt_bias_m = 0.0
        self.baro_offset = NAN  # baro altitude of the origin
        self.baro_alt = NAN
        self._gps_acc = (0.0, 0.0, 0.0)
        self._last_gps_vel = None
        self._origin_acc = [0.0, 0.0, 0.0, 0]
        self.sensor_count = 0
        self.gps_count = 0
        self.gps_raw = None  # the last HIL_GPS as received (GPS_RAW_INT telemetry)

    # -- inputs ----------------------------------------------------------------------------
    def on_sensor(self, t_us: int, acc, gyro, mag, abs_pressure_hpa: float, fields: int) -> None:
        """One HIL_SENSOR: acc m/s^2 and gyro rad/s in FRD, mag gauss FRD, pressure hPa."""
        # the per-step hot path: the rotations (mathx.rotate, rotate_t, qdcm, qnormalize, qto_euler) are
        # written out on the matrix elements, with the same operations in the same order
        dt = (t_us - self.t_us) * 1e-6 if self.sensor_count else 0.0
        self.t_us = t_us
        self.sensor_count += 1
        ax, ay, az = acc
        if not self.att_ok:
            self._init_attitude(acc, mag)
            if abs_pressure_hpa > 0.0:
                self.baro_alt = baro_alt_m(abs_pressure_hpa)
            return
        if dt <= 0.0 or dt > MAX_SENSOR_DT_S:
            return
        p = self.p
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._r
        bx, by, bz = self.gyro_bias
        gx, gy, gz = gyro[0] - bx, gyro[1] - by, gyro[2] - bz
        # --- accelerometer: measured vs expected specific-force direction (body frame) ---
        ex = ey = ez = 0.0
        an = _sqrt(ax * ax + ay * ay + az * az)
        if an > 1e-3:
            ga = self._gps_acc
            v0, v1, v2 = ga[0], ga[1], ga[2] - G
            # expected f in body: rotate_t(R, (ga_n, ga_e, ga_d - g))
            rx = r00 * v0 + r10 * v1 + r20 * v2
            ry = r01 * v0 + r11 * v1 + r21 * v2
            rz = r02 * v0 + r12 * v1 + r22 * v2
            rn = _sqrt(rx * rx + ry * ry + rz * rz)
            trust = 1.0 - abs(an / G - 1.0) / ACC_TRUST_BAND
            if rn > 1e-3 and trust > 0.0:
                k = p.EKF_ATT_KP * trust / (an * rn)
                ex = (ay * rz - az * ry) * k
                ey = (az * rx - ax * rz) * k
                ez = (ax * ry - ay * rx) * k
        # --- magnetometer: heading only ---
        if fields & FU_MAG:
            m0, m1, m2 = mag
            mn = r00 * m0 + r01 * m1 + r02 * m2  # rotate(R, mag)[0:2]
            me = r10 * m0 + r11 * m1 + r12 * m2
            if mn * mn + me * me > 1e-6:
                err = _atan2(me, mn) - _MAG_HEADING
                err = (err + _PI) % _TWO_PI - _PI
                k = -p.EKF_MAG_KP * err  # along NED z in body = third row of R
                ex += r20 * k
                ey += r21 * k
                ez += r22 * k
        ki = p.EKF_ATT_KI * dt
        self.gyro_bias[0] = bx - ex * ki
        self.gyro_bias[1] = by - ey * ki
        self.gyro_bias[2] = bz - ez * ki
        self.rates = (gx, gy, gz)
        wx, wy, wz = (gx + ex) * 0.5 * dt, (gy + ey) * 0.5 * dt, (gz + ez) * 0.5 * dt
        w, x, y, z = self.q
        w, x, y, z = (w - x * wx - y * wy - z * wz, x + w * wx + y * wz - z * wy,
                      y + w * wy - x * wz + z * wx, z + w * wz + x * wy - y * wx)
        n = _sqrt(w * w + x * x + y * y + z * z)  # qnormalize
        if n < 1e-12:
            w, x, y, z = 1.0, 0.0, 0.0, 0.0
        else:
            w, x, y, z = w / n, x / n, y / n, z / n
        self.q = (w, x, y, z)
        # qdcm(q)
        r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        self._r = (r00, r01, r02, r10, r11, r12, r20, r21, r22)
        # --- position / velocity prediction: rotate(R, acc) + gravity ---
        an_ = r00 * ax + r01 * ay + r02 * az
        ae_ = r10 * ax + r11 * ay + r12 * az
        ad_ = (r20 * ax + r21 * ay + r22 * az) + G
        self.acc = (an_, ae_, ad_)
        pos, vel = self.pos, self.vel
        h = 0.5 * dt * dt
        pos[0] += vel[0] * dt + an_ * h
        pos[1] += vel[1] * dt + ae_ * h
        pos[2] += vel[2] * dt + ad_ * h
        vel[0] += an_ * dt
        vel[1] += ae_ * dt
        vel[2] += ad_ * dt
        # --- baro ---
        if abs_pressure_hpa > 0.0 and fields & FU_BARO:
            self.baro_alt = alt = baro_alt_m(abs_pressure_hpa)
            if self.origin_set and self.baro_offset == self.baro_offset:
                err = -(alt - self.baro_offset) - pos[2]
                kb = p.EKF_BARO_K
                pos[2] += kb * err
                vel[2] += kb * 0.5 * err
        # qto_euler(q) on the same matrix elements (2 (wx + yz) = r21, 1 - 2 (x^2 + y^2) = r22, ...)
        self.roll = _atan2(r21, r22)
        s = -r20
        self.pitch = _asin(-1.0 if s < -1.0 else 1.0 if s > 1.0 else s)
        self.yaw = _atan2(r10, r00)

    def health(self) -> tuple[bool, bool]:
        """(``converged``, ``gps_ok()``) with one GPS check (the core's per-step health)."""
        gps_ok = self.gps_ok()
        return self._converged(gps_ok), gps_ok

    def _init_attitude(self, acc, mag) -> None:
        ax, ay, az = acc
        an = math.sqrt(ax * ax + ay * ay + az * az)
        if an < 0.5 * G:
            return
        # NED down axis in body = -f/|f| (at rest the accelerometer reads -g along down)
        dx, dy, dz = -ax / an, -ay / an, -az / an
        mx, my, mz = mag
        # east = down x mag, north = east x down (all in body coordinates)
        ex_, ey_, ez_ = dy * mz - dz * my, dz * mx - dx * mz, dx * my - dy * mx
        en = math.sqrt(ex_ * ex_ + ey_ * ey_ + ez_ * ez_)
        if en < 1e-6:
            ex_, ey_, ez_ = (0.0, 1.0, 0.0) if abs(dy) < 0.9 else (1.0, 0.0, 0.0)
            en = 1.0
        ex_, ey_, ez_ = ex_ / en, ey_ / en, ez_ / en
        nx, ny, nz = ey_ * dz - ez_ * dy, ez_ * dx - ex_ * dz, ex_ * dy - ey_ * dx
        # rows of R (body -> NED) are the NED axes expressed in body coordinates
        q = qfrom_dcm(((nx, ny, nz), (ex_, ey_, ez_), (dx, dy, dz)))
        ref = mavdefs.WORLD_MAG_NED_GAUSS
        decl = math.atan2(ref[1], ref[0])
        if decl:
            q = qmul((math.cos(decl / 2), 0.0, 0.0, math.sin(decl / 2)), q)
        self.q = q
        self._r = _flat(qdcm(q))
        self.roll, self.pitch, self.yaw = qto_euler(q)
        self.att_ok = True

    def on_gps(self, t_us: int, fix_type: int, lat_e7: int, lon_e7: int, alt_mm: int,
               eph_cm: int, vn_cms: int, ve_cms: int, vd_cms: int, sats: int, epv_cm: int = 0xFFFF) -> None:
        """One HIL_GPS (lat/lon degE7, alt mm AMSL, NED velocity cm/s). A fix no newer than the last one
        fused (a lockstep re-send of the same step) is ignored: fusing it twice would change the estimate;
        one more than GPS_REPLAY_WINDOW_US older is a restarted simulation and is taken."""
        if 0 <= self.gps_t_us - t_us < GPS_REPLAY_WINDOW_US and self.gps_raw is not None:
            return
        self.gps_raw = (t_us, fix_type, lat_e7, lon_e7, alt_mm, eph_cm, vn_cms, ve_cms, vd_cms, sats, epv_cm)
        eph_m = eph_cm * 0.01 if eph_cm != 0xFFFF else 99.0
        good = fix_type >= GPS_MIN_FIX and sats >= GPS_MIN_SATS and eph_m <= GPS_MAX_EPH_M
        self.gps_fix = fix_type
        self.gps_sats = sats
        if not good:
            self.gps_good_since_us = -1
            return
        lat, lon, alt = lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3
        vel_m = (vn_cms * 0.01, ve_cms * 0.01, vd_cms * 0.01)
        if not self.origin_set:
            # the origin is the mean of the first ORIGIN_FIXES good fixes (the vehicle rests on its
            # start point): one noisy fix would offset the whole local frame by its error
            acc = self._origin_acc
            acc[0] += lat
            acc[1] += lon
            acc[2] += alt
            acc[3] += 1
            if acc[3] < ORIGIN_FIXES:
                self.gps_t_us = t_us
                return
            n_fix = acc[3]
            self.set_origin(acc[0] / n_fix, acc[1] / n_fix, acc[2] / n_fix)
            self.pos[:] = [0.0, 0.0, 0.0]
            self.vel[:] = list(vel_m)
            self.gps_good_since_us = -1
        n, e = mavdefs.ned_from_gps(lat, lon, self.origin_lat_deg, self.origin_lon_deg)
        d = self.origin_alt_m - alt
        if self.gps_t_us >= 0 and self._last_gps_vel is not None:
            gdt = (t_us - self.gps_t_us) * 1e-6
            if 0.0 < gdt < 0.5:
                lv = self._last_gps_vel
                a = 0.5  # low-pass of the differentiated GPS velocity
                ga = self._gps_acc
                self._gps_acc = tuple(ga[i] + a * ((vel_m[i] - lv[i]) / gdt - ga[i]) for i in range(3))
            else:
                self._gps_acc = (0.0, 0.0, 0.0)
        self._last_gps_vel = vel_m
        if self.gps_good_since_us < 0 or t_us - self.gps_t_us > GPS_TIMEOUT_US:
            self.gps_good_since_us = t_us
        self.gps_t_us = t_us
        self.gps_count += 1
        p = self.p
        kp, kv = p.EKF_GPS_POS_K, p.EKF_GPS_VEL_K
        pos, vel = self.pos, self.vel
        innov2 = 0.0
        kz = p.EKF_GPS_Z_K
        if self.baro_offset == self.baro_offset:  # the baro holds the height: learn GPS height's offset from it
            self.gps_hgt_bias_m += p.EKF_GPS_HB_K * ((d - pos[2]) - self.gps_hgt_bias_m)
        meas = (n, e, d - self.gps_hgt_bias_m)
        for i in range(3):
            ep = meas[i] - pos[i]
            innov2 += ep * ep
            k = kp if i < 2 else kz
            pos[i] += k * ep
            vel[i] += kv * (vel_m[i] - vel[i]) + 0.5 * k * ep
        self.gps_innov_m = math.sqrt(innov2)
        if self.baro_offset != self.baro_offset and self.baro_alt == self.baro_alt:
            self.baro_offset = self.baro_alt + pos[2]

    def set_origin(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        self.origin_lat_deg, self.origin_lon_deg, self.origin_alt_m = lat_deg, lon_deg, alt_m
        self.origin_world_ne = mavdefs.ned_from_gps(lat_deg, lon_deg)
        self.origin_world_up_m = alt_m - mavdefs.WORLD_ORIGIN_ALT_M
        self.origin_set = True

    # -- outputs ---------------------------------------------------------------------------
    @property
    def R(self) -> tuple:
        """Rotation matrix (rows) body -> NED of the attitude ``q`` (mathx.qdcm)."""
        r = self._r
        return (r[0:3], r[3:6], r[6:9])

    def gps_ok(self, t_us: int | None = None) -> bool:
        t = self.t_us if t_us is None else t_us
        return self.gps_good_since_us >= 0 and t - self.gps_t_us <= GPS_TIMEOUT_US

    @property
    def converged(self) -> bool:
        """Attitude initialised, origin set, GPS good for EKF_CONV_S and the last innovation small."""
        return self._converged(self.gps_ok())

    def _converged(self, gps_ok: bool) -> bool:
        return (self.att_ok and self.origin_set and gps_ok
                and self.t_us - self.gps_good_since_us >= self.p.EKF_CONV_S * 1e6
                and self.gps_innov_m < 3.0)

    def world_enu(self) -> tuple[float, float, float]:
        """Estimated position in the world frame (ENU, m; origin at the world centre on the ground)."""
        n0, e0 = self.origin_world_ne
        return (e0 + self.pos[1], n0 + self.pos[0], self.origin_world_up_m - self.pos[2])

    def global_position(self) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of the estimate."""
        lat, lon = mavdefs.gps_from_ned(self.pos[0], self.pos[1], self.origin_lat_deg, self.origin_lon_deg)
        return lat, lon, self.origin_alt_m - self.pos[2]

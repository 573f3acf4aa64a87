"""Multicopter control cascade (pure core), after PX4's PositionControl, AttitudeControl and RateControl.

position P -> velocity PID (anti-windup) -> acceleration -> thrust vector -> attitude (quaternion P)
-> body-rate PID -> torque (N m, FRD) and collective thrust (N).

Every stage is its own class with ``update(dt)``; state and setpoints are set as attributes first.
Setpoints follow PX4's trajectory_setpoint: NaN means 'not controlled'. ``check_setpoint`` returns
the reason a setpoint is unusable (or None): the adapter turns that into a NACK/failsafe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.autopilot.mathx import NAN, clamp, qmul
from services.autopilot.params import Params
from services.common import vehicle

G = vehicle.GRAVITY_MPS2
_INF = math.inf
# aerodynamic drag per unit mass (quadratic, linear) of the vehicle model: the velocity feed-forward
_DRAG_XY = (vehicle.DRAG_QUAD_XY / vehicle.MASS_KG, vehicle.DRAG_LIN_XY / vehicle.MASS_KG)
_DRAG_Z = (vehicle.DRAG_QUAD_Z / vehicle.MASS_KG, vehicle.DRAG_LIN_Z / vehicle.MASS_KG)
(_CQ_XY, _CL_XY), (_CQ_Z, _CL_Z) = _DRAG_XY, _DRAG_Z
_sqrt, _hypot, _sin, _cos, _acos, _asin = math.sqrt, math.hypot, math.sin, math.cos, math.acos, math.asin
_MAX_THRUST_N = vehicle.MAX_THRUST_N


def _fin(v: float) -> bool:
    return v == v and v != _INF and v != -_INF


@dataclass
class Setpoint:
    """A trajectory setpoint in local NED (m, m/s, m/s^2, rad, rad/s); NaN = not controlled."""

    pos: tuple = (NAN, NAN, NAN)
    vel: tuple = (NAN, NAN, NAN)
    acc: tuple = (NAN, NAN, NAN)
    yaw: float = NAN
    yawspeed: float = NAN


def check_setpoint(sp: Setpoint, params: Params) -> str | None:
    """Why ``sp`` cannot be flown (PX4 PositionControl::_inputValid plus range checks), or None."""
    vals = (*sp.pos, *sp.vel, *sp.acc, sp.yaw, sp.yawspeed)
    for v in vals:
        if v in (_INF, -_INF):
            return "infinite setpoint value"
    for i, axis in enumerate("xyz"):
        if not (_fin(sp.pos[i]) or _fin(sp.vel[i]) or _fin(sp.acc[i])):
            return f"axis {axis} has no position, velocity or acceleration setpoint"
    for name, v in (("position", sp.pos), ("velocity", sp.vel), ("acceleration", sp.acc)):
        if _fin(v[0]) != _fin(v[1]):
            return f"{name} x and y must both be set or both be NaN"
    p = params
    if any(_fin(v) and abs(v) > p.POS_ABS_MAX_M for v in sp.pos):
        return f"position beyond {p.POS_ABS_MAX_M:g} m"
    vx, vy, vz = sp.vel
    if _fin(vx) and math.hypot(vx, vy) > p.MPC_XY_VEL_MAX + 1e-6:
        return f"horizontal velocity {math.hypot(vx, vy):.2f} m/s above MPC_XY_VEL_MAX {p.MPC_XY_VEL_MAX:g}"
    if _fin(vz) and not -p.MPC_Z_VEL_MAX_UP - 1e-6 <= vz <= p.MPC_Z_VEL_MAX_DN + 1e-6:
        return f"vertical velocity {vz:.2f} m/s outside [-{p.MPC_Z_VEL_MAX_UP:g}, {p.MPC_Z_VEL_MAX_DN:g}]"
    ax, ay, az = sp.acc
    if _fin(ax) and math.hypot(ax, ay) > p.MPC_ACC_HOR_MAX + 1e-6:
        return f"horizontal acceleration above MPC_ACC_HOR_MAX {p.MPC_ACC_HOR_MAX:g}"
    if _fin(az) and not -p.MPC_ACC_UP_MAX - 1e-6 <= az <= p.MPC_ACC_DOWN_MAX + 1e-6:
        return f"vertical acceleration {az:.2f} outside [-{p.MPC_ACC_UP_MAX:g}, {p.MPC_ACC_DOWN_MAX:g}]"
    if _fin(sp.yaw) and abs(sp.yaw) > 4 * math.pi:
        return "yaw beyond 4 pi"
    if _fin(sp.yawspeed) and abs(sp.yawspeed) > math.radians(p.MC_YAWRATE_MAX) + 1e-6:
        return "yaw rate above MC_YAWRATE_MAX"
    return None


class PositionControl:
    """Position P with velocity feed-forward and saturation (PX4 PositionControl::_positionControl)."""

    def __init__(self, params: Params):
        self.p = params
        self.pos = (0.0, 0.0, 0.0)
        self.pos_sp = (NAN, NAN, NAN)
        self.vel_ff = (NAN, NAN, NAN)
        self.vel_max_xy = params.MPC_XY_VEL_MAX
        self.vel_max_up = params.MPC_Z_VEL_MAX_UP
        self.vel_max_dn = params.MPC_Z_VEL_MAX_DN
        self.vel_sp = (NAN, NAN, NAN)

    def update(self, dt: float) -> tuple:
        p = self.p
        kxy, kz = p.MPC_XY_P, p.MPC_Z_P
        px, py, pz = self.pos
        sx, sy, sz = self.pos_sp
        vx, vy, vz = self.vel_ff
        if sx == sx:
            v = (sx - px) * kxy
            vx = v if vx != vx else vx + v
        if sy == sy:
            v = (sy - py) * kxy
            vy = v if vy != vy else vy + v
        if sz == sz:
            v = (sz - pz) * kz
            vz = v if vz != vz else vz + v
        if vx == vx and vy == vy:
            n = _hypot(vx, vy)
            if n > self.vel_max_xy:
                s = self.vel_max_xy / n
                vx, vy = vx * s, vy * s
        if vz == vz:
            lo, hi = -self.vel_max_up, self.vel_max_dn
            vz = lo if vz < lo else hi if vz > hi else vz
        self.vel_sp = (vx, vy, vz)
        return self.vel_sp


class VelocityControl:
    """Velocity PID -> acceleration -> thrust vector, with PX4's anti-windup (PositionControl::_velocityControl).

Unlike PX4 it adds a drag feed-forward on the velocity setpoint (MPC_DRAG_FF, from vehicle.py's drag
model): the integrator then only carries wind and model error, so position steps do not overshoot
by the wound-up drag compensation.

    Output ``thr_sp``: normalised thrust vector in NED (collective 0..1 along it).
    """

    def __init__(self, params: Params):
        self.p = params
        self.vel = (0.0, 0.0, 0.0)
        self.vel_dot = (0.0, 0.0, 0.0)
        self.vel_sp = (0.0, 0.0, 0.0)
        self.acc_ff = (NAN, NAN, NAN)
        self.int = [0.0, 0.0, 0.0]
        self.acc_sp = (0.0, 0.0, 0.0)
        self.thr_sp = (0.0, 0.0, -params.MPC_THR_HOVER)
        self.update_params()

    def update_params(self) -> None:
        """Recompute what is derived from the parameters (after a PARAM_SET)."""
        self.tilt_max = math.radians(self.p.MPC_TILTMAX_AIR)
        self.cos_tilt_max = math.cos(self.tilt_max)

    def reset(self) -> None:
        self.int = [0.0, 0.0, 0.0]

    def reset_xy(self) -> None:
        self.int[0] = self.int[1] = 0.0

    def update(self, dt: float) -> tuple:
        p = self.p
        kp_xy, ki_xy, kd_xy = p.MPC_XY_VEL_P_ACC, p.MPC_XY_VEL_I_ACC, p.MPC_XY_VEL_D_ACC
        kp_z, ki_z, kd_z = p.MPC_Z_VEL_P_ACC, p.MPC_Z_VEL_I_ACC, p.MPC_Z_VEL_D_ACC
        hover = p.MPC_THR_HOVER
        drag_ff = p.MPC_DRAG_FF
        it = self.int
        v0, v1, v2 = self.vel
        s0, s1, s2 = self.vel_sp
        d0, d1, d2 = self.vel_dot
        a0, a1, a2 = self.acc_ff
        e0, a0 = _vel_axis(s0, v0, it[0], d0, kp_xy, kd_xy, drag_ff, _CQ_XY, _CL_XY, a0)
        e1, a1 = _vel_axis(s1, v1, it[1], d1, kp_xy, kd_xy, drag_ff, _CQ_XY, _CL_XY, a1)
        e2, a2 = _vel_axis(s2, v2, it[2], d2, kp_z, kd_z, drag_ff, _CQ_Z, _CL_Z, a2)
        # acceleration saturation (the anti-windup below sees the unsaturated request)
        req_x, req_y = a0, a1
        axy = _hypot(a0, a1)
        if axy > p.MPC_ACC_HOR_MAX:
            s = p.MPC_ACC_HOR_MAX / axy
            a0 *= s
            a1 *= s
        req_z = a2
        lo, hi = -p.MPC_ACC_UP_MAX, p.MPC_ACC_DOWN_MAX
        a2 = lo if req_z < lo else hi if req_z > hi else req_z
        if (req_z < a2 and e2 < 0.0) or (req_z > a2 and e2 > 0.0):
            e2 = 0.0  # acceleration-limited: do not wind the vertical integrator
        self.acc_sp = (a0, a1, a2)
        # acceleration -> thrust direction with tilt limit (PositionControl::_accelerationControl)
        bx, by, bz = -a0, -a1, G
        n = _sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = bx / n, by / n, bz / n
        if bz < self.cos_tilt_max:
            rn = _hypot(bx, by)
            if rn < 1e-9:
                bx, by, rn = 1.0, 0.0, 1.0
            st, ct = _sin(self.tilt_max), _cos(self.tilt_max)
            bx, by, bz = st * bx / rn, st * by / rn, ct
        thrust_ned_z = a2 * (hover / G) - hover
        coll = thrust_ned_z / bz
        thr_min, thr_max = p.MPC_THR_MIN, p.MPC_THR_MAX
        c_max = -thr_min
        coll = c_max if c_max < coll else coll  # min(coll, -MPC_THR_MIN)
        tx, ty, tz = bx * coll, by * coll, bz * coll
        # vertical anti-windup
        if (tz >= -thr_min and e2 >= 0.0) or (tz <= -thr_max and e2 <= 0.0):
            e2 = 0.0
        # horizontal thrust limit after prioritising vertical
        if tz < -thr_max:
            tz = -thr_max
        mxy2 = thr_max * thr_max - tz * tz
        mxy = _sqrt(mxy2) if mxy2 > 0.0 else 0.0
        txy = _hypot(tx, ty)
        if txy > mxy:
            s = mxy / txy
            tx, ty = tx * s, ty * s
        self.thr_sp = (tx, ty, tz)
        # horizontal anti-windup: no integration while the request is saturated (acceleration or
        # thrust limit). PX4's tracking anti-windup assumes jerk-limited setpoints; offboard clients
        # here may step positions by tens of metres, where it winds the integrator backwards.
        k = G / hover
        px, py = tx * k, ty * k
        if req_x * req_x + req_y * req_y > (px * px + py * py) * 1.0001 + 1e-6:
            e0 = e1 = 0.0
        ix, iy = it[0] + e0 * ki_xy * dt, it[1] + e1 * ki_xy * dt
        n = _hypot(ix, iy)
        lim = p.MPC_XY_INT_LIM
        if n > lim:
            ix, iy = ix * lim / n, iy * lim / n
        it[0], it[1] = ix, iy
        iz = it[2] + e2 * ki_z * dt
        it[2] = -G if iz < -G else G if iz > G else iz
        return self.thr_sp


def _vel_axis(sp, v, integ, vdot, kp, kd, drag_ff, cq, cl, ff):
    """One axis of the velocity PID: (error, acceleration setpoint incl. drag feed-forward). A NaN
    setpoint (not controlled) gives error 0 and leaves the acceleration feed-forward ``ff`` (0 if unset)."""
    if sp == sp:
        e = sp - v
        a = e * kp + integ - vdot * kd + drag_ff * (cq * abs(sp) + cl) * sp
        return e, (a if ff != ff else ff + a)
    return 0.0, (0.0 if ff != ff else ff)


def thrust_to_attitude(thr_sp: tuple, yaw_sp: float) -> tuple:
    """Attitude quaternion whose body z axis opposes ``thr_sp`` with heading ``yaw_sp`` (ControlMath::bodyzToAttitude)."""
    tx, ty, tz = thr_sp
    n = _sqrt(tx * tx + ty * ty + tz * tz)
    if n < 1e-6:
        zx, zy, zz = 0.0, 0.0, 1.0
    else:
        zx, zy, zz = -tx / n, -ty / n, -tz / n
    y0, y1, y2 = -_sin(yaw_sp), _cos(yaw_sp), 0.0
    xx, xy, xz = y1 * zz - y2 * zy, y2 * zx - y0 * zz, y0 * zy - y1 * zx
    if zz < 0.0:
        xx, xy, xz = -xx, -xy, -xz
    xn = _sqrt(xx * xx + xy * xy + xz * xz)
    if xn < 1e-6:
        xx, xy, xz, xn = 0.0, 0.0, 1.0, 1.0
    xx, xy, xz = xx / xn, xy / xn, xz / xn
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    # qfrom_dcm(((xx, yx, zx), (xy, yy, zy), (xz, yz, zz))) written out (same branches and operations)
    tr = xx + yy + zz
    if tr > 0.0:
        s = _sqrt(tr + 1.0) * 2.0
        w, x, y, z = 0.25 * s, (yz - zy) / s, (zx - xz) / s, (xy - yx) / s
    elif xx > yy and xx > zz:
        s = _sqrt(1.0 + xx - yy - zz) * 2.0
        w, x, y, z = (yz - zy) / s, 0.25 * s, (yx + xy) / s, (zx + xz) / s
    elif yy > zz:
        s = _sqrt(1.0 + yy - xx - zz) * 2.0
        w, x, y, z = (zx - xz) / s, (yx + xy) / s, 0.25 * s, (zy + yz) / s
    else:
        s = _sqrt(1.0 + zz - xx - yy) * 2.0
        w, x, y, z = (xy - yx) / s, (zx + xz) / s, (zy + yz) / s, 0.25 * s
    n = _sqrt(w * w + x * x + y * y + z * z)  # qnormalize
    if n < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    return (w / n, x / n, y / n, z / n)


class AttitudeControl:
    """Quaternion attitude P with yaw de-prioritised (PX4 AttitudeControl::update) -> body rate setpoint."""

    def __init__(self, params: Params):
        self.p = params
        self.update_params()
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.q_sp = (1.0, 0.0, 0.0, 0.0)
        self.yawspeed_sp = NAN
        self.rate_sp = (0.0, 0.0, 0.0)

    def update_params(self) -> None:
        """Recompute the gains and limits from the parameters (at start and after a PARAM_SET)."""
        p = self.p
        rp = 0.5 * (p.MC_ROLL_P + p.MC_PITCH_P)
        self.gain = (p.MC_ROLL_P, p.MC_PITCH_P, rp)
        self.yaw_w = clamp(p.MC_YAW_P / rp, 0.0, 1.0) if rp > 0 else 0.0
        self.rate_lim = (math.radians(p.MC_ROLLRATE_MAX), math.radians(p.MC_PITCHRATE_MAX),
                         math.radians(p.MC_YAWRATE_MAX))

    def update(self, dt: float) -> tuple:
        # mathx's qdcm_z, qfrom_two_vectors, qconj, qcanonical and clamp written out (per-step hot path),
        # with the same operations in the same order; the Hamilton products are qmul's
        q = self.q
        qw, qx, qy, qz = q
        dw, dx, dy, dz = qd = self.q_sp
        # e_z, e_z_d: body z axes in NED of the attitude and of its setpoint
        u0, u1, u2 = 2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)
        v0, v1, v2 = 2 * (dx * dz + dw * dy), 2 * (dy * dz - dw * dx), 1 - 2 * (dx * dx + dy * dy)
        # qd_red = qfrom_two_vectors(e_z, e_z_d)
        cx = u1 * v2 - u2 * v1
        cy = u2 * v0 - u0 * v2
        cz = u0 * v1 - u1 * v0
        d = u0 * v0 + u1 * v1 + u2 * v2
        if d < -1.0 + 1e-6:  # opposite: rotate about any perpendicular axis
            rw, rx, ry, rz = (0.0, -u1, u0, 0.0) if abs(u0) > abs(u2) else (0.0, 0.0, -u2, u1)
        else:
            rw, rx, ry, rz = 1.0 + d, cx, cy, cz
        n = _sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
        if n < 1e-12:
            rw, rx, ry, rz = 1.0, 0.0, 0.0, 0.0
        else:
            rw, rx, ry, rz = rw / n, rx / n, ry / n, rz / n
        if abs(rx) > 1 - 1e-5 or abs(ry) > 1 - 1e-5:
            qd_red = qd
        else:
            qd_red = qmul((rw, rx, ry, rz), q)
        rw, rx, ry, rz = qd_red
        # q_mix = qcanonical(conj(qd_red) * qd)
        m0, _m1, _m2, m3 = qmul((rw, -rx, -ry, -rz), qd)
        if not m0 >= 0.0:
            m0, m3 = -m0, -m3
        w0 = -1.0 if m0 < -1.0 else 1.0 if m0 > 1.0 else m0
        w3 = -1.0 if m3 < -1.0 else 1.0 if m3 > 1.0 else m3
        yw = self.yaw_w
        # qd = qd_red * (yaw part), qe = qcanonical(conj(q) * qd)
        qd = qmul(qd_red, (_cos(yw * _acos(w0)), 0.0, 0.0, _sin(yw * _asin(w3))))
        aw, ax, ay, az = qc = (qw, -qx, -qy, -qz)
        e0, e1, e2, e3 = qmul(qc, qd)
        if not e0 >= 0.0:
            e1, e2, e3 = -e1, -e2, -e3
        kx, ky, kz = self.gain
        rx, ry, rz = 2.0 * e1 * kx, 2.0 * e2 * ky, 2.0 * e3 * kz
        ys = self.yawspeed_sp
        if ys == ys:  # + yaw rate feed-forward along NED z in body: qdcm_z(conj(q))
            zx, zy, zz = 2 * (ax * az + aw * ay), 2 * (ay * az - aw * ax), 1 - 2 * (ax * ax + ay * ay)
            rx, ry, rz = rx + zx * ys, ry + zy * ys, rz + zz * ys
        lx, ly, lz = self.rate_lim
        self.rate_sp = (-lx if rx < -lx else lx if rx > lx else rx,
                        -ly if ry < -ly else ly if ry > ly else ry,
                        -lz if rz < -lz else lz if rz > lz else rz)
        return self.rate_sp


class RateControl:
    """Body-rate PID in angular-acceleration units, times inertia -> torque N m (FRD).

    The integrator is clamped (MC_RATE_INT_LIM) and frozen on an axis the mixer reports saturated.
    """

    D_LPF = 0.5  # derivative low-pass coefficient per step

    def __init__(self, params: Params):
        self.p = params
        self.update_params()
        self.J = vehicle.INERTIA_KGM2
        self.rates = (0.0, 0.0, 0.0)
        self.rate_sp = (0.0, 0.0, 0.0)
        self.saturated = (False, False, False)
        self.int = [0.0, 0.0, 0.0]
        self._last = None
        self._d = [0.0, 0.0, 0.0]
        self.torque = (0.0, 0.0, 0.0)

    def update_params(self) -> None:
        """Recompute the gains from the parameters (at start and after a PARAM_SET)."""
        p = self.p
        self.kp = (p.MC_RR_P, p.MC_RR_P, p.MC_YR_P)
        self.ki = (p.MC_RR_I, p.MC_RR_I, p.MC_YR_I)
        self.kd = (p.MC_RR_D, p.MC_RR_D, 0.0)

    def reset(self) -> None:
        self.int = [0.0, 0.0, 0.0]
        self._last = None
        self._d = [0.0, 0.0, 0.0]

    def update(self, dt: float, integrate: bool = True) -> tuple:
        it, d = self.int, self._d
        r = self.rates
        wx, wy, wz = r
        sx, sy, sz = self.rate_sp
        last = self._last
        lx, ly, lz = r if last is None else last
        lim = self.p.MC_RATE_INT_LIM
        a = self.D_LPF
        ex, ey, ez = sx - wx, sy - wy, sz - wz
        if dt > 0.0:
            d[0] += a * ((wx - lx) / dt - d[0])
            d[1] += a * ((wy - ly) / dt - d[1])
            d[2] += a * ((wz - lz) / dt - d[2])
            if integrate:
                sat = self.saturated
                ki = self.ki
                if not sat[0]:
                    v = it[0] + ex * ki[0] * dt
                    it[0] = -lim if v < -lim else lim if v > lim else v
                if not sat[1]:
                    v = it[1] + ey * ki[1] * dt
                    it[1] = -lim if v < -lim else lim if v > lim else v
                if not sat[2]:
                    v = it[2] + ez * ki[2] * dt
                    it[2] = -lim if v < -lim else lim if v > lim else v
        kp, kd = self.kp, self.kd
        jx, jy, jz = self.J
        self._last = r
        # PID x inertia, plus the gyroscopic compensation omega x J omega
        self.torque = ((kp[0] * ex + it[0] - kd[0] * d[0]) * jx + wy * wz * (jz - jy),
                       (kp[1] * ey + it[1] - kd[1] * d[1]) * jy + wz * wx * (jx - jz),
                       (kp[2] * ez + it[2] - kd[2] * d[2]) * jz + wx * wy * (jy - jx))
        return self.torque


#: Position/velocity loops run at the IMU rate / this (250 Hz / 2 = 125 Hz; PX4's EKF2 output,
#: which drives mc_pos_control, is ~100 Hz); attitude and rate loops at the IMU rate.
OUTER_LOOP_DIVIDER = 2


class Cascade:
    """The whole cascade for one vehicle: feed state and a setpoint, get (thrust N, torque N m)."""

    def __init__(self, params: Params, outer_divider: int = OUTER_LOOP_DIVIDER):
        self.p = params
        self.pos_ctl = PositionControl(params)
        self.vel_ctl = VelocityControl(params)
        self.att_ctl = AttitudeControl(params)
        self.rate_ctl = RateControl(params)
        self.yaw_sp = 0.0
        self.thrust_n = 0.0
        self.collective = 0.0
        self.outer_divider = max(1, int(outer_divider))
        self._calls = 0
        self._dt_outer = 0.0
        self._thr = (0.0, 0.0, 0.0)
        self._q_sp = (1.0, 0.0, 0.0, 0.0)
        self._collective = self._thrust_n = 0.0

    def update_params(self) -> None:
        for stage in (self.vel_ctl, self.att_ctl, self.rate_ctl):
            stage.update_params()

    def reset(self) -> None:
        self.vel_ctl.reset()
        self.rate_ctl.reset()
        self._calls = 0  # the next update runs the outer loops at once
        self._dt_outer = 0.0

    def update(self, dt: float, sp: Setpoint, pos, vel, acc, q, rates, yaw: float) -> tuple:
        """One control step. ``sp`` must have passed ``check_setpoint``; returns (thrust N, (tx, ty, tz) N m).

        Position and velocity control (and the thrust-vector attitude setpoint) run every
        ``outer_divider``-th call, as PX4 runs mc_pos_control at the estimator's output rate;
        attitude and rate control run on every call (the IMU rate)."""
        pc, vc, ac, rc = self.pos_ctl, self.vel_ctl, self.att_ctl, self.rate_ctl
        self._dt_outer += dt
        if sp.yaw == sp.yaw:
            self.yaw_sp = sp.yaw
        elif sp.yawspeed == sp.yawspeed:
            self.yaw_sp += sp.yawspeed * dt
        if self._calls % self.outer_divider == 0:
            dto, self._dt_outer = self._dt_outer, 0.0
            pc.pos = pos
            pc.pos_sp = sp.pos
            pc.vel_ff = sp.vel
            vel_sp = pc.update(dto)
            vc.vel = vel
            vc.vel_dot = acc
            vc.vel_sp = vel_sp
            vc.acc_ff = sp.acc
            self._thr = thr = vc.update(dto)
            self._q_sp = thrust_to_attitude(thr, self.yaw_sp)
            self._collective = c = _sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2])
            self._thrust_n = c * 4.0 * _MAX_THRUST_N
        self._calls += 1
        ac.q = q
        ac.q_sp = self._q_sp
        ac.yawspeed_sp = sp.yawspeed
        rc.rate_sp = ac.update(dt)
        rc.rates = rates
        torque = rc.update(dt)
        self.collective = self._collective  # of the thrust vector, which changes with the outer loops only
        self.thrust_n = thrust_n = self._thrust_n
        return thrust_n, torque

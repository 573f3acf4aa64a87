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

from services.autopilot.mathx import NAN, clamp, qcanonical, qconj, qdcm_z, qfrom_dcm, qfrom_two_vectors, qmul
from services.autopilot.params import Params
from services.common import vehicle

G = vehicle.GRAVITY_MPS2
_INF = math.inf
# aerodynamic drag per unit mass (quadratic, linear) of the vehicle model: the velocity feed-forward
_DRAG_XY = (vehicle.DRAG_QUAD_XY / vehicle.MASS_KG, vehicle.DRAG_LIN_XY / vehicle.MASS_KG)
_DRAG_Z = (vehicle.DRAG_QUAD_Z / vehicle.MASS_KG, vehicle.DRAG_LIN_Z / vehicle.MASS_KG)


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
        pos, sp, ff = self.pos, self.pos_sp, self.vel_ff
        kxy, kz = p.MPC_XY_P, p.MPC_Z_P
        out = [ff[0], ff[1], ff[2]]
        for i, k in ((0, kxy), (1, kxy), (2, kz)):
            if sp[i] == sp[i]:
                v = (sp[i] - pos[i]) * k
                out[i] = v if out[i] != out[i] else out[i] + v
        vx, vy, vz = out
        if vx == vx and vy == vy:
            n = math.hypot(vx, vy)
            if n > self.vel_max_xy:
                s = self.vel_max_xy / n
                vx, vy = vx * s, vy * s
        if vz == vz:
            vz = clamp(vz, -self.vel_max_up, self.vel_max_dn)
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
        self.tilt_max = math.radians(params.MPC_TILTMAX_AIR)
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
        vel, vsp, vd, ff, it = self.vel, self.vel_sp, self.vel_dot, self.acc_ff, self.int
        err = [0.0, 0.0, 0.0]
        acc = [ff[0], ff[1], ff[2]]
        for i, kp, kd in ((0, kp_xy, kd_xy), (1, kp_xy, kd_xy), (2, kp_z, kd_z)):
            if vsp[i] == vsp[i]:
                e = vsp[i] - vel[i]
                err[i] = e
                v = vsp[i]
                cq, cl = (_DRAG_XY if i < 2 else _DRAG_Z)
                a = e * kp + it[i] - vd[i] * kd + drag_ff * (cq * abs(v) + cl) * v
                acc[i] = a if acc[i] != acc[i] else acc[i] + a
            elif acc[i] != acc[i]:
                acc[i] = 0.0
        # acceleration saturation (the anti-windup below sees the unsaturated request)
        req_x, req_y = acc[0], acc[1]
        axy = math.hypot(acc[0], acc[1])
        if axy > p.MPC_ACC_HOR_MAX:
            s = p.MPC_ACC_HOR_MAX / axy
            acc[0] *= s
            acc[1] *= s
        req_z = acc[2]
        acc[2] = clamp(req_z, -p.MPC_ACC_UP_MAX, p.MPC_ACC_DOWN_MAX)
        if (req_z < acc[2] and err[2] < 0.0) or (req_z > acc[2] and err[2] > 0.0):
            err[2] = 0.0  # acceleration-limited: do not wind the vertical integrator
        self.acc_sp = (acc[0], acc[1], acc[2])
        # acceleration -> thrust direction with tilt limit (PositionControl::_accelerationControl)
        bx, by, bz = -acc[0], -acc[1], G
        n = math.sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = bx / n, by / n, bz / n
        if bz < self.cos_tilt_max:
            rn = math.hypot(bx, by)
            if rn < 1e-9:
                bx, by, rn = 1.0, 0.0, 1.0
            st, ct = math.sin(self.tilt_max), math.cos(self.tilt_max)
            bx, by, bz = st * bx / rn, st * by / rn, ct
        thrust_ned_z = acc[2] * (hover / G) - hover
        coll = thrust_ned_z / bz
        coll = min(coll, -p.MPC_THR_MIN)
        tx, ty, tz = bx * coll, by * coll, bz * coll
        # vertical anti-windup
        if (tz >= -p.MPC_THR_MIN and err[2] >= 0.0) or (tz <= -p.MPC_THR_MAX and err[2] <= 0.0):
            err[2] = 0.0
        # horizontal thrust limit after prioritising vertical
        if tz < -p.MPC_THR_MAX:
            tz = -p.MPC_THR_MAX
        mxy2 = p.MPC_THR_MAX * p.MPC_THR_MAX - tz * tz
        mxy = math.sqrt(mxy2) if mxy2 > 0.0 else 0.0
        txy = math.hypot(tx, ty)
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
            err[0] = err[1] = 0.0
        ix, iy = it[0] + err[0] * ki_xy * dt, it[1] + err[1] * ki_xy * dt
        n = math.hypot(ix, iy)
        lim = p.MPC_XY_INT_LIM
        if n > lim:
            ix, iy = ix * lim / n, iy * lim / n
        it[0], it[1] = ix, iy
        it[2] = clamp(it[2] + err[2] * ki_z * dt, -G, G)
        return self.thr_sp


def thrust_to_attitude(thr_sp: tuple, yaw_sp: float) -> tuple:
    """Attitude quaternion whose body z axis opposes ``thr_sp`` with heading ``yaw_sp`` (ControlMath::bodyzToAttitude)."""
    tx, ty, tz = thr_sp
    n = math.sqrt(tx * tx + ty * ty + tz * tz)
    if n < 1e-6:
        zx, zy, zz = 0.0, 0.0, 1.0
    else:
        zx, zy, zz = -tx / n, -ty / n, -tz / n
    yc = (-math.sin(yaw_sp), math.cos(yaw_sp), 0.0)
    xx, xy, xz = yc[1] * zz - yc[2] * zy, yc[2] * zx - yc[0] * zz, yc[0] * zy - yc[1] * zx
    if zz < 0.0:
        xx, xy, xz = -xx, -xy, -xz
    xn = math.sqrt(xx * xx + xy * xy + xz * xz)
    if xn < 1e-6:
        xx, xy, xz, xn = 0.0, 0.0, 1.0, 1.0
    xx, xy, xz = xx / xn, xy / xn, xz / xn
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    return qfrom_dcm(((xx, yx, zx), (xy, yy, zy), (xz, yz, zz)))


class AttitudeControl:
    """Quaternion attitude P with yaw de-prioritised (PX4 AttitudeControl::update) -> body rate setpoint."""

    def __init__(self, params: Params):
        p = params
        self.p = p
        rp = 0.5 * (p.MC_ROLL_P + p.MC_PITCH_P)
        self.gain = (p.MC_ROLL_P, p.MC_PITCH_P, rp)
        self.yaw_w = clamp(p.MC_YAW_P / rp, 0.0, 1.0) if rp > 0 else 0.0
        self.rate_lim = (math.radians(p.MC_ROLLRATE_MAX), math.radians(p.MC_PITCHRATE_MAX),
                         math.radians(p.MC_YAWRATE_MAX))
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.q_sp = (1.0, 0.0, 0.0, 0.0)
        self.yawspeed_sp = NAN
        self.rate_sp = (0.0, 0.0, 0.0)

    def update(self, dt: float) -> tuple:
        q, qd = self.q, self.q_sp
        e_z, e_z_d = qdcm_z(q), qdcm_z(qd)
        qd_red = qfrom_two_vectors(e_z, e_z_d)
        if abs(qd_red[1]) > 1 - 1e-5 or abs(qd_red[2]) > 1 - 1e-5:
            qd_red = qd
        else:
            qd_red = qmul(qd_red, q)
        q_mix = qcanonical(qmul(qconj(qd_red), qd))
        w0, w3 = clamp(q_mix[0], -1.0, 1.0), clamp(q_mix[3], -1.0, 1.0)
        yw = self.yaw_w
        qd = qmul(qd_red, (math.cos(yw * math.acos(w0)), 0.0, 0.0, math.sin(yw * math.asin(w3))))
        qe = qcanonical(qmul(qconj(q), qd))
        kx, ky, kz = self.gain
        rx, ry, rz = 2.0 * qe[1] * kx, 2.0 * qe[2] * ky, 2.0 * qe[3] * kz
        ys = self.yawspeed_sp
        if ys == ys:
            zx, zy, zz = qdcm_z(qconj(q))
            rx, ry, rz = rx + zx * ys, ry + zy * ys, rz + zz * ys
        lx, ly, lz = self.rate_lim
        self.rate_sp = (clamp(rx, -lx, lx), clamp(ry, -ly, ly), clamp(rz, -lz, lz))
        return self.rate_sp


class RateControl:
    """Body-rate PID in angular-acceleration units, times inertia -> torque N m (FRD).

    The integrator is clamped (MC_RATE_INT_LIM) and frozen on an axis the mixer reports saturated.
    """

    D_LPF = 0.5  # derivative low-pass coefficient per step

    def __init__(self, params: Params):
        p = params
        self.p = p
        self.kp = (p.MC_RR_P, p.MC_RR_P, p.MC_YR_P)
        self.ki = (p.MC_RR_I, p.MC_RR_I, p.MC_YR_I)
        self.kd = (p.MC_RR_D, p.MC_RR_D, 0.0)
        self.J = vehicle.INERTIA_KGM2
        self.rates = (0.0, 0.0, 0.0)
        self.rate_sp = (0.0, 0.0, 0.0)
        self.saturated = (False, False, False)
        self.int = [0.0, 0.0, 0.0]
        self._last = None
        self._d = [0.0, 0.0, 0.0]
        self.torque = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        self.int = [0.0, 0.0, 0.0]
        self._last = None
        self._d = [0.0, 0.0, 0.0]

    def update(self, dt: float, integrate: bool = True) -> tuple:
        r, sp, it, d = self.rates, self.rate_sp, self.int, self._d
        last = self._last or r
        lim = self.p.MC_RATE_INT_LIM
        out = [0.0, 0.0, 0.0]
        a = self.D_LPF
        for i in range(3):
            e = sp[i] - r[i]
            if dt > 0.0:
                d[i] += a * ((r[i] - last[i]) / dt - d[i])
            if integrate and not self.saturated[i] and dt > 0.0:
                it[i] = clamp(it[i] + e * self.ki[i] * dt, -lim, lim)
            out[i] = (self.kp[i] * e + it[i] - self.kd[i] * d[i]) * self.J[i]
        self._last = r
        # gyroscopic compensation: omega x J omega
        wx, wy, wz = r
        jx, jy, jz = self.J
        self.torque = (out[0] + wy * wz * (jz - jy),
                       out[1] + wz * wx * (jx - jz),
                       out[2] + wx * wy * (jy - jx))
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
            self._thr = vc.update(dto)
            self._q_sp = thrust_to_attitude(self._thr, self.yaw_sp)
        self._calls += 1
        thr = self._thr
        ac.q = q
        ac.q_sp = self._q_sp
        ac.yawspeed_sp = sp.yawspeed
        rc.rate_sp = ac.update(dt)
        rc.rates = rates
        torque = rc.update(dt)
        self.collective = math.sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2])
        self.thrust_n = self.collective * 4.0 * vehicle.MAX_THRUST_N
        return self.thrust_n, torque

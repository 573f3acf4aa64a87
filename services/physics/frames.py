"""Frame conversions on plain tuples (the hot loop avoids numpy for 3-vectors).

World: ENU (x east, y north, z up), as SDF/pybullet. PX4 local: NED. Body: FLU in pybullet,
FRD in PX4/MAVLink. pybullet quaternions are (x, y, z, w); messages use (w, x, y, z).
"""

from __future__ import annotations

import math

from services.common.quat import qmul

Vec3 = tuple[float, float, float]
Mat3 = tuple[float, float, float, float, float, float, float, float, float]  # row-major

_S = math.sqrt(0.5)
# q_ned_enu (w, x, y, z): 180 deg about (x+y)/sqrt2 swaps x/y and flips z
Q_NED_ENU = (0.0, _S, _S, 0.0)
# q_flu_frd: 180 deg about x
Q_FLU_FRD = (0.0, 1.0, 0.0, 0.0)


def enu_to_ned(v: Vec3) -> Vec3:
    return (v[1], v[0], -v[2])


def ned_to_enu(v: Vec3) -> Vec3:
    return (v[1], v[0], -v[2])


def flu_to_frd(v: Vec3) -> Vec3:
    return (v[0], -v[1], -v[2])


frd_to_flu = flu_to_frd


def rot_from_xyzw(q) -> Mat3:
    """Rotation matrix (body -> world) of a pybullet quaternion (x, y, z, w)."""
    x, y, z, w = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return (1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy))


def rotate(r: Mat3, v: Vec3) -> Vec3:
    """r @ v (body -> world for a body->world matrix)."""
    return (r[0] * v[0] + r[1] * v[1] + r[2] * v[2],
            r[3] * v[0] + r[4] * v[1] + r[5] * v[2],
            r[6] * v[0] + r[7] * v[1] + r[8] * v[2])


def rotate_t(r: Mat3, v: Vec3) -> Vec3:
    """r.T @ v (world -> body for a body->world matrix)."""
    return (r[0] * v[0] + r[3] * v[1] + r[6] * v[2],
            r[1] * v[0] + r[4] * v[1] + r[7] * v[2],
            r[2] * v[0] + r[5] * v[1] + r[8] * v[2])


quat_mul = qmul  # Hamilton product of (w, x, y, z) quaternions (services.common.quat)


def xyzw_to_wxyz(q) -> tuple[float, float, float, float]:
    return (q[3], q[0], q[1], q[2])


def quat_ned_frd(q_enu_flu_xyzw) -> tuple[float, float, float, float]:
    """Attitude as PX4 wants it (FRD body -> NED, w x y z) from pybullet's FLU -> ENU (x y z w)."""
    q = quat_mul(quat_mul(Q_NED_ENU, xyzw_to_wxyz(q_enu_flu_xyzw)), Q_FLU_FRD)
    if q[0] < 0:  # canonical sign
        q = (-q[0], -q[1], -q[2], -q[3])
    return q


def euler_from_quat_wxyz(q) -> Vec3:
    """(roll, pitch, yaw) in radians, ZYX convention, of a (w, x, y, z) quaternion."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return (roll, pitch, yaw)


def quat_wxyz_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def yaw_ned_from_enu(yaw_enu_rad: float) -> float:
    """Heading in NED (0 north, +pi/2 east) of an ENU yaw (0 east, +pi/2 north)."""
    y = math.pi / 2 - yaw_enu_rad
    return math.atan2(math.sin(y), math.cos(y))

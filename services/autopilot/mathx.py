"""Small float math for 3-vectors and quaternions (numpy is slow for 3-vectors in CPython).

Quaternions are tuples (w, x, y, z) rotating body FRD into local NED (PX4's convention).
"""

from __future__ import annotations

import math

from services.common.quat import qmul  # noqa: F401  (re-exported for the autopilot)

NAN = float("nan")


def qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


def qnormalize(q):
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    return (w / n, x / n, y / n, z / n)


def qcanonical(q):
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


def qdcm(q):
    """Rotation matrix (rows) body -> NED."""
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def qdcm_z(q):
    """Third column of the rotation matrix: body z axis expressed in NED."""
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def qfrom_euler(roll, pitch, yaw):
    cr, sr = math.cos(roll * 0.5), math.sin(roll * 0.5)
    cp, sp = math.cos(pitch * 0.5), math.sin(pitch * 0.5)
    cy, sy = math.cos(yaw * 0.5), math.sin(yaw * 0.5)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def qto_euler(q):
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    s = 2 * (w * y - z * x)
    pitch = math.asin(-1.0 if s < -1.0 else 1.0 if s > 1.0 else s)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def qfrom_dcm(r):
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        return qnormalize((0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s))
    if r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2.0
        return qnormalize(((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s))
    if r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2.0
        return qnormalize(((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s))
    s = math.sqrt(1.0 + r22 - r00 - r11) * 2.0
    return qnormalize(((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s))


def qfrom_two_vectors(u, v):
    """Shortest rotation taking unit vector u onto unit vector v (matrix::Quatf(src, dst))."""
    cx = u[1] * v[2] - u[2] * v[1]
    cy = u[2] * v[0] - u[0] * v[2]
    cz = u[0] * v[1] - u[1] * v[0]
    d = u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
    if d < -1.0 + 1e-6:  # opposite: rotate about any perpendicular axis
        if abs(u[0]) > abs(u[2]):
            return qnormalize((0.0, -u[1], u[0], 0.0))
        return qnormalize((0.0, 0.0, -u[2], u[1]))
    return qnormalize((1.0 + d, cx, cy, cz))


def rotate(r, v):
    return (r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
            r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
            r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2])


def rotate_t(r, v):
    """Transpose rotation (NED -> body for a body -> NED matrix)."""
    return (r[0][0] * v[0] + r[1][0] * v[1] + r[2][0] * v[2],
            r[0][1] * v[0] + r[1][1] * v[1] + r[2][1] * v[2],
            r[0][2] * v[0] + r[1][2] * v[1] + r[2][2] * v[2])


def wrap_pi(a):
    if -math.pi <= a < math.pi:
        return a
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def clamp(v, lo, hi):
    return lo if v < lo else hi if v > hi else v


def isfinite(v) -> bool:
    return v == v and v not in (math.inf, -math.inf)

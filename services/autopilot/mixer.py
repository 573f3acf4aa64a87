"""Mixer (pure core): thrust + torque demand -> normalised motor commands 0..1 in PX4 motor order.

Inverts ``services.common.vehicle.allocation_matrix()``, the same matrix the physics server applies
forward, so signs always agree. Saturation follows PX4's sequential desaturation priorities:
roll/pitch are kept first (scaled only if their spread alone exceeds the motor range), collective
thrust is shifted as little as possible to fit, and yaw gets whatever authority is left.
"""

from __future__ import annotations

from services.common import vehicle


def invert4(m: list[list[float]]) -> list[list[float]]:
    """Gauss-Jordan inverse of a 4x4 matrix (raises ValueError if singular)."""
    n = 4
    a = [list(map(float, row)) + [1.0 if i == j else 0.0 for j in range(n)] for i, row in enumerate(m)]
    for c in range(n):
        piv = max(range(c, n), key=lambda r: abs(a[r][c]))
        if abs(a[piv][c]) < 1e-12:
            raise ValueError("singular allocation matrix")
        a[c], a[piv] = a[piv], a[c]
        f = a[c][c]
        a[c] = [v / f for v in a[c]]
        for r in range(n):
            if r != c and a[r][c] != 0.0:
                k = a[r][c]
                a[r] = [vr - k * vc for vr, vc in zip(a[r], a[c])]
    return [row[n:] for row in a]


class Mixer:
    """``mix(thrust_n, (tx, ty, tz))`` -> (u1..u4); ``saturated`` = (roll, pitch, yaw) flags of the last call."""

    def __init__(self, max_thrust_n: float = vehicle.MAX_THRUST_N):
        inv = invert4(vehicle.allocation_matrix())
        s = 1.0 / max_thrust_n
        # columns per demand, already divided by the per-rotor max thrust
        self.col_t = tuple(inv[i][0] * s for i in range(4))
        self.col_r = tuple(inv[i][1] * s for i in range(4))
        self.col_p = tuple(inv[i][2] * s for i in range(4))
        self.col_y = tuple(inv[i][3] * s for i in range(4))
        self.saturated = (False, False, False)
        self.thrust_reduced = False

    def mix(self, thrust_n: float, torque) -> tuple:
        # per-step hot path: min/max and the yaw loop written out (same comparisons, same order)
        tx, ty, tz = torque
        ct, cr, cp, cy = self.col_t, self.col_r, self.col_p, self.col_y
        r0 = cr[0] * tx + cp[0] * ty
        r1 = cr[1] * tx + cp[1] * ty
        r2 = cr[2] * tx + cp[2] * ty
        r3 = cr[3] * tx + cp[3] * ty
        sat_rp = False
        lo, hi = min(r0, r1, r2, r3), max(r0, r1, r2, r3)
        if hi - lo > 1.0:  # roll/pitch alone exceed the motor range: scale them
            k = 1.0 / (hi - lo)
            r0, r1, r2, r3 = r0 * k, r1 * k, r2 * k, r3 * k
            sat_rp = True
        u0, u1, u2, u3 = ct[0] * thrust_n + r0, ct[1] * thrust_n + r1, ct[2] * thrust_n + r2, ct[3] * thrust_n + r3
        lo, hi = min(u0, u1, u2, u3), max(u0, u1, u2, u3)
        shift = 0.0
        if hi > 1.0:
            shift = 1.0 - hi
        elif lo < 0.0:
            shift = -lo
        if shift:
            u0, u1, u2, u3 = u0 + shift, u1 + shift, u2 + shift, u3 + shift
        self.thrust_reduced = shift < 0.0
        # yaw last: largest k in [0, 1] keeping every motor in [0, 1]
        y0, y1, y2, y3 = cy[0] * tz, cy[1] * tz, cy[2] * tz, cy[3] * tz
        k = _yaw_limit(_yaw_limit(_yaw_limit(_yaw_limit(1.0, u0, y0), u1, y1), u2, y2), u3, y3)
        v0, v1, v2, v3 = u0 + k * y0, u1 + k * y1, u2 + k * y2, u3 + k * y3
        self.saturated = (sat_rp, sat_rp, k < 1.0)
        return (0.0 if v0 < 0.0 else 1.0 if v0 > 1.0 else v0, 0.0 if v1 < 0.0 else 1.0 if v1 > 1.0 else v1,
                0.0 if v2 < 0.0 else 1.0 if v2 > 1.0 else v2, 0.0 if v3 < 0.0 else 1.0 if v3 > 1.0 else v3)

    def achieved(self, u) -> tuple:
        """(thrust N, tx, ty, tz) that motor commands ``u`` produce (the physics' forward map)."""
        a = vehicle.allocation_matrix()
        t = [ui * vehicle.MAX_THRUST_N for ui in u]
        return tuple(sum(a[r][i] * t[i] for i in range(4)) for r in range(4))


def _yaw_limit(k: float, u: float, y: float) -> float:
    """The yaw scale ``k``, reduced so that this motor's ``u + k * y`` stays in [0, 1]."""
    if y > 0.0:
        if u + y > 1.0:
            return min(k, (1.0 - u) / y if u < 1.0 else 0.0)
    elif y < 0.0 and u + y < 0.0:
        return min(k, u / -y if u > 0.0 else 0.0)
    return k

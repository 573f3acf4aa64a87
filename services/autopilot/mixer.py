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
        tx, ty, tz = torque
        ct, cr, cp, cy = self.col_t, self.col_r, self.col_p, self.col_y
        rp = [cr[i] * tx + cp[i] * ty for i in range(4)]
        sat_rp = False
        lo, hi = min(rp), max(rp)
        if hi - lo > 1.0:  # roll/pitch alone exceed the motor range: scale them
            k = 1.0 / (hi - lo)
            rp = [v * k for v in rp]
            sat_rp = True
        u = [ct[i] * thrust_n + rp[i] for i in range(4)]
        hi, lo = max(u), min(u)
        shift = 0.0
        if hi > 1.0:
            shift = 1.0 - hi
        elif lo < 0.0:
            shift = -lo
        if shift:
            u = [v + shift for v in u]
        self.thrust_reduced = shift < 0.0
        # yaw last: largest k in [0, 1] keeping every motor in [0, 1]
        y = [cy[i] * tz for i in range(4)]
        k = 1.0
        for i in range(4):
            yi = y[i]
            if yi > 0.0 and u[i] + yi > 1.0:
                k = min(k, max(0.0, 1.0 - u[i]) / yi)
            elif yi < 0.0 and u[i] + yi < 0.0:
                k = min(k, max(0.0, u[i]) / -yi)
        out = []
        for i in range(4):
            v = u[i] + k * y[i]
            out.append(0.0 if v < 0.0 else 1.0 if v > 1.0 else v)
        self.saturated = (sat_rp, sat_rp, k < 1.0)
        return tuple(out)

    def achieved(self, u) -> tuple:
        """(thrust N, tx, ty, tz) that motor commands ``u`` produce (the physics' forward map)."""
        a = vehicle.allocation_matrix()
        t = [ui * vehicle.MAX_THRUST_N for ui in u]
        return tuple(sum(a[r][i] * t[i] for i in range(4)) for r in range(4))

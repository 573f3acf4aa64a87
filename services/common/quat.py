"""Quaternion maths shared by physics and autopilot: (w, x, y, z) tuples of floats.

Plain floats, not numpy: these run per vehicle per 4 ms step, where numpy's per-call cost dominates.
"""

from __future__ import annotations


def qmul(a, b):
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)

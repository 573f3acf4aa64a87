"""Geofence check (pure): a box of +-``xy_m`` in world ENU X/Y and an altitude ceiling.

A vehicle is outside when ``|x| > xy_m`` or ``|y| > xy_m`` or ``z > ceiling_m``. It is back
inside (for hysteresis) only when it is at least ``margin_m`` inside every limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Geofence:
    xy_m: float = 100.0  # half-width of the box in world ENU X and Y
    ceiling_m: float = 120.0  # altitude ceiling, world ENU z

    def __post_init__(self) -> None:
        if not self.xy_m > 0:
            raise ValueError(f"geofence_xy_m: must be > 0, got {self.xy_m}")
        if not self.ceiling_m > 0:
            raise ValueError(f"ceiling_m: must be > 0, got {self.ceiling_m}")

    def breach(self, pos_enu_m: Vec3, margin_m: float = 0.0) -> str:
        """'' when inside (shrunk by ``margin_m``), else which limit is crossed, e.g. 'x=101.2 > 100'."""
        x, y, z = pos_enu_m
        lim = self.xy_m - margin_m
        if abs(x) > lim:
            return f"|x|={abs(x):.1f} m > {lim:g} m"
        if abs(y) > lim:
            return f"|y|={abs(y):.1f} m > {lim:g} m"
        if z > self.ceiling_m - margin_m:
            return f"z={z:.1f} m > ceiling {self.ceiling_m - margin_m:g} m"
        return ""

    def outside(self, pos_enu_m: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """Boolean mask over an (N, 3) array: ``breach(p, margin_m) != ''`` for every row, vectorised."""
        lim = self.xy_m - margin_m
        return (np.abs(pos_enu_m[:, 0]) > lim) | (np.abs(pos_enu_m[:, 1]) > lim) | (pos_enu_m[:, 2] > self.ceiling_m - margin_m)

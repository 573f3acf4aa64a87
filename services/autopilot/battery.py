"""Battery model (pure core): energy drawn by the motors (ideal induced power / efficiency) plus avionics."""

from __future__ import annotations

import math

from services.autopilot.params import Params
from services.common import vehicle

AIR_DENSITY_KGM3 = vehicle.AIR_DENSITY_KGM3
_MAX_THRUST_N = vehicle.MAX_THRUST_N
_sqrt = math.sqrt


class Battery:
    """``update(dt, motor_cmds)`` integrates the energy used; read ``remaining`` (0..1), ``voltage_v``, ``current_a``."""

    def __init__(self, params: Params | None = None):
        self.p = params or Params()
        self.reset()  # full, then the power model
        self.update_params()

    def update_params(self) -> None:
        """The power model from the parameters; a new capacity keeps the remaining fraction."""
        area = math.pi * self.p.BAT_ROTOR_RAD_M ** 2
        # P_i = T_i^1.5 / sqrt(2 rho A) / eta  (momentum theory)
        self._k = 1.0 / (math.sqrt(2.0 * AIR_DENSITY_KGM3 * area) * self.p.BAT_PROP_EFF)
        self._fill(self.remaining)

    def reset(self, remaining: float = 1.0) -> None:
        self._fill(remaining)
        self.power_w = 0.0

    def _fill(self, remaining: float) -> None:
        self.capacity_j = self.p.BAT_CAPACITY_WH * 3600.0
        self.energy_j = self.capacity_j * remaining

    def power(self, motor_cmds) -> float:
        t_max = _MAX_THRUST_N
        total = 0.0
        for u in motor_cmds:
            if u > 0.0:
                t = u * t_max
                total += t * _sqrt(t)
        return self.p.BAT_AVIONICS_W + self._k * total

    def update(self, dt: float, motor_cmds) -> float:
        self.power_w = w = self.power(motor_cmds)
        e = self.energy_j - w * dt
        self.energy_j = e if e > 0.0 else 0.0  # max(0.0, e)
        return self.remaining

    @property
    def remaining(self) -> float:
        return self.energy_j / self.capacity_j if self.capacity_j > 0 else 0.0

    @property
    def voltage_v(self) -> float:
        p = self.p
        return p.BAT_V_EMPTY + (p.BAT_V_FULL - p.BAT_V_EMPTY) * self.remaining

    @property
    def current_a(self) -> float:
        return self.power_w / max(self.voltage_v, 1e-3)

"""Closed loop for tests: the real Autopilot core flying the tiny rigid-body model at 250 Hz (GPS 10 Hz)."""

from __future__ import annotations

from services.autopilot.core import Autopilot
from services.autopilot.params import Params
from tests.autopilot.sim6dof import Quad

STEP_US = 4000
GPS_EVERY = 25


class Loop:
    def __init__(self, params: Params | None = None, noise: float = 0.0, pos=(0.0, 0.0, 0.0), yaw=0.0,
                 seed: int = 0, world_ne=(0.0, 0.0), wall_north_m=None):
        self.ap = Autopilot(params or Params())
        self.quad = Quad(pos=pos, yaw=yaw, seed=seed, noise=noise, wall_north_m=wall_north_m)
        self.t_us = 1_000_000
        self.k = 0
        self.world_ne = world_ne
        self.gps_fix = 3
        self.gps_on = True
        self.hooks = []

    def step(self) -> tuple:
        q = self.quad
        if self.gps_on and self.k % GPS_EVERY == 0:
            lat, lon, alt, vn, ve, vd = q.gps(self.world_ne)
            self.ap.on_gps(self.t_us, self.gps_fix, lat, lon, alt, 80, vn, ve, vd, 12)
        acc, gyro, mag, pres = q.sensors()
        u = self.ap.step(self.t_us, acc, gyro, mag, pres, 0x1FFF)
        q.step(u, STEP_US * 1e-6)
        self.t_us += STEP_US
        self.k += 1
        for h in self.hooks:
            h(self)
        return u

    def run(self, seconds: float, until=None) -> bool:
        """Run for ``seconds`` of sim time, or until ``until(loop)`` is true (returns whether it became true)."""
        for _ in range(int(seconds * 250)):
            self.step()
            if until is not None and until(self):
                return True
        return until is None

    def converge(self, timeout_s: float = 10.0) -> None:
        assert self.run(timeout_s, lambda lp: lp.ap.est.converged), "estimator did not converge"

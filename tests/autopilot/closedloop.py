"""Truth-fed control loop for controller tests: the cascade and mixer fly the rigid-body model directly."""

from __future__ import annotations

from services.autopilot.control import Cascade, Setpoint
from services.autopilot.mathx import qto_euler
from services.autopilot.mixer import Mixer
from services.autopilot.params import Params
from tests.autopilot.sim6dof import Quad

DT = 0.004


def fly(sp_at, seconds: float, start=(0.0, 0.0, -10.0), params: Params | None = None, record=None):
    """Fly ``sp_at(t) -> Setpoint`` for ``seconds``; returns the list of (t, pos, vel, euler, motors, cascade)."""
    p = params or Params()
    c, m, q = Cascade(p), Mixer(), Quad(pos=start)
    q.thrusts = [p.MPC_THR_HOVER * 12.0] * 4
    out = []
    for k in range(int(seconds / DT)):
        t = k * DT
        sp: Setpoint = sp_at(t)
        e = qto_euler(q.q)
        f, tau = c.update(DT, sp, tuple(q.pos), tuple(q.vel), q.acc_ned, q.q, tuple(q.w), e[2])
        u = m.mix(f, tau)
        c.rate_ctl.saturated = m.saturated
        q.step(u, DT)
        out.append((t, tuple(q.pos), tuple(q.vel), e, u, c))
    return out

"""Builders of WorldState samples for the safety tests, and a view of the status reply."""

import json

from services.common.messages import SafetyStatus, VehicleState, WorldState


def vehicle(uav_id, pos, vel=(0.0, 0.0, 0.0), t=0.0):
    return VehicleState(uav_id=uav_id, t_sim_s=t, pos_enu_m=tuple(map(float, pos)), vel_enu_mps=tuple(map(float, vel)),
                        quat_wxyz=(1.0, 0.0, 0.0, 0.0), ang_vel_flu_radps=(0.0, 0.0, 0.0),
                        motor_cmd=(0.5, 0.5, 0.5, 0.5), airspeed_mps=0.0, collided=False, alive=True)


def world(t, vehicles, step=None, run="r1"):
    """``vehicles``: list of (uav_id, pos, vel)."""
    return WorldState(run_id=run, t_sim_s=float(t), step=int(round(t * 50)) if step is None else step,
                      wind_enu_mps=(0.0, 0.0, 0.0), vehicles=[vehicle(u, p, v, t) for u, p, v in vehicles])


def head_on(t, gap0=60.0, speed=5.0, z=10.0):
    """Two drones on the x axis closing at 2*speed; gap0 apart at t=0."""
    half = gap0 / 2 - speed * t
    return world(t, [(0, (-half, 0, z), (speed, 0, 0)), (1, (half, 0, z), (-speed, 0, 0))])


def status_view(st: SafetyStatus) -> dict:
    """A SafetyStatus as a dict with its JSON parts parsed, for short assertions."""
    return {"run_id": st.run_id, "counters": st.counters, "pending_commands": st.pending_commands,
            "rejects": {"total": st.rejects_total, "by_key": st.rejects_by_key}, "estop_acks": st.estop_acks,
            "monitor": json.loads(st.monitor_json), "config": json.loads(st.config_json),
            "metrics": json.loads(st.metrics_json)}

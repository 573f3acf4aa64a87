"""Synthetic Skylane traffic (wire messages and MAVLink frames) for the recorder tests and benchmark."""

from __future__ import annotations

from services.common import codec, keys
from services.common.mavlink import MavEndpoint, mavlink
from services.common.messages import Clock, SafetyEvent, VehicleState, WorldState


def vehicle(uav_id: int, t: float) -> VehicleState:
    return VehicleState(uav_id=uav_id, t_sim_s=t, pos_enu_m=(1.0 * uav_id, 2.0, 10.0 + t), vel_enu_mps=(0.5, 0.0, 0.0),
                        quat_wxyz=(1.0, 0.0, 0.0, 0.0), ang_vel_flu_radps=(0.0, 0.0, 0.1),
                        motor_cmd=(0.5, 0.5, 0.5, 0.5), airspeed_mps=0.5, collided=False, alive=True)


def world_state(run: str, step: int, n_uav: int = 3) -> WorldState:
    t = step * 0.02
    return WorldState(run_id=run, t_sim_s=t, step=step, wind_enu_mps=(0.0, 1.0, 0.0),
                      vehicles=[vehicle(i, t) for i in range(n_uav)])


def clock(run: str, step: int) -> Clock:
    return Clock(run_id=run, t_sim_s=step * 0.004, step=step, t_wall_s=1.7e9 + step * 0.004, rtf=1.0,
                 mode="lockstep", paused=False)


def safety_event_nan(run: str) -> SafetyEvent:
    return SafetyEvent(run_id=run, t_sim_s=1.0, kind="stale", uav_ids=[0], severity="info", detail="x")


_ENDPOINTS: dict[tuple[int, str], MavEndpoint] = {}


def _endpoint(uav_id: int, channel: str) -> MavEndpoint:
    """One MAVLink sender per vehicle and channel, so frames on a key have consecutive sequence numbers."""
    ep = _ENDPOINTS.get((uav_id, channel))
    if ep is None:
        ep = _ENDPOINTS[(uav_id, channel)] = MavEndpoint(system_id=1 + uav_id)
    return ep


def hil_actuator(uav_id: int, i: int) -> bytes:
    ep = _endpoint(uav_id, "sim_actuator")
    msg = mavlink.MAVLink_hil_actuator_controls_message(i * 4000, [0.1 * (i % 10)] * 16, 0, 0)
    return ep.pack(msg)


def heartbeat(uav_id: int) -> bytes:
    ep = _endpoint(uav_id, "mavlink_out")
    return ep.pack(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3))


def run_keys(run: str) -> dict[str, str]:
    return {
        "world": keys.run_key(run, "world_state"),
        "clock": keys.run_key(run, "clock"),
        "act0": keys.uav_key(run, 0, "sim_actuator"),
        "out1": keys.uav_key(run, 1, "mavlink_out"),
    }


def hil_sensor(uav_id: int, i: int) -> bytes:
    ep = _endpoint(uav_id, "sim_sensor")
    msg = mavlink.MAVLink_hil_sensor_message(i * 4000, 0.0, 0.0, -9.81, 0.0, 0.0, 0.01 * i, 0.21, 0.0, 0.42,
                                             1013.0, 0.0, 10.0, 20.0, 0x1FFF)
    return ep.pack(msg)


def attitude(uav_id: int, i: int) -> bytes:
    ep = _endpoint(uav_id, "mavlink_out")
    return ep.pack(mavlink.MAVLink_attitude_message(i * 10, 0.01, 0.02, 0.03, 0.0, 0.0, 0.0))


# Nominal per-second rates (Hz) of one drone's channels and of the run-wide ones.
UAV_RATES_HZ = {"sim_sensor": 250, "sim_actuator": 250, "mavlink_out": 100, "state": 50}
RUN_RATES_HZ = {"world_state": 50, "clock": 50}


def nominal_second(run: str, n_uav: int = 3) -> list[tuple[float, str, bytes]]:
    """One second of a run's traffic at real time: (offset s, key, payload), sorted by offset.

    MAVLink sequence numbers continue from the previous call, so consecutive seconds join up."""
    out = []
    for uav in range(n_uav):
        for channel, hz in UAV_RATES_HZ.items():
            key = keys.uav_key(run, uav, channel)
            for i in range(hz):
                if channel == "sim_sensor":
                    payload = hil_sensor(uav, i)
                elif channel == "sim_actuator":
                    payload = hil_actuator(uav, i)
                elif channel == "mavlink_out":
                    payload = attitude(uav, i) if i % 10 else heartbeat(uav)
                else:
                    payload = codec.encode(vehicle(uav, i / hz))
                out.append((i / hz, key, payload))
    for i in range(RUN_RATES_HZ["world_state"]):
        out.append((i / 50, keys.run_key(run, "world_state"), codec.encode(world_state(run, i, n_uav))))
    for i in range(RUN_RATES_HZ["clock"]):
        out.append((i / 50, keys.run_key(run, "clock"), codec.encode(clock(run, i * 5))))
    out.sort(key=lambda r: r[0])
    return out

"""Every drone of one run: missions + the shared controller + MAVLink links (pure: bytes in, bytes out).

The adapter hands it raw MAVLink payloads per vehicle and run-wide events, and publishes what it
returns. Not thread-safe: the adapter serialises calls.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.common.messages import CollisionEvent, EstopCommand, MissionProgress
from services.common.scenario import Scenario
from services.policy.controller import Controller, ScriptedController, VehicleObservation, VelocityCommand
from services.policy.link import VehicleLink
from services.policy.mission import DroneMission


class ControllerError(ValueError):
    """The scenario asks for a controller this service cannot build (the message names the field)."""


def build_controller(scenario: Scenario) -> Controller:
    if scenario.controller == "scripted":
        return ScriptedController(scenario)
    raise ControllerError(f"controller: {scenario.controller!r} is not available yet (only 'scripted'); "
                          f"policy_checkpoint={scenario.policy_checkpoint!r}")


@dataclass
class Stats:
    frames_in: int = 0
    messages_in: int = 0
    setpoints_out: int = 0
    commands_out: int = 0


class Fleet:
    def __init__(self, run_id: str, scenario: Scenario, controller: Controller | None = None):
        self.run_id = run_id
        self.scenario = scenario
        self.controller = controller if controller is not None else build_controller(scenario)
        self.observations: dict[int, VehicleObservation] = {}
        self.links = {i: VehicleLink(i) for i in range(len(scenario.drones))}
        self.missions = {
            i: DroneMission(i, d, scenario.duration_s, self._command_for, self.controller.waypoint_count(i))
            for i, d in enumerate(scenario.drones)}
        self.stats = Stats()
        self._next_silence_check_s = -1.0  # fleet sim time of the next check_silent round

    @property
    def uav_ids(self) -> list[int]:
        return sorted(self.missions)

    def _command_for(self, obs: VehicleObservation) -> VelocityCommand:
        self.observations[obs.uav_id] = obs
        return self.controller.act(self.observations, [obs.uav_id])[obs.uav_id]

    def _pack(self, uav_id: int, msgs: list) -> bytes:
        for m in msgs:
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.stats.setpoints_out += 1
            elif m.get_type() == "COMMAND_LONG":
                self.stats.commands_out += 1
        return self.links[uav_id].pack(msgs) if msgs else b""

    def on_mavlink(self, uav_id: int, payload: bytes) -> tuple[bytes, int]:
        """One payload from ``uav_id``'s autopilot -> (bytes to send it, number of valid messages in)."""
        mission = self.missions[uav_id]
        msgs = self.links[uav_id].parse(payload)
        self.stats.frames_in += 1
        self.stats.messages_in += len(msgs)
        out: list = []
        for m in msgs:
            out += mission.on_message(m)
        obs = mission.observation()
        if obs is not None:
            self.observations[uav_id] = obs
        t = mission.t_s
        if t is not None and t >= self._next_silence_check_s:  # once a second of sim time
            self._next_silence_check_s = t + 1.0
            for other in self.missions.values():
                if other is not mission:
                    other.check_silent(t)
        return self._pack(uav_id, out), len(msgs)

    def on_collision(self, ev: CollisionEvent) -> tuple[int, bytes] | None:
        if ev.uav_id not in self.missions:
            return None
        return ev.uav_id, self._pack(ev.uav_id, self.missions[ev.uav_id].on_collision(ev.other))

    def on_estop(self, cmd: EstopCommand) -> list[int]:
        """Abort the named vehicles (all when ``uav_ids`` is empty) still in a mission; returns the ids aborted
        (a finished mission keeps its outcome: a collision that caused the e-stop stays its reason)."""
        ids = [i for i in (cmd.uav_ids or self.uav_ids) if i in self.missions and not self.missions[i].finished]
        for i in ids:
            self.missions[i].abort(cmd.reason or cmd.request_id)
        return ids

    def stop(self, why: str) -> None:
        """Stop flying every vehicle still in a mission (finished ones keep their outcome)."""
        for m in self.missions.values():
            if not m.finished:
                m.abort(why)

    def progress(self, uav_id: int) -> MissionProgress:
        m = self.missions[uav_id]
        return MissionProgress(run_id=self.run_id, t_sim_s=m.t_s if m.t_s is not None else 0.0, uav_id=uav_id,
                               phase=m.phase, waypoint_index=m.waypoint_index, waypoint_count=m.waypoint_count,
                               success=m.success, detail=m.detail)

    def drain_changes(self) -> list[MissionProgress]:
        """Progress of every vehicle whose phase or detail changed since the last call."""
        out = []
        for i in self.uav_ids:
            if self.missions[i].changed:
                self.missions[i].changed = False
                out.append(self.progress(i))
        return out

    @property
    def finished(self) -> bool:
        return all(m.finished for m in self.missions.values())

    @property
    def safe_to_leave(self) -> bool:
        """Finished, and no aborted/failed vehicle still in the air (leaving drops the GCS link, and a
        PX4-like autopilot answers a data-link loss with NAV_DLL_ACT, e.g. return to launch)."""
        return self.finished and all(m.step == "done" or m.on_ground for m in self.missions.values())

    @property
    def all_succeeded(self) -> bool:
        return all(m.success for m in self.missions.values())

"""The run summary the control plane reports: one accumulator per run, fed with the run's messages.

``new_accumulator`` is the only thing the rest of the control plane uses. It returns this
module's thin ``RunMetrics`` until the safety service's accumulator (``services.safety.metrics``)
is wired in; switching is a one-line change there. Pure: no Zenoh, no clock.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from services.common.messages import CollisionEvent, MissionProgress, SafetyEvent, WorldState
from services.common.scenario import Scenario

TERMINAL_PHASES = frozenset({"done", "failed", "aborted"})
MAX_LISTED_EVENTS = 50


class Accumulator(Protocol):
    def on_world_state(self, ws: WorldState) -> None: ...
    def on_collision(self, ev: CollisionEvent) -> None: ...
    def on_progress(self, mp: MissionProgress) -> None: ...
    def on_safety_event(self, ev: SafetyEvent) -> None: ...
    def summary(self) -> dict[str, Any]: ...


def new_accumulator(scenario: Scenario) -> Accumulator:
    """The accumulator of one run (the single switch point to services.safety.metrics)."""
    return RunMetrics(scenario)


def _num(x: float) -> float | None:
    """JSON has no NaN/inf: report them as null."""
    return float(x) if math.isfinite(x) else None


class RunMetrics:
    """Separation, path length, collisions, safety events and mission outcomes of one run."""

    def __init__(self, scenario: Scenario):
        self._n = len(scenario.drones)
        self._separation_m = scenario.safety.separation_m
        self._frames = 0
        self._t_first_s = math.nan
        self._t_last_s = math.nan
        self._last_pos: dict[int, np.ndarray] = {}
        self._path_m: dict[int, float] = {i: 0.0 for i in range(self._n)}
        self._min_sep_m = math.inf
        self._min_sep_pair: tuple[int, int] | None = None
        self._los_s = 0.0  # sim time with any pair closer than the separation
        self._collisions: list[dict] = []
        self._collision_count = 0
        self._safety_counts: dict[str, int] = {}
        self._phase: dict[int, MissionProgress] = {}
        self._t_done_s: dict[int, float] = {}

    def on_world_state(self, ws: WorldState) -> None:
        dt = 0.0 if math.isnan(self._t_last_s) else max(0.0, ws.t_sim_s - self._t_last_s)
        if math.isnan(self._t_first_s):
            self._t_first_s = ws.t_sim_s
        self._t_last_s = ws.t_sim_s
        self._frames += 1
        ids, pos = [], []
        for v in ws.vehicles:
            p = np.asarray(v.pos_enu_m, dtype=float)
            prev = self._last_pos.get(v.uav_id)
            if prev is not None:
                self._path_m[v.uav_id] = self._path_m.get(v.uav_id, 0.0) + float(np.linalg.norm(p - prev))
            self._last_pos[v.uav_id] = p
            ids.append(v.uav_id)
            pos.append(p)
        if len(pos) >= 2:
            arr = np.stack(pos)
            d = np.linalg.norm(arr[:, None, :] - arr[None, :, :], axis=-1)
            d[np.diag_indices(len(pos))] = np.inf
            k = int(np.argmin(d))
            i, j = divmod(k, len(pos))
            if d[i, j] < self._min_sep_m:
                self._min_sep_m = float(d[i, j])
                self._min_sep_pair = tuple(sorted((ids[i], ids[j])))
            if d[i, j] < self._separation_m:
                self._los_s += dt

    def on_collision(self, ev: CollisionEvent) -> None:
        self._collision_count += 1
        if len(self._collisions) < MAX_LISTED_EVENTS:
            self._collisions.append({"t_sim_s": _num(ev.t_sim_s), "uav_id": ev.uav_id, "other": ev.other})

    def on_progress(self, mp: MissionProgress) -> None:
        self._phase[mp.uav_id] = mp
        if mp.phase in TERMINAL_PHASES and mp.uav_id not in self._t_done_s:
            self._t_done_s[mp.uav_id] = mp.t_sim_s

    def on_safety_event(self, ev: SafetyEvent) -> None:
        self._safety_counts[ev.kind] = self._safety_counts.get(ev.kind, 0) + 1

    def summary(self) -> dict[str, Any]:
        per_uav = []
        for i in sorted(set(range(self._n)) | set(self._phase)):
            mp = self._phase.get(i)
            per_uav.append({
                "uav_id": i,
                "phase": mp.phase if mp else "unknown",
                "success": bool(mp.success) if mp else False,
                "waypoint_index": mp.waypoint_index if mp else 0,
                "waypoint_count": mp.waypoint_count if mp else 0,
                "path_length_m": round(self._path_m.get(i, 0.0), 3),
                "time_to_finish_s": _num(self._t_done_s.get(i, math.nan)),
            })
        done = sum(1 for u in per_uav if u["phase"] in TERMINAL_PHASES)
        succeeded = sum(1 for u in per_uav if u["success"])
        sim_time = self._t_last_s - self._t_first_s if self._frames else math.nan
        return {
            "drones": self._n,
            "frames": self._frames,
            "sim_time_s": _num(sim_time),
            "missions_finished": done,
            "missions_succeeded": succeeded,
            "success_rate": succeeded / self._n if self._n else None,
            "collisions": self._collision_count,
            "collision_events": list(self._collisions),
            "min_separation_m": _num(self._min_sep_m),
            "min_separation_pair": list(self._min_sep_pair) if self._min_sep_pair else None,
            "loss_of_separation_s": round(self._los_s, 3),
            "separation_m": self._separation_m,
            "safety_events": dict(self._safety_counts),
            "per_uav": per_uav,
        }

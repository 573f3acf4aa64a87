"""Run metrics (pure): feed WorldState samples, CollisionEvents, MissionProgress (and optionally
SafetyEvents) in any mix; ``summary()`` returns a ``RunSummary`` (``to_dict()`` is plain JSON).

Rules (the control plane's GET /runs/{id}/metrics and the demo print these):

* A **sample** is one WorldState; a repeat of the same (step, t_sim_s) is ignored. Metrics are
  per sample, i.e. per telemetry step (uniform rate, e.g. 50 Hz).
* A drone is **airborne** when its world ENU z > ``airborne_alt_m`` (default 1 m).
* **Separation compliance** = compliant / counted samples, where a sample is *counted* only if
  >= 2 drones are airborne in it, and *compliant* if EVERY pair of airborne drones is
  >= ``separation_m`` apart (3D). Drones on the ground are not part of any pair. ``None`` when
  no sample was counted. Per drone: samples where it and >= 1 other drone are airborne, compliant
  when it is >= ``separation_m`` from every other airborne drone.
* **Minimum inter-drone distance**: the least 3D distance between two airborne drones over the
  run (``None`` if never two airborne); per drone: to its nearest airborne neighbour.
* **Collisions**: CollisionEvents grouped into episodes per (drone, other); a report within
  ``collision_quiet_s`` (sim) of the previous one for the same pair is the same collision. A
  ground contact slower than ``ground_crash_speed_mps`` (speed in the drone's last WorldState)
  is a landing, not a collision (``services.safety.rules``; default 0: every ground
  CollisionEvent counts, as the physics server already leaves out touch-downs under 2 m/s). A drone-drone collision counts
  once in the total and once for each of the two drones.
* **Mission success** of a drone: its latest MissionProgress says ``success`` AND it had no
  collision. Run ``mission_success``: every drone (seen in WorldState or MissionProgress)
  succeeded. ``success_rate`` = successes / drones.
* **Mission time** of a drone: sim time from the run's start (``start_t_sim_s``, else the first
  message of any kind) to its first MissionProgress with ``success``; ``None`` if it never succeeded. Run
  ``mission_time_s``: the longest, only when every drone succeeded, else ``None``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from services.common.messages import CollisionEvent, MissionProgress, SafetyEvent, WorldState
from services.safety import rules


@dataclass
class DroneSummary:
    uav_id: int
    success: bool
    phase: str | None  # latest MissionProgress phase, None if none received
    waypoints_reached: int | None
    waypoint_count: int | None
    mission_time_s: float | None
    airborne_time_s: float  # sum of sample intervals during which it was airborne
    min_distance_m: float | None
    separation_compliance: float | None
    counted_samples: int
    compliant_samples: int
    collisions: int
    path_length_m: float
    max_speed_mps: float


@dataclass
class RunSummary:
    run_id: str
    separation_m: float
    airborne_alt_m: float
    drones: int
    samples: int
    counted_samples: int
    compliant_samples: int
    separation_compliance: float | None
    min_distance_m: float | None
    min_distance_pair: list[int] | None
    collisions: int
    collisions_by_kind: dict[str, int]
    successes: int
    success_rate: float | None
    mission_success: bool
    mission_time_s: float | None
    sim_time_s: float
    safety_events: dict[str, int]
    per_drone: list[DroneSummary] = field(default_factory=list)
    # WorldStates received but never looked at (the monitor's backlog overflowed at a high RTF): the
    # compliance and the minimum distance are over ``samples`` only
    samples_dropped: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    def format_table(self) -> str:
        """A short human-readable table (what the demo prints); see ``format_summary``."""
        return format_summary(self.to_dict())


def format_summary(d: dict) -> str:
    """Print form of ``RunSummary.to_dict()`` (also of the JSON the control plane serves)."""

    def f(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    lines = [
        f"run {d['run_id']}: {d['drones']} drones, {d['samples']} samples"
        + (f" ({d['samples_dropped']} more dropped unseen)" if d.get("samples_dropped") else "")
        + f", {d['sim_time_s']:.1f} s sim",
        f"  mission success {d['mission_success']} ({d['successes']}/{d['drones']}), "
        f"mission time {f(d['mission_time_s'], '{:.1f} s')}",
        f"  separation compliance {f(d['separation_compliance'], '{:.1%}')} of {d['counted_samples']} samples "
        f"(>= {d['separation_m']:g} m), min distance {f(d['min_distance_m'], '{:.2f} m')}",
        f"  collisions {d['collisions']} {d['collisions_by_kind']}, safety events {d['safety_events']}",
        "  uav  success  phase     wp      time_s  min_dist_m  compliance  collisions",
    ]
    for p in d["per_drone"]:
        wp = "-" if p["waypoint_count"] is None else f"{p['waypoints_reached']}/{p['waypoint_count']}"
        lines.append(f"  {p['uav_id']:<4} {str(p['success']):<8} {str(p['phase'] or '-'):<9} {wp:<7} "
                     f"{f(p['mission_time_s'], '{:.1f}'):<7} {f(p['min_distance_m']):<11} "
                     f"{f(p['separation_compliance'], '{:.1%}'):<11} {p['collisions']}")
    return "\n".join(lines)


@dataclass
class _Drone:
    counted: int = 0
    compliant: int = 0
    min_d: float = math.inf
    airborne_s: float = 0.0
    path_m: float = 0.0
    max_speed: float = 0.0
    speed: float = math.nan
    last_pos: tuple | None = None
    was_airborne: bool = False
    collisions: int = 0
    progress: MissionProgress | None = None
    success_t: float | None = None


class RunMetrics:
    """Accumulates one run's samples; see the module docstring for every rule."""

    def __init__(self, run_id: str = "", separation_m: float = 5.0, airborne_alt_m: float = rules.AIRBORNE_ALT_M,
                 collision_quiet_s: float = 1.0, ground_crash_speed_mps: float = rules.GROUND_CRASH_SPEED_MPS,
                 start_t_sim_s: float | None = None):
        """``start_t_sim_s``: sim time the run started (mission times count from it); default: the first message."""
        if not separation_m > 0:
            raise ValueError(f"separation_m: must be > 0, got {separation_m}")
        self.run_id = run_id
        self.separation_m = separation_m
        self.airborne_alt_m = airborne_alt_m
        self.collision_quiet_s = collision_quiet_s
        self.ground_crash_speed_mps = ground_crash_speed_mps
        self._drones: dict[int, _Drone] = {}
        self.samples = 0
        self.samples_dropped = 0  # counted by the adapter (its backlog), reported in the summary
        self.counted = 0
        self.compliant = 0
        self.min_d = math.inf
        self.min_pair: list[int] | None = None
        self.collisions_by_kind = {"drone": 0, "obstacle": 0, "ground": 0}
        self._last_contact: dict[tuple, float] = {}
        self.safety_events: dict[str, int] = {}
        self.t0: float | None = start_t_sim_s
        self.t_last: float | None = None
        self._last_sample: tuple | None = None

    def _drone(self, uav_id: int) -> _Drone:
        d = self._drones.get(uav_id)
        if d is None:
            d = self._drones[uav_id] = _Drone()
        return d

    def _time(self, t: float) -> None:
        if not math.isfinite(t):
            return
        if self.t0 is None:
            self.t0 = t
        self.t_last = t if self.t_last is None else max(self.t_last, t)

    def feed(self, msg) -> None:
        """Dispatch any of the accepted messages (others are ignored)."""
        if isinstance(msg, WorldState):
            self.add_world_state(msg)
        elif isinstance(msg, CollisionEvent):
            self.add_collision(msg)
        elif isinstance(msg, MissionProgress):
            self.add_progress(msg)
        elif isinstance(msg, SafetyEvent):
            self.add_safety_event(msg)

    def add_world_state(self, ws: WorldState) -> None:
        sig = (ws.step, ws.t_sim_s)
        if sig == self._last_sample:
            return
        dt = 0.0 if self.t_last is None or self._last_sample is None else max(0.0, ws.t_sim_s - self._last_sample[1])
        self._last_sample = sig
        self._time(ws.t_sim_s)
        self.samples += 1
        air_ids, air_pos = [], []
        for v in ws.vehicles:
            if not all(map(math.isfinite, v.pos_enu_m)):
                continue
            d = self._drone(v.uav_id)
            speed = math.sqrt(sum(c * c for c in v.vel_enu_mps))
            if math.isfinite(speed):
                d.speed = speed
                d.max_speed = max(d.max_speed, speed)
            if d.last_pos is not None:
                d.path_m += math.dist(d.last_pos, v.pos_enu_m)
            d.last_pos = v.pos_enu_m
            up = rules.airborne(v.pos_enu_m, self.airborne_alt_m)
            if up and d.was_airborne:
                d.airborne_s += dt
            d.was_airborne = up
            if up:
                air_ids.append(v.uav_id)
                air_pos.append(v.pos_enu_m)
        if len(air_ids) < 2:
            return
        p = np.asarray(air_pos, dtype=float)
        dist = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))
        np.fill_diagonal(dist, np.inf)
        nearest = dist.min(axis=1)
        self.counted += 1
        if bool((nearest >= self.separation_m).all()):
            self.compliant += 1
        k = int(np.argmin(dist))
        a, b = divmod(k, len(air_ids))
        if dist[a, b] < self.min_d:
            self.min_d = float(dist[a, b])
            self.min_pair = sorted((air_ids[a], air_ids[b]))
        for idx, uav in enumerate(air_ids):
            d = self._drones[uav]
            d.counted += 1
            n = float(nearest[idx])
            d.compliant += n >= self.separation_m
            d.min_d = min(d.min_d, n)

    def add_collision(self, ev: CollisionEvent) -> None:
        self._time(ev.t_sim_s)
        d = self._drone(ev.uav_id)
        kind = rules.collision_kind(ev.other, d.speed, self.ground_crash_speed_mps)
        if kind is None:
            return
        other = rules.other_uav(ev.other)
        key = tuple(sorted((ev.uav_id, other))) if other is not None else (ev.uav_id, ev.other)
        last = self._last_contact.get(key)
        self._last_contact[key] = ev.t_sim_s if last is None else max(last, ev.t_sim_s)
        if last is not None and ev.t_sim_s - last <= self.collision_quiet_s:
            return  # the same collision, reported again
        self.collisions_by_kind[kind] += 1
        d.collisions += 1
        if other is not None and other != ev.uav_id:
            self._drone(other).collisions += 1

    def add_progress(self, mp: MissionProgress) -> None:
        self._time(mp.t_sim_s)
        d = self._drone(mp.uav_id)
        if d.progress is None or mp.t_sim_s >= d.progress.t_sim_s:
            d.progress = mp
        if mp.success and d.success_t is None:
            d.success_t = mp.t_sim_s

    def add_safety_event(self, ev: SafetyEvent) -> None:
        if ev.phase == "start":
            self.safety_events[ev.kind] = self.safety_events.get(ev.kind, 0) + 1

    def summary(self) -> RunSummary:
        per = []
        t0 = self.t0 or 0.0
        for uav in sorted(self._drones):
            d = self._drones[uav]
            mp = d.progress
            ok = bool(mp is not None and mp.success and d.collisions == 0)
            per.append(DroneSummary(
                uav_id=uav, success=ok, phase=mp.phase if mp else None,
                waypoints_reached=mp.waypoint_index if mp else None, waypoint_count=mp.waypoint_count if mp else None,
                mission_time_s=(d.success_t - t0) if ok and d.success_t is not None else None,
                airborne_time_s=d.airborne_s,
                min_distance_m=d.min_d if math.isfinite(d.min_d) else None,
                separation_compliance=d.compliant / d.counted if d.counted else None,
                counted_samples=d.counted, compliant_samples=d.compliant, collisions=d.collisions,
                path_length_m=d.path_m, max_speed_mps=d.max_speed))
        successes = sum(p.success for p in per)
        all_ok = bool(per) and successes == len(per)
        return RunSummary(
            run_id=self.run_id, separation_m=self.separation_m, airborne_alt_m=self.airborne_alt_m,
            drones=len(per), samples=self.samples, counted_samples=self.counted, compliant_samples=self.compliant,
            separation_compliance=self.compliant / self.counted if self.counted else None,
            min_distance_m=self.min_d if math.isfinite(self.min_d) else None, min_distance_pair=self.min_pair,
            collisions=sum(self.collisions_by_kind.values()), collisions_by_kind=dict(self.collisions_by_kind),
            successes=successes, success_rate=successes / len(per) if per else None, mission_success=all_ok,
            mission_time_s=max(p.mission_time_s for p in per) if all_ok else None,
            sim_time_s=(self.t_last - t0) if self.t_last is not None else 0.0,
            safety_events=dict(self.safety_events), per_drone=per, samples_dropped=self.samples_dropped)

"""Staleness of vehicles (pure): times are given by the caller (monotonic seconds).

A vehicle is stale when, for more than ``timeout_s``:
  * it was in a WorldState before and no WorldState since has had it (or none arrived), or
  * its autopilot sent a HEARTBEAT before and none since, or
  * ``require_heartbeat`` and it has been in WorldStates that long without any HEARTBEAT.
The HEARTBEAT rules need the timeout to have passed in wall time AND in simulation time (when
the caller gives sim times): a lockstep autopilot sends its 1 Hz HEARTBEAT in *sim* time, so in a
run slower than real time its wall interval grows (1/RTF) without the autopilot being dead.
While the simulation is paused (Clock.paused, e.g. after an e-stop) time stands still for
staleness: nothing goes stale and nothing becomes fresh (the caller keeps its episodes as they
are). On resume each source is as old as it was when the pause began (one heard during the
pause starts a fresh timeout): a vehicle silent before the pause is still stale after it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class StaleTracker:
    timeout_s: float = 2.0
    require_heartbeat: bool = True
    world_seen_s: dict[int, float] = field(default_factory=dict)  # uav -> last WorldState entry
    first_seen_s: dict[int, float] = field(default_factory=dict)
    heartbeat_s: dict[int, float] = field(default_factory=dict)
    heartbeat_sim_s: dict[int, float] = field(default_factory=dict)  # sim time at that HEARTBEAT
    first_seen_sim_s: dict[int, float] = field(default_factory=dict)
    paused: bool = False
    paused_at_s: float = math.nan  # when the current pause began

    def __post_init__(self) -> None:
        if not self.timeout_s > 0:
            raise ValueError(f"stale_timeout_s: must be > 0, got {self.timeout_s}")

    def saw_world(self, uav_ids, now_s: float, t_sim_s: float = math.nan) -> None:
        for u in uav_ids:
            self.world_seen_s[u] = now_s
            if u not in self.first_seen_s:
                self.first_seen_s[u] = now_s
                self.first_seen_sim_s[u] = t_sim_s

    def saw_heartbeat(self, uav_id: int, now_s: float, t_sim_s: float = math.nan) -> None:
        self.heartbeat_s[uav_id] = now_s
        self.heartbeat_sim_s[uav_id] = t_sim_s

    def set_paused(self, paused: bool, now_s: float) -> None:
        if paused and not self.paused:
            self.paused_at_s = now_s
        elif self.paused and not paused:  # resume: the time paused does not count
            since = self.paused_at_s if math.isfinite(self.paused_at_s) else now_s
            for d in (self.world_seen_s, self.first_seen_s, self.heartbeat_s):
                for k in d:
                    d[k] = now_s - max(0.0, since - d[k])
        self.paused = paused

    def known(self) -> set[int]:
        return set(self.world_seen_s) | set(self.heartbeat_s)

    def reasons(self, uav_id: int, now_s: float, timeout_s: float | None = None,
                t_sim_s: float = math.nan) -> list[str]:
        """Why ``uav_id`` is stale at ``now_s`` (empty list: fresh). ``timeout_s`` overrides (hysteresis).
        While paused, always empty: the caller must not take that as fresh (see the module docstring)."""
        if self.paused:
            return []
        t = self.timeout_s if timeout_s is None else timeout_s

        def sim_old(since: float) -> bool:  # unknown sim times do not hold staleness back
            return not (math.isfinite(since) and math.isfinite(t_sim_s)) or t_sim_s - since > t

        out = []
        w = self.world_seen_s.get(uav_id)
        if w is not None and now_s - w > t:
            out.append(f"no WorldState entry for {now_s - w:.1f} s")
        hb = self.heartbeat_s.get(uav_id)
        if hb is not None:
            if now_s - hb > t and sim_old(self.heartbeat_sim_s.get(uav_id, math.nan)):
                out.append(f"no HEARTBEAT for {now_s - hb:.1f} s")
        elif self.require_heartbeat:
            first = self.first_seen_s.get(uav_id)
            if first is not None and now_s - first > t and sim_old(self.first_seen_sim_s.get(uav_id, math.nan)):
                out.append(f"no HEARTBEAT ever ({now_s - first:.1f} s since first seen)")
        return out

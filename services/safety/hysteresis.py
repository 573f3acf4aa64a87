"""Event episodes with hysteresis (pure): one start and one end per episode, never a flood.

An episode of ``key`` starts on the first update whose condition is on. It ends once the
condition has been *clear* (a stricter test than "not on", e.g. distance >= separation + margin)
for ``clear_hold_s`` without interruption; an update that is neither on nor clear (the dead band)
keeps the episode and restarts the clear timer. Times are whatever clock the caller uses
(simulation seconds for geometry, monotonic seconds for staleness).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Hashable


@dataclass
class Episode:
    key: Hashable
    started_s: float
    info: Any = None  # latest information the caller attached (distance, detail...)
    clear_since_s: float | None = None
    updates: int = 0


@dataclass
class Edge:
    """A transition: ``started`` True for a start, False for an end."""

    key: Hashable
    started: bool
    episode: Episode


@dataclass
class EpisodeTracker:
    clear_hold_s: float = 1.0
    active: dict[Hashable, Episode] = field(default_factory=dict)

    def update(self, key: Hashable, on: bool, clear: bool, now_s: float, info: Any = None) -> Edge | None:
        """Feed one observation of ``key``; returns the start or end edge it causes, if any."""
        ep = self.active.get(key)
        if ep is None:
            if not on:
                return None
            ep = Episode(key, now_s, info)
            self.active[key] = ep
            return Edge(key, True, ep)
        ep.updates += 1
        if on or not clear:
            ep.clear_since_s = None
            if on:
                ep.info = info
            return None
        if now_s != now_s:  # a NaN time cannot time the clear hold (and must not stick in clear_since_s)
            return None
        if ep.clear_since_s is None:
            ep.clear_since_s = now_s
        if now_s - ep.clear_since_s >= self.clear_hold_s:
            del self.active[key]
            return Edge(key, False, ep)
        return None

    def clear_missing(self, seen: set, now_s: float) -> list[Edge]:
        """Treat every active key not in ``seen`` as clear at ``now_s`` (e.g. a vehicle that left)."""
        return [e for k in list(self.active) if k not in seen
                if (e := self.update(k, False, True, now_s)) is not None]

    def reset(self) -> None:
        self.active.clear()

"""The run summary the control plane reports: one accumulator per run, fed with the run's messages.

``new_accumulator`` is the only thing the rest of the control plane uses; it wraps the safety
service's pure accumulator (``services.safety.metrics.RunMetrics``, whose docstring defines every
metric), so the control plane, the demo and the safety monitor agree on the numbers.
"""

from __future__ import annotations

from typing import Any, Protocol

from services.common.messages import CollisionEvent, MissionProgress, SafetyEvent, WorldState
from services.common.scenario import Scenario
from services.safety.metrics import RunMetrics

TERMINAL_PHASES = frozenset({"done", "failed", "aborted"})


class Accumulator(Protocol):
    def on_world_state(self, ws: WorldState) -> None: ...
    def on_collision(self, ev: CollisionEvent) -> None: ...
    def on_progress(self, mp: MissionProgress) -> None: ...
    def on_safety_event(self, ev: SafetyEvent) -> None: ...
    def summary(self) -> dict[str, Any]: ...


class _SafetyMetrics:
    """services.safety.metrics.RunMetrics behind the control plane's Accumulator interface."""

    def __init__(self, run_id: str, scenario: Scenario):
        self._m = RunMetrics(run_id=run_id, separation_m=scenario.safety.separation_m)
        self.on_world_state = self._m.add_world_state
        self.on_collision = self._m.add_collision
        self.on_progress = self._m.add_progress
        self.on_safety_event = self._m.add_safety_event

    def summary(self) -> dict[str, Any]:
        return self._m.summary().to_dict()


def new_accumulator(run_id: str, scenario: Scenario) -> Accumulator:
    """The accumulator of one run (the single switch point for how runs are scored)."""
    return _SafetyMetrics(run_id, scenario)

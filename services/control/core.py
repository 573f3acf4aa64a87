"""The control plane's pure core: the run lifecycle, e-stop acknowledgement collection, telemetry
downsampling. No Zenoh, no clock, no environment: times are arguments, tests drive it directly.

Run lifecycle (one run is active at a time; the services serve one run)::

    begin() -> starting --started()--> running --request_stop()--> stopping --finished()--> stopped
                  \\--start_failed()--> failed

A stop requested while the run is starting is kept (``stop_requested``): the adapter stops the run
as soon as physics has started it (or the start fails). So is an e-stop (``estops_pending``): the
adapter publishes it to the run as soon as physics has started it.

A running run ends when every drone's MissionProgress is done or failed (an e-stop's "aborted"
holds the run, paused, for the operator to stop), when
sim time exceeds the scenario's ``duration_s``, or on a stop request; the ``on_*`` handlers
return the end reason the first time one of these holds, and the adapter then stops the run.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time as _time
from dataclasses import dataclass, field
from typing import Any, Callable

from services.common import keys, messages
from services.common.codec import encode
from services.common.messages import (Clock, CollisionEvent, EstopAck, EstopCommand, MissionProgress, RunAnnounce,
                                      SafetyEvent, WorldState)
from services.common.scenario import Scenario
from services.control.summary import TERMINAL_PHASES, Accumulator, new_accumulator
from services.safety import rules

STARTING, RUNNING, STOPPING, STOPPED, FAILED = "starting", "running", "stopping", "stopped", "failed"
ACTIVE_STATES = frozenset({STARTING, RUNNING, STOPPING})

END_MISSIONS = "missions_finished"
END_DURATION = "duration_elapsed"
END_REQUEST = "stop_requested"
END_SHUTDOWN = "control_shutdown"

PHYSICS_SOURCE = messages.ESTOP_PHYSICS_SOURCE
ABORTED = "aborted"  # the policy's phase after an e-stop


class UnknownRun(LookupError):
    pass


class RunBusy(RuntimeError):
    """Another run is active; stop it first."""


class BadState(RuntimeError):
    pass


autopilot_source = messages.estop_autopilot_source


def jsonable(value: Any) -> Any:
    """A JSON-safe copy: dataclasses to dicts, tuples to lists, NaN/inf to None."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value


# -- e-stop -------------------------------------------------------------------------------------
@dataclass
class EstopResult:
    run_id: str
    request_id: str
    behaviour: str
    expected: list[str]
    acked: list[str]  # every source that acknowledged, in arrival order (expected or not)
    missing: list[str]  # expected sources that did not acknowledge in time
    ack_latency_ms: dict[str, float]  # per source, from the request to its acknowledgement
    latency_ms: float | None  # request -> last expected acknowledgement; None if any is missing (or none expected)
    complete: bool  # every expected source acknowledged, and at least one was expected
    t_wall_s: float
    detail: str = ""  # why it is not complete when nobody was expected to acknowledge
    pending_run_id: str | None = None  # a run still starting that gets the same e-stop once started


@dataclass(frozen=True)
class PendingEstop:
    """An e-stop asked for while its run was starting: published to the run once physics started it."""

    behaviour: str | None
    uav_ids: tuple[int, ...]
    pause_physics: bool
    reason: str
    t_request_s: float  # the request's time (perf_counter): the latency is measured from it


class EstopCollector:
    """Collects the acknowledgements of one e-stop request until every expected source acked."""

    def __init__(self, command: EstopCommand, expected: set[str], t_sent_s: float):
        self.command = command
        self.expected = frozenset(expected)
        self.t_sent_s = t_sent_s
        self._ack_t: dict[str, float] = {}

    @property
    def complete(self) -> bool:
        """Every expected source acknowledged; never with none expected (then nobody was stopped)."""
        return bool(self.expected) and self.expected <= self._ack_t.keys()

    def add(self, ack: EstopAck, t_now_s: float) -> bool:
        """Record an acknowledgement; returns True once every expected source has acked.

        Acks of another request or run are ignored; a repeated ack keeps its first time.
        """
        if ack.request_id != self.command.request_id or ack.run_id != self.command.run_id:
            return self.complete
        self._ack_t.setdefault(ack.source, t_now_s)
        return self.complete

    def result(self) -> EstopResult:
        lat = {s: round((t - self.t_sent_s) * 1e3, 3) for s, t in self._ack_t.items()}
        missing = sorted(self.expected - self._ack_t.keys())
        complete = self.complete
        last = max(lat[s] for s in self.expected) if complete else None
        detail = "" if self.expected else ("nobody was expected to acknowledge (no live autopilot or physics "
                                           "for this run): no vehicle is known to have stopped")
        return EstopResult(
            run_id=self.command.run_id, request_id=self.command.request_id, behaviour=self.command.behaviour,
            expected=sorted(self.expected), acked=sorted(self._ack_t, key=self._ack_t.__getitem__),
            missing=missing, ack_latency_ms=lat, latency_ms=last, complete=complete,
            t_wall_s=self.command.t_wall_s, detail=detail)


expected_sources = messages.estop_expected_sources


def expected_from_liveliness(alive_keys: set[str], pause_physics: bool) -> set[str]:
    """Who should acknowledge when no run is known: every live autopilot (and physics, if live)."""
    out = set()
    for key in alive_keys:
        try:
            pk = keys.parse_key(key)
        except keys.KeyError_:
            continue
        if pk.service == "autopilot" and pk.instance is not None and pk.instance.isdigit():
            out.add(autopilot_source(int(pk.instance)))
        elif pk.service == "physics" and pause_physics:
            out.add(PHYSICS_SOURCE)
    return out


# -- telemetry ----------------------------------------------------------------------------------
class RateLimiter:
    """Lets at most ``hz`` events per second through (times from the caller)."""

    def __init__(self, hz: float):
        if not hz > 0:
            raise ValueError("hz must be > 0")
        self.period_s = 1.0 / hz
        self._next_s = -math.inf

    def accept(self, t_now_s: float) -> bool:
        if t_now_s < self._next_s:
            return False
        # Keep the cadence (no drift), but never fall more than a period behind.
        self._next_s = max(self._next_s + self.period_s, t_now_s + self.period_s * 0.5)
        return True


def announce_bytes(scenario: Scenario) -> int:
    """The encoded size of the scenario's RunAnnounce (with the longest run id): what every service
    must decode (``codec.MAX_PAYLOAD_BYTES`` at most)."""
    return len(encode(RunAnnounce(run_id="r" * 64, state=STARTING, scenario_json=scenario.to_json(),
                                  t_wall_s=0.0)))


def world_state_frame(ws: WorldState) -> dict:
    return {"type": "world_state", **jsonable(ws)}


def event_frame(kind: str, msg) -> dict:
    return {"type": kind, **jsonable(msg)}


# -- runs ---------------------------------------------------------------------------------------
@dataclass
class RunRecord:
    run_id: str
    scenario: Scenario
    t_created_wall_s: float
    state: str = STARTING
    t_started_wall_s: float | None = None
    t_ended_wall_s: float | None = None
    end_reason: str | None = None
    error: str = ""
    t_sim_s: float = 0.0
    step: int = 0
    rtf: float = math.nan
    paused: bool = False
    clock_mode: str = ""
    progress: dict[int, MissionProgress] = field(default_factory=dict)
    estops: list[EstopResult] = field(default_factory=list)
    accumulator: Accumulator | None = None
    frozen_summary: dict | None = None
    end_signalled: str | None = None  # the end reason already returned to the adapter
    stop_requested: str | None = None  # the reason of a stop asked for while starting (honoured once started)
    estops_pending: list[PendingEstop] = field(default_factory=list)  # e-stops asked for while starting
    stop_status: int | None = None  # physics did not confirm the stop: 502 (refused) or 504 (no answer)

    @functools.cached_property
    def scenario_json(self) -> str:
        """The scenario as the announcements carry it, serialised once (it can be megabytes)."""
        return self.scenario.to_json()

    @property
    def uav_ids(self) -> list[int]:
        return list(range(len(self.scenario.drones)))

    def summary(self) -> dict:
        if self.frozen_summary is not None:
            return self.frozen_summary
        return self.accumulator.summary() if self.accumulator else {}

    def view(self, with_metrics: bool = True) -> dict:
        out = {
            "run_id": self.run_id,
            "scenario": self.scenario.name,
            "state": self.state,
            "drones": len(self.scenario.drones),
            "clock": self.scenario.clock,
            "duration_s": self.scenario.duration_s,
            "t_created_wall_s": self.t_created_wall_s,
            "t_started_wall_s": self.t_started_wall_s,
            "t_ended_wall_s": self.t_ended_wall_s,
            "end_reason": self.end_reason,
            "error": self.error,
            "t_sim_s": self.t_sim_s,
            "step": self.step,
            "rtf": self.rtf,
            "paused": self.paused,
            "stop_requested": self.stop_requested,
            "estops_pending": len(self.estops_pending),
            "progress": {str(i): {"phase": p.phase, "waypoint_index": p.waypoint_index,
                                  "waypoint_count": p.waypoint_count, "success": p.success}
                         for i, p in sorted(self.progress.items())},
            "estops": [{"request_id": e.request_id, "complete": e.complete, "latency_ms": e.latency_ms,
                        "missing": e.missing} for e in self.estops[-10:]],
        }
        if with_metrics:
            out["metrics"] = self.summary()
        return jsonable(out)


class RunBook:
    """Every run the control plane started, and which one is active. Not thread-safe: the adapter locks."""

    def __init__(self, accumulator_factory: Callable[[str, Scenario], Accumulator] = new_accumulator,
                 max_runs: int = 200):
        self._factory = accumulator_factory
        self._runs: dict[str, RunRecord] = {}
        self._seq = 0
        self._max_runs = max_runs
        self.active_id: str | None = None

    # queries
    def get(self, run_id: str) -> RunRecord:
        try:
            return self._runs[run_id]
        except KeyError:
            raise UnknownRun(run_id) from None

    def runs_get(self, run_id: str) -> RunRecord | None:
        return self._runs.get(run_id)

    def all(self) -> list[RunRecord]:
        return list(self._runs.values())

    def active(self) -> RunRecord | None:
        return self._runs.get(self.active_id) if self.active_id else None

    def latest(self) -> RunRecord | None:
        """The active run, else the most recently created one."""
        if self.active_id:
            return self._runs[self.active_id]
        return next(reversed(self._runs.values()), None)

    def announce(self, t_wall_s: float) -> RunAnnounce | None:
        """The announcement late joiners get: the latest run, with its state as services see it."""
        rec = self.latest()
        if rec is None or rec.state == FAILED:
            return None
        state = "running" if rec.state in (RUNNING, STOPPING) else ("stopped" if rec.state == STOPPED else "starting")
        return RunAnnounce(run_id=rec.run_id, state=state, scenario_json=rec.scenario_json, t_wall_s=t_wall_s)

    # lifecycle
    def allocate_id(self, t_wall_s: float) -> str:
        self._seq += 1
        stamp = _time.strftime("%Y%m%d-%H%M%S", _time.gmtime(t_wall_s))
        run_id = f"run-{stamp}-{self._seq:03d}"
        while run_id in self._runs:  # the same second after a restart of the counter
            self._seq += 1
            run_id = f"run-{stamp}-{self._seq:03d}"
        return keys.check_chunk(run_id, "run")

    def begin(self, scenario: Scenario, t_wall_s: float) -> RunRecord:
        active = self.active()
        if active is not None:
            raise RunBusy(f"run {active.run_id} is {active.state}; stop it first (POST /runs/{active.run_id}/stop)")
        run_id = self.allocate_id(t_wall_s)
        rec = RunRecord(run_id=run_id, scenario=scenario, t_created_wall_s=t_wall_s,
                        accumulator=self._factory(run_id, scenario), clock_mode=scenario.clock)
        self._runs[rec.run_id] = rec
        self.active_id = rec.run_id
        self._trim()
        return rec

    def started(self, run_id: str, t_wall_s: float) -> RunAnnounce:
        rec = self._expect(run_id, STARTING)
        rec.state = RUNNING
        rec.t_started_wall_s = t_wall_s
        return RunAnnounce(run_id=run_id, state="running", scenario_json=rec.scenario_json, t_wall_s=t_wall_s)

    def start_failed(self, run_id: str, error: str, t_wall_s: float) -> None:
        rec = self._expect(run_id, STARTING)
        rec.state = FAILED
        rec.error = error
        rec.t_ended_wall_s = t_wall_s
        rec.frozen_summary = rec.summary()
        if self.active_id == run_id:
            self.active_id = None

    def request_stop(self, run_id: str, reason: str) -> bool:
        """Move a running run to stopping; True only for the call that did (so a run ends once).
        A starting run keeps the (first) request in ``stop_requested``: stop it once started."""
        rec = self.get(run_id)
        if rec.state == STARTING and rec.stop_requested is None:
            rec.stop_requested = reason
        if rec.state != RUNNING:
            return False
        rec.state = STOPPING
        rec.end_reason = reason
        return True

    def keep_estop(self, run_id: str, pending: PendingEstop) -> bool:
        """Keep an e-stop for a run still starting (True), to publish once it has started; False for
        a run in any other state, or ``uav_ids`` that are not its drones."""
        rec = self.get(run_id)
        if rec.state != STARTING or any(i not in rec.uav_ids for i in pending.uav_ids):
            return False
        rec.estops_pending.append(pending)
        return True

    def take_estops(self, run_id: str) -> list[PendingEstop]:
        """The e-stops kept while the run was starting (each returned once)."""
        rec = self.get(run_id)
        out, rec.estops_pending = rec.estops_pending, []
        return out

    def finished(self, run_id: str, t_wall_s: float, error: str = "") -> RunAnnounce:
        rec = self._expect(run_id, STOPPING)
        rec.state = STOPPED
        rec.t_ended_wall_s = t_wall_s
        if error:
            rec.error = error
        rec.frozen_summary = rec.summary()
        if self.active_id == run_id:
            self.active_id = None
        return RunAnnounce(run_id=run_id, state="stopped", scenario_json=rec.scenario_json, t_wall_s=t_wall_s)

    # inputs while running; each returns an end reason the first time the run should end
    def on_clock(self, run_id: str, clock: Clock) -> str | None:
        rec = self._live(run_id)
        if rec is None:
            return None
        rec.t_sim_s, rec.step, rec.rtf, rec.paused = clock.t_sim_s, clock.step, clock.rtf, clock.paused
        rec.clock_mode = clock.mode
        return self._check_end(rec)

    def on_world_state(self, run_id: str, ws: WorldState) -> str | None:
        rec = self._live(run_id)
        if rec is None:
            return None
        rec.t_sim_s = max(rec.t_sim_s, ws.t_sim_s)
        rec.accumulator.on_world_state(ws)
        return self._check_end(rec)

    def on_progress(self, run_id: str, mp: MissionProgress) -> str | None:
        rec = self._live(run_id)
        if rec is None:
            return None
        rec.progress[mp.uav_id] = mp
        rec.accumulator.on_progress(mp)
        return self._check_end(rec)

    def on_collision(self, run_id: str, ev: CollisionEvent) -> None:
        rec = self._live(run_id)
        if rec is not None:
            rec.accumulator.on_collision(ev)

    def on_safety_event(self, run_id: str, ev: SafetyEvent) -> None:
        rec = self._live(run_id)
        if rec is not None:
            rec.accumulator.on_safety_event(ev)

    def vehicles_problem(self, run_id: str, msg) -> str | None:
        """Why ``msg`` (a WorldState, MissionProgress, CollisionEvent or SafetyEvent of run ``run_id``) is about a
        vehicle that is not one of the run's drones, or None."""
        rec = self._runs.get(run_id)
        if rec is None:
            return None
        foreign = sorted(set(rules.vehicles_named(msg)) - set(rec.uav_ids))
        return f"uav {foreign} not in run {run_id!r} ({len(rec.uav_ids)} drones)" if foreign else None

    def record_estop(self, result: EstopResult) -> None:
        rec = self._runs.get(result.run_id)
        if rec is not None:
            rec.estops.append(result)
            del rec.estops[:-100]

    def progress_changed(self, run_id: str, mp: MissionProgress) -> bool:
        """Whether ``mp`` differs in phase or waypoint from what the run last saw (call before on_progress)."""
        rec = self._runs.get(run_id)
        last = rec.progress.get(mp.uav_id) if rec else None
        return last is None or (last.phase, last.waypoint_index) != (mp.phase, mp.waypoint_index)

    # helpers
    def _live(self, run_id: str) -> RunRecord | None:
        rec = self._runs.get(run_id)
        return rec if rec is not None and rec.state in (STARTING, RUNNING) else None

    def _expect(self, run_id: str, state: str) -> RunRecord:
        rec = self.get(run_id)
        if rec.state != state:
            raise BadState(f"run {run_id} is {rec.state}, not {state}")
        return rec

    @staticmethod
    def _check_end(rec: RunRecord) -> str | None:
        if rec.state != RUNNING or rec.end_signalled is not None:
            return None
        ids = rec.uav_ids
        phases = [rec.progress[i].phase for i in ids if i in rec.progress]
        # An e-stop aborts the missions but does not end the run: the vehicles hold, the physics
        # stays paused, and the operator decides (stop the run). Only done/failed end it by themselves.
        if ids and len(phases) == len(ids) and all(p in TERMINAL_PHASES for p in phases) \
                and ABORTED not in phases:
            rec.end_signalled = END_MISSIONS
        elif rec.t_sim_s > rec.scenario.duration_s:
            rec.end_signalled = END_DURATION
        return rec.end_signalled

    def _trim(self) -> None:
        while len(self._runs) > self._max_runs:
            oldest = next(iter(self._runs))
            if oldest == self.active_id:
                break
            del self._runs[oldest]

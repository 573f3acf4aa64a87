"""The policy service's Zenoh adapter: per run, decode -> ``Fleet`` -> encode.

Keys (all from services.common.keys), declared when a run is bound:
- subscribes ``uav_key(run, i, "mavlink_out")`` per drone, publishes ``uav_key(run, i, "mavlink_in")``;
- publishes MissionProgress on ``run_key(run, "mission_progress")`` on every phase/detail change and
  every ``progress_period_s``;
- subscribes ``run_key(run, "safety_estop")`` (EstopCommand -> abort) and ``run_key(run, "world_collision")``.
Always: subscribes ``run_announce_key()`` (RunAnnounce -> bind the new run; "stopped" -> stop sending),
serves ``ctl_key("policy", "status")`` (PolicyStatus: reject counters, the bound run's progress; the query's
payload is ignored), and at start asks the control plane's ``ctl_key("control", "run")`` for a run announced
earlier.

Zenoh callbacks take the lock and call the fleet; (re)binding happens on the main thread.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import asdict, dataclass

import zenoh

from services.common import keys, runtime
from services.common.codec import Rejects, decode, DecodeError, encode
from services.common.messages import MAX_FINISHED_RUNS, CollisionEvent, EstopCommand, PolicyStatus, RunAnnounce
from services.common.scenario import Scenario, scenario_from_json
from services.policy.fleet import ControllerError, Fleet

log = logging.getLogger("skylane.policy")

LOOP_PERIOD_S = 0.1
CONTROL_RUN_QUERY_TIMEOUT_S = 1.0
BIND_STATES = ("starting", "running")


@dataclass
class ServiceOptions:
    progress_period_s: float = 0.5
    follow_announce: bool = True


class _Binding:
    """What is declared for one run."""

    def __init__(self, session: zenoh.Session, run_id: str, fleet: Fleet, svc: "PolicyService"):
        self.run_id = run_id
        self.fleet = fleet
        self.progress_key = keys.run_key(run_id, "mission_progress")
        self.progress_pub = session.declare_publisher(self.progress_key)
        self.mav_pubs = {i: session.declare_publisher(keys.uav_key(run_id, i, "mavlink_in")) for i in fleet.uav_ids}
        self.subs = [session.declare_subscriber(keys.uav_key(run_id, i, "mavlink_out"), svc._mavlink_cb(self, i))
                     for i in fleet.uav_ids]
        self.subs.append(session.declare_subscriber(keys.run_key(run_id, "safety_estop"), svc._estop_cb(self)))
        self.subs.append(session.declare_subscriber(keys.run_key(run_id, "world_collision"), svc._collision_cb(self)))
        self.active = True

    def close(self) -> None:
        self.active = False
        for d in [*self.subs, *self.mav_pubs.values(), self.progress_pub]:
            try:
                d.undeclare()
            except Exception:
                pass


class PolicyService:
    def __init__(self, session: zenoh.Session, options: ServiceOptions | None = None):
        self.session = session
        self.options = options or ServiceOptions()
        self.rejects = Rejects(log)
        self._lock = threading.Lock()
        self._announces: queue.SimpleQueue = queue.SimpleQueue()
        self._binding: _Binding | None = None
        # (run id, every drone succeeded), oldest first: the last MAX_FINISHED_RUNS (a late announce of an older
        # run is no longer recognised as over; the status reply shows the same runs)
        self.runs_finished: list[tuple[str, bool]] = []
        self._announce_sub = (session.declare_subscriber(keys.run_announce_key(), self._on_announce)
                              if self.options.follow_announce else None)
        self._status_key = keys.ctl_key("policy", "status")
        self._status_q = session.declare_queryable(self._status_key, self._on_status)

    # ------------------------------------------------------------------ binding (main thread)
    def bind(self, run_id: str, scenario: Scenario) -> None:
        keys.check_chunk(run_id, "run")
        fleet = Fleet(run_id, scenario)  # ControllerError names the field
        self.unbind("superseded")
        with self._lock:
            self._binding = _Binding(self.session, run_id, fleet, self)
            self._publish_changes(self._binding)
        log.info("flying run %s: scenario %s, %d drones", run_id, scenario.name, len(scenario.drones))

    def unbind(self, why: str) -> None:
        with self._lock:
            b, self._binding = self._binding, None
            if b is None:
                return
            b.fleet.stop(why)
            self._publish_changes(b)
            b.active = False  # callbacks still running return at once
        b.close()  # outside the lock: undeclaring may wait for a callback that waits for the lock
        log.info("run %s: stopped sending (%s)", b.run_id, why)

    @property
    def run_id(self) -> str | None:
        b = self._binding
        return b.run_id if b is not None else None

    @property
    def fleet(self) -> Fleet | None:
        b = self._binding
        return b.fleet if b is not None else None

    def handle_announce(self, ann: RunAnnounce) -> None:
        if ann.state in BIND_STATES:
            if ann.run_id == self.run_id:
                return
            if any(r == ann.run_id for r, _ in self.runs_finished):
                # a late announce of a run already over (e.g. the startup query's reply overtaking the stop
                # announce): run ids are never reused, so it must not be flown again
                log.info("run %s: ignoring a %r announce, the run is already over", ann.run_id, ann.state)
                return
            try:
                scenario = scenario_from_json(ann.scenario_json)
                self.bind(ann.run_id, scenario)
            except (ValueError, ControllerError) as exc:  # a ScenarioError is a ValueError
                self.rejects.reject(keys.run_announce_key(), f"run {ann.run_id}: cannot fly: {exc}")
        elif ann.state == "stopped":
            if ann.run_id == self.run_id:
                fleet = self.fleet  # the control plane stops a run once every drone finished: that is no failure
                ok = fleet is not None and fleet.finished and fleet.all_succeeded
                self.unbind("run stopped")
                self._record_finished(ann.run_id, ok)

    def _record_finished(self, run_id: str, ok: bool) -> bool:
        """Note how ``run_id`` ended, once (its first outcome stays); True if it was new."""
        if any(r == run_id for r, _ in self.runs_finished):
            return False
        with self._lock:  # status() reads it under the lock
            self.runs_finished.append((run_id, ok))
            del self.runs_finished[:-MAX_FINISHED_RUNS]
        return True

    def query_current_run(self) -> None:
        """Pick up a run the control plane announced before this process started (if any)."""
        try:
            for reply in self.session.get(keys.ctl_key("control", "run"), timeout=CONTROL_RUN_QUERY_TIMEOUT_S):
                if reply.ok is not None:
                    self._announces.put(decode(RunAnnounce, reply.ok.payload.to_bytes()))
        except DecodeError as exc:
            self.rejects.reject(keys.ctl_key("control", "run"), str(exc))
        except Exception as exc:  # no control plane: nothing to pick up
            log.debug("no current run from the control plane: %s", exc)

    def status(self) -> PolicyStatus:
        """What ``@ctl/policy/status`` answers (takes the lock)."""
        total, by_key = self.rejects.snapshot()
        with self._lock:
            b = self._binding
            finished = dict(self.runs_finished)
            if b is None:
                return PolicyStatus(run_id="", rejects_total=total, rejects_by_key=by_key, runs_finished=finished)
            return PolicyStatus(run_id=b.run_id, rejects_total=total, rejects_by_key=by_key,
                                progress=[b.fleet.progress(i) for i in b.fleet.uav_ids],
                                counters=asdict(b.fleet.stats), runs_finished=finished)

    # ------------------------------------------------------------------ Zenoh callbacks
    def _on_status(self, query: zenoh.Query) -> None:
        runtime.reply(query, self.status(), self._status_key)

    def _on_announce(self, sample: zenoh.Sample) -> None:
        ann = self.rejects.decode(RunAnnounce, keys.run_announce_key(), sample.payload.to_bytes())
        if ann is not None:
            self._announces.put(ann)

    def _mavlink_cb(self, b: _Binding, uav_id: int):
        key = keys.uav_key(b.run_id, uav_id, "mavlink_out")
        pub = b.mav_pubs[uav_id]

        def cb(sample: zenoh.Sample) -> None:
            with self._lock:
                if not b.active:
                    return
                link = b.fleet.links[uav_id]
                bad0, foreign0 = link.bad_frames, link.foreign
                out, n = b.fleet.on_mavlink(uav_id, sample.payload.to_bytes())
                if link.bad_frames != bad0:
                    self.rejects.reject(key, f"{link.bad_frames - bad0} bad MAVLink 2 frame(s)")
                if link.foreign != foreign0:
                    self.rejects.reject(key, f"frame(s) not from system {uav_id + 1}")
                if out:
                    pub.put(out)
                self._publish_changes(b)

        return cb

    def _estop_cb(self, b: _Binding):
        key = keys.run_key(b.run_id, "safety_estop")

        def cb(sample: zenoh.Sample) -> None:
            cmd = self.rejects.decode(EstopCommand, key, sample.payload.to_bytes())
            if cmd is None:
                return
            if cmd.run_id != b.run_id:  # on this run's key, about another run
                self.rejects.reject(key, f"e-stop {cmd.request_id} is for run {cmd.run_id!r}, not {b.run_id!r}")
                return
            with self._lock:
                if not b.active:
                    return
                ids = b.fleet.on_estop(cmd)
                self._publish_changes(b)
            log.warning("e-stop %s (%s): aborted drones %s", cmd.request_id, cmd.reason or "no reason", ids)

        return cb

    def _collision_cb(self, b: _Binding):
        key = keys.run_key(b.run_id, "world_collision")

        def cb(sample: zenoh.Sample) -> None:
            ev = self.rejects.decode(CollisionEvent, key, sample.payload.to_bytes())
            if ev is None:
                return
            if ev.run_id != b.run_id:  # on this run's key, about another run
                self.rejects.reject(key, f"collision of run {ev.run_id!r}, not {b.run_id!r}")
                return
            with self._lock:
                if not b.active:
                    return
                res = b.fleet.on_collision(ev)
                if res is not None and res[1]:
                    b.mav_pubs[res[0]].put(res[1])
                self._publish_changes(b)

        return cb

    def _publish_changes(self, b: _Binding) -> None:
        """Called with the lock held."""
        for p in b.fleet.drain_changes():
            log.info("uav %d: %s (%d/%d) %s", p.uav_id, p.phase, p.waypoint_index, p.waypoint_count, p.detail)
            b.progress_pub.put(encode(p))

    def publish_progress(self) -> None:
        with self._lock:
            b = self._binding
            if b is None:
                return
            for i in b.fleet.uav_ids:
                b.progress_pub.put(encode(b.fleet.progress(i)))

    # ------------------------------------------------------------------ main loop
    def run(self, stop: threading.Event, exit_when_done: bool = False) -> bool:
        """Until ``stop`` (or, with ``exit_when_done``, the bound run is over). Returns every drone succeeded."""
        next_progress = time.monotonic()
        while not stop.is_set():
            try:
                self.handle_announce(self._announces.get(timeout=LOOP_PERIOD_S))
            except queue.Empty:
                pass
            now = time.monotonic()
            if now >= next_progress:
                next_progress = now + self.options.progress_period_s
                self.publish_progress()
            fleet = self.fleet
            if fleet is not None and fleet.finished:
                ok = fleet.all_succeeded
                if self._record_finished(fleet.run_id, ok):
                    log.info("run %s: every drone finished (%s)", fleet.run_id,
                             "all succeeded" if ok else "not all succeeded")
                    if exit_when_done and not fleet.safe_to_leave:
                        log.warning("run %s: staying up (GCS heartbeat) until the aborted/failed drones are on "
                                    "the ground; leaving now would trigger their data-link-loss failsafe",
                                    fleet.run_id)
                if exit_when_done and fleet.safe_to_leave:
                    self.publish_progress()
                    return ok
            elif exit_when_done and self.runs_finished and fleet is None:
                return self.runs_finished[-1][1]
        return bool(self.runs_finished) and self.runs_finished[-1][1]

    def close(self) -> None:
        self.unbind("shutdown")
        runtime.undeclare_all([d for d in (self._announce_sub, self._status_q) if d is not None])
        self._announce_sub = self._status_q = None

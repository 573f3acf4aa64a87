"""Zenoh adapter of the safety monitor: decode -> core -> encode, on one worker thread.

Zenoh callbacks only hand payloads over (WorldStates into a bounded backlog, the rest into a
queue; HEARTBEAT/COMMAND_ACK frames are picked out of ``mavlink_out`` by a header scan); one
worker thread owns the core (``SafetyMonitor``) and the metrics (``RunMetrics``), ticks at
``tick_hz`` and publishes. A worker that falls ``WS_BACKLOG`` samples behind drops the oldest
(counted): latency stays bounded, every sample is used when it keeps up.

Keys, per run (re-declared on a RunAnnounce with a new run id):
  sub  world_state, world_collision, clock, mission_progress, safety_estop_ack, uav/*/mavlink_out
  pub  safety_event, safety_estop, safety_metrics, uav/<id>/mavlink_in (declared when a vehicle appears)
Not run scoped: sub @ctl/run (RunAnnounce), queryable @ctl/safety/status (SafetyStatus); at start
one query of @ctl/control/run (the control plane's current RunAnnounce), for a late start.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import deque
from contextlib import suppress

import zenoh

from services.common import codec, keys, messages, runtime
from services.common.mavlink import MavEndpoint, mavlink
from services.common.messages import (Clock, CollisionEvent, EstopAck, EstopCommand, MissionProgress, RunAnnounce,
                                      SafetyMetrics, SafetyStatus, VehicleFence, WorldState)
from services.common.scenario import scenario_from_json
from services.safety import commands, rules
from services.safety.core import Action, Output, SafetyMonitor
from services.safety.metrics import RunMetrics
from services.safety.settings import SafetySettings

log = logging.getLogger("skylane.safety")
WS_BACKLOG = 256  # WorldStates waiting for the worker (~5 s at 50 Hz, ~25 ms of work)


class SafetyAdapter:
    def __init__(self, session: zenoh.Session, settings: SafetySettings):
        self.session = session
        self.settings = settings
        self.rejects = codec.Rejects(log)
        self._lock = threading.Lock()  # guards the core, metrics and counters (status queries read them)
        self._wake = threading.Event()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._ws_backlog: deque[tuple[str, bytes]] = deque()
        self._slot_lock = threading.Lock()
        self._run_decls: list = []
        self._pub: dict = {}
        self._mavlink_in: dict[int, zenoh.Publisher] = {}
        self._rx: dict[int, MavEndpoint] = {}
        self._tx = MavEndpoint(commands.SAFETY_SYSTEM_ID, commands.SAFETY_COMPONENT_ID)
        self._pending: dict[tuple[int, int], list] = {}  # (uav, command) -> [attempts, next_send_s, msg]
        self._estops_pending: dict[str, list] = {}  # request id -> [attempts, next_send_s, payload, expected acks]
        self.counters = {"world_states": 0, "world_states_dropped": 0, "events": 0, "estops": 0,
                         "commands_sent": 0, "commands_acked": 0, "commands_failed": 0, "heartbeats": 0,
                         "run_changes": 0, "estops_unacked": 0, "other_run_dropped": 0, "other_vehicle_mavlink": 0}
        self.estop_acks: dict[str, list[str]] = {}
        self._announce_json: str | None = None
        self._runs_stopped: set[str] = set()  # run ids announced stopped: never bound (or reset) again
        # the vehicles of a run are known from its announce only: the run physics simulates before any announce
        # has physics' own --drones, whatever --scenario says
        self._bind(settings.run, settings.monitor_config(), None)
        self._announce_sub = session.declare_subscriber(keys.run_announce_key(), self._on_announce)
        self._status_q = session.declare_queryable(keys.ctl_key("safety", "status"), self._on_status)
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run, name="safety-worker", daemon=True)

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        self._worker.start()
        if self.settings.follow_announce:  # the control plane answers the current run on @ctl/control/run
            threading.Thread(target=self._query_announce, name="safety-announce-query", daemon=True).start()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._worker.is_alive():
            self._worker.join(timeout=5)
        for d in (self._announce_sub, self._status_q):
            with suppress(Exception):
                d.undeclare()
        with self._lock:
            self._unbind()

    def _reset(self, run: str, config, uav_ids: frozenset[int] | None) -> None:
        """A fresh monitor and metrics for ``run`` (keys unchanged); ``uav_ids``: the run's vehicles (None: not
        known, no scenario)."""
        self.run = run
        self.config = config
        self.uav_ids = uav_ids
        self.monitor = SafetyMonitor(config, run)
        self.metrics = RunMetrics(run, config.separation_m, config.airborne_alt_m, config.collision_quiet_s,
                                  config.ground_crash_speed_mps)
        self._pending.clear()
        self._estops_pending.clear()
        self.estop_acks.clear()
        log.info("monitoring run %s: separation %.1f m, look-ahead %.1f s, %s, actions conflict=%s los=%s "
                 "geofence=%s collision=%s (e-stop %s)", run, config.separation_m, config.lookahead_s, config.cpa_mode,
                 config.on_conflict, config.on_loss_of_separation, config.on_geofence, config.on_collision,
                 config.estop_behaviour)

    def _bind(self, run: str, config, uav_ids: frozenset[int] | None) -> None:
        """Declare every run-scoped key and start a fresh monitor."""
        self._reset(run, config, uav_ids)
        s = self.session
        self._pub = {ch: s.declare_publisher(keys.run_key(run, ch)) for ch in ("safety_event", "safety_metrics")}
        # as the control plane's e-stop: never dropped under congestion, the highest priority, no batching
        self._pub["safety_estop"] = s.declare_publisher(keys.run_key(run, "safety_estop"),
                                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                                        priority=zenoh.Priority.REAL_TIME, express=True)
        self._run_decls = [
            s.declare_subscriber(keys.run_key(run, "world_state"), self._on_world_state),
            s.declare_subscriber(keys.run_key(run, "world_collision"), self._queued("collision")),
            s.declare_subscriber(keys.run_key(run, "clock"), self._queued("clock")),
            s.declare_subscriber(keys.run_key(run, "mission_progress"), self._queued("progress")),
            s.declare_subscriber(keys.run_key(run, "safety_estop_ack"), self._queued("estop_ack")),
            s.declare_subscriber(keys.uav_wildcard(run, "mavlink_out"), self._on_mavlink_out),
            s.declare_subscriber(keys.uav_wildcard(run, "fence"), self._queued("fence")),
        ]

    def _unbind(self) -> None:
        for d in [*self._run_decls, *self._pub.values(), *self._mavlink_in.values()]:
            with suppress(Exception):
                d.undeclare()
        self._run_decls, self._pub, self._mavlink_in, self._rx = [], {}, {}, {}
        with self._slot_lock:
            self._ws_backlog.clear()

    # -- Zenoh callbacks (Zenoh threads: hand over, never block) --------------------------------
    def _on_world_state(self, sample: zenoh.Sample) -> None:
        with self._slot_lock:
            if len(self._ws_backlog) >= WS_BACKLOG:
                self._ws_backlog.popleft()
                self.counters["world_states_dropped"] += 1
                self.metrics.samples_dropped += 1
            self._ws_backlog.append((str(sample.key_expr), sample.payload.to_bytes()))
        self._wake.set()

    def _queued(self, kind: str):
        def cb(sample: zenoh.Sample) -> None:
            self._inbox.put((kind, str(sample.key_expr), sample.payload.to_bytes()))
            self._wake.set()
        return cb

    def _on_mavlink_out(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        key = str(sample.key_expr)
        frames, err = commands.scan_frames(data)
        if err:
            self.rejects.reject(key, f"mavlink_out: {err}")
        if frames:
            self._inbox.put(("mavlink", key, b"".join(data[f.start:f.end] for f in frames)))
            self._wake.set()

    def _on_announce(self, sample: zenoh.Sample) -> None:
        self._inbox.put(("announce", str(sample.key_expr), sample.payload.to_bytes()))
        self._wake.set()

    def _query_announce(self) -> None:
        """Late start: ask the control plane for the current run (it answers on @ctl/control/run)."""
        key = keys.ctl_key("control", "run")
        with suppress(Exception):
            for reply in self.session.get(key, timeout=2.0):
                if reply.ok is not None:
                    self._inbox.put(("announce", key, reply.ok.payload.to_bytes()))
                    self._wake.set()

    def _on_status(self, query: zenoh.Query) -> None:
        with self._lock:
            status = self.status()
        runtime.reply(query, status)

    # -- worker ---------------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.settings.tick_hz
        next_tick = next_metrics = time.monotonic()
        while not self._stop.is_set():
            self._wake.wait(period)
            self._wake.clear()
            with self._lock:
                try:
                    self._drain()
                    now = time.monotonic()
                    if now >= next_tick:
                        next_tick = now + period
                        self._handle(self.monitor.tick(now))
                        self._retry_commands(now)
                    mp = self.settings.metrics_period_s
                    if mp > 0 and now >= next_metrics:
                        next_metrics = now + mp
                        self._publish_metrics()
                except Exception:  # a bug must not silently kill the monitor thread
                    log.exception("safety worker step failed")

    def _drain(self) -> None:
        while True:
            try:
                kind, key, payload = self._inbox.get_nowait()
            except queue.Empty:
                break
            now = time.monotonic()
            if kind == "announce":
                self._announce(key, payload)
                continue
            if not self._of_this_run(key):
                continue  # queued before a run change: it belongs to the previous run
            if kind == "collision":
                ev = self._decode_run(CollisionEvent, key, payload)
                if ev is not None and self._in_run(key, ev):
                    self.metrics.add_collision(ev)
                    self._handle(self.monitor.collision(ev))
            elif kind == "clock":
                clk = self._decode_run(Clock, key, payload)
                if clk is not None:
                    self._handle(self.monitor.clock(clk.paused, now))
            elif kind == "progress":
                mp = self._decode_run(MissionProgress, key, payload)
                if mp is not None and self._in_run(key, mp):
                    self.metrics.add_progress(mp)
            elif kind == "estop_ack":
                ack = self._decode_run(EstopAck, key, payload)
                if ack is not None and ack.request_id in self.estop_acks:
                    self.estop_acks[ack.request_id].append(ack.source)
            elif kind == "mavlink":
                self._mavlink(key, payload, now)
            elif kind == "fence":
                self._fence(key, payload)
        with self._slot_lock:
            backlog, self._ws_backlog = self._ws_backlog, deque()
        for key, payload in backlog:
            if not self._of_this_run(key):
                continue
            ws = self.rejects.decode(WorldState, key, payload)  # (its check refuses ids outside the keyspace)
            if ws is not None and self._in_run(key, ws):
                self.counters["world_states"] += 1
                for v in ws.vehicles:
                    self._ensure_vehicle(v.uav_id)
                self.metrics.add_world_state(ws)
                self._handle(self.monitor.world_state(ws, time.monotonic()))

    def _of_this_run(self, key: str) -> bool:
        """False (counted) for a message whose key is of another run than the one bound now: it was queued
        before a run change and must not reach the new run's monitor and metrics."""
        try:
            run = keys.parse_key(key).run
        except keys.KeyError_ as exc:
            self.rejects.reject(key, str(exc))
            return False
        if run == self.run:
            return True
        self.counters["other_run_dropped"] += 1
        log.debug("dropped a message of run %s queued before the change to run %s (%s)", run, self.run, key)
        return False

    def _decode_run(self, cls, key: str, payload: bytes):
        """``cls`` decoded from ``payload``, or None (rejected) if malformed or it names another run."""
        msg = self.rejects.decode(cls, key, payload)
        if msg is not None and msg.run_id != self.run:
            self.rejects.reject(key, f"{cls.__name__} of run {msg.run_id!r} on a key of run {self.run!r}")
            return None
        return msg

    def _in_run(self, key: str, msg) -> bool:
        """False (rejected) if ``msg`` is about a vehicle that is not one of the run's (when its scenario is known)."""
        if self.uav_ids is None:
            return True
        foreign = sorted(set(rules.vehicles_named(msg)) - self.uav_ids)
        if foreign:
            self.rejects.reject(key, f"{type(msg).__name__}: uav {foreign} not in run {self.run!r} "
                                     f"(uavs {sorted(self.uav_ids)})")
            return False
        return True

    def _mavlink(self, key: str, frames: bytes, now: float) -> None:
        try:
            uav = keys.parse_key(key).uav_id
        except keys.KeyError_ as exc:
            self.rejects.reject(key, str(exc))
            return
        if self.uav_ids is not None and uav not in self.uav_ids:
            # an autopilot of the deployment that is not a drone of this run (a 2-drone run on a 3-vehicle stack):
            # its heartbeats are normal traffic, not a vehicle to watch (it would go stale when it stops)
            self.counters["other_vehicle_mavlink"] += 1
            return
        rx = self._rx.get(uav)
        if rx is None:
            rx = self._rx[uav] = MavEndpoint(commands.SAFETY_SYSTEM_ID, commands.SAFETY_COMPONENT_ID)
        bad = rx.bad_frames
        for msg in rx.parse(frames):
            if msg.get_msgId() == commands.HEARTBEAT_ID:
                self.counters["heartbeats"] += 1
                self._ensure_vehicle(uav, "HEARTBEAT")
                self.monitor.heartbeat(uav, now)
            elif msg.get_msgId() == commands.COMMAND_ACK_ID:
                self._command_ack(uav, msg)
        if rx.bad_frames > bad:
            self.rejects.reject(key, "mavlink_out: frame with a bad CRC")

    def _fence(self, key: str, payload: bytes) -> None:
        msg = self.rejects.decode(VehicleFence, key, payload)
        if msg is None:
            return
        try:
            uav = keys.parse_key(key).uav_id
        except keys.KeyError_ as exc:
            self.rejects.reject(key, str(exc))
            return
        if msg.uav_id != uav or msg.run_id != self.run:
            self.rejects.reject(key, f"VehicleFence of uav {msg.uav_id} in run {msg.run_id!r} on this key")
            return
        if self.monitor.vehicle_fence(msg):
            log.info("run %s: uav %d applies %d uploaded fence shape(s)%s", self.run, uav, len(msg.shapes),
                     f", not {msg.not_applied_seqs}" if msg.not_applied_seqs else "")

    def _announce(self, key: str, payload: bytes) -> None:
        ann = self.rejects.decode(RunAnnounce, key, payload)
        if ann is None or not self.settings.follow_announce:
            return
        if ann.state == "stopped":
            self._runs_stopped.add(ann.run_id)
            if ann.run_id == self.run and not self.monitor.stopped:
                log.info("run %s stopped: staleness checks off", ann.run_id)
                self.monitor.run_stopped()
            return  # another run's stop (e.g. a late-start answer) is not a run to watch
        if ann.run_id in self._runs_stopped:
            # a late announce of a run already over (e.g. the startup query's reply overtaking the stop announce):
            # run ids are never reused, and resetting would wipe the stopped run's metrics
            log.info("run %s: ignoring a %r announce, the run is already stopped", ann.run_id, ann.state)
            return
        if ann.run_id == self.run and ann.scenario_json == self._announce_json:
            return  # a repeat
        config = self.config if ann.run_id == self.run else self.settings.monitor_config()
        uav_ids = self.uav_ids if ann.run_id == self.run else None
        try:
            scenario = scenario_from_json(ann.scenario_json) if ann.scenario_json else None
            if scenario is not None:
                config = self.settings.monitor_config(scenario)
                uav_ids = frozenset(range(len(scenario.drones)))
        except ValueError as exc:  # ScenarioError, or a bad monitor setting from it
            self.rejects.reject(key, f"RunAnnounce.scenario_json: {exc}")
            if ann.run_id == self.run:
                return  # no new scenario for the run watched now: its monitor and metrics are not reset
        self._announce_json = ann.scenario_json
        self.counters["run_changes"] += 1
        if ann.run_id == self.run:
            log.info("run announce: %s (%s) with a new scenario -> reset", ann.run_id, ann.state)
            self._reset(ann.run_id, config, uav_ids)
            return
        log.info("run announce: %s (%s) -> rebinding", ann.run_id, ann.state)
        self._unbind()
        self._bind(ann.run_id, config, uav_ids)

    def _ensure_vehicle(self, uav: int, source: str = "WorldState") -> None:
        if uav not in self._mavlink_in:
            try:
                self._mavlink_in[uav] = self.session.declare_publisher(keys.uav_key(self.run, uav, "mavlink_in"))
                log.info("run %s: uav %d first seen (%s)", self.run, uav, source)
            except keys.KeyError_ as exc:
                log.warning("vehicle %r: %s", uav, exc)

    # -- outputs --------------------------------------------------------------------------------
    def _handle(self, out: Output) -> None:
        for ev in out.events:
            self.counters["events"] += 1
            self.metrics.add_safety_event(ev)
            level = logging.WARNING if ev.phase == "start" and ev.severity != "info" else logging.INFO
            log.log(level, "%s %s %s: %s (action %s)", ev.kind, ev.phase, ev.uav_ids, ev.detail, ev.action)
            self._pub["safety_event"].put(codec.encode(ev))
        for act in out.actions:
            self._act(act)

    def _act(self, act: Action) -> None:
        if act.kind == "estop":
            self.counters["estops"] += 1
            req = f"safety-{self.run}-{self.counters['estops']}"
            self.estop_acks[req] = []
            cmd = EstopCommand(run_id=self.run, request_id=req, t_wall_s=time.time(), uav_ids=[],
                               behaviour=act.behaviour, pause_physics=act.pause_physics, reason=act.reason)
            log.warning("E-STOP %s (%s, pause_physics=%s): %s", req, act.behaviour, act.pause_physics, act.reason)
            expected = messages.estop_expected_sources(self._mavlink_in, act.pause_physics)
            self._estops_pending[req] = [0, time.monotonic(), codec.encode(cmd), expected]
            self._retry_commands(time.monotonic())
            return
        build, command = commands.COMMANDS[act.kind]
        now = time.monotonic()
        for uav in act.uav_ids:
            msg = build(self._tx, uav)
            log.warning("%s uav %d: %s", act.kind, uav, act.reason)
            self._pending[(uav, command)] = [0, now, msg]
        self._retry_commands(now)

    def _retry_commands(self, now: float) -> None:
        if not self.monitor.estop_latched:  # resumed, or what caused it is over: never stop anything again
            self._estops_pending.clear()
        for req, entry in list(self._estops_pending.items()):
            attempts, due, payload, expected = entry
            missing = expected - set(self.estop_acks.get(req, ()))
            if attempts and not missing:
                del self._estops_pending[req]
                continue
            if now < due:
                continue
            if attempts >= commands.CMD_ATTEMPTS:
                self.counters["estops_unacked"] += 1
                log.error("e-stop %s: no acknowledgement from %s after %d sends", req, sorted(missing), attempts)
                del self._estops_pending[req]
                continue
            self._pub["safety_estop"].put(payload)  # the same request id: receivers stop (and ack) again
            entry[0], entry[1] = attempts + 1, now + commands.CMD_RETRY_S
        for (uav, command), entry in list(self._pending.items()):
            attempts, due, msg = entry
            if now < due:
                continue
            if attempts >= commands.CMD_ATTEMPTS:
                self.counters["commands_failed"] += 1
                log.error("uav %d: command %d not acknowledged after %d sends", uav, command, attempts)
                del self._pending[(uav, command)]
                continue
            self._ensure_vehicle(uav)
            pub = self._mavlink_in.get(uav)
            if pub is None:
                del self._pending[(uav, command)]
                continue
            pub.put(self._tx.pack(msg))
            self.counters["commands_sent"] += 1
            entry[0], entry[1] = attempts + 1, now + commands.CMD_RETRY_S

    def _command_ack(self, uav: int, msg) -> None:
        key = (uav, msg.command)
        if key not in self._pending:
            return
        # every client's ACKs come on the vehicle's mavlink_out: the policy sends the same commands
        if getattr(msg, "target_system", 0) not in (0, commands.SAFETY_SYSTEM_ID) or \
                getattr(msg, "target_component", 0) not in (0, commands.SAFETY_COMPONENT_ID):
            return
        if msg.result in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
            self.counters["commands_acked"] += 1
        else:
            self.counters["commands_failed"] += 1
            log.error("uav %d refused command %d: result %d", uav, msg.command, msg.result)
        del self._pending[key]

    def _publish_metrics(self) -> None:
        if self.metrics.samples == 0:
            return
        summary = self.metrics.summary()
        self._pub["safety_metrics"].put(codec.encode(SafetyMetrics(
            run_id=self.run, t_sim_s=self.monitor.t_sim_s, summary_json=json.dumps(summary.to_dict()))))

    def status(self) -> SafetyStatus:
        """What ``@ctl/safety/status`` answers (caller holds ``_lock``)."""
        with self._slot_lock:
            counters = dict(self.counters)
        rejects_total, rejects_by_key = self.rejects.snapshot()  # a callback may count one meanwhile
        return SafetyStatus(
            run_id=self.run, counters=counters, rejects_total=rejects_total,
            rejects_by_key=rejects_by_key, estop_acks={k: list(v) for k, v in self.estop_acks.items()},
            pending_commands=len(self._pending), monitor_json=json.dumps(self.monitor.snapshot()),
            config_json=json.dumps(self.config.to_dict()), metrics_json=json.dumps(self.metrics.summary().to_dict()))

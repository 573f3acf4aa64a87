"""The control plane's Zenoh adapter: declares its keys, decodes into the pure core, encodes its decisions.

Keys (all built by services.common.keys):
- publishes RunAnnounce on ``run_announce_key()``; serves the current one on ``ctl_key("control", "run")``;
- queries ``ctl_key(<physics>, "start" | "stop")`` with msgpack dicts, replies ``{"ok": bool, "error": str}``;
- per run: subscribes world_state, clock, safety_event, world_collision, mission_progress;
  publishes EstopCommand on safety_estop and collects EstopAck on safety_estop_ack (declared once per run);
- watches every liveliness token under ``liveliness_wildcard()``;
- GET /services/status: queries ``ctl_key(<physics> | "safety" | "recorder" | "policy", "status")`` and
  ``ctl_vehicle_wildcard("autopilot", "status")`` all at once (one overall timeout), decodes each reply
  into its <Service>Status (a malformed one is counted in ``rejects``, logged, and reported as not answered).

Zenoh callbacks run on Zenoh threads: they take the lock, update the core, and never query (a
run that ends from a callback is stopped on the worker thread).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import msgpack
import zenoh

from services.common import keys, runtime
from services.common.codec import DecodeError, Rejects, decode, encode
from services.common.messages import (AutopilotStatus, Clock, CollisionEvent, EstopAck, EstopCommand, Message,
                                      MissionProgress, PhysicsReply, PhysicsStatus, PolicyStatus, RecorderStatus,
                                      RunAnnounce, SafetyEvent, SafetyStatus, WorldState)
from services.common.scenario import Scenario
from services.control import core
from services.control.prom import ControlMetrics
from services.control.settings import ControlSettings

log = logging.getLogger("skylane.control")

SHUTDOWN_STOP_TIMEOUT_S = 1.0
PHYSICS_STATUS_TIMEOUT_S = 0.25
SERVICE_STATUS_TIMEOUT_S = 1.0  # GET /services/status: every query in flight at once, so this is the whole wait
ZENOH_TIMEOUT_ERROR = b"Timeout"  # the error reply Zenoh ends a query that timed out with
STATUS_SERVICES: tuple[tuple[str, type[Message]], ...] = (
    ("safety", SafetyStatus), ("recorder", RecorderStatus), ("policy", PolicyStatus))
CLOCK_FRAME_HZ = 1.0  # WebSocket clock frames (sim time, RTF, paused)
TELEMETRY_QUEUE = 256

Listener = Callable[[dict], None]


def _error_text(raw: bytes) -> str:
    """The reason in a reply_err payload: msgpack ``{"error": ...}``, any msgpack, else the bytes as text."""
    try:
        err = msgpack.unpackb(raw, raw=False)
        err = err.get("error", err) if isinstance(err, dict) else err
    except Exception:
        err = raw.decode(errors="replace")
    return str(err)


def reported_rejects(status: Message) -> int:
    """The malformed payloads a service says it rejected, from its status message."""
    if isinstance(status, PhysicsStatus):
        return status.rejects
    if isinstance(status, RecorderStatus):  # payloads of the run's keys, and run announcements
        return status.totals.get("rejected", 0) + status.rejected_announces
    return getattr(status, "rejects_total", 0)


class StartError(RuntimeError):
    """Physics did not start the run: ``status`` is the HTTP status to report."""

    def __init__(self, status: int, detail: str):
        super().__init__(detail)
        self.status = status
        self.detail = detail


class ScenarioRefused(StartError):
    """Physics refused the scenario itself (e.g. a start inside a building of the world it generated, which
    only physics knows): a 422 naming ``field`` (the scenario's dotted path), as a scenario the control plane
    refuses."""

    def __init__(self, error: str):
        super().__init__(422, error)
        head, sep, msg = error.partition(": ")
        path = head.removeprefix("scenario.") if head.startswith("scenario.") else ""
        self.field, self.msg = (path, msg) if sep and path else ("scenario", error)


class StopError(StartError):
    """Physics did not confirm a stop (the run is stopped here all the same): ``status`` is 502 or 504."""


class EstopTargetError(ValueError):
    pass


class _EstopChannel:
    """The e-stop publisher and acknowledgement subscriber of one run, declared once."""

    def __init__(self, session: zenoh.Session, run_id: str, decode: Callable):
        self.run_id = run_id
        self._decode = decode
        self._lock = threading.Lock()
        self._pending: dict[str, tuple[core.EstopCollector, Callable[[], None]]] = {}
        self._ack_key = keys.run_key(run_id, "safety_estop_ack")
        self.pub = session.declare_publisher(keys.run_key(run_id, "safety_estop"),
                                             congestion_control=zenoh.CongestionControl.BLOCK,
                                             priority=zenoh.Priority.REAL_TIME, express=True)
        self.sub = session.declare_subscriber(self._ack_key, self._on_ack)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        ack = self._decode(EstopAck, self._ack_key, sample.payload.to_bytes())
        if ack is None:
            return
        with self._lock:
            entry = self._pending.get(ack.request_id)
            if entry is None:
                return
            collector, wake = entry
            was = collector.complete
            if collector.add(ack, t) and not was:
                wake()

    def send(self, cmd: EstopCommand, expected: set[str], t_request_s: float,
             wake: Callable[[], None]) -> core.EstopCollector:
        collector = core.EstopCollector(cmd, expected, t_request_s)
        with self._lock:
            self._pending[cmd.request_id] = (collector, wake)
        self.pub.put(encode(cmd))
        if not expected or collector.complete:  # nobody to wait for
            wake()
        return collector

    def done(self, request_id: str) -> None:
        with self._lock:
            self._pending.pop(request_id, None)

    def close(self) -> None:
        for ent in (self.sub, self.pub):
            try:
                ent.undeclare()
            except Exception:  # the session may already be closed
                pass


class ControlBus:
    def __init__(self, session: zenoh.Session, settings: ControlSettings, metrics: ControlMetrics):
        self._session = session
        self._settings = settings
        self._metrics = metrics
        self._lock = threading.RLock()
        self._settled = threading.Condition(self._lock)  # notified when a run leaves the active states
        self.book = core.RunBook()
        self.rejects = Rejects(log)
        self._alive: set[str] = set()
        self._run_subs: dict[str, list] = {}
        self._estop: dict[str, _EstopChannel] = {}
        self._listeners: dict[str, set[Listener]] = {}
        self._limiters: dict[str, core.RateLimiter] = {}
        self._clock_limiters: dict[str, core.RateLimiter] = {}
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="control-stop")
        self._decl: list = []
        self._closing = False  # no new run starts
        self._closed = False  # the keys are undeclared

    # -- lifetime ---------------------------------------------------------------------------------
    def start(self) -> None:
        s = self._session
        self._announce_pub = s.declare_publisher(keys.run_announce_key(),
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
        self._decl.append(self._announce_pub)
        self._decl.append(s.declare_queryable(keys.ctl_key("control", "run"), self._on_run_query))
        self._decl.append(s.liveliness().declare_subscriber(keys.liveliness_wildcard(), self._on_live, history=True))
        self._metrics.watch(self.services, self._active_view)
        log.info("control bus up: announcing on %s", keys.run_announce_key())

    def close(self) -> None:
        """Stop the active run (briefly waiting for physics; a run still starting is stopped once
        its start completed), then undeclare everything."""
        if self._closed:
            return
        with self._lock:
            self._closing = True
            active = self.book.active()
        if active is not None:  # running: stopped now; still starting: stopped by start_run, waited for
            self.stop_run(active.run_id, core.END_SHUTDOWN, timeout_s=SHUTDOWN_STOP_TIMEOUT_S)
        with self._lock:
            self._closed = True
        self._worker.shutdown(wait=True, cancel_futures=True)
        with self._lock:
            for run_id in list(self._run_subs):
                self._close_run_subs(run_id)
            for ch in self._estop.values():
                ch.close()
            self._estop.clear()
        runtime.undeclare_all(self._decl)

    # -- decoding ---------------------------------------------------------------------------------
    def _decode(self, cls, key: str, payload: bytes):
        try:
            return decode(cls, payload)
        except DecodeError as exc:
            self._reject(key, str(exc))
            return None

    def _reject(self, key: str, reason: str) -> None:
        """Count (and log, rate limited) a malformed payload on ``key``."""
        self.rejects.reject(key, reason)
        try:
            channel = keys.parse_key(key).channel
        except keys.KeyError_:
            channel = "unknown"
        self._metrics.rejected.labels(channel).inc()

    # -- liveliness -------------------------------------------------------------------------------
    def _on_live(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)

    def alive_keys(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def services(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for key in self.alive_keys():
            try:
                pk = keys.parse_key(key)
            except keys.KeyError_:
                continue
            if pk.kind == "live":
                out.setdefault(pk.service, []).append(pk.instance)
        return {k: sorted(v) for k, v in sorted(out.items())}

    # -- service status ---------------------------------------------------------------------------
    def _status_get(self, key: str, timeout_s: float):
        """Send a status query (it does not wait): (its reply handler, "") or (None, why it could not be sent)."""
        try:
            return self._session.get(key, target=zenoh.QueryTarget.ALL, timeout=timeout_s), ""
        except Exception as exc:
            return None, f"query {key} failed: {exc}"

    @staticmethod
    def _drain(handler, error: str) -> tuple[list, str]:
        """Every reply of a query sent by ``_status_get`` (blocks until it is finished: answered or timed out)."""
        if handler is None:
            return [], error
        try:
            return list(handler), ""
        except Exception as exc:
            return [], f"receiving the replies failed: {exc}"

    @staticmethod
    def _timed_out(reply) -> bool:
        """Zenoh finishes a query that timed out with an error reply of its own, "Timeout"."""
        return reply.ok is None and reply.err.payload.to_bytes() == ZENOH_TIMEOUT_ERROR

    def _status_reply(self, cls: type[Message], reply) -> tuple[Message | None, str]:
        """A reply decoded into ``cls``, or (None, why not); a malformed one is counted and logged."""
        if reply.ok is None:
            return None, f"replied an error: {_error_text(reply.err.payload.to_bytes())}"
        key = str(reply.ok.key_expr)
        try:
            return decode(cls, reply.ok.payload.to_bytes()), ""
        except DecodeError as exc:
            self._reject(key, f"{cls.__name__} status reply: {exc}")
            return None, f"malformed {cls.__name__} on {key}: {exc}"

    @staticmethod
    def _answered(key: str, live: bool, status: Message) -> dict[str, Any]:
        return {"answered": True, "live": live, "key": key, "rejects": reported_rejects(status),
                "status": core.jsonable(status)}

    @staticmethod
    def _unanswered(key: str, live: bool, error: str) -> dict[str, Any]:
        return {"answered": False, "live": live, "key": key, "error": error}

    @classmethod
    def _silent(cls, key: str, live: bool, timeout_s: float) -> dict[str, Any]:
        why = f"no answer within {timeout_s:g} s" + ("" if live else " (no liveliness token: not running?)")
        return cls._unanswered(key, live, why)

    def service_status(self, timeout_s: float = SERVICE_STATUS_TIMEOUT_S) -> dict[str, Any]:
        """What every service reports about itself (GET /services/status). Blocks for at most about
        ``timeout_s``: every query is sent before any reply is waited for."""
        t0 = time.monotonic()
        physics = self._settings.physics_service
        asks = [("physics", physics, PhysicsStatus), *((name, name, cls) for name, cls in STATUS_SERVICES)]
        sent = [(name, service, cls, keys.ctl_key(service, "status")) for name, service, cls in asks]
        sent = [(name, service, cls, key, *self._status_get(key, timeout_s)) for name, service, cls, key in sent]
        ap_key = keys.ctl_vehicle_wildcard("autopilot", "status")
        ap_handler, ap_error = self._status_get(ap_key, timeout_s)

        alive = self.services()
        services: dict[str, dict[str, Any]] = {}
        for name, service, cls, key, handler, error in sent:
            live = service in alive
            replies, error = self._drain(handler, error)
            entry = None
            problems = [error] if error else []
            for reply in replies:
                if self._timed_out(reply):
                    continue
                msg, why = self._status_reply(cls, reply)
                if msg is not None:
                    entry = self._answered(key, live, msg)
                    break
                problems.append(why)
            if entry is None:
                entry = (self._unanswered(key, live, "; ".join(problems)) if problems
                         else self._silent(key, live, timeout_s))
            services[name] = entry

        expected: set[int] = set()
        for instance in alive.get("autopilot", []):
            try:
                expected.add(keys.parse_uav_id(instance))
            except keys.KeyError_:
                pass
        replies, error = self._drain(ap_handler, ap_error)
        autopilots: dict[int, dict[str, Any]] = {}
        unattributed: list[dict[str, str]] = [{"key": ap_key, "error": error}] if error else []
        for reply in replies:
            if self._timed_out(reply):  # the live autopilots that did not answer are listed below
                continue
            if reply.ok is None:  # an error reply does not say whose it is
                unattributed.append({"key": ap_key, "error": self._status_reply(AutopilotStatus, reply)[1]})
                continue
            key = str(reply.ok.key_expr)
            try:  # the reply's key matches the wildcard: a parsed one names a vehicle
                uav_id = keys.parse_key(key).uav_id
            except keys.KeyError_ as exc:
                why = f"AutopilotStatus status reply on a key naming no vehicle: {exc}"
                self._reject(key, why)
                unattributed.append({"key": key, "error": why})
                continue
            if autopilots.get(uav_id, {}).get("answered"):
                continue
            msg, why = self._status_reply(AutopilotStatus, reply)
            if msg is not None and msg.uav_id != uav_id:
                why = f"AutopilotStatus of uav_id {msg.uav_id} on the key of vehicle {uav_id}"
                self._reject(key, why)
                msg = None
            live = uav_id in expected
            autopilots[uav_id] = self._answered(key, live, msg) if msg is not None else self._unanswered(key, live, why)
        for uav_id in expected - autopilots.keys():
            key = keys.ctl_vehicle_key("autopilot", uav_id, "status")
            autopilots[uav_id] = self._unanswered(key, True, error) if error else self._silent(key, True, timeout_s)

        total, by_key = self.rejects.snapshot()  # after this call's own rejects
        services["control"] = {"answered": True, "live": True, "key": None, "rejects": total,
                               "status": {"rejects_total": total, "rejects_by_key": by_key}}
        entries = [*services.items(), *((f"autopilot/{i}", e) for i, e in sorted(autopilots.items()))]
        return {
            "services": services,
            "autopilots": {str(i): autopilots[i] for i in sorted(autopilots)},
            "unattributed": unattributed,
            "rejects_total": sum(e["rejects"] for _, e in entries if e["answered"]),
            "not_answered": [name for name, e in entries if not e["answered"]],
            "timeout_s": timeout_s,
            "elapsed_ms": round((time.monotonic() - t0) * 1e3, 1),
        }

    # -- run announcement -------------------------------------------------------------------------
    def _on_run_query(self, query: zenoh.Query) -> None:
        with self._lock:
            ann = self.book.announce(time.time())
        if ann is None:
            query.reply_err(msgpack.packb({"error": "no run yet"}))
        else:
            query.reply(keys.ctl_key("control", "run"), encode(ann))

    def _announce(self, ann: RunAnnounce) -> None:
        self._announce_pub.put(encode(ann))
        log.info("announced run %s %s", ann.run_id, ann.state)

    # -- physics RPC ------------------------------------------------------------------------------
    def _query_physics(self, verb: str, payload: dict,
                       timeout_s: float) -> tuple[PhysicsReply | PhysicsStatus | None, str]:
        """(reply, "") on an ok reply; else (the reply, or None if nobody answered, and the reason).
        ``status`` answers a PhysicsStatus, every other verb a PhysicsReply (validated: a malformed
        reply is an error that names the field). The error reply Zenoh ends a timed-out query with
        (physics got the query but held it past ``timeout_s``) is no answer, not a refusal."""
        name = self._settings.physics_service
        key = keys.ctl_key(name, verb)
        try:
            replies = list(self._session.get(key, payload=msgpack.packb(payload, use_bin_type=True),
                                             timeout=timeout_s))
        except Exception as exc:
            return None, f"query {key} failed: {exc}"
        answers = [r for r in replies if not self._timed_out(r)]
        if not answers:
            why = ("the query timed out: it reached physics, or a router on the way, and no reply came in time"
                   if replies else "is `skylane physics` running and connected to the same hub?")
            return None, f"{name} did not answer {verb!r} within {timeout_s:g} s ({why})"
        reply = answers[0]
        if reply.ok is None:
            err = _error_text(reply.err.payload.to_bytes())
            return PhysicsReply(ok=False, error=err), f"{name} refused {verb!r}: {err}"
        cls = PhysicsStatus if verb == "status" else PhysicsReply
        try:
            data = decode(cls, reply.ok.payload.to_bytes())
        except DecodeError as exc:
            return PhysicsReply(ok=False, error=str(exc)), f"{name} answered {verb!r} with a bad reply: {exc}"
        if not data.ok:
            return data, f"{name} refused {verb!r}: {data.error}"
        return data, ""

    # -- runs -------------------------------------------------------------------------------------
    def _start_bound_s(self) -> float:
        """How long a start (and the e-stop and stop that may follow it) can take."""
        return (self._settings.start_timeout_s + self._settings.estop_timeout_s
                + max(1.0, self._settings.stop_timeout_s) + 2.0)

    def start_run(self, scenario: Scenario) -> dict:
        """Start a run (raises core.RunBusy or StartError); returns its view. An e-stop requested
        while it was starting is published to it as soon as physics started it, before this returns;
        a stop requested while it was starting then stops it (the view is then stopped)."""
        with self._lock:
            if self._closing:
                raise StartError(503, "the control plane is shutting down")
            rec = self.book.begin(scenario, time.time())
            run_id = rec.run_id
            try:
                self._open_run(run_id)
            except Exception as exc:  # Zenoh refused a declaration: the run never starts
                self._fail_start(run_id, f"cannot declare the run's keys: {exc}")
                raise StartError(503, f"cannot declare the run's keys: {exc}") from None
        reply, err = self._query_physics("start", {"run_id": run_id, "scenario": scenario.model_dump(mode="json")},
                                         self._settings.start_timeout_s)
        if err and reply is None:
            # physics did not answer in time but may still carry the start out later: tell it to
            # stop that run, so no run nobody announced is left simulating
            self._query_physics("stop", {"run_id": run_id}, 1.0)
        status = 502 if reply is not None else 504
        with self._lock:
            undo = not err and self._closed  # close() gave up waiting for this start (it outlived the bound)
            if undo:
                status, err = 503, "the control plane shut down while the run was starting"
            if err:
                self._fail_start(run_id, err)
            else:
                ann = self.book.started(run_id, time.time())
                self._announce(ann)
                self._metrics.runs_started.inc()
                estops = self.book.take_estops(run_id)
                view = rec.view()
                stop_reason = rec.stop_requested
        if err:
            if undo:  # physics started it: stop it, if the session still carries the query
                self._query_physics("stop", {"run_id": run_id}, SHUTDOWN_STOP_TIMEOUT_S)
            self._push(run_id, {"type": "run_state", "run_id": run_id, "state": core.FAILED, "error": err})
            if status == 502 and reply.invalid:
                raise ScenarioRefused(reply.error)
            raise StartError(status, err)
        self._push(run_id, {"type": "run_state", "run_id": run_id, "state": core.RUNNING})
        log.info("run %s started (%s, %d drones)", run_id, scenario.name, len(scenario.drones))
        for pending in estops:  # e-stopped while starting: now physics runs it, e-stop it too
            self._estop_started(run_id, pending)
        if estops:
            view = self.run_view(run_id)
        if stop_reason is not None:  # stopped while starting: now physics runs it, stop it
            log.info("run %s: stop requested while starting (%s)", run_id, stop_reason)
            return self.stop_run(run_id, stop_reason,
                                 SHUTDOWN_STOP_TIMEOUT_S if stop_reason == core.END_SHUTDOWN else None)
        return view

    def _fail_start(self, run_id: str, err: str) -> None:
        """With the lock held."""
        self.book.start_failed(run_id, err, time.time())
        if self.book.take_estops(run_id):  # it never ran: nothing of it to stop
            log.info("run %s: the e-stops kept for it are dropped (it did not start)", run_id)
        self._close_run_subs(run_id)
        self._metrics.runs_failed.inc()
        self._settled.notify_all()
        log.warning("run %s did not start: %s", run_id, err)

    def resume_run(self, run_id: str) -> dict:
        """Un-pause the physics of a running run (after an e-stop); the vehicles keep holding where
        they braked. Raises core.UnknownRun, core.BadState (not running) or StartError (physics)."""
        with self._lock:
            rec = self.book.get(run_id)
            if rec.state != core.RUNNING:
                raise core.BadState(f"run {run_id} is {rec.state}, not running")
        reply, err = self._query_physics("resume", {"run_id": run_id}, 2.0)
        if err:
            raise StartError(502 if reply is not None else 504, err)
        with self._lock:
            rec.paused = False
            return rec.view()

    def stop_run(self, run_id: str, reason: str = core.END_REQUEST, timeout_s: float | None = None,
                 confirmed: bool = False) -> dict:
        """Stop a running run (idempotent); raises core.UnknownRun; returns its view. A run still
        starting is stopped as soon as its start completes: this waits for that, then returns the
        view (stopped, or failed if it did not start; still starting, with ``stop_requested``, only
        if the start outlived its bound). If physics refused or did not answer the stop, the run is
        stopped here all the same (its slot is freed, the view has the error); with ``confirmed``
        this call (the one that stopped it or waited for that) then raises StopError."""
        with self._lock:
            rec = self.book.get(run_id)
            if not self.book.request_stop(run_id, reason):
                if rec.state != core.STARTING:
                    return rec.view()
                self._settled.wait_for(lambda: rec.state not in core.ACTIVE_STATES, self._start_bound_s())
                view = rec.view()
                if confirmed and rec.state == core.STOPPED and rec.stop_status is not None:
                    raise StopError(rec.stop_status, self._unconfirmed(run_id, rec.error))
                return view
        reply, err = self._query_physics("stop", {"run_id": run_id}, timeout_s or self._settings.stop_timeout_s)
        if err:
            log.warning("run %s: %s", run_id, err)
        with self._lock:
            self._close_run_subs(run_id)
            ann = self.book.finished(run_id, time.time(), error=err)
            if err:
                rec.stop_status = 502 if reply is not None else 504
            self._settled.notify_all()
            self._announce(ann)
            self._metrics.runs_finished.labels(reason).inc()
            view = rec.view()
        self._push(run_id, {"type": "run_state", "run_id": run_id, "state": core.STOPPED, "end_reason": reason})
        log.info("run %s stopped (%s)", run_id, reason)
        if confirmed and err:
            raise StopError(rec.stop_status, self._unconfirmed(run_id, err))
        return view

    @staticmethod
    def _unconfirmed(run_id: str, err: str) -> str:
        return f"run {run_id} is stopped here (no run is active now), but physics did not confirm the stop: {err}"

    def run_view(self, run_id: str, with_metrics: bool = True) -> dict:
        with self._lock:
            return self.book.get(run_id).view(with_metrics)

    def runs(self) -> tuple[list[dict], str | None]:
        with self._lock:
            return [r.view(with_metrics=False) for r in self.book.all()], self.book.active_id

    def run_summary(self, run_id: str) -> dict:
        with self._lock:
            rec = self.book.get(run_id)
            return core.jsonable({"run_id": run_id, "state": rec.state, "final": rec.frozen_summary is not None,
                                  "end_reason": rec.end_reason, "summary": rec.summary()})

    def _active_view(self) -> dict | None:
        with self._lock:
            rec = self.book.active()
            return rec.view(with_metrics=False) if rec else None

    def _end_soon(self, run_id: str, reason: str | None) -> None:
        if reason is not None and not self._closed:
            log.info("run %s ends: %s", run_id, reason)
            try:
                self._worker.submit(self.stop_run, run_id, reason)
            except RuntimeError:  # worker already shut down
                pass

    def _open_run(self, run_id: str) -> None:
        """Declare the run's subscribers and its e-stop channel (called with the lock held)."""
        for other in [r for r in self._estop if r != run_id]:
            self._estop.pop(other).close()
        if run_id not in self._estop:
            self._estop[run_id] = _EstopChannel(self._session, run_id, self._decode)
        s = self._session
        handlers = {
            "world_state": (WorldState, self._on_world_state),
            "clock": (Clock, self._on_clock),
            "mission_progress": (MissionProgress, self._on_progress),
            "world_collision": (CollisionEvent, self._on_collision),
            "safety_event": (SafetyEvent, self._on_safety_event),
        }
        subs = []
        for channel, (cls, fn) in handlers.items():
            key = keys.run_key(run_id, channel)
            subs.append(s.declare_subscriber(key, self._callback(run_id, key, cls, fn)))
        self._run_subs[run_id] = subs
        self._limiters[run_id] = core.RateLimiter(self._settings.telemetry_hz)
        self._clock_limiters[run_id] = core.RateLimiter(CLOCK_FRAME_HZ)

    def _close_run_subs(self, run_id: str) -> None:
        for sub in self._run_subs.pop(run_id, []):
            try:
                sub.undeclare()
            except Exception:
                pass
        self._limiters.pop(run_id, None)  # a callback still running finds none and sends nothing
        self._clock_limiters.pop(run_id, None)

    def _callback(self, run_id: str, key: str, cls, fn):
        def on_sample(sample: zenoh.Sample) -> None:
            msg = self._decode(cls, key, sample.payload.to_bytes())
            if msg is not None:
                if getattr(msg, "run_id", run_id) != run_id:
                    why = f"run_id {msg.run_id!r} on the key of run {run_id!r}"
                else:
                    with self._lock:
                        why = self.book.vehicles_problem(run_id, msg)
                    why = why and f"{type(msg).__name__}: {why}"
                if why:
                    self.rejects.reject(key, why)
                    self._metrics.rejected.labels(keys.parse_key(key).channel).inc()
                    return
                try:
                    fn(run_id, msg)
                except Exception:  # a bug must not kill the Zenoh callback thread
                    log.exception("handling %s on %s failed", type(msg).__name__, key)
        return on_sample

    def _on_world_state(self, run_id: str, ws: WorldState) -> None:
        with self._lock:
            reason = self.book.on_world_state(run_id, ws)
            limiter = self._limiters.get(run_id)
            send = bool(self._listeners.get(run_id)) and limiter is not None and limiter.accept(time.monotonic())
        if send:
            self._push(run_id, core.world_state_frame(ws))
        self._end_soon(run_id, reason)

    def _on_clock(self, run_id: str, clock: Clock) -> None:
        with self._lock:
            rec = self.book.runs_get(run_id)
            was_paused = rec.paused if rec else clock.paused
            reason = self.book.on_clock(run_id, clock)
            limiter = self._clock_limiters.get(run_id)
            send = bool(self._listeners.get(run_id)) and limiter is not None and (
                clock.paused != was_paused or limiter.accept(time.monotonic()))
        if send:  # 1 Hz, and at once when physics pauses or resumes
            self._push(run_id, core.event_frame("clock", clock))
        self._end_soon(run_id, reason)

    def _on_progress(self, run_id: str, mp: MissionProgress) -> None:
        with self._lock:
            changed = self.book.progress_changed(run_id, mp)
            reason = self.book.on_progress(run_id, mp)
        if changed:
            self._push(run_id, core.event_frame("mission_progress", mp))
        self._end_soon(run_id, reason)

    def _on_collision(self, run_id: str, ev: CollisionEvent) -> None:
        with self._lock:
            self.book.on_collision(run_id, ev)
        self._push(run_id, core.event_frame("collision", ev))

    def _on_safety_event(self, run_id: str, ev: SafetyEvent) -> None:
        with self._lock:
            self.book.on_safety_event(run_id, ev)
        self._push(run_id, core.event_frame("safety_event", ev))

    # -- telemetry fan-out ------------------------------------------------------------------------
    def subscribe_telemetry(self, run_id: str, listener: Listener) -> Callable[[], None]:
        with self._lock:
            self.book.get(run_id)
            self._listeners.setdefault(run_id, set()).add(listener)

        def unsubscribe() -> None:
            with self._lock:
                listeners = self._listeners.get(run_id)
                if listeners is not None:
                    listeners.discard(listener)
                    if not listeners:  # no state kept per finished run
                        del self._listeners[run_id]
        return unsubscribe

    def _push(self, run_id: str, frame: dict) -> None:
        with self._lock:
            listeners = list(self._listeners.get(run_id, ()))
        for fn in listeners:
            try:
                fn(frame)
            except Exception:
                log.exception("telemetry listener failed")

    # -- e-stop -----------------------------------------------------------------------------------
    def _physics_run_id(self) -> str:
        """The run physics is simulating (asked when the control plane knows none, e.g. after a restart)."""
        data, err = self._query_physics("status", {}, PHYSICS_STATUS_TIMEOUT_S)
        run_id = data.run_id if data is not None and not err else None
        try:
            return keys.check_chunk(run_id, "run")
        except keys.KeyError_:
            return keys.DEFAULT_RUN

    def _keep_estop(self, run_id: str, pending: core.PendingEstop) -> str | None:
        """Keep an e-stop for a run still starting (with the lock held); its id if kept."""
        if self.book.keep_estop(run_id, pending):
            log.warning("run %s is starting: it will be e-stopped as soon as it has started", run_id)
            return run_id
        rec = self.book.get(run_id)
        if rec.state == core.STARTING:
            log.warning("run %s is starting, but uav_ids %s are not its drones: it will not be e-stopped",
                        run_id, list(pending.uav_ids))
        return None

    def _prepare_estop(self, run_id: str | None, behaviour: str | None, uav_ids: list[int], reason: str,
                       pause_physics: bool, unknown_run: str = keys.DEFAULT_RUN,
                       keep: core.PendingEstop | None = None,
                       ) -> tuple[_EstopChannel, EstopCommand, set[str], str | None]:
        """The channel, command and expected sources of an e-stop; with ``keep``, a ``run_id`` still
        starting also keeps it for when it has started (the last item: that run's id, else None)."""
        kept = None
        with self._lock:
            rec = self.book.get(run_id) if run_id is not None else self.book.runs_get(unknown_run)
            if rec is not None:
                target = rec.run_id
                bad = [i for i in uav_ids if i not in rec.uav_ids]
                if bad:
                    raise EstopTargetError(f"uav_ids {bad} are not drones of run {target} (0..{len(rec.uav_ids) - 1})")
                if keep is not None and run_id is not None and rec.state == core.STARTING:
                    kept = self._keep_estop(run_id, keep)
                behaviour = behaviour or rec.scenario.safety.estop_behaviour
                expected = core.expected_sources(uav_ids or rec.uav_ids, pause_physics)
            else:  # a run we did not start (the default one): acknowledged by whoever is alive
                target = unknown_run
                behaviour = behaviour or "hover"
                expected = core.expected_from_liveliness(self._alive, pause_physics)
                if uav_ids:
                    expected = {s for s in expected if s == core.PHYSICS_SOURCE} | \
                        core.expected_sources(uav_ids, False)
            channel = self._estop.get(target)
            if channel is None:
                channel = self._estop[target] = _EstopChannel(self._session, target, self._decode)
        cmd = EstopCommand(run_id=target, request_id=uuid.uuid4().hex[:16], t_wall_s=time.time(),
                           uav_ids=list(uav_ids), behaviour=behaviour, pause_physics=pause_physics, reason=reason)
        return channel, cmd, expected, kept

    def _finish_estop(self, channel: _EstopChannel, collector: core.EstopCollector,
                      pending_run_id: str | None = None) -> core.EstopResult:
        channel.done(collector.command.request_id)
        result = collector.result()
        result.pending_run_id = pending_run_id
        with self._lock:
            self.book.record_estop(result)
        self._metrics.estops.labels("complete" if result.complete else "incomplete").inc()
        if result.latency_ms is not None:
            self._metrics.estop_latency.observe(result.latency_ms / 1e3)
        level = logging.INFO if result.complete else logging.WARNING
        log.log(level, "e-stop %s on run %s: acked %s, missing %s, %s ms%s", result.request_id, result.run_id,
                result.acked, result.missing, result.latency_ms, f" ({result.detail})" if result.detail else "")
        self._push(result.run_id, {"type": "estop", **core.jsonable(result)})
        return result

    async def estop(self, *, t_request_s: float, run_id: str | None = None, behaviour: str | None = None,
                    uav_ids: list[int] | None = None, reason: str = "", pause_physics: bool = True) -> core.EstopResult:
        """Publish an e-stop and wait (without blocking the event loop) for every acknowledgement. Without
        ``run_id``: the running run, else the run physics says it simulates (after a start that failed,
        or while one starts, that is still the run before, often the default one). A run still starting
        (the active one, or ``run_id``) also gets the same e-stop once physics has started it
        (``pending_run_id`` of the result)."""
        uav_ids = list(uav_ids or [])
        keep = core.PendingEstop(behaviour, tuple(uav_ids), pause_physics, reason, t_request_s)
        unknown_run = keys.DEFAULT_RUN
        pending_run = None
        if run_id is None:
            with self._lock:
                rec = self.book.active()
                running = rec.run_id if rec is not None and rec.state == core.RUNNING else None
                if rec is not None and rec.state == core.STARTING:  # kept before physics is asked, so a
                    pending_run = self._keep_estop(rec.run_id, keep)  # start completing meanwhile sends it
            unknown_run = running or await asyncio.to_thread(self._physics_run_id)
        channel, cmd, expected, kept = self._prepare_estop(run_id, behaviour, uav_ids, reason, pause_physics,
                                                           unknown_run, keep=keep)
        loop = asyncio.get_running_loop()
        done = asyncio.Event()
        collector = channel.send(cmd, expected, t_request_s, lambda: loop.call_soon_threadsafe(done.set))
        try:
            await asyncio.wait_for(done.wait(), timeout=self._settings.estop_timeout_s)
        except asyncio.TimeoutError:
            pass
        return self._finish_estop(channel, collector, pending_run or kept)

    def _estop_started(self, run_id: str, pending: core.PendingEstop) -> core.EstopResult | None:
        """Publish an e-stop kept while ``run_id`` was starting and wait for its acknowledgements (the
        thread blocks; start_run calls it once physics has started the run). Its latency counts from the
        original request."""
        try:
            channel, cmd, expected, _ = self._prepare_estop(run_id, pending.behaviour, list(pending.uav_ids),
                                                            pending.reason, pending.pause_physics)
        except Exception:  # the ids were checked when it was kept; a Zenoh declaration may still fail
            log.exception("run %s: the e-stop kept while it was starting could not be sent", run_id)
            return None
        done = threading.Event()
        collector = channel.send(cmd, expected, pending.t_request_s, done.set)
        done.wait(self._settings.estop_timeout_s)
        log.warning("run %s: e-stopped as it started (e-stop requested while it was starting)", run_id)
        return self._finish_estop(channel, collector)


def describe(bus: ControlBus) -> dict[str, Any]:
    """What /healthz reports."""
    runs, active = bus.runs()
    return {"status": "ok", "active_run": active, "runs": len(runs), "services": bus.services(),
            "rejected_payloads": bus.rejects.total}

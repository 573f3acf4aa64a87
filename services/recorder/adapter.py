"""Zenoh side of the recorder: subscriber per run, run announcements, status queryable.

Callbacks only count and queue (``Sink.offer``); announcements are handed to the main thread,
which re-declares the run subscriber (no declarations inside Zenoh callbacks).
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time

import zenoh

from services.common import codec, keys, runtime
from services.common.messages import RecorderStatus, RunAnnounce
from services.recorder.pipeline import Pipeline, Sink

log = logging.getLogger("skylane.recorder")

ANNOUNCE_POLL_S = 0.2
REBIND_STATES = ("starting", "running")


class RecorderAdapter:
    """Binds a ``Pipeline`` to Zenoh. ``run()`` blocks until ``stop`` is set."""

    def __init__(self, session: zenoh.Session, pipeline: Pipeline, run_id: str | None,
                 scenario_json: str | None = None, follow_announce: bool = True):
        self.session = session
        self.pipeline = pipeline
        self.rejects = codec.Rejects(log)
        self._announces: queue.SimpleQueue = queue.SimpleQueue()
        self._sub: zenoh.Subscriber | None = None
        self._run_id: str | None = None
        self._status_key = keys.ctl_key("recorder", "status")
        self._queryable = session.declare_queryable(self._status_key, self._on_status)
        self._announce_sub = (session.declare_subscriber(keys.run_announce_key(), self._on_announce)
                              if follow_announce else None)
        if run_id is not None:
            self._bind(run_id, scenario_json)

    # -- Zenoh callbacks (Zenoh threads) -----------------------------------------------------------
    def _on_status(self, query: zenoh.Query) -> None:
        runtime.reply(query, self.status(), self._status_key)

    def _on_announce(self, sample: zenoh.Sample) -> None:
        ann = self.rejects.decode(RunAnnounce, keys.run_announce_key(), sample.payload.to_bytes())
        if ann is not None:
            self._announces.put(ann)

    def _callback(self, sink: Sink):
        offer = sink.offer
        now = time.time_ns

        def on_sample(sample: zenoh.Sample) -> None:
            offer(str(sample.key_expr), sample.payload.to_bytes(), now())

        return on_sample

    # -- binding (main thread) ---------------------------------------------------------------------
    def _bind(self, run_id: str, scenario_json: str | None) -> None:
        self._unbind()
        sink = self.pipeline.bind(run_id, scenario_json)  # queued before the new subscriber exists
        self._sub = self.session.declare_subscriber(keys.run_wildcard(run_id), self._callback(sink))
        self._run_id = run_id
        log.info("subscribed to %s", keys.run_wildcard(run_id))

    def _unbind(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
            self.pipeline.unbind()
        self._run_id = None

    def handle_announce(self, ann: RunAnnounce) -> None:
        if ann.state in REBIND_STATES:
            if ann.run_id != self._run_id:
                log.info("run announce %s (%s): switching recording", ann.run_id, ann.state)
                self._bind(ann.run_id, ann.scenario_json or None)
            elif ann.scenario_json:
                self.pipeline.set_scenario(ann.run_id, ann.scenario_json)
        elif ann.state == "stopped":
            if ann.run_id == self._run_id:
                log.info("run %s stopped: closing its recording", ann.run_id)
                self._unbind()
        else:
            self.rejects.reject(keys.run_announce_key(), f"state {ann.state!r} is not starting/running/stopped")

    def query_current_run(self, timeout_s: float = 2.0) -> None:
        """Ask the control plane for its current run and adopt it if it is starting or running.

        The control plane serves it on ``ctl_key("control", "run")``; ``run_announce_key()`` is asked
        too, for a service that answers there."""
        for key in (keys.ctl_key("control", "run"), keys.run_announce_key()):
            try:
                replies = list(self.session.get(key, timeout=timeout_s))
            except zenoh.ZError as exc:
                log.info("no answer on %s: %s", key, exc)
                continue
            for reply in replies:
                if reply.ok is None:
                    continue
                ann = self.rejects.decode(RunAnnounce, key, reply.ok.payload.to_bytes())
                if ann is not None and ann.state in REBIND_STATES:
                    log.info("current run from %s: %s (%s)", key, ann.run_id, ann.state)
                    self._announces.put(ann)
                    return

    def status(self) -> RecorderStatus:
        return dataclasses.replace(self.pipeline.status(), subscribed_run=self._run_id or "",
                                   rejected_announces=self.rejects.total)

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                ann = self._announces.get(timeout=ANNOUNCE_POLL_S)
            except queue.Empty:
                continue
            self.handle_announce(ann)

    def close(self) -> None:
        """Undeclare everything; the caller then stops the pipeline (which closes the file)."""
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._announce_sub is not None:
            self._announce_sub.undeclare()
            self._announce_sub = None
        self._queryable.undeclare()

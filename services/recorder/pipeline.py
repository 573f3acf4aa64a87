"""Bounded hand-off between the Zenoh callback threads and one writer thread. No Zenoh here.

``Sink.offer`` (called on a Zenoh thread) never blocks: it counts the message as received and
either queues it or, when the queue is full, drops it and counts the drop. The writer thread
owns the file: it opens, writes and closes recordings in queue order, so a run switch puts
every message of the old run into the old file.

On a MAVLink key ``offer`` also gives the payload its verdict (``channels.mavlink2_problem``, once per
payload: the writer is handed it with the message) and counts sequence gaps on the valid payloads only, so
a corrupted frame's header bytes (seq, sysid) do not count as lost frames.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from services.common.messages import RecordedFile, RecorderStatus
from services.recorder.channels import SeqTracker, mavlink2_problem, spec_for_key
from services.recorder.writer import TOTAL_FIELDS, UNCHECKED, McapRecording, RecordingFailed, count_table

log = logging.getLogger("skylane.recorder")

DEFAULT_QUEUE_MESSAGES = 200_000
# Payload bytes the queue may hold: a message bound alone lets a burst of large payloads (up to
# codec.MAX_PAYLOAD_BYTES each, or more on a raw key) take gigabytes before anything is dropped.
DEFAULT_QUEUE_BYTES = 512 * 1024 * 1024
# The writer is woken when this many messages wait, else it looks every WRITER_PERIOD_S: one wake-up
# (a context switch) per batch instead of one per message at the nominal 2 kHz of a 3-drone run.
WAKE_BATCH = 256
WRITER_PERIOD_S = 0.05
FLUSH_PERIOD_S = 2.0  # the chunk in progress is written out this often: what a crash can lose


class Sink:
    """Where one run's subscriber callback puts messages; counts received and dropped per key."""

    def __init__(self, pipeline: "Pipeline", run_id: str):
        self._p = pipeline
        self.run_id = run_id
        self.received: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self._seq: dict[str, SeqTracker | None] = {}  # MAVLink keys: frames lost before us

    def offer(self, key: str, payload: bytes, log_time_ns: int) -> bool:
        """Queue one message; False (and counted as dropped) if the queue is full. Never blocks."""
        p = self._p
        tracker = self._seq.get(key, False)
        if tracker is False:  # a new key
            with p._cond:
                tracker = self._seq.setdefault(key, SeqTracker() if spec_for_key(key).kind == "mavlink" else None)
        # the writer's verdict on a MAVLink payload, outside the lock; a dropped payload is judged too, so
        # that it is not counted as lost before the recorder
        verdict = UNCHECKED if tracker is None else mavlink2_problem(payload)
        with p._cond:
            self.received[key] = self.received.get(key, 0) + 1
            if verdict is None:  # only valid MAVLink payloads: not a corrupted frame's seq and sysid
                tracker.feed(payload)
            if len(p._queue) >= p.max_messages or p._queued_bytes + len(payload) > p.max_bytes:
                self.dropped[key] = self.dropped.get(key, 0) + 1
                p.dropped_total += 1
                return False
            queue = p._queue
            queue.append((self, key, payload, log_time_ns, verdict))
            p._queued_bytes += len(payload)
            if p._writer_waiting and len(queue) >= p.wake_batch:
                p._cond.notify()
        return True

    def seq_gaps(self) -> dict[str, int]:
        """Per MAVLink key: frames missing in the sequence numbers (lost before the recorder)."""
        return {k: t.gaps for k, t in list(self._seq.items()) if t is not None}


@dataclass
class ClosedFile:
    run_id: str
    path: str
    counts: dict[str, dict[str, int]]


OpenFn = Callable[[str, "str | None"], McapRecording]


class Pipeline:
    """The queue and the writer thread. ``open_recording(run_id, scenario_json)`` makes a recording."""

    def __init__(self, open_recording: OpenFn, max_messages: int = DEFAULT_QUEUE_MESSAGES,
                 flush_period_s: float = FLUSH_PERIOD_S, max_bytes: int = DEFAULT_QUEUE_BYTES):
        if not isinstance(max_messages, int) or max_messages < 1:
            raise ValueError(f"queue_messages: {max_messages!r} must be an integer >= 1")
        if not isinstance(max_bytes, int) or max_bytes < 1:
            raise ValueError(f"queue_bytes: {max_bytes!r} must be an integer >= 1")
        self.max_messages = max_messages
        self.max_bytes = max_bytes
        self._queued_bytes = 0  # payload bytes in the queue (the batch being written is held apart)
        self.wake_batch = min(WAKE_BATCH, max(1, max_messages // 4))  # a small queue must not fill up first
        self._open = open_recording
        self._cond = threading.Condition()
        self._queue: collections.deque = collections.deque()
        self._writer_waiting = False
        self._stopping = False
        self.dropped_total = 0
        self.late_total = 0  # messages of a run whose file was already closed
        self.lost_total = 0  # messages of a run whose file had failed
        self.flush_period_s = flush_period_s
        self._flushed_at = time.monotonic()
        self._dirty = False  # written since the last flush
        self.errors: list[str] = []
        self.closed_files: list[ClosedFile] = []
        self._current: McapRecording | None = None
        self._current_sink: Sink | None = None
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()

    # -- control (any thread) ----------------------------------------------------------------------
    def _control(self, item: tuple) -> None:
        with self._cond:  # control items bypass the bound: they are few and must not be lost
            self._queue.append(item)
            self._cond.notify_all()  # the writer, not only a wait_idle caller

    def bind(self, run_id: str, scenario_json: str | None = None) -> Sink:
        """Close the current file (if any) and record ``run_id`` into a new one; returns its sink."""
        sink = Sink(self, run_id)
        self._control(("open", sink, scenario_json))
        return sink

    def set_scenario(self, run_id: str, scenario_json: str) -> None:
        """Add the scenario metadata to the current file of ``run_id`` if it has none yet."""
        self._control(("scenario", run_id, scenario_json))

    def unbind(self) -> None:
        """Close the current file (the caller first stops feeding its sink)."""
        self._control(("close",))

    def stop(self, timeout_s: float = 60.0) -> None:
        """Write out everything queued, close the file and end the writer thread."""
        self._control(("close",))
        self._control(("stop",))
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self._error(f"the writer thread did not finish within {timeout_s:g} s: the last file is left "
                        "unfinished (.part)")

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """Wait until the queue is empty (tests, benchmarks)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue or not self._writer_waiting:
                left = deadline - time.monotonic()
                if left <= 0 or not self._thread.is_alive():
                    return False
                self._cond.wait(min(left, 0.05))
            return True

    # -- status (any thread) -----------------------------------------------------------------------
    def status(self) -> RecorderStatus:
        """What ``@ctl/recorder/status`` answers, but the adapter's part (``subscribed_run``, rejects)."""
        with self._cond:
            rec, sink = self._current, self._current_sink
            depth = len(self._queue)
            received = dict(sink.received) if sink else {}
            dropped = dict(sink.dropped) if sink else {}
            gaps = sink.seq_gaps() if sink else {}
        table = count_table(dict(rec.counts) if rec else {}, received, dropped, gaps) if (rec or sink) else {}
        totals = {name: sum(row.get(name, 0) for row in table.values()) for name in TOTAL_FIELDS}
        if rec is None:
            state = "failed" if sink is not None else "idle"  # a sink without a file: it could not be opened
        else:
            state = "failed" if rec.failed else "recording"
        return RecorderStatus(
            state=state, queue_depth=depth, queue_max=self.max_messages, lost_total=self.lost_total,
            run_id=rec.run_id if rec else sink.run_id if sink else "", file=str(rec.part_path) if rec else "", totals=totals,
            channels=table, dropped_total=self.dropped_total, late_total=self.late_total,
            errors=list(self.errors[-5:]),
            closed_files=[RecordedFile(c.run_id, c.path) for c in self.closed_files[-20:]])

    # -- writer thread -----------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                if not self._queue:
                    self._writer_waiting = True
                    self._cond.notify_all()  # wakes wait_idle
                    while not self._queue:  # woken by a full batch or a control item, else it looks
                        if self._dirty and time.monotonic() - self._flushed_at >= self.flush_period_s:
                            break  # a quiet run's last messages go out too
                        self._cond.wait(WRITER_PERIOD_S)
                self._writer_waiting = False
                batch, self._queue = self._queue, collections.deque()
                self._queued_bytes = 0
            for item in batch:
                if item[0] == "stop":
                    with self._cond:
                        self._writer_waiting = True
                        self._cond.notify_all()
                    return
                try:
                    self._handle(item)
                except RecordingFailed as exc:  # the run's file is given up; the recorder goes on
                    self._error(f"recording failed: {exc}")
                except Exception as exc:  # a bug must not kill the recorder silently
                    self._error(f"{type(exc).__name__}: {exc}", exc_info=True)
            self._maybe_flush()

    def _error(self, msg: str, exc_info: bool = False) -> None:
        with self._cond:
            if len(self.errors) < 1000:
                self.errors.append(msg)
        log.error("%s", msg, exc_info=exc_info)

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if not self._dirty or now - self._flushed_at < self.flush_period_s:
            return
        self._flushed_at, self._dirty = now, False
        rec = self._current
        if rec is not None:
            try:
                rec.flush()
            except RecordingFailed as exc:
                self._error(f"recording failed: {exc}")

    def _handle(self, item: tuple) -> None:
        head = item[0]
        if isinstance(head, Sink):
            sink, key, payload, t_ns, verdict = item
            if sink is not self._current_sink:
                self.late_total += 1
                return
            if self._current is None or self._current.failed:  # None: its file could not be opened
                self.lost_total += 1
                return
            self._current.write(key, payload, t_ns, verdict)
            self._dirty = True
        elif head == "open":
            self._close_current()
            sink, scenario_json = item[1], item[2]
            try:
                rec = self._open(sink.run_id, scenario_json)
            except Exception as exc:  # directory gone, disk full, permissions: the run is failed, not idle
                with self._cond:
                    self._current, self._current_sink = None, sink
                self._error(f"recording of run {sink.run_id} could not be opened: {type(exc).__name__}: {exc}")
                return
            with self._cond:
                self._current, self._current_sink = rec, sink
            log.info("recording run %s to %s", sink.run_id, rec.part_path)
        elif head == "scenario":
            if self._current is not None and self._current.run_id == item[1]:
                if self._current.set_scenario(item[2]):
                    log.info("scenario metadata added to %s", self._current.part_path)
        elif head == "close":
            self._close_current()

    def _close_current(self) -> None:
        rec, sink = self._current, self._current_sink
        if rec is None:
            if sink is not None:  # its file could not be opened: nothing to close
                with self._cond:
                    self._current_sink = None
            return
        with self._cond:
            received = dict(sink.received) if sink else {}
            dropped = dict(sink.dropped) if sink else {}
            gaps = sink.seq_gaps() if sink else {}
        try:
            path = rec.close(received, dropped, gaps)
        except RecordingFailed as exc:  # the .part is left as it is; the next run gets its own file
            with self._cond:
                self._current, self._current_sink = None, None
            self._error(f"recording of run {rec.run_id} not finished: {exc}")
            return
        counts = count_table(rec.counts, received, dropped, gaps)
        with self._cond:  # status shows "idle" only once the file is complete and listed
            self.closed_files.append(ClosedFile(rec.run_id, str(path), counts))
            self._current, self._current_sink = None, None
        totals = {n: sum(r.get(n, 0) for r in counts.values()) for n in TOTAL_FIELDS}
        log.info("closed %s: %s", path, ", ".join(f"{k} {v}" for k, v in totals.items()))


def open_in_dir(out_dir: Path, now_ns: Callable[[], int], settings=None) -> OpenFn:
    """An ``open_recording`` that writes ``out_dir/<run_id>.mcap`` (the adapter's clock is passed in)."""
    from services.recorder.writer import McapRecording, final_path_for

    def _open(run_id: str, scenario_json: str | None) -> McapRecording:
        return McapRecording(final_path_for(Path(out_dir), run_id), run_id, now_ns(), scenario_json, settings)

    return _open

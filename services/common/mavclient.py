"""A small MAVLink 2 client of one vehicle over Zenoh (benchmarks, tests, tools).

Sends on ``uav/<id>/mavlink/in`` and listens on ``uav/<id>/mavlink/out``, as an offboard
computer in the system would. ``wait_for`` blocks on a condition over received messages.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import queue
import threading
import time
from collections import deque
from typing import Callable, Iterator

import zenoh

from services.common import keys
from services.common.mavlink import MavEndpoint, TextAssembler, mavlink
from services.common.plan import MissionItem

MISSION_RETRY_S = 1.0  # no answer for this long: send the last message again (MAVLink's default is 1.5 s)
MISSION_RETRIES = 5
MISSION = mavlink.MAV_MISSION_TYPE_MISSION


class ZenohMavClient:
    def __init__(self, session: zenoh.Session, run: str, uav_id: int, system_id: int = 255,
                 component_id: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, on_message: Callable | None = None,
                 keep: int = 2000):
        self.uav_id = uav_id
        self.target_system = uav_id + 1
        self.system_id, self.component_id = system_id, component_id
        self.mav = MavEndpoint(system_id, component_id)
        self._rx = MavEndpoint(system_id, component_id)
        self._cond = threading.Condition()
        self.last: dict[str, object] = {}
        self.recent: deque = deque(maxlen=keep)
        self.received = 0  # messages received so far (``mark``)
        self.counts: dict[str, int] = {}
        self._on_message = on_message
        self._taps: list[tuple[frozenset, queue.Queue]] = []
        self._texts = TextAssembler()
        self._pub = session.declare_publisher(keys.uav_key(run, uav_id, "mavlink_in"))
        self._sub = session.declare_subscriber(keys.uav_key(run, uav_id, "mavlink_out"), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        msgs = self._rx.parse(sample.payload.to_bytes())
        if self._on_message is not None:
            for m in msgs:
                self._on_message(m, now)
        for types, q in list(self._taps):
            for m in msgs:
                if m.get_type() in types:
                    q.put(m)
        with self._cond:
            for m in msgs:
                t = m.get_type()
                self.last[t] = m
                self.counts[t] = self.counts.get(t, 0) + 1
                self.recent.append((now, m))
            self.received += len(msgs)
            self._cond.notify_all()

    def send(self, msg) -> None:
        self._pub.put(self.mav.pack(msg))

    def command_long(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(self.target_system, 1, command, 0, *p))

    def arm(self, timeout_s: float = 60.0) -> bool:
        """Send ARM until the vehicle accepts it (its arming checks pass once the estimator converged)."""
        ack, _ = self.command_until_accepted(timeout_s, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        return ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED

    def wait_for(self, predicate: Callable[["ZenohMavClient"], bool], timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def mark(self) -> int:
        """A point in the stream of received messages, for ``wait_message(since=...)``: take it before
        sending a request so that an answer arriving before the wait is not missed."""
        with self._cond:
            return self.received

    def wait_message(self, msg_type: str, timeout_s: float = 10.0, where: Callable | None = None,
                     since: int | None = None):
        """The first message of ``msg_type`` matching ``where`` received after ``since`` (a ``mark()``;
        default: this call). Every message is looked at, not only the latest of its type; one that
        is no longer among the ``keep`` most recent counts as missed."""
        with self._cond:
            seen = self.received if since is None else since
        found = []

        def ok(c):
            nonlocal seen
            new = c.received - seen
            if new <= 0:
                return False
            tail = list(itertools.islice(reversed(c.recent), min(new, len(c.recent))))[::-1]
            seen = c.received
            for _, m in tail:
                if m.get_type() == msg_type and (where is None or where(m)):
                    found.append(m)
                    return True
            return False

        return found[0] if self.wait_for(ok, timeout_s) else None

    @contextlib.contextmanager
    def tap(self, *types: str) -> Iterator[queue.Queue]:
        """Every message of ``types`` that arrives while inside, in order (a protocol exchange)."""
        entry = (frozenset(types), queue.Queue())
        self._taps.append(entry)
        try:
            yield entry[1]
        finally:
            self._taps.remove(entry)

    def _exchange(self, send, q: queue.Queue, ok: Callable, texts: list[str] | None = None) -> object | None:
        """``send()``, then the first message from ``q`` for which ``ok(m)``; sent again after MISSION_RETRY_S.
        The vehicle's STATUSTEXTs on the way (its reasons) go to ``texts``."""
        for _ in range(MISSION_RETRIES):
            send()
            deadline = time.monotonic() + MISSION_RETRY_S
            while (left := deadline - time.monotonic()) > 0:
                try:
                    m = q.get(timeout=left)
                except queue.Empty:
                    break
                if m.get_srcSystem() != self.target_system or not self._for_us(m):
                    continue
                if m.get_type() == "STATUSTEXT":
                    whole = self._texts.feed(m)
                    if texts is not None and whole is not None:
                        texts.append(whole)
                elif ok(m):
                    return m
        return None

    def _for_us(self, m) -> bool:
        """Answers to other ground stations come on the same key (every link gets the vehicle's output):
        only those addressed to us, or to everyone, count. STATUSTEXT has no address."""
        ts, tc = getattr(m, "target_system", 0), getattr(m, "target_component", 0)
        return ts in (0, self.system_id) and tc in (0, self.component_id)

    def upload_mission(self, items: list[MissionItem], mission_type: int = MISSION) -> tuple[int, str]:
        """The MAVLink mission upload (MISSION_COUNT, then a MISSION_ITEM_INT per request) of a mission,
        geofence or rally point list (``mission_type``); returns the vehicle's MAV_MISSION_RESULT (0
        accepted) and its reason (a STATUSTEXT), or (-1, why) if it never answered."""
        ts = self.target_system
        texts: list[str] = []
        ours = lambda m: m.mission_type == mission_type  # noqa: E731  (an answer about this list)
        with self.tap("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK", "STATUSTEXT") as q:
            msg = mavlink.MAVLink_mission_count_message(ts, 1, len(items), mission_type)
            m = self._exchange(lambda: self.send(msg), q, ours, texts)
            while m is not None and m.get_type() != "MISSION_ACK":
                if not 0 <= m.seq < len(items):
                    return -1, f"the vehicle asked for item {m.seq} of {len(items)}"
                msg = dataclasses.replace(items[m.seq], seq=m.seq).to_message(ts, 1, mission_type=mission_type)
                m = self._exchange(lambda: self.send(msg), q, ours, texts)
            if m is None:
                return -1, "no answer from the vehicle"
            return int(m.type), "; ".join(texts)

    def download_mission(self, mission_type: int = MISSION) -> list[MissionItem] | None:
        """MISSION_REQUEST_LIST, then MISSION_REQUEST_INT per item, of a mission, geofence or rally point
        list; None if the vehicle refuses it (MISSION_ACK) or stops answering."""
        ts, mt = self.target_system, mission_type
        with self.tap("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK") as q:
            c = self._exchange(lambda: self.send(mavlink.MAVLink_mission_request_list_message(ts, 1, mt)), q,
                               lambda m: m.get_type() != "MISSION_ITEM_INT" and m.mission_type == mt)  # or a refusal
            if c is None or c.get_type() != "MISSION_COUNT":
                return None
            out = []
            for seq in range(c.count):
                m = self._exchange(lambda: self.send(mavlink.MAVLink_mission_request_int_message(ts, 1, seq, mt)), q,
                                   lambda m: m.mission_type == mt and (m.get_type() == "MISSION_ACK" or (
                                       m.get_type() == "MISSION_ITEM_INT" and m.seq == seq)))
                if m is None or m.get_type() != "MISSION_ITEM_INT":
                    return None
                out.append(MissionItem.from_message(m))
            self.send(mavlink.MAVLink_mission_ack_message(ts, 1, mavlink.MAV_MISSION_ACCEPTED, mt))
            return out

    def clear_mission(self, mission_type: int = MISSION) -> bool:
        """MISSION_CLEAR_ALL of one list (or MAV_MISSION_TYPE_ALL); whether the vehicle acknowledged it."""
        msg = mavlink.MAVLink_mission_clear_all_message(self.target_system, 1, mission_type)
        with self.tap("MISSION_ACK") as q:
            ack = self._exchange(lambda: self.send(msg), q,
                                 lambda m: m.mission_type == mission_type or mission_type == mavlink.MAV_MISSION_TYPE_ALL)
        return ack is not None and ack.type == mavlink.MAV_MISSION_ACCEPTED

    def command(self, command: int, *params: float) -> tuple[object | None, str]:
        """COMMAND_LONG, sent again while unanswered: (its COMMAND_ACK or None, the STATUSTEXTs that came
        with it: the vehicle's reason for a refusal)."""
        texts: list[str] = []
        with self.tap("COMMAND_ACK", "STATUSTEXT") as q:
            ack = self._exchange(lambda: self.command_long(command, *params), q, lambda m: m.command == command, texts)
        return ack, "; ".join(texts)

    def command_until_accepted(self, timeout_s: float, command: int, *params: float) -> tuple[object | None, str]:
        """``command`` again while unanswered or TEMPORARILY_REJECTED (e.g. arming waits for the estimator),
        for up to ``timeout_s``: the last (ACK or None, reason)."""
        deadline = time.monotonic() + timeout_s
        while True:
            ack, why = self.command(command, *params)
            settled = ack is not None and ack.result != mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if settled or time.monotonic() + 1.0 > deadline:
                return ack, why
            if ack is not None:
                time.sleep(1.0)

    def close(self) -> None:
        for ent in (self._sub, self._pub):
            try:
                ent.undeclare()
            except Exception:
                pass

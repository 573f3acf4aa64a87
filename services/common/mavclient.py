"""A small MAVLink 2 client of one vehicle over Zenoh (benchmarks, tests, tools).

Sends on ``uav/<id>/mavlink/in`` and listens on ``uav/<id>/mavlink/out``, as an offboard
computer in the system would. ``wait_for`` blocks on a condition over received messages.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable

import zenoh

from services.common import keys
from services.common.mavlink import MavEndpoint, mavlink


class ZenohMavClient:
    def __init__(self, session: zenoh.Session, run: str, uav_id: int, system_id: int = 255,
                 component_id: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, on_message: Callable | None = None,
                 keep: int = 2000):
        self.uav_id = uav_id
        self.target_system = uav_id + 1
        self.mav = MavEndpoint(system_id, component_id)
        self._rx = MavEndpoint(system_id, component_id)
        self._cond = threading.Condition()
        self.last: dict[str, object] = {}
        self.recent: deque = deque(maxlen=keep)
        self.counts: dict[str, int] = {}
        self._on_message = on_message
        self._pub = session.declare_publisher(keys.uav_key(run, uav_id, "mavlink_in"))
        self._sub = session.declare_subscriber(keys.uav_key(run, uav_id, "mavlink_out"), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        msgs = self._rx.parse(sample.payload.to_bytes())
        if self._on_message is not None:
            for m in msgs:
                self._on_message(m, now)
        with self._cond:
            for m in msgs:
                t = m.get_type()
                self.last[t] = m
                self.counts[t] = self.counts.get(t, 0) + 1
                self.recent.append((now, m))
            self._cond.notify_all()

    def send(self, msg) -> None:
        self._pub.put(self.mav.pack(msg))

    def command_long(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(self.target_system, 1, command, 0, *p))

    def arm(self, timeout_s: float = 60.0) -> bool:
        """Send ARM until the vehicle accepts it (its arming checks pass once the estimator converged)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            ack = self.wait_message("COMMAND_ACK", 1.0,
                                    where=lambda m: m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
            if ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED:
                return True
        return False

    def wait_for(self, predicate: Callable[["ZenohMavClient"], bool], timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def wait_message(self, msg_type: str, timeout_s: float = 10.0, where: Callable | None = None):
        """Wait for the next message of ``msg_type`` (arriving after this call) matching ``where``."""
        start = self.counts.get(msg_type, 0)
        found = []

        def ok(c):
            if c.counts.get(msg_type, 0) <= start:
                return False
            m = c.last[msg_type]
            if where is None or where(m):
                found.append(m)
                return True
            return False

        return found[0] if self.wait_for(ok, timeout_s) else None

    def close(self) -> None:
        for ent in (self._sub, self._pub):
            try:
                ent.undeclare()
            except Exception:
                pass

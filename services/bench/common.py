"""Shared pieces of the benchmarks: percentiles, JSON output, clock watching."""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import zenoh

from services.common import codec, keys
from services.common.messages import Clock


def percentile(values: list[float], q: float) -> float:
    """Nearest-rank percentile (q in [0, 100]) of a non-empty list."""
    if not values:
        return math.nan
    s = sorted(values)
    k = max(0, min(len(s) - 1, math.ceil(q / 100.0 * len(s)) - 1))
    return s[k]


def write_json(path: str | None, data: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(data, indent=2) + "\n")


class ClockWatch:
    """Latest Clock of a run, with its local receive time."""

    def __init__(self, session: zenoh.Session, run: str):
        self._cond = threading.Condition()
        self.last: Clock | None = None
        self.t_recv = 0.0
        self._sub = session.declare_subscriber(keys.run_key(run, "clock"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            c = codec.decode(Clock, sample.payload.to_bytes())
        except codec.DecodeError:
            return
        with self._cond:
            self.last, self.t_recv = c, time.monotonic()
            self._cond.notify_all()

    def wait_sim_time(self, t_sim_s: float, timeout_s: float) -> Clock | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.last is None or self.last.t_sim_s < t_sim_s:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return self.last

    def close(self) -> None:
        self._sub.undeclare()

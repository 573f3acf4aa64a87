"""Fake vehicles served over Zenoh by the test itself: the policy process talks to them as to autopilots.

Lockstep like the real stack: each step every vehicle publishes its telemetry on ``mavlink_out``,
then the loop waits (bounded) for the setpoint answering that step from every vehicle that is
being streamed to, so the run is as fast as the policy answers and independent of machine load.
"""

from __future__ import annotations

import threading
import time

from services.common import codec, keys
from services.common.messages import MissionProgress
from tests.policy.fake_vehicle import FakeVehicle

REPLY_WAIT_S = 0.25


class ZenohVehicles:
    def __init__(self, session, run: str, n: int, dt: float = 0.02, **vehicle_kw):
        self.run, self.dt = run, dt
        self.vehicles = {i: FakeVehicle(i, **vehicle_kw) for i in range(n)}
        self._cond = threading.Condition()
        self._pubs = {i: session.declare_publisher(keys.uav_key(run, i, "mavlink_out")) for i in self.vehicles}
        self._subs = [session.declare_subscriber(keys.uav_key(run, i, "mavlink_in"), self._on_in(i))
                      for i in self.vehicles]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self.t = 0.0
        self.wall_s = 0.0

    def _on_in(self, i):
        def cb(sample):
            with self._cond:
                acks = self.vehicles[i].receive(sample.payload.to_bytes())
                self._cond.notify_all()
            if acks:
                self._pubs[i].put(acks)
        return cb

    def start(self):
        self._thread.start()
        return self

    def _loop(self):
        t0 = time.monotonic()
        while not self._stop.is_set():
            with self._cond:
                self.t += self.dt
                ms = int(round(self.t * 1000))
                expect = [i for i, v in self.vehicles.items() if self.t - v.last_sp_t <= 5 * self.dt]
                frames = {i: v.step(self.dt) for i, v in self.vehicles.items()}
            for i, data in frames.items():
                self._pubs[i].put(data)
            with self._cond:
                self._cond.wait_for(lambda: all(self.vehicles[i].last_sp_ms >= ms for i in expect), REPLY_WAIT_S)
            self.wall_s = time.monotonic() - t0
            if not expect:
                time.sleep(0.002)  # nobody streaming (idle / landing): run ~10x real time

    def close(self):
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        for s in self._subs:
            s.undeclare()
        for p in self._pubs.values():
            p.undeclare()


class ProgressWatch:
    """Every MissionProgress of a run, with a condition to wait on."""

    def __init__(self, session, run: str):
        self._cond = threading.Condition()
        self.history: list[MissionProgress] = []
        self.last: dict[int, MissionProgress] = {}
        self._sub = session.declare_subscriber(keys.run_key(run, "mission_progress"), self._on)

    def _on(self, sample):
        p = codec.decode(MissionProgress, sample.payload.to_bytes())
        with self._cond:
            self.history.append(p)
            self.last[p.uav_id] = p
            self._cond.notify_all()

    def wait(self, predicate, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.last), timeout_s)

    def phases(self, uav_id: int) -> list[str]:
        out: list[str] = []
        with self._cond:
            for p in self.history:
                if p.uav_id == uav_id and (not out or out[-1] != p.phase):
                    out.append(p.phase)
        return out

    def close(self):
        self._sub.undeclare()

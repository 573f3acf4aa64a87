"""A test-side stand-in for N autopilots: answers sim_sensor with HIL_ACTUATOR_CONTROLS."""

from __future__ import annotations

import math
import struct
import threading

from services.common import keys, vehicle
from services.physics import hil

HIL_SENSOR_ID = 107


def sensor_time(payload: bytes) -> int:
    """time_usec of the first frame (HIL_SENSOR) of a sim_sensor payload."""
    assert payload[0] == 0xFD and payload[7] | payload[8] << 8 | payload[9] << 16 == HIL_SENSOR_ID
    return struct.unpack_from("<Q", payload, 10)[0]


def hover_wobble(uav: int, t_usec: int) -> list[float]:
    """A deterministic command: climb gently, wobble in yaw."""
    u = vehicle.HOVER_THROTTLE * (1.08 + 0.02 * math.sin(t_usec * 1e-6 * 3 + uav))
    return [u, u, u * 0.99, u * 0.99]


class FakeAutopilots:
    def __init__(self, session, run: str, ids, command=hover_wobble, token=True, answer_limit=None):
        self.session = session
        self.command = command
        self.lock = threading.Lock()
        self.sensors: dict[int, dict[int, bytes]] = {i: {} for i in ids}  # uav -> time_usec -> first payload
        self.answered = {i: 0 for i in ids}  # distinct steps answered
        self._times: dict[int, set[int]] = {i: set() for i in ids}
        self.answer_limit = answer_limit
        self.paused = False
        self.closed = False
        self._pk = {i: hil.HilPacker(i + 1, 1) for i in ids}
        self._pubs = {i: session.declare_publisher(keys.uav_key(run, i, "sim_actuator")) for i in ids}
        self._subs = [session.declare_subscriber(keys.uav_key(run, i, "sim_sensor"),
                                                 lambda s, i=i: self._on_sensor(i, s)) for i in ids]
        self._tokens = {i: session.liveliness().declare_token(keys.liveliness_key("autopilot", str(i)))
                        for i in ids} if token else {}

    def _on_sensor(self, uav: int, sample) -> None:
        data = sample.payload.to_bytes()
        t = sensor_time(data)
        with self.lock:
            if self.closed:
                return
            self.sensors[uav].setdefault(t, data)
            seen = self._times[uav]
            if self.paused or (self.answer_limit is not None and t not in seen and len(seen) >= self.answer_limit):
                return
            if t not in seen:  # a repeated time_usec (a re-send) is answered again, counted once
                seen.add(t)
                self.answered[uav] += 1
            reply = hil.pack_actuator(self._pk[uav], t, self.command(uav, t))
            self._pubs[uav].put(reply)  # under the lock: close() must not undeclare it meanwhile

    def put_raw(self, uav: int, data: bytes) -> None:
        """Put arbitrary bytes on the vehicle's actuator key (a zenoh publisher is not for concurrent use)."""
        with self.lock:
            self._pubs[uav].put(data)

    def drop_token(self, uav: int) -> None:
        self._tokens.pop(uav).undeclare()

    def close(self) -> None:
        with self.lock:
            self.closed = True
        for s in self._subs:
            s.undeclare()
        for t in self._tokens.values():
            t.undeclare()
        for p in self._pubs.values():
            p.undeclare()

"""Integration tests start the real services as separate processes over real Zenoh sessions."""

import threading

import pytest

from services.common import codec, keys
from services.common.messages import WorldState


class WorldWatch:
    """Latest WorldState of a run, with a condition to wait on."""

    def __init__(self, session, run):
        self.cond = threading.Condition()
        self.last: WorldState | None = None
        self.history: list[WorldState] = []
        self._sub = session.declare_subscriber(keys.run_key(run, "world_state"), self._on)

    def _on(self, sample):
        ws = codec.decode(WorldState, sample.payload.to_bytes())
        with self.cond:
            self.last = ws
            self.history.append(ws)
            self.cond.notify_all()

    def wait(self, predicate, timeout_s):
        with self.cond:
            return self.cond.wait_for(lambda: self.last is not None and predicate(self.last), timeout_s)

    def close(self):
        self._sub.undeclare()


@pytest.fixture
def world_watch():
    made = []

    def make(session, run):
        w = WorldWatch(session, run)
        made.append(w)
        return w

    yield make
    for w in made:
        w.close()

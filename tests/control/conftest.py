"""Fixtures: a real hub process, test-side Zenoh sessions, the app under TestClient with a real session."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from services.common.procs import ServiceProcess, free_port, wait_tcp
from services.common.zenoh_settings import ZenohSettings
from services.control.main import create_app
from services.control.settings import ControlSettings
from services.control.standin import StandIn

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def hub(tmp_path_factory):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = ServiceProcess("hub", ["hub", "--listen", endpoint], log_dir=tmp_path_factory.mktemp("hub"))
    try:
        assert wait_tcp(endpoint, 30), "hub did not start"
        yield endpoint
    finally:
        proc.stop()


@pytest.fixture
def zsession(hub):
    """A test-side Zenoh client of the hub."""
    with ZenohSettings(connect=[hub]).open() as session:
        yield session


@pytest.fixture
def standin(zsession):
    """Stand-in physics + autopilots 0..2 (the real ones are other engineers' processes)."""
    made = []

    def make(**kw):
        s = StandIn(zsession, **kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


@pytest.fixture
def settings(tmp_path: Path) -> ControlSettings:
    return ControlSettings(token=TOKEN, recordings_dir=tmp_path / "recordings", estop_timeout_s=0.5,
                           start_timeout_s=3.0, stop_timeout_s=2.0, telemetry_hz=10.0)


@pytest.fixture
def client(hub, settings):
    app = create_app(settings, ZenohSettings(connect=[hub]).open)
    with TestClient(app) as c:
        yield c


def wait_until(predicate, timeout_s: float = 10.0, what: str = "condition"):
    """Poll a condition with a deadline (for HTTP state that has no event to wait on)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")

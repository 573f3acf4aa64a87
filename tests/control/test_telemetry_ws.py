"""The telemetry WebSocket leaves no listener behind, whatever happens between subscribe and the view."""

from __future__ import annotations

import pytest
from starlette.websockets import WebSocketDisconnect

from services.control import core

from .test_api import _start


def test_a_run_trimmed_between_subscribe_and_view_leaves_no_listener(client, standin, monkeypatch):
    standin()
    run = _start(client)
    bus = client.app.state.bus

    def gone(run_id, with_metrics=True):  # the book dropped the run right after the subscription
        raise core.UnknownRun(run_id)

    monkeypatch.setattr(bus, "run_view", gone)
    with client.websocket_connect(f"/runs/{run}/telemetry") as ws:
        with pytest.raises(WebSocketDisconnect) as exc:
            ws.receive_json()
        assert exc.value.code == 4404
    assert run not in bus._listeners

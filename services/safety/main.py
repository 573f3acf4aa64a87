"""``skylane safety``: the safety monitor and live run metrics (see services/safety/core.py)."""

from __future__ import annotations

import logging

from services.common import runtime
from services.safety.adapter import SafetyAdapter
from services.safety.settings import SafetySettings

log = logging.getLogger("skylane.safety")


def main(argv: list[str]) -> int:
    parser = SafetySettings.parser()
    args = parser.parse_args(argv)
    try:
        settings = SafetySettings.from_args(args)
    except ValueError as exc:  # SettingsError, ScenarioError, KeyError_: the message names the field
        parser.error(str(exc))
    runtime.setup_logging(settings.log_level)
    stop = runtime.shutdown_event()
    with runtime.session_scope(settings.zenoh) as session:
        adapter = SafetyAdapter(session, settings)  # declares every key before the token says "ready"
        try:
            adapter.start()
            with runtime.liveliness(session, "safety", "main"):
                stop.wait()
        finally:
            adapter.close()
    log.info("safety monitor stopped")
    return 0

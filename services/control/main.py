"""The FastAPI control plane: ``create_app`` builds the app; ``main`` is ``skylane control``.

    skylane control --host 127.0.0.1 --port 8080 [--token T] [--recordings-dir DIR] [zenoh args]

The token comes from --token or SKYLANE_API_TOKEN (read here only); docs at /docs.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import threading
from typing import Callable

import uvicorn
import zenoh
from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from services.common import runtime
from services.common.zenoh_settings import SettingsError, ZenohSettings
from services.control import core
from services.control.bus import ControlBus
from services.control.prom import ControlMetrics
from services.control.routers import estop, health, runs, services
from services.control.settings import (DEFAULT_HOST, DEFAULT_PORT, TOKEN_ENV, ControlSettings,
                                       ControlSettingsError)

log = logging.getLogger("skylane.control")


def create_app(settings: ControlSettings, zenoh_session_factory: Callable[[], zenoh.Session]) -> FastAPI:
    """The app; its lifespan opens the Zenoh session (and closes it, always)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        session = zenoh_session_factory()
        bus = ControlBus(session, settings, app.state.metrics)
        try:
            with runtime.liveliness(session, "control"):
                bus.start()
                app.state.bus = bus
                yield
        finally:
            app.state.bus = None
            bus.close()
            with contextlib.suppress(Exception):
                session.close()

    app = FastAPI(title="Skylane control plane", version="1", lifespan=lifespan,
                  description="Runs, e-stop, live telemetry and service health of a Skylane simulation. "
                              "POST endpoints need `Authorization: Bearer <token>`. Live telemetry: "
                              "WebSocket `/runs/{run_id}/telemetry` (JSON frames: hello, world_state at "
                              f"{settings.telemetry_hz:g} Hz, mission_progress, clock, collision, safety_event, estop, "
                              "run_state).")
    app.state.settings = settings
    app.state.metrics = ControlMetrics()
    app.state.bus = None
    for r in (runs.router, estop.router, services.router, health.router):
        app.include_router(r)

    @app.exception_handler(RequestValidationError)
    async def _invalid_body(request: Request, exc: RequestValidationError):
        # FastAPI's own handler echoes each bad input, and a NaN or Infinity in a JSON body (which
        # Starlette parses) cannot be rendered back: it would be a 500. Same 422, inputs made JSON-safe.
        return JSONResponse(status_code=422, content={"detail": jsonable_encoder(core.jsonable(exc.errors()))})
    return app


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="skylane control", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default=DEFAULT_HOST, help=f"HTTP bind address (default {DEFAULT_HOST})")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"HTTP port (default {DEFAULT_PORT})")
    p.add_argument("--token", help=f"API bearer token (default: ${TOKEN_ENV})")
    p.add_argument("--recordings-dir", help="the recorder's output directory (default ./recordings)")
    p.add_argument("--estop-timeout", type=float, dest="estop_timeout_s", help="seconds to wait for e-stop acks")
    p.add_argument("--start-timeout", type=float, dest="start_timeout_s", help="seconds to wait for physics start")
    p.add_argument("--telemetry-hz", type=float, help="WebSocket world-state rate (default 10)")
    p.add_argument("--log-level", default="INFO")
    ZenohSettings.add_arguments(p)
    args = p.parse_args(argv)
    runtime.setup_logging(args.log_level)
    try:
        settings = ControlSettings.build(
            host=args.host, port=args.port, token=args.token or os.environ.get(TOKEN_ENV),
            recordings_dir=args.recordings_dir, estop_timeout_s=args.estop_timeout_s,
            start_timeout_s=args.start_timeout_s, telemetry_hz=args.telemetry_hz)
        zsettings = ZenohSettings.from_args(args)
    except (ControlSettingsError, SettingsError) as exc:
        log.error("bad settings: %s", exc)
        return 2
    stop = runtime.shutdown_event()
    app = create_app(settings, lambda: zsettings.open(cancel=stop))  # a signal ends a wait for the router
    server = uvicorn.Server(uvicorn.Config(app, host=settings.host, port=settings.port, log_level="warning",
                                           lifespan="on", ws="websockets-sansio"))
    # uvicorn installs no signal handlers off the main thread: ours set `stop`, which stops it cleanly.
    thread = threading.Thread(target=server.run, name="uvicorn")
    thread.start()
    while thread.is_alive() and not server.started and not stop.wait(0.05):
        pass
    if server.started:  # bound and serving: only now say so
        log.info("control plane on http://%s:%d (docs at /docs)", settings.host, settings.port)
    while thread.is_alive() and not stop.wait(0.2):
        pass
    server.should_exit = True
    thread.join()
    if not server.started and stop.is_set():
        log.info("control plane stopped before it started")
        return 0
    if not server.started:
        log.error("control plane did not start (cannot bind %s:%d, port in use, or the Zenoh hub unreachable?)",
                  settings.host, settings.port)
        return 1
    log.info("control plane stopped")
    return 0

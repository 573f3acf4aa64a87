"""Runs: start, list, inspect, stop, summary, recording, and the live telemetry WebSocket."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect, status
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from services.common.codec import MAX_PAYLOAD_BYTES
from services.common.scenario import Scenario, ScenarioError, builtin_names, load_scenario, parse_scenario
from services.control import core
from services.control.bus import TELEMETRY_QUEUE, ScenarioRefused, StartError, StopError
from services.control.deps import AUTH_RESPONSES, Authorized, BusDep, SettingsDep

router = APIRouter(prefix="/runs", tags=["runs"])

RECORDING_FINALISE_WAIT_S = 3.0
TERMINAL_STATES = (core.STOPPED, core.FAILED)  # the telemetry socket closes on these


class StartRunRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    scenario: str | dict[str, Any] = Field(
        description="a built-in scenario name (e.g. dense, sparse) or an inline scenario object",
        examples=["dense"])


def _scenario_error(err: ScenarioError) -> HTTPException:
    detail = [{"type": "scenario", "loc": ["body", "scenario", *loc.split(".")], "field": loc, "msg": msg}
              for loc, msg in err.errors]
    return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=detail)


def _scenario(body: StartRunRequest) -> Scenario:
    scenario = _parsed(body)
    size = core.announce_bytes(scenario)
    if size > MAX_PAYLOAD_BYTES:  # no service could decode the run's announcement
        raise _scenario_error(ScenarioError([("scenario", f"encodes to {size} bytes, more than the {MAX_PAYLOAD_BYTES} "
                                                          f"a message may carry: fewer drones or waypoints")]))
    return scenario


def _parsed(body: StartRunRequest) -> Scenario:
    if isinstance(body.scenario, str):
        if body.scenario not in builtin_names():
            raise _scenario_error(ScenarioError([("scenario", f"no built-in scenario {body.scenario!r} "
                                                              f"(built-ins: {builtin_names()})")]))
        try:
            return load_scenario(body.scenario)
        except ScenarioError as err:  # a broken built-in file
            raise _scenario_error(err) from None
    try:
        return parse_scenario(body.scenario)
    except ScenarioError as err:
        raise _scenario_error(err) from None


def _unknown(run_id: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no run {run_id!r}")


@router.post("", status_code=status.HTTP_201_CREATED, dependencies=[Authorized],
             responses={**AUTH_RESPONSES, 409: {"description": "another run is active"},
                        422: {"description": "invalid scenario (also one that physics refused, e.g. a start "
                                              "inside a building); detail[i].field names the field"},
                        502: {"description": "physics failed to start the run"},
                        504: {"description": "physics did not answer"}},
             summary="Start a run from a built-in or inline scenario")
def start_run(body: StartRunRequest, bus: BusDep) -> dict:
    scenario = _scenario(body)
    try:
        return bus.start_run(scenario)
    except core.RunBusy as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None
    except ScenarioRefused as exc:
        raise _scenario_error(ScenarioError([(exc.field, exc.msg)])) from None
    except StartError as exc:
        raise HTTPException(exc.status, detail=exc.detail) from None


@router.get("", summary="Every run, and the active one")
def list_runs(bus: BusDep) -> dict:
    runs, active = bus.runs()
    return {"runs": runs, "active": active}


@router.get("/{run_id}", summary="A run: state, sim time, RTF, progress and live metrics")
def get_run(run_id: str, bus: BusDep) -> dict:
    try:
        return bus.run_view(run_id)
    except core.UnknownRun:
        raise _unknown(run_id) from None


@router.post("/{run_id}/resume", dependencies=[Authorized],
             summary="Resume the physics after an e-stop (the vehicles keep holding where they braked)",
             responses={**AUTH_RESPONSES, 404: {"description": "unknown run"}, 409: {"description": "not running"}})
def resume_run(run_id: str, bus: BusDep) -> dict:
    try:
        return bus.resume_run(run_id)
    except core.UnknownRun:
        raise _unknown(run_id) from None
    except core.BadState as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None
    except StartError as exc:
        raise HTTPException(exc.status, detail=exc.detail) from None


@router.post("/{run_id}/stop", dependencies=[Authorized], summary="Stop a run (idempotent)",
             responses={**AUTH_RESPONSES, 404: {"description": "unknown run"},
                        502: {"description": "physics refused the stop (the run is stopped here all the same)"},
                        504: {"description": "physics did not answer the stop (the run is stopped here all the same)"}})
def stop_run(run_id: str, bus: BusDep) -> dict:
    """A run still starting is stopped as soon as physics has started it: the answer waits for that and
    is the stopped run (or the failed one, if it did not start). If physics did not confirm the stop, the
    run is stopped here (no run is active, another can start) and the answer is a 502 or 504 with the error."""
    try:
        return bus.stop_run(run_id, confirmed=True)
    except core.UnknownRun:
        raise _unknown(run_id) from None
    except StopError as exc:  # physics did not confirm
        raise HTTPException(exc.status, detail=exc.detail) from None


@router.get("/{run_id}/metrics", summary="The run summary (final once the run stopped)")
def run_metrics(run_id: str, bus: BusDep) -> dict:
    try:
        return bus.run_summary(run_id)
    except core.UnknownRun:
        raise _unknown(run_id) from None


@router.get("/{run_id}/recording", summary="The run's MCAP recording",
            response_class=FileResponse, responses={404: {"description": "unknown run or no recording"}})
def run_recording(run_id: str, bus: BusDep, settings: SettingsDep) -> FileResponse:
    try:
        state = bus.run_view(run_id, with_metrics=False)["state"]
    except core.UnknownRun:
        raise _unknown(run_id) from None
    path = settings.recordings_dir / f"{run_id}.mcap"
    part = path.with_name(path.name + ".part")  # the recorder renames it when the run stops
    if not path.is_file() and part.exists() and state not in core.ACTIVE_STATES:
        deadline = time.monotonic() + RECORDING_FINALISE_WAIT_S
        while not path.is_file() and time.monotonic() < deadline:
            time.sleep(0.05)  # the recorder is closing the file; there is no event to wait on
    if not path.is_file():
        if part.exists():
            raise HTTPException(status.HTTP_409_CONFLICT, headers={"Retry-After": "1"},
                                detail=f"the recording of run {run_id} is still being written ({part})")
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            detail=f"no recording {path} (is `skylane recorder` writing to {settings.recordings_dir}?)")
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.websocket("/{run_id}/telemetry")
async def telemetry(ws: WebSocket, run_id: str, bus: BusDep) -> None:
    """JSON frames: hello (the run), world_state (downsampled), mission_progress (on change), clock (1 Hz and
    on pause/resume), collision, safety_event, estop, run_state; closes after the run stopped or failed (code 1000),
    or 4404 for an unknown run."""
    await ws.accept()
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[dict] = asyncio.Queue(maxsize=TELEMETRY_QUEUE)

    def put(frame: dict) -> None:
        if queue.full():  # a slow client loses the oldest frames, never blocks Zenoh
            queue.get_nowait()
        queue.put_nowait(frame)

    try:  # subscribed before the view is read, so a run that ends in between still closes the socket
        unsubscribe = bus.subscribe_telemetry(run_id, lambda frame: loop.call_soon_threadsafe(put, frame))
    except core.UnknownRun:
        await ws.close(code=4404, reason=f"no run {run_id!r}")
        return
    try:
        view = bus.run_view(run_id, with_metrics=False)
    except core.UnknownRun:  # trimmed from the book in between: the listener must not stay behind
        unsubscribe()
        await ws.close(code=4404, reason=f"no run {run_id!r}")
        return
    receiver = asyncio.ensure_future(_drain(ws))
    try:
        await ws.send_json({"type": "hello", "run": view})
        if view["state"] in TERMINAL_STATES:
            await ws.close(code=1000)
            return
        while True:
            getter = asyncio.ensure_future(queue.get())
            done, _ = await asyncio.wait({getter, receiver}, return_when=asyncio.FIRST_COMPLETED)
            if getter not in done:
                getter.cancel()
                return
            frame = getter.result()
            await ws.send_json(frame)
            if frame.get("type") == "run_state" and frame.get("state") in TERMINAL_STATES:
                await ws.close(code=1000)
                return
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        unsubscribe()
        receiver.cancel()
        with contextlib.suppress(BaseException):
            await receiver


async def _drain(ws: WebSocket) -> None:
    """Read (and ignore) client messages until it disconnects."""
    with contextlib.suppress(WebSocketDisconnect, RuntimeError):
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return

"""E-stop: every vehicle halts (hover or land) and physics pauses; reports who acknowledged."""

from __future__ import annotations

import time
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, status
from pydantic import BaseModel, ConfigDict, Field

from services.common import keys
from services.control import core
from services.control.bus import EstopTargetError
from services.control.deps import AUTH_RESPONSES, Authorized, BusDep

router = APIRouter(tags=["estop"])

MAX_UAV_ID = keys.MAX_UAV_ID


class EstopRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    behaviour: Literal["hover", "land"] | None = Field(
        None, description="brake to a hover or land; default: the scenario's safety.estop_behaviour")
    uav_ids: list[Annotated[int, Field(ge=0, le=MAX_UAV_ID)]] = Field(
        default_factory=list, max_length=keys.MAX_DRONES,
        description=f"vehicles to stop (ids 0..{MAX_UAV_ID}, at most {keys.MAX_DRONES}); empty means every vehicle")
    pause_physics: bool = Field(True, description="also pause the physics (and expect its acknowledgement)")
    reason: str = Field("", max_length=500)


class EstopResponse(BaseModel):
    run_id: str
    request_id: str
    behaviour: str
    expected: list[str]
    acked: list[str]
    missing: list[str]
    ack_latency_ms: dict[str, float]
    latency_ms: float | None = Field(description="request -> last expected acknowledgement; null if any is missing "
                                                 "or none was expected")
    complete: bool = Field(description="every expected source acknowledged; false if none was expected "
                                       "(then no vehicle is known to have stopped, see detail)")
    t_wall_s: float
    detail: str = Field("", description="why the e-stop is not complete when nobody was expected to acknowledge")
    pending_run_id: str | None = Field(
        None, description="a run still starting when the e-stop arrived: it gets the same e-stop as soon as "
                          "physics has started it (its result is then in the run's estops)")


async def _estop(bus, t0: float, run_id: str | None, body: EstopRequest | None) -> EstopResponse:
    body = body or EstopRequest()
    try:
        result = await bus.estop(t_request_s=t0, run_id=run_id, behaviour=body.behaviour, uav_ids=body.uav_ids,
                                 reason=body.reason, pause_physics=body.pause_physics)
    except core.UnknownRun:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no run {run_id!r}") from None
    except EstopTargetError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT,
                            detail=[{"type": "value_error", "loc": ["body", "uav_ids"], "msg": str(exc)}]) from None
    return EstopResponse(**core.jsonable(result))


@router.post("/estop", dependencies=[Authorized], response_model=EstopResponse, responses=AUTH_RESPONSES,
             summary="E-stop every vehicle of the running run (else the run physics simulates)")
async def estop_all(bus: BusDep, body: EstopRequest | None = None) -> EstopResponse:
    return await _estop(bus, time.perf_counter(), None, body)


@router.post("/runs/{run_id}/estop", dependencies=[Authorized], response_model=EstopResponse,
             responses={**AUTH_RESPONSES, 404: {"description": "unknown run"}},
             summary="E-stop the vehicles of one run")
async def estop_run(run_id: str, bus: BusDep, body: EstopRequest | None = None) -> EstopResponse:
    return await _estop(bus, time.perf_counter(), run_id, body)

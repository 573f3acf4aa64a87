"""Which services are alive, from their Zenoh liveliness tokens."""

from __future__ import annotations

from fastapi import APIRouter

from services.control.deps import BusDep

router = APIRouter(tags=["services"])


@router.get("/services", summary="Live services and their instances (liveliness tokens)")
def services(bus: BusDep) -> dict:
    alive = bus.services()
    return {"services": alive, "count": sum(len(v) for v in alive.values()), "tokens": sorted(bus.alive_keys())}

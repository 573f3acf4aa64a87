"""Which services are alive, from their Zenoh liveliness tokens, and what each reports about itself."""

from __future__ import annotations

from fastapi import APIRouter

from services.control.deps import BusDep

router = APIRouter(tags=["services"])


@router.get("/services", summary="Live services and their instances (liveliness tokens)")
def services(bus: BusDep) -> dict:
    alive = bus.services()
    return {"services": alive, "count": sum(len(v) for v in alive.values()), "tokens": sorted(bus.alive_keys())}


@router.get("/services/status", summary="What every service reports about itself (its status queryable)")
def services_status(bus: BusDep) -> dict:
    """Queries physics, safety, recorder, policy and every autopilot at once (about 1 s at most). Each entry is
    ``{"answered": true, "live", "key", "rejects", "status": {...}}`` or ``{"answered": false, "live", "key",
    "error"}`` (no answer, an error reply, or a malformed one: counted in the control plane's rejects);
    autopilots are keyed by vehicle id; ``rejects_total`` sums every answering service's rejects."""
    return bus.service_status()

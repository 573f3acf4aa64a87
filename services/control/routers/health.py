"""Health and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from services.control.bus import describe
from services.control.deps import BusDep, MetricsDep

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness of the control plane and its Zenoh session")
def healthz(bus: BusDep) -> dict:
    return describe(bus)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(m: MetricsDep) -> Response:
    return Response(generate_latest(m.registry), media_type=CONTENT_TYPE_LATEST)

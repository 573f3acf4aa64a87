"""FastAPI dependencies, as Annotated aliases."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.requests import HTTPConnection

from services.control.bus import ControlBus
from services.control.prom import ControlMetrics
from services.control.settings import ControlSettings

_bearer = HTTPBearer(auto_error=False, description="the control plane's API token (--token or SKYLANE_API_TOKEN)")


def get_settings(conn: HTTPConnection) -> ControlSettings:
    return conn.app.state.settings


def get_bus(conn: HTTPConnection) -> ControlBus:
    bus = getattr(conn.app.state, "bus", None)
    if bus is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail="the Zenoh session is not open")
    return bus


def get_metrics(conn: HTTPConnection) -> ControlMetrics:
    return conn.app.state.metrics


SettingsDep = Annotated[ControlSettings, Depends(get_settings)]
BusDep = Annotated[ControlBus, Depends(get_bus)]
MetricsDep = Annotated[ControlMetrics, Depends(get_metrics)]


def require_token(settings: SettingsDep,
                  creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
    """Every mutating endpoint: ``Authorization: Bearer <token>``, else 401."""
    if creds is None or creds.scheme.lower() != "bearer":
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, detail="missing bearer token (Authorization: Bearer ...)",
                            headers={"WWW-Authenticate": "Bearer"})
    if not hmac.compare_digest(creds.credentials.encode(), settings.token.get_secret_value().encode()):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, detail="invalid bearer token",
                            headers={"WWW-Authenticate": "Bearer"})


Authorized = Depends(require_token)

#: OpenAPI documentation of the 401 every mutating endpoint can answer.
AUTH_RESPONSES = {401: {"description": "missing or invalid bearer token"}}

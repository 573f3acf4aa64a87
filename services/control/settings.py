"""The control plane's settings: one typed object, validated at start with the field at fault.

Built by the entry point only (which also reads SKYLANE_API_TOKEN); everything else gets it passed.
"""

from __future__ import annotations

import ipaddress
import math
import re
import socket
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, field_validator

TOKEN_ENV = "SKYLANE_API_TOKEN"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080


class ControlSettingsError(ValueError):
    """Bad settings; the message names the field."""


class ControlSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = Field(DEFAULT_HOST, min_length=1, description="address the HTTP server binds")
    port: int = Field(DEFAULT_PORT, ge=1, le=65535, description="HTTP port")
    token: SecretStr = Field(description="bearer token every mutating endpoint requires")
    recordings_dir: Path = Field(Path("recordings"), description="where the recorder writes <run_id>.mcap")
    start_timeout_s: float = Field(15.0, gt=0, le=300, description="wait for physics to answer 'start'")
    stop_timeout_s: float = Field(5.0, gt=0, le=300, description="wait for physics to answer 'stop'")
    estop_timeout_s: float = Field(1.0, gt=0, le=30, description="wait for every e-stop acknowledgement")
    telemetry_hz: float = Field(10.0, gt=0, le=100, description="WebSocket world-state rate")
    physics_service: str = Field("physics", pattern=r"^[A-Za-z0-9_-]{1,64}$",
                                 description="service name of the physics queryables (@ctl/<name>/<verb>)")

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        """An IP address, or a name that resolves (else the server fails later, blaming the port)."""
        try:
            ipaddress.ip_address(v)
            return v
        except ValueError:
            pass
        if re.fullmatch(r"[0-9.]+", v):  # 999.1.1.1: no resolver should be asked to make an address of it
            raise ValueError(f"{v!r} is not a valid IP address")
        try:
            socket.getaddrinfo(v, None)
        except (socket.gaierror, UnicodeError) as exc:
            raise ValueError(f"{v!r} is neither an IP address nor a name that resolves ({exc})") from None
        return v

    @field_validator("token")
    @classmethod
    def _token(cls, v: SecretStr) -> SecretStr:
        token = v.get_secret_value()
        if len(token) < 8:
            raise ValueError("must be at least 8 characters")
        if not all("!" <= c <= "~" for c in token):  # the secret itself is never echoed
            raise ValueError("must be printable ASCII without spaces, tabs or newlines "
                             "(an HTTP client cannot send any other in an Authorization header)")
        return v

    @field_validator("start_timeout_s", "stop_timeout_s", "estop_timeout_s", "telemetry_hz")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be finite")
        return v

    @classmethod
    def build(cls, **data) -> "ControlSettings":
        """Validate, raising ControlSettingsError naming the field (``control.port: ...``)."""
        data = {k: v for k, v in data.items() if v is not None}
        try:
            return cls(**data)
        except ValidationError as exc:
            e = exc.errors()[0]
            loc = ".".join(str(p) for p in e["loc"]) or "settings"
            hint = f" (pass --token or set {TOKEN_ENV})" if loc == "token" else ""
            raise ControlSettingsError(f"control.{loc}: {e['msg']}{hint}") from None

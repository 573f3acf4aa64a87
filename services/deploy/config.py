"""Launch configuration: which services this host starts and how they join Zenoh.

One JSON file per host (see deploy/*.json). The same services run on one machine or many by
changing this file only: on a single machine the launcher starts the hub and every service; in
a multi-host deployment one host runs the hub (router) and others run services that connect to it.
Unknown or wrong fields fail at start with the field's name.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from services.common.keys import DEFAULT_RUN, check_chunk
from services.common.zenoh_settings import DEFAULT_HUB, SettingsError, ZenohSettings

#: Services as gossiping peers: they find each other through the hub, then talk directly (one hop
#: instead of two; the lockstep exchange is latency-bound). Measured in bench/zenoh_lockstep_ceiling.py.
PEER_MODE = {"mode": "peer", "gossip": True, "listen": ["tcp/127.0.0.1:0"]}
SERVICES = ("physics", "autopilots", "safety", "recorder", "policy", "control")


class ConfigError(ValueError):
    """A bad launch configuration; the message names the field."""


@dataclass
class LaunchConfig:
    """What `skylane up` starts on this host.

    hub_listen: endpoints of the embedded hub to start here ([] = none; connect to a remote one).
    zenoh: the services' Zenoh settings (by default clients of the local hub).
    drones: number of vehicles; autopilot_ids: which of them run here (None = all).
    realtime_batch: real time only: physics sends each vehicle its sensor frames every this many
        steps, all of them in one message (2 holds 35 vehicles on 2 cores; commands change every 2 steps).
    services: which services run on this host.
    persist_params: each autopilot keeps the parameters set over MAVLink in
        ``work_dir/params/autopilot-<id>.json`` and loads them when it starts again, as PX4 SITL keeps
        parameters.bson in each instance's folder (false: every start from the defaults).
    """

    hub_listen: list[str] = field(default_factory=lambda: [DEFAULT_HUB])
    zenoh: dict = field(default_factory=lambda: dict(PEER_MODE))
    run: str = DEFAULT_RUN
    drones: int = 3
    autopilot_ids: list[int] | None = None
    clock: str = "realtime"
    realtime_batch: int = 1  # real time: physics puts each vehicle's sensor frames every this many steps
    world: str | None = None  # SDF file; None = generate the default world into work_dir
    seed: int = 0
    services: list[str] = field(default_factory=lambda: list(SERVICES))
    udp: bool = True
    udp_offboard_base: int = 14540
    udp_local_base: int = 14580
    udp_gcs_port: int = 14550
    control_host: str = "127.0.0.1"
    control_port: int = 8080
    work_dir: str = "runs"
    log_level: str = "INFO"
    persist_params: bool = True

    def __post_init__(self) -> None:
        try:
            self.zenoh_settings()
        except SettingsError as exc:
            raise ConfigError(str(exc)) from None
        try:
            check_chunk(self.run, "run")
        except ValueError as exc:
            raise ConfigError(f"run: {exc}") from None
        if not isinstance(self.drones, int) or not 1 <= self.drones <= 200:
            raise ConfigError("drones: must be an integer in [1, 200]")
        if self.autopilot_ids is not None and any(
                not isinstance(i, int) or not 0 <= i < self.drones for i in self.autopilot_ids):
            raise ConfigError(f"autopilot_ids: every id must be in [0, {self.drones - 1}]")
        if self.clock not in ("realtime", "lockstep"):
            raise ConfigError("clock: must be 'realtime' or 'lockstep'")
        if isinstance(self.realtime_batch, bool) or not isinstance(self.realtime_batch, int) \
                or not 1 <= self.realtime_batch <= 10:
            raise ConfigError("realtime_batch: must be an integer in [1, 10]")
        if not isinstance(self.persist_params, bool):
            raise ConfigError("persist_params: must be true or false")
        bad = [s for s in self.services if s not in SERVICES]
        if bad:
            raise ConfigError(f"services: unknown service {bad[0]!r} (known: {list(SERVICES)})")
        for name in ("udp_offboard_base", "udp_local_base", "udp_gcs_port", "control_port"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 1 <= v <= 65535:
                raise ConfigError(f"{name}: must be a port number")

    def zenoh_settings(self) -> ZenohSettings:
        data = {"connect": list(self.hub_listen) or [DEFAULT_HUB], "connect_timeout_ms": -1}
        data.update(self.zenoh)
        return ZenohSettings.from_dict(data)

    def ids_here(self) -> list[int]:
        return list(range(self.drones)) if self.autopilot_ids is None else list(self.autopilot_ids)

    @classmethod
    def from_dict(cls, data: dict) -> "LaunchConfig":
        if not isinstance(data, dict):
            raise ConfigError("config: must be a JSON object")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown field (known: {sorted(known)})")
        try:
            return cls(**data)
        except TypeError as exc:
            raise ConfigError(str(exc)) from None

    @classmethod
    def from_file(cls, path: str | Path) -> "LaunchConfig":
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path}: {exc}") from None
        return cls.from_dict(data)

    def to_dict(self) -> dict:
        return asdict(self)

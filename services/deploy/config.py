"""Launch configuration: which services this host starts and how they join Zenoh.

One JSON file per host (see deploy/*.json). The same services run on one machine or many by
changing this file only: on a single machine the launcher starts the hub and every service; in
a multi-host deployment one host runs the hub (router) and others run services that connect to it.
Unknown or wrong fields fail at start with the field's name.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from services.common.keys import DEFAULT_RUN, MAX_DRONES, check_chunk
from services.common.scenario import MAX_SEED
from services.common.zenoh_settings import DEFAULT_HUB, ZenohSettings, endpoint_problem, tcp_host_port

#: Services as gossiping peers: they find each other through the hub, then talk directly (one hop
#: instead of two; the lockstep exchange is latency-bound). Measured in bench/zenoh_lockstep_ceiling.py.
PEER_MODE = {"mode": "peer", "gossip": True, "listen": ["tcp/127.0.0.1:0"]}
SERVICES = ("physics", "autopilots", "safety", "recorder", "policy", "control")
LOG_LEVELS = tuple(logging.getLevelNamesMapping())  # any case: the services upper-case it


class ConfigError(ValueError):
    """A bad launch configuration; the message names the field."""


@dataclass
class LaunchConfig:
    """What `skylane up` starts on this host.

    hub_listen: endpoints of the embedded hub to start here ([] = none; connect to a remote one).
    zenoh: the services' Zenoh settings (by default gossiping peers: discovery through the local hub, then direct).
    drones: number of vehicles; autopilot_ids: which of them run here (None = all).
    realtime_batch: real time only: physics sends each vehicle its sensor frames every this many
        steps, all of them in one message (2 holds 35 vehicles on 2 cores; commands change every 2 steps).
    services: which services run on this host.
    udp: PX4-style UDP MAVLink ports for each autopilot here (vehicle i: offboard port
        udp_offboard_base + i, local port udp_local_base + i, GCS traffic to udp_gcs_port); the
        local (bound) ports must be nobody's destination for the ids that run here (the defaults hold 40
        vehicles; an offboard port that is the GCS port, from vehicle 10 on, is allowed as in PX4's SITL).
    persist_params: each autopilot keeps the parameters set over MAVLink in
        ``work_dir/params/autopilot-<id>.json``, and its mission, geofence and rally points in
        ``work_dir/storage/autopilot-<id>.json``, and loads them when it starts again, as PX4 SITL keeps
        parameters.bson and its dataman file in each instance's folder (false: every start from the defaults,
        with nothing stored).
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
        def integer(v) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def text(name: str) -> None:
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ConfigError(f"{name}: must be a non-empty string")

        if not isinstance(self.hub_listen, list) or not all(isinstance(e, str) for e in self.hub_listen):
            raise ConfigError("hub_listen: must be a list of endpoint strings")
        for e in self.hub_listen:
            why = endpoint_problem(e)
            if why is not None:
                raise ConfigError(f"hub_listen: endpoint {e!r} {why}")
        if not isinstance(self.zenoh, dict):
            raise ConfigError("zenoh: must be an object of Zenoh settings")
        try:
            self.zenoh_settings()
        except (ValueError, TypeError) as exc:
            msg = str(exc)
            raise ConfigError(msg if msg.startswith("zenoh") else f"zenoh: {msg}") from None
        try:
            check_chunk(self.run, "run")
        except ValueError as exc:
            raise ConfigError(f"run: {exc}") from None
        if not integer(self.drones) or not 1 <= self.drones <= MAX_DRONES:
            raise ConfigError(f"drones: must be an integer in [1, {MAX_DRONES}] (the physics server's limit)")
        if self.autopilot_ids is not None:
            if not isinstance(self.autopilot_ids, list) or any(
                    not integer(i) or not 0 <= i < self.drones for i in self.autopilot_ids):
                raise ConfigError(f"autopilot_ids: every id must be an integer in [0, {self.drones - 1}]")
            twice = sorted({i for i in self.autopilot_ids if self.autopilot_ids.count(i) > 1})
            if twice:
                raise ConfigError(f"autopilot_ids: {twice[0]} is listed twice (each autopilot runs once)")
        if self.clock not in ("realtime", "lockstep"):
            raise ConfigError("clock: must be 'realtime' or 'lockstep'")
        if not integer(self.realtime_batch) or not 1 <= self.realtime_batch <= 10:
            raise ConfigError("realtime_batch: must be an integer in [1, 10]")
        if self.world is not None:
            text("world")
        if not integer(self.seed) or not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"seed: must be an integer in [0, {MAX_SEED}]")
        if not isinstance(self.services, list) or not all(isinstance(s, str) for s in self.services):
            raise ConfigError(f"services: must be a list of service names (known: {list(SERVICES)})")
        bad = [s for s in self.services if s not in SERVICES]
        if bad:
            raise ConfigError(f"services: unknown service {bad[0]!r} (known: {list(SERVICES)})")
        for name in ("udp", "persist_params"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name}: must be true or false")
        for name in ("udp_offboard_base", "udp_local_base", "udp_gcs_port", "control_port"):
            v = getattr(self, name)
            if not integer(v) or not 1 <= v <= 65535:
                raise ConfigError(f"{name}: must be a port number")
        text("control_host")
        text("work_dir")
        if not isinstance(self.log_level, str) or self.log_level.upper() not in LOG_LEVELS:
            raise ConfigError(f"log_level: must be one of {list(LOG_LEVELS)}")
        if self.udp:
            self._check_udp_ports()
        self._check_tcp_ports()

    def _check_tcp_ports(self) -> None:
        """Every service process of this host listens on ``zenoh.listen``, the hub on ``hub_listen`` and the
        control plane on ``control_port``: a fixed TCP port may be bound by one of them only (else all but
        the first fail to start, and the launcher even takes the hub answering on the control port for the
        control plane being up)."""
        n_services = sum(1 for s in self.services if s != "autopilots") + \
            (len(self.ids_here()) if "autopilots" in self.services else 0)
        peers = [b for b in map(tcp_host_port, self.zenoh_settings().listen) if b is not None and b[1] != 0]
        if peers and n_services > 1:
            raise ConfigError(f"zenoh.listen: fixed port {peers[0][1]}, but each of the {n_services} service "
                              "processes here listens with these settings; use port 0 (any free port)")
        hub = [b for b in map(tcp_host_port, self.hub_listen) if b is not None and b[1] != 0]
        for p in peers:
            for h in hub:
                if _same_bind(p, h):
                    raise ConfigError(f"zenoh.listen: port {p[1]} is also the hub's (hub_listen)")
        if "control" in self.services:
            for name, taken in (("hub_listen", hub), ("zenoh.listen", peers)):
                for b in taken:
                    if _same_bind((self.control_host, self.control_port), b):
                        raise ConfigError(f"control_port: {self.control_port} is also a port of {name} "
                                          f"({b[0]}:{b[1]})")

    def _check_udp_ports(self) -> None:
        """Vehicle i binds its local port (udp_local_base + i) and sends to its offboard port (udp_offboard_base
        + i) and to the GCS port. A bound port may be nobody else's destination (vehicle 40's telemetry would
        go into vehicle 0's command socket with the defaults). An offboard port that is the GCS port is
        allowed, as in PX4's SITL (vehicle 10's offboard stream goes to 14550 too)."""
        ids = self.ids_here() if "autopilots" in self.services else []
        if not ids:
            return
        top = max(ids)
        for name in ("udp_offboard_base", "udp_local_base"):
            if getattr(self, name) + top > 65535:
                raise ConfigError(f"{name}: {getattr(self, name)} + vehicle id {top} is past port 65535")
        offboard = {self.udp_offboard_base + i: i for i in ids}
        local = {self.udp_local_base + i: i for i in ids}
        both = sorted(offboard.keys() & local.keys())
        if both:
            raise ConfigError(f"udp_offboard_base, udp_local_base: port {both[0]} is both the offboard port of "
                              f"vehicle {offboard[both[0]]} and the local port of vehicle {local[both[0]]} "
                              f"({len(ids)} vehicles here); move one base")
        if self.udp_gcs_port in local:
            raise ConfigError(f"udp_gcs_port, udp_local_base: the GCS port {self.udp_gcs_port} is also the local port "
                              f"of vehicle {local[self.udp_gcs_port]} (udp_local_base + id); move one of them")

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
        except (OSError, ValueError, RecursionError) as exc:  # also not text, a > 4300-digit integer, deep nesting
            raise ConfigError(f"{path}: {exc}") from None
        return cls.from_dict(data)

    def to_dict(self) -> dict:
        return asdict(self)


_WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def _same_bind(a: tuple[str, int], b: tuple[str, int]) -> bool:
    """Two TCP listeners that cannot both bind: the same port on the same address, or one a wildcard."""
    ha, hb = a[0].strip("[]"), b[0].strip("[]")
    return a[1] == b[1] and (ha == hb or ha in _WILDCARD_HOSTS or hb in _WILDCARD_HOSTS)

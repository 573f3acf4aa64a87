"""The Skylane keyspace. Every key expression is built and parsed here, and nowhere else.

Layout (version chunk ``@v1``; ``@`` chunks are never matched by ``*`` or ``**``)::

    skylane/@v1/<run>/uav/<id>/sim/sensor      physics -> autopilot   MAVLink 2 (HIL_SENSOR, HIL_GPS, HIL_STATE_QUATERNION)
    skylane/@v1/<run>/uav/<id>/sim/actuator    autopilot -> physics   MAVLink 2 (HIL_ACTUATOR_CONTROLS)
    skylane/@v1/<run>/uav/<id>/mavlink/out     autopilot -> clients   MAVLink 2 telemetry (HEARTBEAT, ATTITUDE, ...)
    skylane/@v1/<run>/uav/<id>/mavlink/in      clients -> autopilot   MAVLink 2 commands (COMMAND_LONG, SET_POSITION_TARGET_LOCAL_NED, ...)
    skylane/@v1/<run>/uav/<id>/state           physics -> all         msgpack VehicleState (ground truth, telemetry rate)
    skylane/@v1/<run>/uav/<id>/fence           autopilot -> all       msgpack VehicleFence (the uploaded geofence it applies)
    skylane/@v1/<run>/uav/<id>/trace/setpoint  autopilot -> bench     msgpack SetpointTrace (only with --trace-setpoints)
    skylane/@v1/<run>/world/state              physics -> all         msgpack WorldState (every vehicle, telemetry rate)
    skylane/@v1/<run>/world/collision          physics -> all         msgpack CollisionEvent
    skylane/@v1/<run>/clock                    physics -> all         msgpack Clock
    skylane/@v1/<run>/safety/event             safety -> all          msgpack SafetyEvent
    skylane/@v1/<run>/safety/metrics           safety -> all          msgpack SafetyMetrics (live run summary, 1 Hz)
    skylane/@v1/<run>/safety/estop             control/safety -> all  msgpack EstopCommand
    skylane/@v1/<run>/safety/estop_ack         autopilot/physics -> * msgpack EstopAck
    skylane/@v1/<run>/policy/progress          policy -> all          msgpack MissionProgress
    skylane/@v1/<run>/policy/<name>/<leaf>     other policy service keys
    skylane/@v1/@ctl/<service>/<verb>          control-plane RPC (queryables), not run scoped:
                                               physics/start|stop|pause|resume|status, control/run,
                                               safety|recorder|policy/status (msgpack <Service>Status)
    skylane/@v1/@ctl/<service>/<id>/<verb>     the same, of vehicle <id>'s instance of a per-vehicle service:
                                               autopilot/<id>/status (AutopilotStatus); autopilot/*/status asks all
    skylane/@v1/@ctl/run                       current run announcement (msgpack RunAnnounce)
    skylane/@v1/@live/<service>/<instance>     liveliness token of every service instance

Run ids and service names are single chunks of ``[A-Za-z0-9_-]``; vehicle ids are integers >= 0.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "skylane"
VERSION = "@v1"
PREFIX = f"{ROOT}/{VERSION}"
DEFAULT_RUN = "default"

_CHUNK = re.compile(r"[A-Za-z0-9_-]{1,64}")  # whole string only (fullmatch: no "$" before a trailing newline)

# Per-vehicle channels: name -> path below uav/<id>/
UAV_CHANNELS = {
    "sim_sensor": "sim/sensor",
    "sim_actuator": "sim/actuator",
    "mavlink_out": "mavlink/out",
    "mavlink_in": "mavlink/in",
    "state": "state",
    "fence": "fence",
    "setpoint_trace": "trace/setpoint",
}
# Run-wide channels: name -> path below <run>/
RUN_CHANNELS = {
    "world_state": "world/state",
    "world_collision": "world/collision",
    "clock": "clock",
    "safety_event": "safety/event",
    "safety_metrics": "safety/metrics",
    "safety_estop": "safety/estop",
    "safety_estop_ack": "safety/estop_ack",
    "mission_progress": "policy/progress",
}
_UAV_BY_PATH = {v: k for k, v in UAV_CHANNELS.items()}
_RUN_BY_PATH = {v: k for k, v in RUN_CHANNELS.items()}


class KeyError_(ValueError):
    """A key expression that is not part of the Skylane keyspace."""


def check_chunk(value: str, what: str) -> str:
    if not isinstance(value, str) or not _CHUNK.fullmatch(value):
        raise KeyError_(f"{what} {value!r} must be 1-64 characters of [A-Za-z0-9_-]")
    return value


MAX_UAV_ID = 9999  # vehicle ids are 0..MAX_UAV_ID
MAX_DRONES = 100  # vehicles in a run: scenarios, launch configs and the physics server take at most this many
MAX_SEED = 2**64 - 1  # seeds are integers in [0, MAX_SEED]: msgpack's largest, as they travel in the start query


def check_uav_id(uav_id: int) -> int:
    if not isinstance(uav_id, int) or isinstance(uav_id, bool) or uav_id < 0 or uav_id > MAX_UAV_ID:
        raise KeyError_(f"uav id {uav_id!r} must be an integer in [0, {MAX_UAV_ID}]")
    return uav_id


def parse_uav_id(text: str) -> int:
    """A vehicle id from a key chunk, only as ``uav_key`` writes it (``str(uav_id)``): ASCII digits without a
    leading zero, in [0, MAX_UAV_ID]; "01", "+1", " 1", "1_0", "-1" or non-ASCII digits name no vehicle."""
    if not (isinstance(text, str) and text.isascii() and text.isdigit() and str(int(text)) == text
            and int(text) <= MAX_UAV_ID):
        raise KeyError_(f"uav id {text!r} is not an integer in [0, {MAX_UAV_ID}] as str(id) writes it")
    return int(text)


def uav_key(run: str, uav_id: int, channel: str) -> str:
    """Key of one vehicle's channel, e.g. ``uav_key("default", 0, "sim_sensor")``."""
    if channel not in UAV_CHANNELS:
        raise KeyError_(f"unknown uav channel {channel!r}; known: {sorted(UAV_CHANNELS)}")
    return f"{PREFIX}/{check_chunk(run, 'run')}/uav/{check_uav_id(uav_id)}/{UAV_CHANNELS[channel]}"


def uav_wildcard(run: str, channel: str) -> str:
    """Key expression matching one channel of every vehicle of a run."""
    if channel not in UAV_CHANNELS:
        raise KeyError_(f"unknown uav channel {channel!r}; known: {sorted(UAV_CHANNELS)}")
    return f"{PREFIX}/{check_chunk(run, 'run')}/uav/*/{UAV_CHANNELS[channel]}"


def run_key(run: str, channel: str) -> str:
    """Key of a run-wide channel, e.g. ``run_key("default", "clock")``."""
    if channel not in RUN_CHANNELS:
        raise KeyError_(f"unknown run channel {channel!r}; known: {sorted(RUN_CHANNELS)}")
    return f"{PREFIX}/{check_chunk(run, 'run')}/{RUN_CHANNELS[channel]}"


def run_wildcard(run: str) -> str:
    """Every key of a run (what the recorder subscribes to)."""
    return f"{PREFIX}/{check_chunk(run, 'run')}/**"


def policy_key(run: str, name: str, leaf: str) -> str:
    return f"{PREFIX}/{check_chunk(run, 'run')}/policy/{check_chunk(name, 'policy')}/{check_chunk(leaf, 'leaf')}"


def ctl_key(service: str, verb: str) -> str:
    """Control-plane RPC key (a queryable), not scoped per run."""
    return f"{PREFIX}/@ctl/{check_chunk(service, 'service')}/{check_chunk(verb, 'verb')}"


def ctl_vehicle_key(service: str, uav_id: int, verb: str) -> str:
    """Control-plane RPC key (a queryable) of vehicle ``uav_id``'s instance of a per-vehicle service, not scoped per
    run, e.g. ``ctl_vehicle_key("autopilot", 3, "status")``."""
    return f"{PREFIX}/@ctl/{check_chunk(service, 'service')}/{check_uav_id(uav_id)}/{check_chunk(verb, 'verb')}"


def ctl_vehicle_wildcard(service: str, verb: str) -> str:
    """Key expression matching ``verb`` of every vehicle's instance of ``service`` (one query reaches them all)."""
    return f"{PREFIX}/@ctl/{check_chunk(service, 'service')}/*/{check_chunk(verb, 'verb')}"


def run_announce_key() -> str:
    return f"{PREFIX}/@ctl/run"


def liveliness_key(service: str, instance: str) -> str:
    return f"{PREFIX}/@live/{check_chunk(service, 'service')}/{check_chunk(instance, 'instance')}"


def liveliness_wildcard(service: str | None = None) -> str:
    if service is None:
        return f"{PREFIX}/@live/**"
    return f"{PREFIX}/@live/{check_chunk(service, 'service')}/*"


@dataclass(frozen=True)
class ParsedKey:
    """What a key names: ``kind`` is 'uav', 'run', 'policy', 'ctl', 'live' or 'announce'. A 'ctl' key's
    ``channel`` is its verb; ``uav_id`` is set for a vehicle's instance (``ctl_vehicle_key``), else None."""

    kind: str
    channel: str
    run: str | None = None
    uav_id: int | None = None
    service: str | None = None
    instance: str | None = None


def parse_key(key: str) -> ParsedKey:
    """Parse any Skylane key; raises ``KeyError_`` with the reason if it is not one."""
    key = str(key)
    head = PREFIX + "/"
    if not key.startswith(head):
        raise KeyError_(f"key {key!r} does not start with {head!r}")
    parts = key[len(head):].split("/")
    if parts[0] == "@live" and len(parts) == 3:
        return ParsedKey("live", "live", service=check_chunk(parts[1], "service"),
                         instance=check_chunk(parts[2], "instance"))
    if parts[0] == "@ctl":
        if parts == ["@ctl", "run"]:
            return ParsedKey("announce", "run")
        if len(parts) == 3:
            return ParsedKey("ctl", check_chunk(parts[2], "verb"), service=check_chunk(parts[1], "service"))
        if len(parts) == 4:
            try:
                uav_id = parse_uav_id(parts[2])
            except KeyError_ as exc:
                raise KeyError_(f"{exc} (in {key!r})") from None
            return ParsedKey("ctl", check_chunk(parts[3], "verb"), service=check_chunk(parts[1], "service"),
                             uav_id=uav_id)
        raise KeyError_(f"malformed control key {key!r}")
    run = check_chunk(parts[0], "run")
    rest = parts[1:]
    if len(rest) >= 3 and rest[0] == "uav":
        try:
            uav_id = parse_uav_id(rest[1])
        except KeyError_ as exc:
            raise KeyError_(f"{exc} (in {key!r})") from None
        path = "/".join(rest[2:])
        if path not in _UAV_BY_PATH:
            raise KeyError_(f"unknown uav channel {path!r} in {key!r}")
        return ParsedKey("uav", _UAV_BY_PATH[path], run=run, uav_id=uav_id)
    if len(rest) == 3 and rest[0] == "policy":
        return ParsedKey("policy", check_chunk(rest[2], "leaf"), run=run, service=check_chunk(rest[1], "policy"))
    path = "/".join(rest)
    if path in _RUN_BY_PATH:
        return ParsedKey("run", _RUN_BY_PATH[path], run=run)
    raise KeyError_(f"unknown channel {path!r} in {key!r}")

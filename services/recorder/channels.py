"""Which payload each recorded key carries: ONE table, looked up through ``keys.parse_key``.

Three storage kinds:

* ``json``: a msgpack wire message (``services.common.messages``), transcoded to JSON with a
  JSON schema (MCAP well-known encodings ``json`` / ``jsonschema``). NaN floats become ``null``
  (JSON has no NaN); replay turns them back into NaN.
* ``mavlink``: raw MAVLink 2 frames, byte for byte (message encoding ``mavlink2``, no schema). A payload
  is recorded only if it is whole MAVLink 2 frames of the ``common`` dialect with good CRCs
  (``mavlink2_problem``, services.common.mavframe's C-speed splitter).
* ``raw``: any other key under the run (``policy/<name>/<leaf>``, or a key outside the known
  keyspace): bytes as received (message encoding ``application/octet-stream``, no schema).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass

from services.common import codec, keys
from services.common.mavframe import STX2, FrameError, split_payloads
from services.common.messages import (Clock, CollisionEvent, EstopAck, EstopCommand, Message, MissionProgress,
                                      SafetyEvent, SafetyMetrics, SetpointTrace, VehicleFence, VehicleState,
                                      WorldState)

MAVLINK = "mavlink2"

#: (parsed key kind, channel name) -> message class, or MAVLINK for raw MAVLink 2 frames.
CHANNEL_TYPES: dict[tuple[str, str], type[Message] | str] = {
    ("uav", "sim_sensor"): MAVLINK,
    ("uav", "sim_actuator"): MAVLINK,
    ("uav", "mavlink_out"): MAVLINK,
    ("uav", "mavlink_in"): MAVLINK,
    ("uav", "state"): VehicleState,
    ("uav", "fence"): VehicleFence,
    ("uav", "setpoint_trace"): SetpointTrace,
    ("run", "world_state"): WorldState,
    ("run", "world_collision"): CollisionEvent,
    ("run", "clock"): Clock,
    ("run", "safety_event"): SafetyEvent,
    ("run", "safety_estop"): EstopCommand,
    ("run", "safety_estop_ack"): EstopAck,
    ("run", "mission_progress"): MissionProgress,
    ("run", "safety_metrics"): SafetyMetrics,
}

JSON_ENCODING = "json"
JSONSCHEMA_ENCODING = "jsonschema"
MAVLINK_ENCODING = "mavlink2"
RAW_ENCODING = "application/octet-stream"
MAVLINK_CHANNEL_METADATA = {"protocol": "mavlink2", "dialect": "common"}
#: Topic prefix of the channel that keeps payloads rejected on a typed channel (see ``invalid_topic``).
INVALID_PREFIX = "@invalid/"
MAVLINK2_STX = STX2
MAVLINK2_MIN_FRAME = 12  # header 10 + checksum 2, empty payload


@dataclass(frozen=True)
class ChannelSpec:
    """How one key is stored: ``kind`` is json, mavlink or raw; ``cls`` is set for json. ``run`` is the run the
    key names (None outside the keyspace), ``uav_id`` the vehicle a per-vehicle key names (else None)."""

    kind: str
    cls: type[Message] | None = None
    run: str | None = None
    uav_id: int | None = None

    @property
    def message_encoding(self) -> str:
        return {"json": JSON_ENCODING, "mavlink": MAVLINK_ENCODING, "raw": RAW_ENCODING}[self.kind]


def spec_for_key(key: str) -> ChannelSpec:
    """Storage of one key (never raises: a key outside the keyspace is stored raw)."""
    try:
        parsed = keys.parse_key(key)
    except keys.KeyError_:
        return ChannelSpec("raw")
    found = CHANNEL_TYPES.get((parsed.kind, parsed.channel))
    uav_id = parsed.uav_id if parsed.kind == "uav" else None
    if found is None:
        return ChannelSpec("raw", run=parsed.run)
    if found == MAVLINK:
        return ChannelSpec("mavlink", run=parsed.run, uav_id=uav_id)
    return ChannelSpec("json", cls=found, run=parsed.run, uav_id=uav_id)


def _cut(value: typing.Any, n: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= n else f"{text[:n]}... ({len(text)} characters)"


def key_check(spec: ChannelSpec) -> typing.Callable[[dict], str | None] | None:
    """The rule that a well-formed message of a json channel must not contradict its key, on its plain form (the
    msgpack map with its fields checked, as ``transcode`` has it): ``fn(obj) -> reason or None``; None when
    ``spec``'s class has nothing the key names. Its ``run_id`` must be the key's run; on a per-vehicle key its
    ``uav_id`` must be the key's vehicle and its ``uav_ids`` none but it. (On a run-wide key ``uav_id`` and
    ``uav_ids`` name vehicles of the run, which the key does not list: they are not checked against it.)"""
    if spec.kind != "json":
        return None
    names = {f.name for f in dataclasses.fields(spec.cls)}
    run = spec.run if "run_id" in names else None
    uav = spec.uav_id
    one, many = uav is not None and "uav_id" in names, uav is not None and "uav_ids" in names
    if run is None and not one and not many:
        return None
    cls_name = spec.cls.__name__

    def check(obj: dict) -> str | None:
        if run is not None and obj["run_id"] != run:
            return f"{cls_name}: run_id {_cut(obj['run_id'])} on a key of run {run!r}"
        if one and obj["uav_id"] != uav:
            return f"{cls_name}: uav_id {_cut(obj['uav_id'])} on a key of uav {uav}"
        if many and any(i != uav for i in obj["uav_ids"]):
            return f"{cls_name}: uav_ids {_cut(obj['uav_ids'])} on a key of uav {uav}"
        return None
    return check


def invalid_topic(key: str) -> str:
    """Topic of the channel that stores the payloads of ``key`` that failed validation."""
    return INVALID_PREFIX + key


def is_invalid_topic(topic: str) -> bool:
    return topic.startswith(INVALID_PREFIX)


# -- JSON transcoding ---------------------------------------------------------------------------

def from_json_obj(value: typing.Any) -> typing.Any:
    """Stored JSON back to wire data: None -> NaN (the recorder stores NaN as null; no field is optional)."""
    if value is None:
        return math.nan
    if isinstance(value, dict):
        return {k: from_json_obj(v) for k, v in value.items()}
    if isinstance(value, list):
        return [from_json_obj(v) for v in value]
    return value


def _nullable_numbers(schema: typing.Any) -> typing.Any:
    if isinstance(schema, dict):
        if schema.get("type") == "number":
            return {**schema, "type": ["number", "null"], "description": "null encodes NaN (not set)"}
        return {k: _nullable_numbers(v) for k, v in schema.items()}
    if isinstance(schema, list):
        return [_nullable_numbers(v) for v in schema]
    return schema


def recorded_json_schema(cls: type[Message]) -> dict:
    """The JSON schema written into MCAP for ``cls``: ``codec.json_schema`` with NaN stored as null."""
    schema = _nullable_numbers(codec.json_schema(cls))
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


def mavlink2_problem(payload: bytes) -> str | None:
    """None if the payload is one or more whole MAVLink 2 frames, each of a message of the ``common`` dialect with
    a good CRC (signed frames: the signature is not verified), else the reason: what the recorder keeps on a
    MAVLink channel. ``mavframe.split_payloads`` (C-speed CRC, a fast path for one frame) does the splitting."""
    if not payload:  # the splitter's one silent case: no frame at all
        return "empty payload: no MAVLink 2 frame"
    try:
        split_payloads(payload)
    except FrameError as exc:
        return f"not MAVLink 2 frames: {exc}"
    return None


class SeqTracker:
    """MAVLink 2 frames lost before the recorder on one key, from sequence numbers per (sysid, compid).

    A sender's sequence number goes up by one per frame (mod 256); a forward jump of ``k`` (< 128)
    counts ``k`` lost frames, a backward one is a duplicate or reordering (counted apart). An
    estimate: more than 127 frames lost in a row look like reordering.
    """

    __slots__ = ("_next", "gaps", "reordered")

    def __init__(self) -> None:
        self._next: dict[int, int] = {}
        self.gaps = 0
        self.reordered = 0

    def feed(self, payload: bytes) -> None:
        n, i, nxt = len(payload), 0, self._next
        while i + MAVLINK2_MIN_FRAME <= n and payload[i] == MAVLINK2_STX:
            seq, src = payload[i + 4], payload[i + 5] << 8 | payload[i + 6]
            expected = nxt.get(src)
            if expected is None or seq == expected:
                nxt[src] = (seq + 1) & 0xFF
            else:
                gap = (seq - expected) & 0xFF
                if gap < 128:
                    self.gaps += gap
                    nxt[src] = (seq + 1) & 0xFF
                else:
                    self.reordered += 1
            i += MAVLINK2_MIN_FRAME + payload[i + 1] + (13 if payload[i + 2] & 1 else 0)

"""Replay core: MCAP messages -> (key, wire payload, log time). No Zenoh, no clock.

JSON channels are re-encoded to msgpack through the message classes (subscribers see the
original wire format); MAVLink and raw channels are returned byte for byte. ``@invalid/``
channels (payloads rejected when recording) are skipped. With ``new_run`` every key is rebuilt
for that run with ``keys.parse_key`` and the key builders, and ``run_id`` fields are rewritten.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import BinaryIO, Iterator

import msgpack
from mcap.reader import NonSeekingReader, make_reader

from services.common import codec, keys
from services.common.messages import ALL_MESSAGES
from services.recorder import channels

SPEED_MAX = 0.0  # "max": no pacing


def parse_speed(text: str) -> float:
    """``max`` -> SPEED_MAX; else a positive factor (1.0 = real time)."""
    if str(text).lower() == "max":
        return SPEED_MAX
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"speed: {text!r} is not a number or 'max'") from None
    if not value > 0 or value == float("inf"):
        raise ValueError(f"speed: {text!r} must be > 0 (or 'max')")
    return value


def remap_key(key: str, new_run: str) -> str:
    """The same channel in run ``new_run``; raises ``keys.KeyError_`` for a key outside the keyspace."""
    p = keys.parse_key(key)
    if p.kind == "uav":
        return keys.uav_key(new_run, p.uav_id, p.channel)
    if p.kind == "run":
        return keys.run_key(new_run, p.channel)
    if p.kind == "policy":
        return keys.policy_key(new_run, p.service, p.channel)
    raise keys.KeyError_(f"key {key!r} is not run scoped")


@dataclass
class ReplayItem:
    key: str
    payload: bytes
    log_time_ns: int
    source_topic: str


@dataclass
class ReplayStats:
    """Per published key: count and bytes; skipped counts by reason."""

    published: dict[str, int] = field(default_factory=dict)
    bytes_out: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    truncated: str | None = None  # why reading stopped early (a damaged, unfinished file)
    notes: list[str] = field(default_factory=list)

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def count(self, item: ReplayItem) -> None:
        self.published[item.key] = self.published.get(item.key, 0) + 1
        self.bytes_out[item.key] = self.bytes_out.get(item.key, 0) + len(item.payload)

    @property
    def total(self) -> int:
        return sum(self.published.values())


class Transcoder:
    """Turns one stored MCAP message back into a wire payload, with optional run remapping."""

    def __init__(self, new_run: str | None = None):
        if new_run is not None:
            keys.check_chunk(new_run, "run")
        self.new_run = new_run
        self._keys: dict[str, str | None] = {}

    def key_for(self, topic: str) -> str | None:
        if topic not in self._keys:
            if self.new_run is None:
                self._keys[topic] = topic
            else:
                try:
                    self._keys[topic] = remap_key(topic, self.new_run)
                except keys.KeyError_:
                    self._keys[topic] = None
        return self._keys[topic]

    def payload_for(self, message_encoding: str, schema_name: str | None, data: bytes) -> bytes:
        """Wire bytes of a stored message; raises ValueError (with the reason) if it cannot be rebuilt."""
        if message_encoding != channels.JSON_ENCODING:
            return bytes(data)
        cls = ALL_MESSAGES.get(schema_name or "")
        if cls is None:
            raise ValueError(f"schema {schema_name!r} is not a Skylane message")
        try:
            obj = channels.from_json_obj(json.loads(data))
            packed = msgpack.packb(obj, use_bin_type=True)
        except (ValueError, RecursionError, OverflowError, TypeError) as exc:  # deep nesting, huge integers
            raise ValueError(f"not a JSON message: {type(exc).__name__}: {exc}") from None
        msg = codec.decode(cls, packed)  # validates (DecodeError is a ValueError)
        if self.new_run is not None and hasattr(msg, "run_id"):
            msg = dataclasses.replace(msg, run_id=self.new_run)
        return codec.encode(msg)


def _stored_messages(stream: BinaryIO, stats: "ReplayStats") -> Iterator[tuple]:
    """(schema, channel, message) in log-time order; a file without summary (a ``.part`` left by a
    crash) is streamed in file order up to the first damaged record, counted as ``truncated``."""
    try:
        summary = make_reader(stream).get_summary()
    except Exception:  # mcap raises several types for a file without a valid footer
        summary = None
    stream.seek(0)
    if summary is not None:
        yield from make_reader(stream).iter_messages(log_time_order=True)
        return
    stats.notes.append("no summary (unfinished file?): read in file order")
    try:
        yield from NonSeekingReader(stream, validate_crcs=True).iter_messages(log_time_order=False)
    except Exception as exc:
        stats.truncated = f"{type(exc).__name__}: {str(exc)[:120]}"


def iter_replay(stream: BinaryIO, transcoder: Transcoder, stats: ReplayStats) -> Iterator[ReplayItem]:
    """Every replayable message of an MCAP stream in log-time order."""
    for schema, channel, message in _stored_messages(stream, stats):
        if channels.is_invalid_topic(channel.topic):
            stats.skip("invalid (rejected when recorded)")
            continue
        key = transcoder.key_for(channel.topic)
        if key is None:
            stats.skip("key outside the keyspace cannot be remapped")
            continue
        try:
            payload = transcoder.payload_for(channel.message_encoding, schema.name if schema else None, message.data)
        except ValueError as exc:
            stats.skip(f"cannot re-encode: {str(exc)[:80]}")
            continue
        if stats.first_log_ns is None:
            stats.first_log_ns = message.log_time
        stats.last_log_ns = message.log_time
        yield ReplayItem(key, payload, message.log_time, channel.topic)


def due_offset_s(log_time_ns: int, first_log_ns: int, speed: float) -> float:
    """Seconds after replay start at which a message is due (0 for every message at max speed)."""
    if speed == SPEED_MAX:
        return 0.0
    return (log_time_ns - first_log_ns) / 1e9 / speed


def read_metadata(stream: BinaryIO) -> dict[str, dict[str, str]]:
    """Every metadata record of an MCAP file, by name (last one wins)."""
    reader = make_reader(stream)
    return {m.name: dict(m.metadata) for m in reader.iter_metadata()}

"""msgpack codec for ``services.common.messages``: encode, and decode that validates.

``decode`` raises ``DecodeError`` with the reason (field, expected type) on a malformed payload.
Adapters use ``Rejects`` to log and count rejections instead of crashing.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import typing
from functools import lru_cache
from typing import Any, TypeVar

import msgpack

from services.common.messages import Message

M = TypeVar("M", bound=Message)

MAX_PAYLOAD_BYTES = 4 * 1024 * 1024


class DecodeError(ValueError):
    """A payload that is not a valid message; ``str(err)`` is the reason."""


def _to_wire(value: Any) -> Any:
    if isinstance(value, Message):
        return {f.name: _to_wire(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_to_wire(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    return value


def encode(msg: Message) -> bytes:
    """Encode a message as a msgpack map of its fields."""
    return msgpack.packb(_to_wire(msg), use_bin_type=True)


@lru_cache(maxsize=None)
def _hints(cls: type) -> tuple[tuple[str, Any, bool], ...]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        out.append((f.name, hints[f.name], required))
    return tuple(out)


def _check(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise DecodeError(f"{where}: expected a number, got {type(value).__name__}")
        value = float(value)
        if math.isinf(value):
            raise DecodeError(f"{where}: infinite value")
        return value  # NaN is allowed: it means 'not set', as in PX4 setpoints
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise DecodeError(f"{where}: expected an integer, got {type(value).__name__}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise DecodeError(f"{where}: expected a boolean, got {type(value).__name__}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise DecodeError(f"{where}: expected a string, got {type(value).__name__}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise DecodeError(f"{where}: expected an array of {len(args)}")
        return tuple(_check(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is list:
        (arg,) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise DecodeError(f"{where}: expected an array, got {type(value).__name__}")
        return [_check(v, arg, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        karg, varg = typing.get_args(tp)
        if karg is not str:
            raise TypeError(f"unsupported map key type {karg!r} at {where}")  # a bug in messages.py
        if not isinstance(value, dict):
            raise DecodeError(f"{where}: expected a map, got {type(value).__name__}")
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise DecodeError(f"{where}: map key {k!r} is not a string")
            out[k] = _check(v, varg, f"{where}[{k!r}]")
        return out
    if isinstance(tp, type) and issubclass(tp, Message):
        return _from_wire(tp, value, where)
    raise TypeError(f"unsupported field type {tp!r} at {where}")  # a bug in messages.py


def _from_wire(cls: type[M], obj: Any, where: str) -> M:
    if not isinstance(obj, dict):
        raise DecodeError(f"{where}: expected a map for {cls.__name__}, got {type(obj).__name__}")
    kwargs = {}
    for name, tp, required in _hints(cls):
        if name not in obj:
            if required:
                raise DecodeError(f"{where}.{name}: missing field")
            continue
        kwargs[name] = _check(obj[name], tp, f"{where}.{name}")
    msg = cls(**kwargs)
    reason = msg.check()
    if reason:
        raise DecodeError(f"{where}: {reason}")
    return msg


def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
    """Decode and validate one message of type ``cls``; raises ``DecodeError`` with a reason."""
    data = bytes(payload)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise DecodeError(f"not msgpack: {type(exc).__name__}: {exc}") from None
    return _from_wire(cls, obj, cls.__name__)


def json_schema(cls: type[Message]) -> dict:
    """A JSON schema of a message (the recorder writes it into MCAP)."""

    def schema_of(tp: Any) -> dict:
        origin = typing.get_origin(tp)
        if tp is float:
            return {"type": "number"}
        if tp is int:
            return {"type": "integer"}
        if tp is bool:
            return {"type": "boolean"}
        if tp is str:
            return {"type": "string"}
        if origin is tuple:
            args = typing.get_args(tp)
            return {"type": "array", "prefixItems": [schema_of(a) for a in args],
                    "minItems": len(args), "maxItems": len(args)}
        if origin is list:
            return {"type": "array", "items": schema_of(typing.get_args(tp)[0])}
        if origin is dict:
            return {"type": "object", "additionalProperties": schema_of(typing.get_args(tp)[1])}
        if isinstance(tp, type) and issubclass(tp, Message):
            return json_schema(tp)
        raise TypeError(tp)

    props, required = {}, []
    for name, tp, req in _hints(cls):
        props[name] = schema_of(tp)
        if req:
            required.append(name)
    return {"title": cls.__name__, "type": "object", "properties": props, "required": required}


class Rejects:
    """Counts and logs rejected payloads per key; thread-safe (Zenoh callbacks run on its threads).

    At most ``max_keys`` keys are counted by name (a wildcard subscriber can see any number of them);
    rejects on further keys are counted together under ``OTHER_KEYS`` (and logged at the same rate, with
    their own key)."""

    OTHER_KEYS = "(other keys)"
    MAX_REASON_CHARS = 500  # of a reason in the log

    def __init__(self, logger: logging.Logger, log_every: int = 100, max_keys: int = 256):
        self._log = logger
        self._lock = threading.Lock()
        self.total = 0
        self.by_key: dict[str, int] = {}
        self._log_every = log_every
        self._max_keys = max_keys

    def reject(self, key: str, reason: str) -> None:
        with self._lock:
            self.total += 1
            if key not in self.by_key and len(self.by_key) >= self._max_keys:
                n = self.by_key.get(self.OTHER_KEYS, 0) + 1
                self.by_key[self.OTHER_KEYS] = n
            else:
                n = self.by_key.get(key, 0) + 1
                self.by_key[key] = n
        if n == 1 or n % self._log_every == 0:
            if len(reason) > self.MAX_REASON_CHARS:  # a reason quoting a 100 kB field is not a 100 kB log line
                reason = f"{reason[:self.MAX_REASON_CHARS]}... ({len(reason)} characters)"
            self._log.warning("rejected payload on %s (%d so far): %s", key, n, reason)

    def snapshot(self) -> tuple[int, dict[str, int]]:
        """The total and a copy of the counts per key, taken together (what a status query answers)."""
        with self._lock:
            return self.total, dict(self.by_key)

    def decode(self, cls: type[M], key: str, payload: bytes) -> M | None:
        """Decode or count-and-log; returns None for a rejected payload."""
        try:
            return decode(cls, payload)
        except DecodeError as exc:
            self.reject(key, str(exc))
            return None

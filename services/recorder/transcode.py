"""msgpack wire message -> JSON text in one validating pass (the recorder's hot path).

``codec.decode`` builds dataclasses and walks type hints per message (~200 us for a 3-drone
WorldState); recording only needs "is it valid?" and the JSON text. ``compile_transcoder``
turns a message class into nested closures, once, that check each field exactly as
``codec._check`` does (the tests hold the two to the same verdicts) and return JSON-able data
with NaN as ``None``. Unknown fields are dropped, as ``codec.decode`` ignores them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from functools import lru_cache
from typing import Any, Callable

import msgpack

from services.common import codec
from services.common.messages import Message

Check = Callable[[Any], Any]
_INF = (math.inf, -math.inf)
_FLOAT_ONLY = {float}
_dumps = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode


class TranscodeError(ValueError):
    """A payload that ``codec.decode`` would reject; ``str(err)`` is the reason."""


class _Bad(Exception):
    """Internal: a reason plus the path (built only on failure, never on the hot path)."""

    def __init__(self, reason: str, path: str = ""):
        super().__init__(reason)
        self.reason, self.path = reason, path

    def under(self, prefix: str) -> "_Bad":
        self.path = prefix + self.path
        return self


def _float(v: Any) -> Any:
    t = type(v)
    if t is float:
        if v != v:
            return None
        if v in _INF:
            raise _Bad("infinite value")
        return v
    if t is int:
        return float(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _Bad(f"expected a number, got {type(v).__name__}")
    return _float(float(v))


def _int(v: Any) -> Any:
    if type(v) is int:
        return v
    if isinstance(v, bool) or not isinstance(v, int):
        raise _Bad(f"expected an integer, got {type(v).__name__}")
    return int(v)


def _bool(v: Any) -> Any:
    if v is True or v is False:
        return v
    raise _Bad(f"expected a boolean, got {type(v).__name__}")


def _str(v: Any) -> Any:
    if isinstance(v, str):
        return v
    raise _Bad(f"expected a string, got {type(v).__name__}")


def _items(subs: list[Check], v: Any) -> list:
    out = []
    for i, (sub, x) in enumerate(zip(subs, v)):
        try:
            out.append(sub(x))
        except _Bad as bad:
            raise bad.under(f"[{i}]") from None
    return out


def _compile(tp: Any) -> Check:
    if tp is float:
        return _float
    if tp is int:
        return _int
    if tp is bool:
        return _bool
    if tp is str:
        return _str
    origin = typing.get_origin(tp)
    if origin is tuple:
        subs = [_compile(a) for a in typing.get_args(tp)]
        n = len(subs)
        floats_only = all(s is _float for s in subs)

        def check_tuple(v: Any) -> Any:
            if not isinstance(v, (list, tuple)) or len(v) != n:
                raise _Bad(f"expected an array of {n}")
            # fast path: all floats and their sum finite means no NaN or infinity in them
            if floats_only and set(map(type, v)) == _FLOAT_ONLY and math.isfinite(sum(v)):
                return v
            return _items(subs, v)
        return check_tuple
    if origin is list:
        (arg,) = typing.get_args(tp)
        sub = _compile(arg)

        def check_list(v: Any) -> Any:
            if not isinstance(v, (list, tuple)):
                raise _Bad(f"expected an array, got {type(v).__name__}")
            return _items([sub] * len(v), v)
        return check_list
    if isinstance(tp, type) and issubclass(tp, Message):
        return _compile_message(tp)
    raise TypeError(f"unsupported field type {tp!r}")  # a bug in messages.py


def _compile_message(cls: type[Message]) -> Check:
    hints = typing.get_type_hints(cls)
    spec = []
    for f in dataclasses.fields(cls):
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        default = None
        if not required:  # filled in as decoding would (the dataclass default)
            default = _compile(hints[f.name])(f.default if f.default is not dataclasses.MISSING
                                              else f.default_factory())
        spec.append((f.name, _compile(hints[f.name]), required, default))
    name = cls.__name__

    def check_message(obj: Any) -> Any:
        if not isinstance(obj, dict):
            raise _Bad(f"expected a map for {name}, got {type(obj).__name__}")
        out = {}
        for field_name, check, required, default in spec:
            if field_name in obj:
                try:
                    out[field_name] = check(obj[field_name])
                except _Bad as bad:
                    raise bad.under(f".{field_name}") from None
            elif required:
                raise _Bad("missing field", f".{field_name}")
            else:
                out[field_name] = default
        return out
    return check_message


def _has_own_check(tp, seen: set | None = None) -> bool:
    """Whether ``tp`` or a message type inside it has its own ``Message.check`` (value rules beyond the
    field types, e.g. VehicleFence's shapes)."""
    seen = set() if seen is None else seen
    if tp in seen:
        return False
    seen.add(tp)
    if isinstance(tp, type) and issubclass(tp, Message):
        if tp.check is not Message.check:
            return True
        hints = typing.get_type_hints(tp)
        return any(_has_own_check(hints[f.name], seen) for f in dataclasses.fields(tp))
    return any(_has_own_check(a, seen) for a in typing.get_args(tp))


@lru_cache(maxsize=None)
def compile_transcoder(cls: type[Message]) -> Callable[..., tuple[bytes, float | None]]:
    """``fn(payload, check_more=None) -> (json bytes, t_sim_s or None)``; raises ``TranscodeError`` with the
    reason. A class with value rules of its own (``check``) is also decoded by ``codec.decode`` for its verdict:
    those messages are rare (announcements, fences), and the rules are then kept in one place. ``check_more``, if
    given, is one more rule on the valid message's plain form (``fn(obj) -> reason or None``, e.g. the
    recorder's ``channels.key_check``: a message must not contradict its key); its reason is raised the same way."""
    check = _compile_message(cls)
    root = cls.__name__
    plain_check = cls.check_plain if cls.check_plain.__func__ is not Message.check_plain.__func__ else None
    own_check = plain_check is None and _has_own_check(cls)

    def transcode(payload: bytes, check_more: Callable[[dict], str | None] | None = None,
                  ) -> tuple[bytes, float | None]:
        if len(payload) > codec.MAX_PAYLOAD_BYTES:
            raise TranscodeError(f"payload of {len(payload)} bytes exceeds {codec.MAX_PAYLOAD_BYTES}")
        try:
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several unrelated types
            raise TranscodeError(f"not msgpack: {type(exc).__name__}: {exc}") from None
        try:
            out = check(obj)
        except _Bad as bad:
            raise TranscodeError(f"{root}{bad.path}: {bad.reason}") from None
        if plain_check is not None:
            why = plain_check(out)
            if why:
                raise TranscodeError(f"{root}: {why}")
        elif own_check:
            try:
                codec.decode(cls, payload)
            except codec.DecodeError as exc:
                raise TranscodeError(str(exc)) from None
        if check_more is not None and (why := check_more(out)):
            raise TranscodeError(why)
        return _dumps(out).encode(), out.get("t_sim_s")

    return transcode

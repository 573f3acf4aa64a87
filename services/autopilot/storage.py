"""The stored lists over a restart, as PX4's dataman keeps them (a file in the SITL instance's folder):
mission, geofence and rally points as a JSON file, written atomically after every change, loaded at start.

``save(path, lists)`` / ``load(path, ap)``: ``lists`` maps a list name of ``mission_link.LISTS`` ("mission",
"geofence", "rally point list") to its items. Loading checks every item and every list as an upload does
(``mission_link.LISTS``): a list that does not pass is not loaded, and the reason is returned (the vehicle
still starts; the next change of that list writes the file again).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from services.autopilot import mission_link
from services.autopilot.core import Autopilot
from services.autopilot.params import write_json_atomic
from services.common.plan import MissionItem, PlanError, json_int, json_number

VERSION = 1
_FIELDS = tuple(f.name for f in dataclasses.fields(MissionItem))
_INTS = {f.name for f in dataclasses.fields(MissionItem) if f.type in (int, "int")}  # the others are floats


def lists_of(ap: Autopilot) -> dict[str, list[MissionItem]]:
    """The lists ``ap`` stores now, by name."""
    return {kind.name: list(kind.items(ap)) for kind in mission_link.LISTS.values()}


def save(path: str | Path, lists: dict[str, list[MissionItem]]) -> None:
    """Write the lists atomically (a crash leaves the old file or the new one)."""
    write_json_atomic(path, {"version": VERSION, **{name: [dataclasses.asdict(it) for it in items]
                                                    for name, items in lists.items()}})


def load(path: str | Path, ap: Autopilot) -> tuple[dict[str, int], list[str]]:
    """Store the file's lists into ``ap``; returns the items loaded per list, and why any list was not.
    ``ValueError`` if the file is not a storage file at all (not JSON, not an object, another version)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"storage file {path}: {exc}") from exc
    if not isinstance(data, dict) or data.get("version") != VERSION:
        raise ValueError(f"storage file {path}: not a version {VERSION} storage object")
    loaded, refused = {}, []
    for kind in mission_link.LISTS.values():
        raw = data.get(kind.name)
        if raw is None:
            continue
        why = _load_list(ap, kind, raw)
        if why:
            refused.append(f"{kind.name}: {why}")
        else:
            loaded[kind.name] = len(raw)
    return loaded, refused


def _load_list(ap: Autopilot, kind, raw) -> str:
    if not isinstance(raw, list) or len(raw) > kind.max_items:
        return f"not a list of at most {kind.max_items} items"
    items = []
    for seq, d in enumerate(raw):
        if not isinstance(d, dict) or set(d) != set(_FIELDS):
            return f"item {seq} is not a mission item with the fields {list(_FIELDS)}"
        values = {}
        for name, v in d.items():
            try:
                if v is None:  # (json_number reads null as NaN, as QGC writes it; this file never has one)
                    raise PlanError(f"{name} {v!r} is not a number")
                values[name] = json_int(v, name) if name in _INTS else json_number(v, name)
            except PlanError as exc:
                return f"item {seq}: {exc}"
            if name in _INTS and not -2**31 <= v < 2**31:
                return f"item {seq}: {name} {v!r} is not an int32"
        item = MissionItem(**values)
        try:
            bad = kind.check_item(ap, item, seq)
        except (TypeError, ValueError, OverflowError) as exc:  # a value no check expected
            return f"item {seq}: {exc}"
        if bad is not None:
            return bad[1]
        items.append(item)
    bad = kind.check_list(items) if items else None
    if bad is not None:
        return bad[1]
    kind.store(ap, items)  # (check_list is what an upload passes before the same store)
    return ""

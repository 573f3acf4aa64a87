"""The MAVLink mission protocol (pure: messages in, frames out), as PX4's mavlink_mission.

https://mavlink.io/en/services/mission.html

* Upload: MISSION_COUNT -> MISSION_REQUEST_INT(0) -> MISSION_ITEM_INT(0) -> ... -> MISSION_ACK. Each item is
  checked as it arrives (``mission.check_item``); a bad one ends the upload with its MAV_MISSION_RESULT and
  the stored mission stays as it was. A missing item is requested again every ``RETRY_US`` of sim time,
  and after ``MAX_RETRIES`` the upload is cancelled. Another MISSION_COUNT restarts the upload.
* Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT(seq).
* MISSION_CLEAR_ALL, MISSION_SET_CURRENT; MISSION_ITEM / MISSION_REQUEST (float coordinates) as well.
* Geofences (MAV_MISSION_TYPE_FENCE): uploaded, checked (``fence.check_item``, ``fence.shapes_of``),
  stored, downloaded and cleared the same way, at most ``fence.MAX_FENCE_ITEMS`` items; the autopilot
  applies them (``Autopilot.set_fence``). Rally points (MAV_MISSION_TYPE_RALLY, ``rally.check_item``)
  the same way, at most ``rally.MAX_RALLY_ITEMS``: RTL goes to the closest of home and them.
* The last item sent again after the upload ended (our MISSION_ACK was lost) is answered with the ACK
  again. Items from anyone but the uploading partner are ignored (PX4 answers them with an error); a
  MISSION_COUNT from another partner is refused with MAV_MISSION_ERROR, as PX4: the upload goes on.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Callable, Sequence

from services.autopilot import fence
from services.autopilot import mission as mis
from services.autopilot import rally
from services.autopilot.commander import State
from services.autopilot.core import Autopilot
from services.common.mavlink import MavEndpoint, mavlink


log = logging.getLogger("skylane.autopilot.mission")

RETRY_US = 1_500_000  # no item for this long (sim time): request it again
MAX_RETRIES = 5
TYPE_MISSION, TYPE_FENCE, TYPE_RALLY, TYPE_ALL = (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_FENCE,
                                                  mavlink.MAV_MISSION_TYPE_RALLY, mavlink.MAV_MISSION_TYPE_ALL)


@dataclasses.dataclass(frozen=True)
class _List:
    """One list the autopilot stores: its name, size, item check, whole-list check, and its place in the
    autopilot (``items`` reads it, ``store`` replaces it)."""

    name: str
    max_items: int
    check_item: Callable[[Autopilot, mis.MissionItem, int], "tuple[int, str] | None"]
    check_list: Callable[[list], "tuple[int, str] | None"]
    items: Callable[[Autopilot], Sequence]
    store: Callable[[Autopilot, list], None]


LISTS = {
    TYPE_MISSION: _List("mission", mis.MAX_ITEMS, lambda ap, it, seq: mis.check_item(it, seq, ap.p.GF_MAX_ALT_M),
                        mis.check_mission, lambda ap: ap.mission.items, Autopilot.set_mission),
    TYPE_FENCE: _List("geofence", fence.MAX_FENCE_ITEMS, lambda ap, it, seq: fence.check_item(it, seq),
                      lambda items: fence.shapes_of(items)[1], lambda ap: ap.fence_items, Autopilot.set_fence),
    TYPE_RALLY: _List("rally point list", rally.MAX_RALLY_ITEMS,
                      lambda ap, it, seq: rally.check_item(it, seq, ap.p.GF_MAX_ALT_M), lambda items: None,
                      lambda ap: ap.rally_items, Autopilot.set_rally),
}


def _what(mission_type: int) -> str:
    kind = LISTS.get(mission_type)
    return kind.name if kind is not None else f"mission type {mission_type}"
MODE_IN_MISSION, MODE_SUSPENDED = 1, 2  # MISSION_CURRENT.mission_mode (0 unknown; the field's own definition)


class _Upload:
    def __init__(self, partner: tuple[int, int], count: int, mission_type: int, now_us: int):
        self.partner = partner
        self.count = count
        self.mission_type = mission_type
        self.items: list[mis.MissionItem] = []
        self.int_items = True  # ask with MISSION_REQUEST_INT (False once the partner sent MISSION_ITEM)
        self.current = 0  # the item flagged current (0 unless one is)
        self.requested_us = now_us
        self.retries = 0


def _float_position_error(m) -> tuple[int, str] | None:
    """Why a MISSION_ITEM's float latitude/longitude cannot be stored: one NaN without the other, an infinite
    value, or degrees out of range; None if both are NaN (not given) or both are degrees."""
    x, y = m.x, m.y
    if (x != x) != (y != y):
        return mavlink.MAV_MISSION_INVALID_PARAM5_X, f"latitude {x} and longitude {y}: given one without the other"
    if x != x:
        return None
    if not (math.isfinite(x) and abs(x) <= 90.0):
        return mavlink.MAV_MISSION_INVALID_PARAM5_X, f"latitude {x} is not in degrees"
    if not (math.isfinite(y) and abs(y) <= 180.0):
        return mavlink.MAV_MISSION_INVALID_PARAM6_Y, f"longitude {y} is not in degrees"
    return None


class MissionLink:
    def __init__(self, autopilot: Autopilot, ep: MavEndpoint):
        self.ap = autopilot
        self.ep = ep
        self.upload: _Upload | None = None
        self._done: tuple | None = None  # (partner, count, type) of the last upload stored: its ACK may be lost
        self.counts = {"uploads": 0, "uploads_failed": 0, "items_sent": 0}

    # -- helpers -------------------------------------------------------------------------------------
    def _ack(self, partner: tuple[int, int], result: int, mission_type: int, out: list, why: str = "") -> None:
        if why:
            out.append(self.ep.statustext(why))
        out.append(self.ep.pack(mavlink.MAVLink_mission_ack_message(partner[0], partner[1], result, mission_type)))

    def _fail(self, partner: tuple[int, int], result: int, mission_type: int, out: list, why: str) -> None:
        """The upload (if any) ends unstored: counted, logged, acknowledged with ``result`` and the reason."""
        self.upload = None
        self._done = None  # a resent last item is not answered ACCEPTED for an earlier upload
        self.counts["uploads_failed"] += 1
        log.info("%s upload failed: %s", _what(mission_type), why)
        self._ack(partner, result, mission_type, out, why)

    def _request(self, out: list) -> None:
        u = self.upload
        seq = len(u.items)
        make = mavlink.MAVLink_mission_request_int_message if u.int_items else mavlink.MAVLink_mission_request_message
        out.append(self.ep.pack(make(u.partner[0], u.partner[1], seq, u.mission_type)))
        u.requested_us = self.ap.now_us

    @staticmethod
    def _partner(m) -> tuple[int, int]:
        return (m.get_srcSystem(), m.get_srcComponent())

    # -- upload --------------------------------------------------------------------------------------
    def on_count(self, m, out: list) -> None:
        mtype = getattr(m, "mission_type", TYPE_MISSION)
        partner = self._partner(m)
        self._done = None  # a new transfer: the last one's lost ACK is no longer asked for
        if mtype not in LISTS:
            if m.count == 0:
                self._ack(partner, mavlink.MAV_MISSION_ACCEPTED, mtype, out)
            else:
                self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, mtype, out, f"mission type {mtype} not supported")
            return
        if self.upload is not None and partner != self.upload.partner:
            # another ground station's upload is going on: it goes on, this one is refused (as PX4)
            self._ack(partner, mavlink.MAV_MISSION_ERROR, mtype, out,
                      f"{_what(self.upload.mission_type)} upload of another ground station in progress")
            return
        if self.upload is not None and self.upload.mission_type != mtype:
            # one transfer at a time: the running upload of the other list goes on (PX4 answers busy too)
            self._ack(partner, mavlink.MAV_MISSION_ERROR, mtype, out,
                      f"{_what(self.upload.mission_type)} upload in progress: {_what(mtype)} refused")
            return
        if self.upload is not None:
            log.info("%s upload restarted by a new MISSION_COUNT", _what(mtype))
        self.upload = None
        if m.count > LISTS[mtype].max_items:
            self._fail(partner, mavlink.MAV_MISSION_NO_SPACE, mtype, out,
                       f"{_what(mtype)} of {m.count} items: at most {LISTS[mtype].max_items}")
            return
        if m.count == 0:
            LISTS[mtype].store(self.ap, [])
            self.counts["uploads"] += 1
            self._ack(partner, mavlink.MAV_MISSION_ACCEPTED, mtype, out)
            return
        self.upload = _Upload(partner, m.count, mtype, self.ap.now_us)
        self._request(out)

    def on_item(self, m, out: list) -> None:
        """MISSION_ITEM_INT, or MISSION_ITEM (float degrees)."""
        is_int = m.get_type() == "MISSION_ITEM_INT"
        u = self.upload
        partner = self._partner(m)
        mtype = getattr(m, "mission_type", TYPE_MISSION)
        if u is None and self._done == (partner, m.seq + 1, mtype):
            # the last item again: our ACK was lost, say it again (as PX4)
            self._ack(partner, mavlink.MAV_MISSION_ACCEPTED, mtype, out)
            return
        if u is None or partner != u.partner or mtype != u.mission_type:
            return  # no upload of this partner going on: ignored
        seq = len(u.items)
        if m.seq != seq:
            if m.seq < seq:
                return  # a duplicate of an item already stored
            self._request(out)  # one was lost: ask for it again
            return
        u.int_items = is_int
        if not is_int:  # MISSION_ITEM: degrees as floats; NaN for both is "not given" (as 0 in MISSION_ITEM_INT)
            bad = _float_position_error(m)
            if bad is not None:
                self._fail(u.partner, bad[0], u.mission_type, out, f"item {seq}: {bad[1]}")
                return
            if m.x != m.x:
                m.x = m.y = 0.0
        item = dataclasses.replace(mis.MissionItem.from_message(m), current=0)  # the flag is kept in u.current
        kind = LISTS[u.mission_type]
        bad = kind.check_item(self.ap, item, seq)
        if bad is not None:
            self._fail(u.partner, bad[0], u.mission_type, out, bad[1])
            return
        u.items.append(item)
        if m.current == 1 and u.mission_type == TYPE_MISSION:
            u.current = seq
        u.retries = 0
        if len(u.items) < u.count:
            self._request(out)
            return
        bad = kind.check_list(u.items)
        if bad is not None:
            self._fail(u.partner, bad[0], u.mission_type, out, bad[1])
            return
        self.upload = None
        self._done = (u.partner, u.count, u.mission_type)
        kind.store(self.ap, u.items)
        if u.current:  # an item flagged current: the mission starts there
            self.ap.set_mission_current(u.current)
        self.counts["uploads"] += 1
        log.info("%s of %d items stored", _what(u.mission_type), len(u.items))
        self._ack(u.partner, mavlink.MAV_MISSION_ACCEPTED, u.mission_type, out)  # MISSION_CURRENT: drain()

    def _items(self, mtype: int) -> Sequence:
        kind = LISTS.get(mtype)
        return kind.items(self.ap) if kind is not None else ()

    def on_ack(self, m, out: list) -> None:
        """A MISSION_ACK from the partner during an upload: UNSUPPORTED to MISSION_REQUEST_INT means a
        ground station without MISSION_ITEM_INT (ask with MISSION_REQUEST); another error cancels it. An ACK
        of another list's type, or ACCEPTED (the end of a download going on at the same time), is no part of it.
        Outside an upload it ends a download: nothing to do."""
        u = self.upload
        if u is None or self._partner(m) != u.partner:
            return
        if getattr(m, "mission_type", TYPE_MISSION) != u.mission_type or m.type == mavlink.MAV_MISSION_ACCEPTED:
            return  # the end of a download (of another list), not about this upload (PX4 ignores it too)
        if m.type == mavlink.MAV_MISSION_UNSUPPORTED and u.int_items:
            u.int_items = False
            self._request(out)
            return
        log.info("%s upload cancelled by the ground station (MISSION_ACK %d)", _what(u.mission_type), m.type)
        self.upload = None
        self.counts["uploads_failed"] += 1

    def cancel(self, why: str) -> list[bytes]:
        """End an upload in progress (the simulation restarted): MISSION_ACK OPERATION_CANCELLED."""
        u, out = self.upload, []
        if u is not None:
            self._fail(u.partner, mavlink.MAV_MISSION_OPERATION_CANCELLED, u.mission_type, out, why)
        return out

    def tick(self, now_us: int) -> list[bytes]:
        """Re-request a missing upload item (sim time); cancel the upload after MAX_RETRIES."""
        u = self.upload
        out: list[bytes] = []
        if u is None or now_us - u.requested_us < RETRY_US:
            return out
        if u.retries >= MAX_RETRIES:
            self._fail(u.partner, mavlink.MAV_MISSION_OPERATION_CANCELLED, u.mission_type, out,
                       f"{_what(u.mission_type)} upload timed out at item {len(u.items)}")
            return out
        u.retries += 1
        self._request(out)
        return out

    # -- download and the rest -----------------------------------------------------------------------
    def on_request_list(self, m, out: list) -> None:
        mtype = getattr(m, "mission_type", TYPE_MISSION)
        n = len(self._items(mtype))
        p = self._partner(m)
        out.append(self.ep.pack(mavlink.MAVLink_mission_count_message(p[0], p[1], n, mtype)))

    def on_request(self, m, out: list) -> None:
        """MISSION_REQUEST_INT, or MISSION_REQUEST (answered in float degrees)."""
        mtype = getattr(m, "mission_type", TYPE_MISSION)
        items = self._items(mtype)
        p = self._partner(m)
        if not 0 <= m.seq < len(items):
            self._ack(p, mavlink.MAV_MISSION_INVALID_SEQUENCE, mtype, out)
            return
        it = items[m.seq]
        self.counts["items_sent"] += 1
        current = int(mtype == TYPE_MISSION and m.seq == self.ap.mission.current)
        out.append(self.ep.pack(it.to_message(p[0], p[1], current, mtype,
                                              as_int=m.get_type() == "MISSION_REQUEST_INT")))

    def on_clear_all(self, m, out: list) -> None:
        mtype = getattr(m, "mission_type", TYPE_MISSION)
        partner = self._partner(m)
        if mtype not in LISTS and mtype != TYPE_ALL:
            self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, mtype, out, f"mission type {mtype} not supported")
            return
        if self.upload is not None and partner != self.upload.partner:
            # another ground station's upload is going on: not ended under it (PX4 ignores the clear, busy)
            self._ack(partner, mavlink.MAV_MISSION_ERROR, mtype, out,
                      f"{_what(self.upload.mission_type)} upload of another ground station in progress: clear refused")
            return
        if self.upload is not None and mtype not in (self.upload.mission_type, TYPE_ALL):
            self._ack(partner, mavlink.MAV_MISSION_ERROR, mtype, out,
                      f"{_what(self.upload.mission_type)} upload in progress: clearing the {_what(mtype)} refused")
            return
        if self.upload is not None:  # clearing the list being uploaded ends that upload
            self.upload = None
        if self._done is not None and mtype in (self._done[2], TYPE_ALL):
            self._done = None
        for t, kind in LISTS.items():
            if mtype in (t, TYPE_ALL):
                kind.store(self.ap, [])
        self._ack(partner, mavlink.MAV_MISSION_ACCEPTED, mtype, out)

    def on_set_current(self, m, out: list) -> None:
        res, why = self.ap.set_mission_current(m.seq)
        if why:  # unchanged: say so, with the current item (a change is reported by drain())
            out.append(self.ep.statustext(why))
            out.append(self.ep.pack(self.current_msg()))

    def current_msg(self):
        m = self.ap.mission
        in_mission = self.ap.cmd.state is State.MISSION
        if not m.items:
            state = mavlink.MISSION_STATE_NO_MISSION
        elif m.complete:
            state = mavlink.MISSION_STATE_COMPLETE
        elif in_mission:
            state = mavlink.MISSION_STATE_ACTIVE
        elif m.started:
            state = mavlink.MISSION_STATE_PAUSED
        else:
            state = mavlink.MISSION_STATE_NOT_STARTED
        mode = MODE_IN_MISSION if in_mission else MODE_SUSPENDED if state == mavlink.MISSION_STATE_PAUSED else 0
        seq = min(m.current, max(0, len(m.items) - 1))
        return mavlink.MAVLink_mission_current_message(seq, len(m.items) if m.items else 0xFFFF, state, mode)

    def drain(self) -> list[bytes]:
        """MISSION_ITEM_REACHED for every item reached since the last call, then MISSION_CURRENT if it changed."""
        m = self.ap.mission
        out = []
        while m.reached:
            out.append(self.ep.pack(mavlink.MAVLink_mission_item_reached_message(m.reached.pop(0))))
        if m.changed:
            m.changed = False
            out.append(self.ep.pack(self.current_msg()))
        return out

"""MAVLink 2 framing at C speed: split concatenated frames and check each CRC-16/MCRF4XX.

pymavlink computes its CRC byte by byte in pure Python. Here the CRC runs in C (``binascii.crc_hqx`` on
bit-reversed bytes: the reflected CRC equals the bit-reversed non-reflected one over bit-reversed input).
Shared by the autopilot's hot path (services.autopilot.fastmav, which re-exports these names) and the
recorder's check of MAVLink channels.
"""

from __future__ import annotations

import binascii
import struct
from array import array

from services.common.mavlink import mavlink

STX2 = 0xFD
_HDR = struct.Struct("<BBBBBBBHB")  # stx len incompat compat seq sys comp msgid(lo16) msgid(hi8)
_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _rev16(v: int) -> int:
    return (_REV8[v & 0xFF] << 8) | _REV8[v >> 8]


_REV16 = array("H", map(_rev16, range(1 << 16)))  # 128 KiB: one index instead of a call per frame
_REV8_1 = [bytes((_REV8[i],)) for i in range(256)]  # a CRC_EXTRA byte, already bit-reversed
crc_hqx = binascii.crc_hqx


def crc_mcrf4xx(data: bytes, crc_extra: int) -> int:
    """MAVLink's X.25 CRC of ``data`` followed by the message's CRC_EXTRA byte (C speed)."""
    return _REV16[crc_hqx(data.translate(_REV8) + _REV8_1[crc_extra], 0xFFFF)]



_CRC_EXTRA = {mid: cls.crc_extra for mid, cls in mavlink.mavlink_map.items()}


class FrameError(ValueError):
    """A payload that is not a sequence of valid MAVLink 2 frames; ``str`` is the reason."""


def split_frames(data: bytes) -> list[tuple[int, int, int, bytes, bytes]]:
    """Split concatenated MAVLink 2 frames: [(msgid, sysid, compid, payload padded to full length, raw frame)].

    Raises ``FrameError`` on garbage, a truncated frame, an unknown message id or a bad CRC.
    """
    out = []
    i, n = 0, len(data)
    while i < n:
        if data[i] != STX2:
            raise FrameError(f"byte {i}: 0x{data[i]:02x} is not a MAVLink 2 start marker")
        if n - i < 12:
            raise FrameError(f"byte {i}: truncated header")
        _stx, plen, incompat, _compat, _seq, sysid, compid, lo, hi = _HDR.unpack_from(data, i)
        msgid = lo | (hi << 16)
        end = i + 10 + plen + 2 + (13 if incompat & 1 else 0)
        if end > n:
            raise FrameError(f"byte {i}: frame of msgid {msgid} truncated ({n - i} of {end - i} bytes)")
        extra = _CRC_EXTRA.get(msgid)
        if extra is None:
            raise FrameError(f"byte {i}: unknown msgid {msgid}")
        crc = data[i + 10 + plen] | (data[i + 11 + plen] << 8)
        if crc_mcrf4xx(data[i + 1:i + 10 + plen], extra) != crc:
            raise FrameError(f"byte {i}: bad CRC for msgid {msgid}")
        payload = data[i + 10:i + 10 + plen]
        out.append((msgid, sysid, compid, payload, data[i:end]))
        i = end
    return out


_CRC_EXTRA_REV = {mid: _REV8_1[extra] for mid, extra in _CRC_EXTRA.items()}


def split_payloads(data: bytes) -> list[tuple[int, bytes]]:
    """``split_frames`` for the sim payload hot path: [(msgid, payload)] only, the same checks (the same
    ``FrameError`` on garbage, truncation, unknown message id or bad CRC)."""
    n = len(data)
    if n >= 12 and data[0] == STX2:  # the common case: one frame
        plen = data[1]
        end = 12 + plen + (13 if data[2] & 1 else 0)
        if end == n:
            msgid = data[7] | (data[8] << 8) | (data[9] << 16)
            extra = _CRC_EXTRA_REV.get(msgid)
            if extra is not None and _REV16[crc_hqx(data[1:10 + plen].translate(_REV8) + extra, 0xFFFF)] == (
                    data[10 + plen] | (data[11 + plen] << 8)):
                return [(msgid, data[10:10 + plen])]
    return [(f[0], f[3]) for f in split_frames(data)]  # several frames, or an error to report

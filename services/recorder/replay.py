"""``skylane replay FILE``: publish an MCAP recording back onto Zenoh.

Same keys (or remapped with ``--run``), relative timing preserved at ``--speed`` (1.0 real
time, N times faster, ``max`` as fast as possible); prints a summary of what it published.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import zenoh

from services.common import keys, runtime
from services.common.zenoh_settings import SettingsError, ZenohSettings
from services.recorder.replay_core import ReplayStats, Transcoder, due_offset_s, iter_replay, parse_speed

log = logging.getLogger("skylane.replay")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="skylane replay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", type=Path, help="MCAP file written by skylane recorder")
    p.add_argument("--speed", default="1.0", help="1.0 = real time, N = N times faster, max = no pacing")
    p.add_argument("--run", default=None, help="publish under this run id instead of the recorded one")
    p.add_argument("--log-level", default="INFO")
    ZenohSettings.add_arguments(p)
    return p


def replay(session: zenoh.Session, path: Path, speed: float, transcoder: Transcoder,
           stop, clock=time.monotonic) -> ReplayStats:
    """Publish every message of ``path``; returns what was published."""
    stats = ReplayStats()
    publishers: dict[str, zenoh.Publisher] = {}
    start = None
    try:
        with open(path, "rb") as f:
            for item in iter_replay(f, transcoder, stats):
                if stop.is_set():
                    break
                if start is None:
                    start = clock()
                delay = start + due_offset_s(item.log_time_ns, stats.first_log_ns, speed) - clock()
                if delay > 0 and stop.wait(delay):
                    break
                pub = publishers.get(item.key)
                if pub is None:
                    pub = publishers[item.key] = session.declare_publisher(
                        item.key, congestion_control=zenoh.CongestionControl.BLOCK)
                pub.put(item.payload)
                stats.count(item)
    finally:
        for pub in publishers.values():
            pub.undeclare()
    return stats


def summary(stats: ReplayStats, wall_s: float) -> str:
    rec_s = ((stats.last_log_ns or 0) - (stats.first_log_ns or 0)) / 1e9
    lines = [f"{'key':<60} {'messages':>9} {'bytes':>11}"]
    for key in sorted(stats.published):
        lines.append(f"{key:<60} {stats.published[key]:>9} {stats.bytes_out[key]:>11}")
    lines.append(f"{'total':<60} {stats.total:>9} {sum(stats.bytes_out.values()):>11}")
    for reason, n in sorted(stats.skipped.items()):
        lines.append(f"skipped {n} ({reason})")
    lines.extend(stats.notes)
    if stats.truncated:
        lines.append(f"stopped early, file damaged: {stats.truncated}")
    lines.append(f"recording span {rec_s:.3f} s, replayed in {wall_s:.3f} s")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    runtime.setup_logging(args.log_level)
    try:
        speed = parse_speed(args.speed)
        transcoder = Transcoder(args.run)
        zsettings = ZenohSettings.from_args(args)
    except (ValueError, keys.KeyError_, SettingsError) as exc:
        log.error("bad configuration: %s", exc)
        return 2
    if not args.file.is_file():
        log.error("file: %s does not exist", args.file)
        return 2
    stop = runtime.shutdown_event()
    t0 = time.monotonic()
    with runtime.session_scope(zsettings) as session, runtime.liveliness(session, "replay"):
        try:
            stats = replay(session, args.file, speed, transcoder, stop)
        except Exception as exc:  # mcap raises its own error types for a corrupt file
            log.error("cannot replay %s: %s: %s", args.file, type(exc).__name__, exc)
            return 1
    sys.stdout.write(summary(stats, time.monotonic() - t0) + "\n")
    sys.stdout.flush()
    return 0

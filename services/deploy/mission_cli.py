"""``skylane mission``: upload, download, start or clear a vehicle's mission over Zenoh, from any machine
that reaches the hub (no UDP port needed), with the MAVLink mission protocol the autopilot speaks.

    skylane mission upload PLAN --uav 0 [--start]      # a QGroundControl .plan or a QGC WPL 110 file
    skylane mission download --uav 0 [--type mission|fence|rally] [--out FILE]   # as QGC WPL 110 text
    skylane mission start --uav 0 [--first N]          # MAV_CMD_MISSION_START: AUTO.MISSION, arms
    skylane mission clear --uav 0 [--type mission|fence|rally|all]

A .plan's geofence and rally points are uploaded after its mission, in QGroundControl's order (mission,
fence, rally points; an empty section clears the vehicle's list, a missing one leaves it as it is), and
the upload stops at the first list the vehicle refuses, saying which lists it already replaced. A WPL
file holds a mission only.

Exit status: 0 done, 1 refused or unanswered by the vehicle, 2 bad arguments or a bad mission file.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

from services.common import keys, plan, runtime
from services.common.mavclient import ZenohMavClient
from services.common.mavlink import mavlink
from services.common.zenoh_settings import SettingsError, ZenohSettings

log = logging.getLogger("skylane.mission")
TYPES = {"mission": mavlink.MAV_MISSION_TYPE_MISSION, "fence": mavlink.MAV_MISSION_TYPE_FENCE,
         "rally": mavlink.MAV_MISSION_TYPE_RALLY, "all": mavlink.MAV_MISSION_TYPE_ALL}


def _upload(client: ZenohMavClient, items, mission_type: int, what: str) -> bool:
    result, why = client.upload_mission(items, mission_type)
    if result < 0:
        print(f"{what} upload failed: {why}", file=sys.stderr)
        return False
    if result != mavlink.MAV_MISSION_ACCEPTED:
        entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
        name = entry.name if entry is not None else str(result)
        print(f"{what} upload refused: {name}{': ' + why if why else ''}", file=sys.stderr)
        return False
    return True


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="skylane mission", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", choices=("upload", "download", "start", "clear"))
    p.add_argument("plan", nargs="?", help="mission file (upload): a QGroundControl .plan or QGC WPL 110")
    p.add_argument("--uav", type=int, required=True, help="vehicle id (MAVLink system id is id + 1)")
    p.add_argument("--run", default=keys.DEFAULT_RUN, help=f"run id (default {keys.DEFAULT_RUN})")
    p.add_argument("--start", action="store_true", help="upload: then start the mission (and arm)")
    p.add_argument("--first", type=int, default=-1, help="start (and upload --start): first item (-1: the current one)")
    p.add_argument("--wait-s", type=float, default=30.0,
                   help="start: keep asking this long while the vehicle is not ready to arm (default 30)")
    p.add_argument("--out", help="download: write the WPL text here instead of stdout")
    p.add_argument("--type", default="mission", choices=tuple(TYPES),
                   help="download, clear: which list (default mission; all: clear every list)")
    ZenohSettings.add_arguments(p)
    p.add_argument("--log-level", default="WARNING")
    return p


def _start(client: ZenohMavClient, first: int, wait_s: float) -> int:
    """MISSION_START, again while TEMPORARILY_REJECTED (arming waits for the estimator) for up to ``wait_s``."""
    ack, why = client.command_until_accepted(wait_s, mavlink.MAV_CMD_MISSION_START, float(first))
    if ack is None:
        print("mission start: no answer from the vehicle", file=sys.stderr)
        return 1
    if ack.result != mavlink.MAV_RESULT_ACCEPTED:
        print(f"mission start refused (MAV_RESULT {ack.result})" + (f": {why}" if why else ""), file=sys.stderr)
        return 1
    print("mission started")
    return 0


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    runtime.setup_logging(args.log_level)
    doc = None
    try:
        zsettings = ZenohSettings.from_args(args)
        keys.uav_key(args.run, args.uav, "mavlink_in")  # a bad run id or vehicle id fails here
        if args.action == "upload":
            if not args.plan:
                parser.error("upload needs a mission file")
            doc = plan.load_plan(args.plan)
        if args.action == "download" and args.type == "all":
            parser.error("download takes one list: --type mission, fence or rally")
        if args.action in ("upload", "start") and args.type != "mission":
            parser.error(f"--type is for download and clear, not {args.action}")
        if not 0.0 <= args.wait_s < math.inf:  # NaN: the retry loop's deadline never passes
            parser.error(f"--wait-s: {args.wait_s} is not a number of seconds >= 0")
        if args.action == "download" and args.out:
            out = Path(args.out)
            if out.is_dir() or not out.parent.is_dir():
                raise OSError(f"--out {args.out}: not a file in an existing directory")
    except (SettingsError, keys.KeyError_, plan.PlanError, OSError) as exc:
        print(f"skylane mission: {exc}", file=sys.stderr)
        return 2
    with runtime.session_scope(zsettings) as session:
        client = ZenohMavClient(session, args.run, args.uav)
        try:
            if args.action == "upload":
                lists = [("mission", "mission", doc.mission, f"mission of {len(doc.mission)} items"),
                         ("fence", "geofence", doc.fence, f"geofence of {len(doc.fence or ())} items"),
                         ("rally", "rally point", doc.rally, f"{len(doc.rally or ())} rally points")]
                done: list[str] = []
                for kind, name, items, summary in lists:
                    if items is None:  # the file has no such section: the vehicle's list stays
                        continue
                    if not _upload(client, items, TYPES[kind], name):
                        if done:
                            print(f"the vehicle's {', '.join(done)} already replaced", file=sys.stderr)
                        return 1
                    print(f"{summary} uploaded to vehicle {args.uav}")
                    done.append(name)
                return _start(client, args.first, args.wait_s) if args.start else 0
            if args.action == "download":
                got = client.download_mission(TYPES[args.type])
                if got is None:
                    print(f"{args.type} download: no answer from the vehicle", file=sys.stderr)
                    return 1
                text = plan.to_wpl(got)
                if args.out:
                    try:
                        with open(args.out, "w") as f:
                            f.write(text)
                    except OSError as exc:
                        print(f"skylane mission: --out {args.out}: {exc}", file=sys.stderr)
                        return 2
                else:
                    sys.stdout.write(text)
                return 0
            if args.action == "start":
                return _start(client, args.first, args.wait_s)
            if not client.clear_mission(TYPES[args.type]):
                print(f"{args.type} clear: not acknowledged", file=sys.stderr)
                return 1
            print(f"{args.type} cleared")
            return 0
        finally:
            client.close()

"""``skylane autopilot``: one vehicle's PX4-like autopilot process (see ``services.autopilot.adapter``)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from services.autopilot import storage
from services.autopilot.adapter import HEARTBEAT_FALLBACK_S, AutopilotAdapter, AutopilotSettings
from services.autopilot.params import Params, load_file
from services.common import keys, runtime
from services.common.zenoh_settings import SettingsError, ZenohSettings

log = logging.getLogger("skylane.autopilot")
HOUSEKEEPING_PERIOD_S = HEARTBEAT_FALLBACK_S  # adapter.housekeeping: one call per period


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="skylane autopilot", description=__doc__)
    p.add_argument("--id", type=int, required=True, help="vehicle id (MAVLink system id is id + 1)")
    p.add_argument("--run", default=keys.DEFAULT_RUN, help="run id until the control plane announces one")
    p.add_argument("--udp", action=argparse.BooleanOptionalAction, default=True,
                   help="MAVLink over UDP as PX4 SITL (default on)")
    p.add_argument("--udp-offboard-port", type=int, help="send telemetry here (default 14540 + id)")
    p.add_argument("--udp-local-port", type=int, help="bind this port for commands (default 14580 + id)")
    p.add_argument("--udp-gcs-port", type=int, default=14550, help="GCS telemetry port (default 14550; 0 = off)")
    p.add_argument("--geofence-xy-m", type=float, default=100.0, help="geofence |x|,|y| limit in the world frame")
    p.add_argument("--ceiling-m", type=float, default=120.0, help="geofence altitude ceiling above the ground")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override a parameter (see services/autopilot/params.py), repeatable")
    p.add_argument("--params-file", metavar="PATH",
                   help="keep parameters set over MAVLink here (JSON), loaded at start, as PX4 SITL's "
                        "parameters.bson; --param values override it")
    p.add_argument("--storage-file", metavar="PATH",
                   help="keep the mission, geofence and rally points here (JSON), loaded at start, as PX4's "
                        "dataman file")
    p.add_argument("--trace-setpoints", action="store_true",
                   help="put the monotonic-clock time of every applied offboard setpoint on "
                        "uav/<id>/trace/setpoint (skylane bench latency: one-way send -> applied)")
    ZenohSettings.add_arguments(p)
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    runtime.setup_logging(args.log_level)
    try:
        zsettings = ZenohSettings.from_args(args)
        settings = AutopilotSettings(
            vehicle_id=args.id, run=args.run, udp=args.udp, udp_offboard_port=args.udp_offboard_port,
            udp_local_port=args.udp_local_port, udp_gcs_port=args.udp_gcs_port or None,
            geofence_xy_m=args.geofence_xy_m, ceiling_m=args.ceiling_m, params_file=args.params_file,
            storage_file=args.storage_file, trace_setpoints=args.trace_setpoints)
        params = Params()
        kept: dict[str, float] = {}
        if args.params_file and Path(args.params_file).exists():
            kept, unknown = load_file(args.params_file, params)
            for name in unknown:
                log.warning("parameters file %s: unknown parameter %r skipped", args.params_file, name)
            log.info("parameters from %s: %s", args.params_file, kept)
        for item in args.param:
            name, _, value = item.partition("=")
            params.set(name.strip(), float(value))
    except (SettingsError, ValueError, keys.KeyError_) as exc:
        log.error("bad settings: %s", exc)
        return 2
    stop = runtime.shutdown_event()
    with runtime.session_scope(zsettings) as session:
        adapter = AutopilotAdapter(session, settings, params, kept)
        if args.storage_file and Path(args.storage_file).exists():
            try:
                loaded, refused = storage.load(args.storage_file, adapter.ap)
            except ValueError as exc:  # the vehicle starts without them; the next change writes the file anew
                log.error("%s; starting without stored lists", exc)
            else:
                adapter.stored_loaded()
                log.info("stored lists from %s: %s", args.storage_file, loaded)
                for why in refused:
                    log.error("storage file %s: %s not loaded", args.storage_file, why)
        try:
            adapter.start()
            while not stop.wait(HOUSEKEEPING_PERIOD_S):
                adapter.housekeeping()
        except OSError as exc:  # e.g. the UDP port is taken by another instance
            log.error("autopilot %d cannot run: %s", settings.vehicle_id, exc)
            return 1
        finally:
            adapter.close()
    return 0

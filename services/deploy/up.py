"""`skylane up`: start the hub, physics, N autopilots (one process each) and the operations
services, wait until every one is live, supervise them, and stop them all on Ctrl-C or SIGTERM
(also while they are starting).

Until the control plane starts a run, the stack simulates the default run: the default world,
the vehicles on the ground at their start positions, real-time clock, so any MAVLink client can
arm and fly them (vehicle i: UDP offboard port 14540+i, GCS traffic to 14550, as PX4 SITL).
"""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import sys
from pathlib import Path

from services.common import runtime
from services.deploy.config import SERVICES, ConfigError, LaunchConfig
from services.deploy.launcher import LaunchCancelled, LaunchError, Launcher, ensure_world, plan, write_zenoh_file

log = logging.getLogger("skylane.up")


TOKEN_ENV = "SKYLANE_API_TOKEN"


def ensure_api_token(work_dir: Path) -> None:
    """The control plane's bearer token: SKYLANE_API_TOKEN if set, else a new one written to
    work_dir/api-token (mode 0600) and exported to the children."""
    if os.environ.get(TOKEN_ENV):
        return
    path = work_dir / "api-token"
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(24)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    os.environ[TOKEN_ENV] = token
    log.info("no %s set: generated one in %s", TOKEN_ENV, path)


def build_config(args: argparse.Namespace) -> LaunchConfig:
    data = LaunchConfig.from_file(args.config).to_dict() if args.config else {}
    for name in ("drones", "clock", "world", "run", "seed", "work_dir", "log_level", "control_port",
                 "realtime_batch"):
        v = getattr(args, name, None)
        if v is not None:
            data[name] = v
    if args.no_udp:
        data["udp"] = False
    if args.only:
        data["services"] = args.only
    if args.without:
        data["services"] = [s for s in data.get("services", list(SERVICES)) if s not in args.without]
    return LaunchConfig.from_dict(data)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="skylane up", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", help="launch config JSON (see deploy/*.json)")
    p.add_argument("--drones", type=int)
    p.add_argument("--clock", choices=["realtime", "lockstep"])
    p.add_argument("--world", metavar="SDF")
    p.add_argument("--realtime-batch", dest="realtime_batch", type=int, metavar="K",
                   help="real time: physics sends each vehicle's sensor frames every K steps (default 1)")
    p.add_argument("--run")
    p.add_argument("--seed", type=int)
    p.add_argument("--work-dir", dest="work_dir", help="logs, generated world, recordings (default runs/)")
    p.add_argument("--control-port", dest="control_port", type=int)
    p.add_argument("--no-udp", action="store_true", help="no PX4-style UDP MAVLink ports")
    p.add_argument("--only", nargs="+", choices=SERVICES, help="start only these services (and the hub)")
    p.add_argument("--without", nargs="+", choices=SERVICES, help="do not start these services")
    p.add_argument("--log-level", dest="log_level")
    args = p.parse_args(argv)
    try:
        cfg = build_config(args)  # first: a bad --log-level is a ConfigError, not a logging traceback
        runtime.setup_logging(args.log_level)
        world = ensure_world(cfg) if "physics" in cfg.services else (cfg.world or "")
        if "control" in cfg.services:
            ensure_api_token(Path(cfg.work_dir))
        zenoh_file = write_zenoh_file(cfg)
    except (ConfigError, LaunchError) as exc:
        print(f"skylane up: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # work_dir cannot be created or written (world, api-token, zenoh settings)
        print(f"skylane up: cannot write the work directory: {exc}", file=sys.stderr)
        return 2
    log_dir = Path(cfg.work_dir) / "logs"
    stop = runtime.shutdown_event()
    launcher = Launcher(cfg, plan(cfg, world, zenoh_file=zenoh_file), log_dir, cancel=stop)
    try:
        launcher.start()
    except LaunchCancelled as exc:  # SIGINT/SIGTERM while starting: start() stopped what it had started
        log.info("%s; everything stopped", exc)
        return 0
    except LaunchError as exc:
        log.error("%s", exc)
        return 1
    names = ", ".join(launcher.children)
    log.info("stack up (%s); logs in %s; Ctrl-C stops everything", names, log_dir)
    if "control" in cfg.services:
        log.info("control plane: http://%s:%d/docs", cfg.control_host, cfg.control_port)
    try:
        launcher.supervise(stop)
    finally:
        launcher.stop()
    if launcher.failed:  # a service died while the stack was up: a process manager should know
        log.error("services that died: %s", ", ".join(f"{n} (exit {c})" for n, c in launcher.failed.items()))
        return 1
    return 0

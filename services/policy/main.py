"""``skylane policy``: the offboard controller that flies every drone of a run over MAVLink 2.

With ``--scenario`` it flies run ``--run`` at once; it also follows run announcements (a new run
id is flown from its announced scenario, "stopped" stops sending). ``--exit-when-done`` exits once
every drone is done, failed or aborted and none of the failed/aborted ones is still in the air
(leaving drops the GCS heartbeat, and the autopilot answers a data-link loss by returning to launch):
exit code 0 when every drone succeeded, 1 otherwise.
Bad arguments or an unflyable scenario exit with code 2 and the field at fault.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass

from services.common import keys, runtime
from services.common.scenario import Scenario, ScenarioError, load_scenario
from services.common.zenoh_settings import SettingsError, ZenohSettings
from services.policy.fleet import ControllerError, build_controller
from services.policy.service import PolicyService, ServiceOptions

log = logging.getLogger("skylane.policy")


@dataclass
class PolicySettings:
    """run: run id flown from the start (with scenario). scenario: what to fly (None: wait for an announcement).
    exit_when_done: exit once every drone finished. options: adapter options."""

    run: str
    scenario: Scenario | None
    exit_when_done: bool
    options: ServiceOptions

    def __post_init__(self) -> None:
        try:
            keys.check_chunk(self.run, "run")
        except keys.KeyError_ as exc:
            raise ValueError(f"--run: {exc}") from None
        if not 0.05 <= self.options.progress_period_s <= 60:
            raise ValueError(f"--progress-period-s: {self.options.progress_period_s} must be in [0.05, 60]")
        if self.scenario is None and not self.options.follow_announce:
            raise ValueError("--scenario: required with --no-follow-announce (nothing to fly otherwise)")
        if self.scenario is not None:
            build_controller(self.scenario)  # ControllerError names the field


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="skylane policy", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default=None, help="built-in scenario name or YAML/JSON file to fly at once")
    p.add_argument("--run", default=keys.DEFAULT_RUN, help=f"run id (default {keys.DEFAULT_RUN})")
    p.add_argument("--exit-when-done", action="store_true",
                   help="exit once every drone is done/failed/aborted (0: all succeeded, 1: not)")
    p.add_argument("--no-follow-announce", action="store_true", help="ignore run announcements")
    p.add_argument("--progress-period-s", type=float, default=0.5, help="MissionProgress period (wall seconds)")
    p.add_argument("--log-level", default="INFO")
    ZenohSettings.add_arguments(p)
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    runtime.setup_logging(args.log_level)
    try:
        scenario = load_scenario(args.scenario) if args.scenario else None
        settings = PolicySettings(run=args.run, scenario=scenario, exit_when_done=args.exit_when_done,
                                  options=ServiceOptions(progress_period_s=args.progress_period_s,
                                                         follow_announce=not args.no_follow_announce))
        zsettings = ZenohSettings.from_args(args)
    except (ScenarioError, ControllerError, SettingsError, ValueError) as exc:
        log.error("bad configuration: %s", exc)
        return 2
    stop = runtime.shutdown_event()
    with runtime.session_scope(zsettings) as session:
        svc = PolicyService(session, settings.options)  # declares its subscribers before the token says "up"
        try:
            if settings.scenario is not None:
                svc.bind(settings.run, settings.scenario)
            elif settings.options.follow_announce:
                svc.query_current_run()
            with runtime.liveliness(session, "policy", "main"):
                log.info("policy up (run %s, %s)", settings.run, f"scenario {settings.scenario.name}"
                         if settings.scenario else "waiting for a run announcement")
                ok = svc.run(stop, exit_when_done=settings.exit_when_done)
        finally:
            svc.close()
    log.info("policy stopped")
    if settings.exit_when_done and not stop.is_set():
        return 0 if ok else 1
    return 0

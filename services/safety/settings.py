"""The safety service's typed settings, built from the command line (``skylane safety --help``).

Precedence for the monitor's tunables: built-in defaults < the scenario (``--scenario`` at start,
or the one in each RunAnnounce) < flags given explicitly on the command line (these stick across
run changes).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field

from services.common import keys
from services.common.scenario import Scenario, load_scenario
from services.common.zenoh_settings import SettingsError, ZenohSettings
from services.safety.core import ACTIONS, MonitorConfig
from services.safety.cpa import MODES

# (flag, MonitorConfig field, type, help). Every flag defaults to None = "not given".
_MONITOR_FLAGS = [
    ("--separation-m", "separation_m", float, "minimum separation, m (default 5)"),
    ("--lookahead-s", "lookahead_s", float, "conflict-prediction look-ahead, s (default 10)"),
    ("--stale-timeout-s", "stale_timeout_s", float, "no WorldState entry/HEARTBEAT this long -> stale (default 2)"),
    ("--geofence-xy-m", "geofence_xy_m", float, "geofence half-width in world X/Y, m (default 100)"),
    ("--ceiling-m", "ceiling_m", float, "altitude ceiling, m (default 120)"),
    ("--vertical-separation-m", "vertical_separation_m", float, "vertical separation for --cpa-mode cylinder, m"),
    ("--airborne-alt-m", "airborne_alt_m", float, "z above which a drone is airborne, m (default 1)"),
    ("--clear-margin-m", "clear_margin_m", float, "hysteresis band for separation/geofence, m (default 0.5)"),
    ("--clear-hold-s", "clear_hold_s", float, "an episode ends after clear this long, sim s (default 1)"),
    ("--collision-quiet-s", "collision_quiet_s", float, "a collision ends this long after its last report"),
    ("--ground-crash-speed-mps", "ground_crash_speed_mps", float, "ground contact at >= this speed is a crash"),
]
_CHOICE_FLAGS = [
    ("--on-conflict", "on_conflict", ACTIONS),
    ("--on-loss-of-separation", "on_loss_of_separation", ACTIONS),
    ("--on-geofence", "on_geofence", ACTIONS),
    ("--on-collision", "on_collision", ACTIONS),
    ("--estop-behaviour", "estop_behaviour", ("hover", "land")),
    ("--cpa-mode", "cpa_mode", MODES),
]


@dataclass
class SafetySettings:
    run: str = keys.DEFAULT_RUN
    overrides: dict = field(default_factory=dict)  # MonitorConfig fields given on the command line
    scenario: Scenario | None = None
    tick_hz: float = 10.0  # staleness checks, command retries
    metrics_period_s: float = 1.0  # live SafetyMetrics publication period; 0 disables
    follow_announce: bool = True  # rebind to the run of each RunAnnounce
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    log_level: str = "INFO"

    def __post_init__(self) -> None:
        keys.check_chunk(self.run, "run")
        if not (math.isfinite(self.tick_hz) and 1.0 <= self.tick_hz <= 100.0):
            raise SettingsError(f"tick_hz: must be in [1, 100], got {self.tick_hz}")
        if not (math.isfinite(self.metrics_period_s) and self.metrics_period_s >= 0):
            raise SettingsError(f"metrics_period_s: must be >= 0, got {self.metrics_period_s}")
        self.monitor_config()  # fails now, naming the field, if the combination is invalid

    def monitor_config(self, scenario: Scenario | None = None) -> MonitorConfig:
        sc = scenario or self.scenario
        base = MonitorConfig.from_spec(sc.safety, sc.geofence_xy_m, sc.ceiling_m) if sc else MonitorConfig()
        return dataclasses.replace(base, **self.overrides)

    @staticmethod
    def parser() -> argparse.ArgumentParser:
        p = argparse.ArgumentParser(prog="skylane safety", description="Skylane safety monitor and run metrics.")
        p.add_argument("--run", default=keys.DEFAULT_RUN, help="run id to monitor (default %(default)s)")
        p.add_argument("--scenario", help="scenario name or file: its safety spec and geofence")
        g = p.add_argument_group("monitor (defaults from the scenario's safety spec)")
        for flag, _, tp, help_ in _MONITOR_FLAGS:
            g.add_argument(flag, type=tp, default=None, help=help_)
        for flag, _, choices in _CHOICE_FLAGS:
            g.add_argument(flag, choices=choices, default=None)
        g.add_argument("--no-estop-pause", action="store_true", help="e-stops do not pause the physics")
        g.add_argument("--no-require-heartbeat", action="store_true",
                       help="a vehicle never heard on mavlink_out is not stale")
        p.add_argument("--tick-hz", type=float, default=10.0, help="staleness/retry tick rate (default 10)")
        p.add_argument("--metrics-period-s", type=float, default=1.0, help="live metrics period, 0 = off")
        p.add_argument("--no-follow-announce", action="store_true", help="ignore RunAnnounce (stay on --run)")
        p.add_argument("--log-level", default="INFO")
        ZenohSettings.add_arguments(p)
        return p

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "SafetySettings":
        """Raises ValueError (SettingsError, ScenarioError, keys.KeyError_) naming the field at fault."""
        overrides = {}
        for flag, name, *_ in _MONITOR_FLAGS + _CHOICE_FLAGS:
            value = getattr(args, flag[2:].replace("-", "_"))
            if value is not None:
                overrides[name] = value
        if args.no_estop_pause:
            overrides["estop_pause_physics"] = False
        if args.no_require_heartbeat:
            overrides["require_heartbeat"] = False
        scenario = load_scenario(args.scenario) if args.scenario else None
        return cls(run=args.run, overrides=overrides, scenario=scenario, tick_hz=args.tick_hz,
                   metrics_period_s=args.metrics_period_s, follow_announce=not args.no_follow_announce,
                   zenoh=ZenohSettings.from_args(args), log_level=args.log_level)


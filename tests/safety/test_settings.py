"""Settings: defaults < scenario < explicit flags; bad values fail at start naming the field."""

import pytest

from services.common.scenario import DroneSpec, SafetySpec, Scenario, ScenarioError
from services.safety.settings import SafetySettings


def settings(*argv):
    return SafetySettings.from_args(SafetySettings.parser().parse_args(list(argv)))


def test_defaults_match_the_safety_spec_defaults():
    cfg = settings().monitor_config()
    spec = SafetySpec()
    assert (cfg.separation_m, cfg.lookahead_s, cfg.on_collision, cfg.on_geofence) == (
        spec.separation_m, spec.lookahead_s, spec.on_collision, spec.on_geofence)
    assert (cfg.geofence_xy_m, cfg.ceiling_m, cfg.require_heartbeat, cfg.estop_pause_physics) == (100, 120, True, True)


def test_scenario_then_explicit_flags_win_and_stick_for_announced_scenarios():
    s = settings("--scenario", "demo", "--on-geofence", "land", "--separation-m", "7", "--no-estop-pause")
    cfg = s.monitor_config()
    assert (cfg.on_geofence, cfg.separation_m, cfg.estop_pause_physics) == ("land", 7.0, False)
    assert cfg.on_collision == "estop" and cfg.geofence_xy_m == s.scenario.geofence_xy_m
    other = Scenario(name="x", geofence_xy_m=40, ceiling_m=30, safety=SafetySpec(on_geofence="none", lookahead_s=3),
                     drones=[DroneSpec(start_enu_m=(0, 0, 0), waypoints_enu_m=[(1, 1, 5)])])
    cfg = s.monitor_config(other)
    assert (cfg.on_geofence, cfg.lookahead_s, cfg.geofence_xy_m, cfg.ceiling_m, cfg.separation_m) == (
        "land", 3.0, 40.0, 30.0, 7.0)


@pytest.mark.parametrize("argv, field", [
    (["--separation-m", "-1"], "separation_m"),
    (["--lookahead-s", "nan"], "lookahead_s"),
    (["--clear-hold-s", "-0.5"], "clear_hold_s"),
    (["--tick-hz", "0"], "tick_hz"),
    (["--run", "a/b"], "run"),
    (["--connect", "nonsense"], "zenoh.connect"),
])
def test_bad_values_name_the_field(argv, field):
    with pytest.raises(ValueError, match=field):
        settings(*argv)


def test_unknown_scenario_is_a_scenario_error():
    with pytest.raises(ScenarioError, match="no-such-scenario"):
        settings("--scenario", "no-such-scenario")

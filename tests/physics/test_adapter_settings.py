"""The physics server's settings fail at start naming the field that is wrong (no Zenoh needed)."""

import math

import pytest

from services.physics.adapter import PhysicsSettings
from services.physics.core import CoreConfig, CoreError


def test_default_settings_are_valid():
    PhysicsSettings().validate()
    CoreConfig().validate()


@pytest.mark.parametrize("field, value", [
    ("lockstep_timeout_s", math.inf),  # Condition.wait(inf) raises OverflowError in the main loop
    ("lockstep_timeout_s", math.nan),  # never times out: a busy spin, a silent vehicle never lost
    ("lockstep_timeout_s", 1e12),
    ("lockstep_timeout_s", True),
    ("lockstep_timeout_s", "0.5"),
    ("drones", 2.5),
    ("drones", True),
    ("realtime_batch", True),
    ("wait_for", 1.5),
    ("seed", "7"),
    ("seed", -1),
    ("gusts", "no"),
    ("realtime_drain", 1),
    ("gps_bias_xy_m", -1.0),
    ("gps_bias_z_m", math.nan),
    ("gps_bias_tau_s", 0.0),
    ("gps_bias_xy_m", 1e6),  # was accepted: eph saturated at 65534 cm
    ("gps_bias_tau_s", 1e17),  # was accepted: a rounded to 1, the bias stayed 0 while eph said 1 m
])
def test_bad_physics_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"^{field}: "):
        PhysicsSettings(**{field: value}).validate()


@pytest.mark.parametrize("field, value", [
    ("ray_range_m", math.nan), ("ray_range_m", math.inf), ("gust_sigma_mps", math.nan), ("gust_sigma_mps", -1.0),
    ("gust_tau_s", math.inf), ("gust_tau_s", 0.0),
])
def test_bad_core_settings_name_the_field(field, value):
    with pytest.raises(CoreError, match=f"^{field}: "):
        CoreConfig(**{field: value}).validate()


def test_the_gps_bias_settings_reach_the_sensors():
    """--gps-bias-* become the run's noise: the vehicles' GPS wanders (and says so in eph/epv)."""
    from services.physics import world
    from services.physics.core import PhysicsCore

    settings = PhysicsSettings(gps_bias_xy_m=1.5, gps_bias_z_m=2.5, gps_bias_tau_s=20.0)
    settings.validate()
    noise = settings.noise()
    assert (noise.gps_bias_xy_m, noise.gps_bias_z_m, noise.gps_bias_tau_s) == (1.5, 2.5, 20.0)
    with PhysicsCore(world.generate(), [(0.0, 0.0, 0.0)], CoreConfig(noise=noise)) as core:
        suite = core.drones[0].suite
        for _ in range(250):  # 1 s: 10 GPS readings
            core.step()
        assert suite.gps_bias_neu_m != [0.0, 0.0, 0.0]
        assert suite._bias_a == pytest.approx(math.exp(-0.1 / 20.0))  # stepped at the GPS rate (10 Hz), not 250 Hz
        assert (suite.gps_eph_cm, suite.gps_epv_cm) == (153, 255)
    assert PhysicsSettings().noise().gps_bias_xy_m == 0.0  # off by default

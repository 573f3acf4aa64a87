"""Start requests: the control plane's scenario and the minimal form; errors name the field."""

import math

import pytest

from services.common import keys
from services.common.scenario import load_scenario, builtin_names
from services.physics import runspec, sensors, world as w


def test_minimal_start():
    spec = runspec.spec_from_start({"run_id": "r1", "scenario": {
        "world": {"rows": 3, "cols": 3, "spacing_m": 40.0}, "drones": [{"start_enu_m": [20, 2, 0]}],
        "clock": "realtime", "wind_mps": 1.5, "seed": 9}})  # x = 20: the street between two building columns
    assert spec.run_id == "r1" and spec.clock == "realtime" and spec.seed == 9
    assert len(spec.world.buildings) == 9 and spec.starts == [(20.0, 2.0, 0.0)]
    assert spec.wind_enu_mps == (1.5, 0.0, 0.0) and spec.world.seed == 9


def test_world_file_and_default_drones(tmp_path):
    path = w.write(w.generate(w.WorldParams(seed=2)), tmp_path / "c.sdf")
    spec = runspec.spec_from_start({"run_id": "x", "scenario": {"world": {"file": str(path)}}}, default_drones=2)
    assert len(spec.starts) == 2 and spec.clock == "lockstep"


@pytest.mark.skipif(not builtin_names(), reason="no built-in scenarios")
def test_control_plane_scenario_is_accepted():
    sc = load_scenario(builtin_names()[0])
    spec = runspec.spec_from_start({"run_id": "run-7", "scenario": sc.model_dump(mode="json")})
    assert len(spec.starts) == len(sc.drones) and spec.clock == sc.clock
    assert spec.world.geofence_xy_m == sc.geofence_xy_m


@pytest.mark.parametrize("payload,field", [
    ([], "payload"), ({"run_id": "bad id"}, "run_id"),
    ({"run_id": "a", "scenario": {"clock": "fast"}}, "scenario.clock"),
    ({"run_id": "a", "scenario": {"world": {"towers": 3}}}, "scenario.world.towers"),
    ({"run_id": "a", "scenario": {"world": {"spacing_m": 22}}}, "spacing_m"),
    ({"run_id": "a", "scenario": {"drones": [{"start_enu_m": [1, 2]}]}}, "scenario.drones.0.start_enu_m"),
    ({"run_id": "a", "scenario": {"wind_mps": "x"}}, "scenario.wind_mps"),
    ({"run_id": "a", "scenario": {"seed": -5}}, "scenario.seed"),  # was taken as seed 5 for the sensor noise
    ({"run_id": "a", "scenario": {"seed": 2**64}}, "scenario.seed"),
    ({"run_id": "a", "scenario": {"world": {"file": "/nonexistent.sdf"}}}, "scenario.world.file"),
    ({"run_id": "a", "scenario": {"world": {"file": 5}}}, "scenario.world.file"),  # was a bare TypeError
    ({"run_id": "a", "scenario": {"world": {"file": None}}}, "scenario.world.file"),
    ({"run_id": "a", "scenario": {"world": {"seed": -1}}}, "scenario.world.seed"),  # was the world of seed 1
    ({"run_id": "a", "scenario": {"world": {"seed": 2**64}}}, "scenario.world.seed"),
    ({"run_id": "a", "scenario": {"world": {"seed": 1.5}}}, "scenario.world.seed"),
    ({"run_id": "a", "scenario": {"world": {"seed": True}}}, "scenario.world.seed"),
    ({"run_id": "a", "scenario": {"gps": [1.0]}}, "scenario.gps"),
    ({"run_id": "a", "scenario": {"gps": {"bias_m": 1.0}}}, "scenario.gps.bias_m"),
    ({"run_id": "a", "scenario": {"gps": {"bias_xy_m": -0.5}}}, "scenario.gps.bias_xy_m"),
    ({"run_id": "a", "scenario": {"gps": {"bias_z_m": math.inf}}}, "scenario.gps.bias_z_m"),
    ({"run_id": "a", "scenario": {"gps": {"bias_z_m": 51.0}}}, "scenario.gps.bias_z_m"),
    ({"run_id": "a", "scenario": {"gps": {"bias_tau_s": 0}}}, "scenario.gps.bias_tau_s"),
    ({"run_id": "a", "scenario": {"gps": {"bias_tau_s": "30"}}}, "scenario.gps.bias_tau_s"),
])
def test_bad_start_names_the_field(payload, field):
    with pytest.raises(runspec.SpecError, match=field.replace(".", r"\.")):
        runspec.spec_from_start(payload)


@pytest.mark.parametrize("randomization, field", [
    ({"wind_mps": [1.0, math.inf]}, "scenario.randomization.wind_mps"),
    ({"wind_mps": 3.0}, "scenario.randomization.wind_mps"),
    ({"building_height_m": math.nan}, "scenario.randomization.building_height_m"),
    ({"tree_position_m": math.nan}, "scenario.randomization.tree_position_m"),
    ({"tree_count": [5, 15, 20]}, "scenario.randomization.tree_count"),
])
def test_a_non_finite_randomization_is_refused_naming_the_scenario_field(randomization, field):
    """An infinite wind range was accepted, then NaN states killed the server when HIL_GPS was packed."""
    payload = {"run_id": "r", "scenario": {"world": {"randomize": True}, "drones": [{"start_enu_m": [0, -17.5, 0]}],
                                           "randomization": randomization}}
    with pytest.raises(runspec.SpecError, match=f"^{field.replace('.', r'[.]')}: "):
        runspec.spec_from_start(payload)


def test_the_wind_of_a_world_file_run_must_be_in_range(tmp_path):
    path = w.write(w.generate(), tmp_path / "c.sdf")
    with pytest.raises(runspec.SpecError, match=r"^scenario\.wind_mps: "):
        runspec.spec_from_start({"run_id": "x", "scenario": {"world": {"file": str(path)}, "wind_mps": 1e300}})


def test_the_world_seed_limits_themselves_are_valid():
    for seed in (0, keys.MAX_SEED):
        spec = runspec.spec_from_start({"run_id": "r", "scenario": {"world": {"seed": seed}}})
        assert spec.world.seed == seed


# Default world: buildings 15 m wide at x in {-70, -35, 0, 35, 70}, y in {-52.5, -17.5, 17.5, 52.5};
# (0, 0) is on the street y = 0.
@pytest.mark.parametrize("starts, drone, why", [
    ([[0, -52.5, 0]], 0, "inside or touching building_2"),  # the centre of a building
    ([[0, -52.5 + 7.5 + 0.3, 0]], 0, "inside or touching building_2"),  # 0.3 m from its wall: the sphere touches
    ([[0, 0, -50]], 0, "on the ground"),
    ([[0, 0, 100]], 0, "on the ground"),
    ([[0, 0, 0], [0, 0, 0]], 1, "from the start of drone 0"),
    ([[0, 0, 0], [0.5, 0, 0]], 1, "from the start of drone 0"),
    ([[0, 0, 0], [150, 0, 0]], 1, "outside the 100 m geofence"),
])
def test_a_start_the_vehicle_cannot_stand_on_is_refused_naming_the_drone(starts, drone, why):
    """Each was accepted: physics spawned the body in the building, under the ground, on the other one."""
    payload = {"run_id": "r", "scenario": {"drones": [{"start_enu_m": s} for s in starts]}}
    with pytest.raises(runspec.SpecError, match=rf"^scenario\.drones\.{drone}\.start_enu_m: .*{why}"):
        runspec.spec_from_start(payload)


def test_a_start_on_a_tree_is_refused_and_one_clear_of_everything_is_accepted():
    world = w.generate(w.WorldParams())
    tree = world.trees[0]
    x, y = tree.center_enu_m[0] + tree.radius_m + 0.2, tree.center_enu_m[1]  # 0.2 m from its trunk
    with pytest.raises(runspec.SpecError, match=rf"^scenario\.drones\.0\.start_enu_m: .*{tree.name}"):
        runspec.spec_from_start({"run_id": "r", "scenario": {"drones": [{"start_enu_m": [x, y, 0]}]}})
    from services.common import vehicle
    sep = vehicle.MIN_START_SEPARATION_M
    ok = [[0, 0, 0], [sep, 0, 0], [2 * sep, 0, 0.005]]  # the minimum apart; z within the rounding tolerance
    spec = runspec.spec_from_start({"run_id": "r", "scenario": {"drones": [{"start_enu_m": s} for s in ok]}})
    assert spec.starts == [tuple(float(c) for c in s) for s in ok]


def test_the_start_rules_are_the_scenarios():
    """One rule (vehicle.start_problem) for both, naming the same drone for the same starts."""
    from services.common import vehicle
    from services.common.scenario import ScenarioError, parse_scenario
    assert vehicle.MIN_START_SEPARATION_M > 2 * vehicle.COLLISION_RADIUS_M
    for starts in ([[0, 0, 0], [0.5, 0, 0]], [[0, 0, 0], [5, 0, 0.5]]):
        with pytest.raises(runspec.SpecError, match=r"^scenario\.drones\.1\.start_enu_m: "):
            runspec.spec_from_start({"run_id": "r", "scenario": {"drones": [{"start_enu_m": s} for s in starts]}})
        with pytest.raises(ScenarioError, match=r"drones\.1\.start_enu_m"):
            parse_scenario({"name": "t", "drones": [{"start_enu_m": s, "waypoints_enu_m": [[s[0], s[1], 10]]}
                                                     for s in starts]})


@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_scenario_starts_clear_of_the_obstacles(name):
    sc = load_scenario(name)
    spec = runspec.spec_from_start({"run_id": "r", "scenario": sc.model_dump(mode="json")})
    assert spec.starts == [tuple(d.start_enu_m) for d in sc.drones]


def _bias(spec):
    n = spec.gps_noise
    return None if n is None else (n.gps_bias_xy_m, n.gps_bias_z_m, n.gps_bias_tau_s)


def test_the_scenarios_gps_error_is_the_runs():
    """``scenario.gps`` (the control plane's GpsSpec, whole) is the run's; without it the process's own."""
    from services.common.scenario import GpsSpec

    base = {"world": {"rows": 3, "cols": 3, "spacing_m": 40.0}, "drones": [{"start_enu_m": [20, 2, 0]}]}
    assert runspec.spec_from_start({"run_id": "r", "scenario": base}).gps_noise is None
    spec = runspec.spec_from_start({"run_id": "r", "scenario": {**base, "gps": {"bias_xy_m": 1.5}}})
    assert _bias(spec) == (1.5, 0.0, 30.0)
    assert spec.gps_noise.gps_xy_m == sensors.NoiseParams().gps_xy_m  # the rest of the noise as by default
    full = GpsSpec(bias_xy_m=1.0, bias_z_m=2.0, bias_tau_s=12.0).model_dump(mode="json")
    assert set(full) == set(runspec.GPS_KEYS)
    assert _bias(runspec.spec_from_start({"run_id": "r", "scenario": {**base, "gps": full}})) == (1.0, 2.0, 12.0)
    # what the control plane sends: a scenario without gps carries null, so physics' own setting applies
    for name in builtin_names():
        sent = load_scenario(name).model_dump(mode="json")
        assert sent["gps"] is None and runspec.spec_from_start({"run_id": "r", "scenario": sent}).gps_noise is None
    sent = load_scenario("sparse").model_copy(update={"gps": GpsSpec(bias_xy_m=2.0)}).model_dump(mode="json")
    assert _bias(runspec.spec_from_start({"run_id": "r", "scenario": sent})) == (2.0, 0.0, 30.0)
    for name, field in GpsSpec.model_fields.items():  # the same limits on both sides
        limit = sensors.MAX_GPS_TAU_S if name == "bias_tau_s" else sensors.MAX_GPS_BIAS_M
        assert any(getattr(m, "le", None) == limit for m in field.metadata), name

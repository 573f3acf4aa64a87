"""Start requests: the control plane's scenario and the minimal form; errors name the field."""

import math

import pytest

from services.common.scenario import load_scenario, builtin_names
from services.physics import runspec, world as w


def test_minimal_start():
    spec = runspec.spec_from_start({"run_id": "r1", "scenario": {
        "world": {"rows": 3, "cols": 3, "spacing_m": 40.0}, "drones": [{"start_enu_m": [1, 2, 0]}],
        "clock": "realtime", "wind_mps": 1.5, "seed": 9}})
    assert spec.run_id == "r1" and spec.clock == "realtime" and spec.seed == 9
    assert len(spec.world.buildings) == 9 and spec.starts == [(1.0, 2.0, 0.0)]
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

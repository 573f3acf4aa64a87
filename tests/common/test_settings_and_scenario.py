"""Zenoh settings and scenarios fail at start naming the field that is wrong."""

import json

import pytest

from services.common.scenario import ScenarioError, parse_scenario
from services.common.zenoh_settings import SettingsError, ZenohSettings


def test_default_settings_are_a_client_of_the_local_hub_without_multicast():
    s = ZenohSettings()
    assert s.mode == "client" and s.connect == ["tcp/127.0.0.1:7447"] and s.multicast_scouting is False
    conf = s.to_config()  # accepted by zenoh itself
    assert conf is not None


@pytest.mark.parametrize("data, field", [
    ({"mode": "server"}, "zenoh.mode"),
    ({"connect": ["127.0.0.1:7447"]}, "zenoh.connect"),
    ({"connect": []}, "zenoh.connect"),
    ({"mode": "router", "listen": []}, "zenoh.listen"),
    ({"gossip": "yes"}, "zenoh.gossip"),
    ({"conect": ["tcp/1.2.3.4:7447"]}, "zenoh.conect"),
    ({"connect_timeout_ms": -5}, "zenoh.connect_timeout_ms"),
    ({"connect": ["tcp/localhost"]}, "zenoh.connect"),  # no port
    ({"connect": ["tcp/127.0.0.1:abc"]}, "zenoh.connect"),
    ({"mode": "router", "listen": ["tcp/127.0.0.1:99999"]}, "zenoh.listen"),
])
def test_bad_settings_name_the_field(data, field):
    with pytest.raises(SettingsError, match=field.replace(".", r"\.")):
        ZenohSettings.from_dict(data)


def test_settings_from_file(tmp_path):
    f = tmp_path / "z.json"
    f.write_text(json.dumps({"zenoh": {"mode": "peer", "connect": ["tcp/10.0.0.1:7447"], "listen": ["tcp/0.0.0.0:7448"]}}))
    s = ZenohSettings.from_file(f)
    assert s.mode == "peer" and s.listen == ["tcp/0.0.0.0:7448"]


def _scenario(**over):
    d = {"name": "t", "drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 10]]}]}
    d.update(over)
    return d


def test_minimal_scenario_gets_defaults():
    sc = parse_scenario(_scenario())
    assert sc.clock == "realtime" and sc.wind_mps == 2.5 and sc.safety.separation_m == 5.0
    assert sc.gps is None  # physics' own GPS error (off by default)


@pytest.mark.parametrize("over, field", [
    ({"drones": []}, "drones"),
    ({"clock": "warp"}, "clock"),
    ({"drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, -1]]}]}, "drones.0.waypoints_enu_m"),
    ({"drones": [{"start_enu_m": [0, 0], "waypoints_enu_m": [[0, 0, 1]]}]}, "drones.0.start_enu_m"),
    ({"drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[500, 0, 10]]}]}, "drones.0.waypoints_enu_m.0"),
    ({"wind_mps": -1}, "wind_mps"),
    ({"surprise": 1}, "surprise"),
    ({"controller": "policy"}, "policy_checkpoint"),
    ({"randomization": {"wind_mps": [float("nan"), 1.0]}}, "randomization.wind_mps"),
    ({"seed": 2**64}, "seed"),
    ({"gps": {"bias_xy_m": -1.0}}, "gps.bias_xy_m"),
    ({"gps": {"bias_z_m": float("inf")}}, "gps.bias_z_m"),
    ({"gps": {"bias_tau_s": 0}}, "gps.bias_tau_s"),
    ({"gps": {"bias": 1.0}}, "gps.bias"),
    ({"drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 10]] * 1001}]}, "drones.0.waypoints_enu_m"),
])
def test_bad_scenarios_name_the_field(over, field):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_scenario(**over))
    assert field in str(err.value)


def test_low_latency_transport_is_accepted_by_zenoh_and_validated():
    assert ZenohSettings(low_latency=True).to_config() is not None
    with pytest.raises(SettingsError, match=r"zenoh\.low_latency"):
        ZenohSettings.from_dict({"low_latency": "on"})


def test_launcher_default_is_gossiping_peers_through_the_hub():
    from services.deploy.config import LaunchConfig

    s = LaunchConfig().zenoh_settings()
    assert (s.mode, s.gossip, s.connect) == ("peer", True, ["tcp/127.0.0.1:7447"])
    assert s.multicast_scouting is False


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/0.0.0.0:0", "udp/host.example:14550",
                                      "unixsock-stream//tmp/z.sock", "tcp/10.0.0.1:7447#iface=eth0", "ws/h:80"])
def test_good_endpoints_pass(endpoint):
    assert ZenohSettings(mode="peer", connect=[endpoint]).connect == [endpoint]


def _fields(err: ScenarioError) -> list[str]:
    return [loc for loc, _ in err.errors]


@pytest.mark.parametrize("starts, field", [
    ([[0, 0, -50]], "drones.0.start_enu_m"),  # under the ground
    ([[0, 0, 100]], "drones.0.start_enu_m"),  # in the air
    ([[0, 0, 0], [0, 0, 0]], "drones.1.start_enu_m"),  # on the other one
    ([[0, 0, 0], [10, 0, 0], [10.5, 0.5, 0]], "drones.2.start_enu_m"),  # 0.7 m: the collision spheres touch
    ([[0, 0, 0], [150, 0, 0]], "drones.1.start_enu_m"),  # outside the geofence
])
def test_a_start_the_vehicle_cannot_stand_on_is_refused_naming_the_drone(starts, field):
    data = _scenario(drones=[{"start_enu_m": s, "waypoints_enu_m": [[s[0], s[1], 10]]} for s in starts])
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data)
    assert _fields(err.value) == [field], err.value


def test_starts_the_minimum_apart_and_on_the_ground_within_rounding_are_valid():
    from services.common.vehicle import COLLISION_RADIUS_M, MIN_START_SEPARATION_M, START_Z_TOLERANCE_M
    assert MIN_START_SEPARATION_M > 2 * COLLISION_RADIUS_M  # spheres on the ground do not touch
    sep = MIN_START_SEPARATION_M
    starts = [[0, 0, 0], [sep, 0, 0], [2 * sep, 0, START_Z_TOLERANCE_M / 2]]
    sc = parse_scenario(_scenario(drones=[{"start_enu_m": s, "waypoints_enu_m": [[0, 0, 10]]} for s in starts]))
    assert [d.start_enu_m for d in sc.drones] == [tuple(s) for s in starts]


@pytest.mark.parametrize("over", [
    {"world": {"rows": 20, "cols": 20}},  # 340 m from the centre in the 100 m geofence
    {"world": {"rows": 20, "cols": 20, "spacing_m": 200}},
    {"world": {"rows": 4, "cols": 5, "randomize": True}, "geofence_xy_m": 10,
     "drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 5]]}]},
])
def test_a_world_reaching_outside_the_geofence_is_refused_naming_the_world(over):
    """It passed, and physics refused the start (the client got a 502)."""
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_scenario(**over))
    assert _fields(err.value) == ["world"] and "geofence_xy_m" in str(err.value)


@pytest.mark.parametrize("randomize", [False, True])
def test_the_world_fits_the_geofence_exactly_when_physics_generates_it(randomize):
    """The scenario's rule is physics' own: a scenario is valid iff its world generates."""
    from services.physics import runspec
    from services.physics import world as w

    drone = {"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 5]]}
    for rows, cols, spacing, fence in [(1, 1, 35, 7.5), (1, 1, 35, 7.4), (4, 5, 35, 77.5), (4, 5, 35, 77.4),
                                       (5, 4, 35, 77.5), (5, 4, 35, 77.0), (3, 2, 200, 207.5), (3, 2, 200, 207),
                                       (20, 1, 35, 340), (20, 1, 35, 339.9), (2, 2, 40, 27.5), (2, 2, 40, 27)]:
        data = _scenario(world={"rows": rows, "cols": cols, "spacing_m": spacing, "randomize": randomize},
                         geofence_xy_m=fence, drones=[drone])
        try:
            sc = parse_scenario(data)
        except ScenarioError as err:
            assert _fields(err) == ["world"], err
            sc = None
        try:
            w.generate(w.WorldParams(rows=rows, cols=cols, spacing_m=spacing, randomize=randomize,
                                     geofence_xy_m=fence))
            generated = True
        except w.WorldError:
            generated = False
        assert (sc is not None) == generated, (rows, cols, spacing, fence)
        if sc is not None:  # and physics takes the world of the scenario (the start may sit in a building)
            try:
                runspec.spec_from_start({"run_id": "r", "scenario": sc.model_dump(mode="json")})
            except runspec.SpecError as err:
                assert str(err).startswith("scenario.drones.0.start_enu_m") and "building_" in str(err), err


def test_the_policy_controller_is_refused_until_it_exists():
    """It was accepted with any checkpoint, answered 201, and the policy service could not fly it."""
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_scenario(controller="policy", policy_checkpoint="/some/model.pt"))
    assert _fields(err.value) == ["controller"] and "not available" in str(err.value)
    assert "scripted" in str(err.value)
    assert parse_scenario(_scenario(controller="scripted")).controller == "scripted"


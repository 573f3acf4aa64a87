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

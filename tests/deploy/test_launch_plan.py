"""Launch configs: every shipped config is valid, bad ones name the field, plans are what they say."""

from pathlib import Path

import pytest

from services.common import keys
from services.deploy.config import ConfigError, LaunchConfig
from services.deploy.launcher import plan

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


@pytest.mark.parametrize("path", sorted(DEPLOY.rglob("*.json")), ids=lambda p: p.name)
def test_every_shipped_launch_config_is_valid(path):
    cfg = LaunchConfig.from_file(path)
    assert plan(cfg, "world.sdf")  # plans at least one process


def test_default_plan_starts_hub_first_then_physics_and_one_autopilot_per_drone():
    specs = plan(LaunchConfig(drones=3), "w.sdf")
    names = [s.name for s in specs]
    assert names[:5] == ["hub", "physics", "autopilot-0", "autopilot-1", "autopilot-2"]
    assert specs[2].ready_key == keys.liveliness_key("autopilot", "0")
    ap1 = specs[3].argv
    assert ap1[ap1.index("--udp-offboard-port") + 1] == "14541"  # PX4 SITL instance 1
    assert ap1[ap1.index("--connect") + 1] == "tcp/127.0.0.1:7447"
    phys = specs[1].argv
    assert phys[phys.index("--realtime-batch") + 1] == "1"
    phys = plan(LaunchConfig(drones=3, realtime_batch=2), "w.sdf")[1].argv
    assert phys[phys.index("--realtime-batch") + 1] == "2"


def test_each_autopilot_keeps_its_parameters_in_the_work_dir_unless_told_not_to():
    ap1 = plan(LaunchConfig(drones=3, work_dir="/tmp/w"), "w.sdf")[3].argv
    assert ap1[ap1.index("--params-file") + 1] == "/tmp/w/params/autopilot-1.json"
    assert "--params-file" not in plan(LaunchConfig(drones=3, persist_params=False), "w.sdf")[3].argv
    with pytest.raises(ConfigError, match="persist_params"):
        LaunchConfig(persist_params="yes")


def test_multihost_vehicle_host_runs_only_its_autopilots_against_the_remote_router():
    cfg = LaunchConfig.from_file(DEPLOY / "multihost" / "vehicles-0.json")
    specs = plan(cfg, "w.sdf")
    assert [s.name for s in specs] == ["autopilot-0", "autopilot-1"]
    assert "tcp/10.0.0.1:7447" in specs[0].argv


@pytest.mark.parametrize("data, field", [
    ({"drones": 0}, "drones"),
    ({"clock": "fast"}, "clock"),
    ({"services": ["physics", "gazebo"]}, "services"),
    ({"drones": 2, "autopilot_ids": [2]}, "autopilot_ids"),
    ({"zenoh": {"mode": "bogus"}}, "zenoh.mode"),
    ({"run": "a/b"}, "run"),
    ({"udp_gcs_port": 70000}, "udp_gcs_port"),
    ({"realtime_batch": 0}, "realtime_batch"),
    ({"realtime_batch": 2.5}, "realtime_batch"),
    ({"dornes": 3}, "dornes"),
])
def test_bad_launch_config_names_the_field(data, field):
    with pytest.raises(ConfigError, match=field):
        LaunchConfig.from_dict(data)

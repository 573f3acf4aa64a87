"""Launch configs: every shipped config is valid, bad ones name the field, plans are what they say."""

import argparse
import json
from pathlib import Path

import pytest

from services.common import keys
from services.common.zenoh_settings import ZenohSettings
from services.deploy import launcher, up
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
    assert phys[phys.index("--realtime-batch") + 1] == "2" and "--wait-for" not in phys
    # lockstep: the first step waits for every vehicle (started one by one), so a seed gives one run
    phys = plan(LaunchConfig(drones=3, clock="lockstep"), "w.sdf")[1].argv
    assert phys[phys.index("--wait-for") + 1] == "3"


def test_each_autopilot_keeps_its_parameters_in_the_work_dir_unless_told_not_to():
    ap1 = plan(LaunchConfig(drones=3, work_dir="/tmp/w"), "w.sdf")[3].argv
    assert ap1[ap1.index("--params-file") + 1] == "/tmp/w/params/autopilot-1.json"
    assert ap1[ap1.index("--storage-file") + 1] == "/tmp/w/storage/autopilot-1.json"  # mission, fence, rally
    bare = plan(LaunchConfig(drones=3, persist_params=False), "w.sdf")[3].argv
    assert "--params-file" not in bare and "--storage-file" not in bare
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
    ({"drones": True}, "drones"),
    ({"drones": 3, "autopilot_ids": [0, 0]}, "autopilot_ids"),
    ({"drones": 3, "autopilot_ids": [True]}, "autopilot_ids"),
    ({"zenoh": "peer"}, "zenoh"),
    ({"zenoh": {"connect": 5}}, "zenoh.connect"),
    ({"hub_listen": "tcp/127.0.0.1:7447"}, "hub_listen"),
    ({"hub_listen": ["127.0.0.1:7447"]}, "hub_listen"),
    ({"hub_listen": ["tcp/localhost"]}, "hub_listen"),
    ({"hub_listen": ["tcp/127.0.0.1:99999"]}, "hub_listen"),
    ({"udp": "false"}, "udp"),
    ({"udp_offboard_base": True}, "udp_offboard_base"),
    ({"log_level": "LOUD"}, "log_level"),
    ({"work_dir": 5}, "work_dir"),
    ({"control_host": ""}, "control_host"),
    ({"world": 5}, "world"),
    ({"seed": "abc"}, "seed"),
    ({"seed": 2**64}, "seed"),
    ({"services": "physics"}, "services"),
])
def test_bad_launch_config_names_the_field(data, field):
    with pytest.raises(ConfigError, match=field):
        LaunchConfig.from_dict(data)


@pytest.mark.parametrize("data, fields", [
    ({"drones": 41}, "udp_offboard_base, udp_local_base"),  # 14540 + 40 == 14580 + 0: into vehicle 0's socket
    ({"drones": 3, "udp_local_base": 14548}, "udp_gcs_port, udp_local_base"),
    ({"drones": 3, "udp_offboard_base": 65534}, "udp_offboard_base"),  # 65534 + 2 is no port
    ({"drones": 60, "autopilot_ids": [0, 40], "udp_gcs_port": 15000}, "udp_offboard_base, udp_local_base"),
    ({"drones": 101, "udp": False}, "drones"),  # more than physics takes
])
def test_overlapping_udp_port_ranges_fail_naming_the_fields(data, fields):
    with pytest.raises(ConfigError, match=fields):
        LaunchConfig.from_dict(data)


def test_udp_port_ranges_that_do_not_overlap_are_accepted():
    assert LaunchConfig.from_dict({"drones": 40}).udp  # the defaults hold 40 vehicles
    # vehicle 10's offboard port is the GCS port 14550, as in PX4's SITL: both are destinations, allowed
    LaunchConfig.from_dict({"drones": 11})
    LaunchConfig.from_dict({"drones": 100, "udp": False})  # no UDP: no ports to clash
    LaunchConfig.from_dict({"drones": 60, "services": ["physics"]})  # no autopilot on this host: no UDP port
    LaunchConfig.from_dict({"drones": 60, "autopilot_ids": [0, 1, 11, 39]})
    cfg = LaunchConfig.from_dict({"drones": 100, "udp_offboard_base": 20000, "udp_local_base": 20100,
                                  "udp_gcs_port": 14550})
    ports = [int(s.argv[s.argv.index(flag) + 1]) for s in plan(cfg, "w.sdf") if s.name.startswith("autopilot-")
             for flag in ("--udp-offboard-port", "--udp-local-port")]
    assert len(ports) == 200 and len(set(ports) | {14550}) == 201


def test_a_plan_with_two_processes_of_one_name_is_refused_and_the_first_is_stopped(monkeypatch, tmp_path):
    started, stopped = [], []

    class FakeProcess:
        def __init__(self, name, argv, log_dir=None, env=None):
            self.name = name
            started.append(name)

        def interrupt(self):
            pass

        def stop(self, grace_s=10.0, force=None):
            stopped.append(self.name)
            return 0

    monkeypatch.setattr(launcher.procs, "ServiceProcess", FakeProcess)
    cfg = LaunchConfig(hub_listen=[], zenoh={"mode": "peer", "connect": [], "listen": []}, drones=1,
                       services=["autopilots"], udp=False, work_dir=str(tmp_path))
    spec = plan(cfg, "w.sdf")[0]
    spec.ready_key = None
    la = launcher.Launcher(cfg, [spec, spec], tmp_path / "logs")
    with pytest.raises(launcher.LaunchError, match="two processes named autopilot-0"):
        la.start()
    assert started == ["autopilot-0"] and stopped == ["autopilot-0"]


@pytest.mark.parametrize("argv, field", [
    (["--log-level", "LOUD"], "log_level"),
    (["--seed", "-3"], "seed"),
])
def test_skylane_up_refuses_a_bad_config_naming_the_field_before_starting_anything(argv, field, tmp_path, capsys):
    assert up.main([*argv, "--work-dir", str(tmp_path)]) == 2
    assert field in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # not even a world was generated


def test_skylane_up_config_file_errors_name_the_field(tmp_path, capsys):
    f = tmp_path / "up.json"
    f.write_text(json.dumps({"zenoh": "peer"}))
    assert up.main(["--config", str(f)]) == 2
    assert "zenoh: must be an object" in capsys.readouterr().err


def test_zenoh_runtime_reaches_every_service_and_the_hub_keeps_zenohs_pools():
    """zenoh.runtime: the services get it in their Zenoh settings (flags or the file); the hub, a router, is
    always 'auto' (Zenoh's own pools) whatever the services use."""
    specs = plan(LaunchConfig(drones=2), "w.sdf")
    assert all("--zenoh-runtime" not in s.argv for s in specs)  # auto needs no flag
    specs = plan(LaunchConfig(drones=2, zenoh={"runtime": "zenoh"}), "w.sdf")
    hub, ap = specs[0].argv, specs[2].argv
    assert "--zenoh-runtime" not in hub
    assert ap[ap.index("--zenoh-runtime") + 1] == "zenoh"
    p = argparse.ArgumentParser()
    ZenohSettings.add_arguments(p)
    assert ZenohSettings.from_args(p.parse_args(ap[ap.index("--mode"):ap.index("--zenoh-runtime") + 2])).runtime == "zenoh"
    specs = plan(LaunchConfig(drones=2, zenoh={"runtime": "compact"}), "w.sdf")
    assert "--zenoh-runtime" not in specs[0].argv and "compact" in specs[2].argv
    with pytest.raises(ConfigError, match=r"zenoh\.runtime"):
        LaunchConfig.from_dict({"drones": 2, "zenoh": {"runtime": "many"}})


@pytest.mark.parametrize("data, field", [
    # the launcher probed tcp/127.0.0.1:7447 for the control plane: the hub answered, "control is up"
    ({"control_port": 7447}, "control_port"),
    ({"control_host": "0.0.0.0", "hub_listen": ["tcp/127.0.0.1:8081"], "control_port": 8081}, "control_port"),
    ({"hub_listen": ["tcp/[::1]:8080"], "control_host": "::1"}, "control_port"),
    # every service process here listens with these settings: all but the first fail to bind
    ({"zenoh": {"mode": "peer", "gossip": True, "listen": ["tcp/127.0.0.1:7500"]}}, "zenoh.listen"),
    ({"services": ["physics"], "zenoh": {"mode": "peer", "listen": ["tcp/0.0.0.0:7447"]}}, "zenoh.listen"),
])
def test_tcp_ports_bound_twice_on_this_host_fail_naming_the_field(data, field):
    with pytest.raises(ConfigError, match=rf"^{field}: "):
        LaunchConfig.from_dict(data)


def test_distinct_or_remote_tcp_ports_are_accepted():
    LaunchConfig.from_dict({"services": ["physics"], "zenoh": {"mode": "peer", "listen": ["tcp/0.0.0.0:7500"]}})
    LaunchConfig.from_dict({"hub_listen": [], "control_port": 7447})  # the hub runs on another host
    LaunchConfig.from_dict({"hub_listen": ["tcp/10.0.0.1:8080"], "control_host": "127.0.0.1"})

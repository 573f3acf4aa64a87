"""Hostile inputs to the shared contracts: Zenoh settings files and endpoints, mission files that cannot be
packed into MAVLink, all refused at start with a reason (never a traceback, never half an upload)."""

import copy
import json

import pytest

from services.common import plan
from services.common.mavlink import MavEndpoint
from services.common.zenoh_settings import SettingsError, ZenohSettings, endpoint_problem


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447\n", "tcp/local host:7447", "tcp/127.0.0.1:7447 ",
                                      "unixsock-stream/tmp/x.sock\n"])
def test_an_endpoint_with_whitespace_zenoh_refuses_at_open_is_refused_by_the_settings(endpoint):
    assert endpoint_problem(endpoint) is not None
    with pytest.raises(SettingsError, match="zenoh.connect"):
        ZenohSettings(connect=[endpoint])


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/0.0.0.0:0?x=1",
                                      "unixsock-stream//tmp/a b.sock", "tcp/hub.local:7447#iface=lo"])
def test_good_endpoints_stay_accepted(endpoint):
    assert endpoint_problem(endpoint) is None


@pytest.mark.parametrize("field", ["listen", "connect"])
def test_an_endpoint_listed_twice_is_refused_naming_the_field(field):
    # two listeners on one endpoint: Zenoh fails at open with "Address already in use"
    data = {"mode": "router" if field == "listen" else "client", "connect": [], "listen": []}
    data[field] = ["tcp/127.0.0.1:17447", "tcp/127.0.0.1:17447"]
    with pytest.raises(SettingsError, match=f"zenoh.{field}: .*twice"):
        ZenohSettings.from_dict(data)


@pytest.mark.parametrize("content", [None, b"\xff\xfe\x00bad", b"[" * 100000 + b"]" * 100000,
                                     b'{"connect_timeout_ms": ' + b"9" * 5000 + b"}"])
def test_a_zenoh_config_file_that_is_missing_or_not_json_text_is_a_settings_error(tmp_path, content):
    path = tmp_path / "zenoh.json"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(SettingsError, match=str(path)):
        ZenohSettings.from_file(path)
    with pytest.raises(SettingsError):
        ZenohSettings.from_file(tmp_path)  # a directory


QGC = {"fileType": "Plan", "version": 1,
       "mission": {"version": 2, "items": [{"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True,
                                            "params": [0, 0, 0, None, 47.3977, 8.5456, 10]}]},
       "geoFence": {"version": 2, "polygons": [],
                    "circles": [{"inclusion": True, "circle": {"center": [47.39, 8.54], "radius": 50}}]},
       "rallyPoints": {"version": 2, "points": [[47.39, 8.54, 20]]}}


def _set(doc, path, value):
    d = doc
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value


@pytest.mark.parametrize("path, value, words", [
    (("mission", "items", 0, "command"), 70000, "command 70000"),
    (("mission", "items", 0, "frame"), 256, "frame 256"),
    (("mission", "items", 0, "frame"), -1, "frame -1"),
    (("mission", "items", 0, "params", 0), 1e39, "param1"),
    (("mission", "items", 0, "params", 6), -1e300, " z "),
    (("geoFence", "circles", 0, "circle", "radius"), 1e40, "geoFence item 0: param1"),
    (("rallyPoints", "points", 0, 2), 1e40, "rallyPoints.points.0: z"),
])
def test_a_plan_value_mavlink_cannot_carry_is_refused_naming_the_item(tmp_path, path, value, words):
    doc = copy.deepcopy(QGC)
    good = tmp_path / "good.plan"
    good.write_text(json.dumps(doc))
    ep = MavEndpoint(255, 191)
    f = plan.load_plan(good)
    for it in f.mission + f.fence + f.rally:  # the valid file packs
        ep.pack(it.to_message(1, 1))
    _set(doc, path, value)
    bad = tmp_path / "bad.plan"
    bad.write_text(json.dumps(doc))
    with pytest.raises(plan.PlanError, match=words):
        plan.load_plan(bad)


def test_a_binary_mission_file_is_a_plan_error(tmp_path):
    path = tmp_path / "x.plan"
    path.write_bytes(b"\xff\xfe\x00\x01binary")
    with pytest.raises(plan.PlanError, match="not a text file"):
        plan.load_plan(path)

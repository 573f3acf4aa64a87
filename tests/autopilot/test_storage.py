"""Mission, geofence and rally points kept over a restart (storage.py, as PX4's dataman file)."""

from __future__ import annotations

import json
import time

import pytest

from services.autopilot import storage
from services.autopilot.core import Autopilot
from services.common import keys
from services.common.mavclient import ZenohMavClient
from services.common.mavlink import mavlink
from services.common.plan import MissionItem
from services.common.procs import LivelinessWatch, ServiceProcess, free_port
from services.common.zenoh_settings import ZenohSettings

RUN = "storetest"
LAT, LON = 473977420, 85455940


def mission() -> list[MissionItem]:
    return [MissionItem(seq=0, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=mavlink.MAV_CMD_NAV_TAKEOFF, z=5.0),
            MissionItem(seq=1, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=mavlink.MAV_CMD_NAV_WAYPOINT,
                        x=LAT + 900, y=LON + 900, z=8.0, param1=2.0)]


def fence_items() -> list[MissionItem]:
    return [MissionItem(seq=0, frame=mavlink.MAV_FRAME_GLOBAL_INT, command=mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
                        x=LAT + 3000, y=LON, param1=10.0)]


def rally_items() -> list[MissionItem]:
    return [MissionItem(seq=0, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=mavlink.MAV_CMD_NAV_RALLY_POINT,
                        x=LAT - 2000, y=LON, z=0.0)]


def key(it: MissionItem) -> tuple:
    return (it.seq, it.frame, it.command, it.x, it.y, it.z, it.param1)


def test_lists_saved_and_loaded_back_the_same_and_a_bad_list_is_refused_not_the_others(tmp_path):
    ap = Autopilot()
    ap.set_mission(mission())
    ap.set_fence(fence_items())
    ap.set_rally(rally_items())
    path = tmp_path / "storage" / "autopilot-0.json"
    storage.save(path, storage.lists_of(ap))
    fresh = Autopilot()
    loaded, refused = storage.load(path, fresh)
    assert loaded == {"mission": 2, "geofence": 1, "rally point list": 1} and refused == []
    assert [key(i) for i in fresh.mission.items] == [key(i) for i in mission()]
    assert [key(i) for i in fresh.fence_items] == [key(i) for i in fence_items()]
    assert [key(i) for i in fresh.rally_items] == [key(i) for i in rally_items()]
    # a hand-edited file: the fence circle's radius made invalid; the mission and rally points still load
    data = json.loads(path.read_text())
    data["geofence"][0]["param1"] = -1.0
    path.write_text(json.dumps(data))
    other = Autopilot()
    loaded, refused = storage.load(path, other)
    assert loaded == {"mission": 2, "rally point list": 1}
    assert len(refused) == 1 and refused[0].startswith("geofence: fence item 0: radius -1.0 m invalid")
    assert other.fence_items == []
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a version 1 storage object"):
        storage.load(path, Autopilot())


@pytest.mark.integration
def test_an_autopilot_restarted_with_its_storage_file_has_its_mission_fence_and_rally_points(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = ServiceProcess("hub", ["hub", "--listen", ep], log_dir=tmp_path)
    sfile = tmp_path / "storage" / "autopilot-0.json"
    session = ZenohSettings(connect=[ep], connect_timeout_ms=-1).open()
    watch = LivelinessWatch(session, keys.liveliness_wildcard())

    def start(name):
        ap = ServiceProcess(name, ["autopilot", "--id", "0", "--run", RUN, "--connect", ep, "--no-udp",
                                   "--storage-file", str(sfile)], log_dir=tmp_path)
        assert watch.wait_for({keys.liveliness_key("autopilot", "0")}, 60), "autopilot never became live"
        return ap

    try:
        ap = start("autopilot-a")
        c = ZenohMavClient(session, RUN, 0)
        try:
            for items, mtype in ((mission(), mavlink.MAV_MISSION_TYPE_MISSION), (fence_items(), mavlink.MAV_MISSION_TYPE_FENCE),
                                 (rally_items(), mavlink.MAV_MISSION_TYPE_RALLY)):
                result, why = c.upload_mission(items, mtype)
                assert result == mavlink.MAV_MISSION_ACCEPTED, why
            deadline = time.monotonic() + 10
            while not (sfile.exists() and len(json.loads(sfile.read_text()).get("rally point list", [])) == 1):
                assert time.monotonic() < deadline, "the storage file was not written"
                time.sleep(0.05)  # polling the file the autopilot writes, not waiting for readiness
        finally:
            c.close()
        assert ap.stop(grace_s=15) == 0
        assert watch.wait_gone(keys.liveliness_key("autopilot", "0"), 10)
        ap = start("autopilot-b")  # again, with the same file
        c = ZenohMavClient(session, RUN, 0)
        try:
            assert [key(i) for i in c.download_mission()] == [key(i) for i in mission()]
            assert [key(i) for i in c.download_mission(mavlink.MAV_MISSION_TYPE_FENCE)] == [key(i) for i in fence_items()]
            assert [key(i) for i in c.download_mission(mavlink.MAV_MISSION_TYPE_RALLY)] == [key(i) for i in rally_items()]
            assert c.clear_mission(mavlink.MAV_MISSION_TYPE_ALL)  # a clear is kept too
            deadline = time.monotonic() + 10
            while json.loads(sfile.read_text())["mission"]:
                assert time.monotonic() < deadline, "the clear was not saved"
                time.sleep(0.05)
        finally:
            c.close()
        assert ap.stop(grace_s=15) == 0
        assert "stored lists from" in (tmp_path / "autopilot-b.log").read_text()
    finally:
        watch.close()
        session.close()
        hub.stop()


@pytest.mark.parametrize("field, value", [("x", "abc"), ("param1", None), ("x", 473978320.5), ("autocontinue", "yes"),
                                          ("seq", True), ("z", [1]), ("x", 2**40), ("z", 10**400)])
def test_a_stored_item_of_the_wrong_type_is_refused_with_its_field_never_a_crash(tmp_path, field, value):
    ap = Autopilot()
    ap.set_mission(mission())
    path = tmp_path / "s.json"
    storage.save(path, storage.lists_of(ap))
    data = json.loads(path.read_text())
    data["mission"][1][field] = value
    path.write_text(json.dumps(data))
    fresh = Autopilot()
    loaded, refused = storage.load(path, fresh)
    assert "mission" not in loaded and len(refused) == 1 and f"item 1: {field}" in refused[0]
    assert fresh.mission.items == ()

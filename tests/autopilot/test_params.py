"""The parameters file: what a restart keeps, and a clear error naming what is wrong."""

import json

import pytest

from services.autopilot.params import Params, load_file, save_file


def test_saved_values_load_back_into_the_parameters(tmp_path):
    path = tmp_path / "sub" / "ap.json"
    save_file(path, {"MPC_XY_CRUISE": 6.5})
    assert json.loads(path.read_text()) == {"_format": 2, "MPC_XY_CRUISE": 6.5}
    assert not path.with_name("ap.json.tmp").exists()
    p = Params()
    assert load_file(path, p) == ({"MPC_XY_CRUISE": 6.5}, [])
    assert p.MPC_XY_CRUISE == 6.5


def test_a_name_this_version_does_not_know_is_skipped_not_fatal(tmp_path):
    path = tmp_path / "ap.json"
    path.write_text(json.dumps({"MPC_XY_CRUISE": 6.5, "OLD_NAME": 1.0}))
    assert load_file(path, Params()) == ({"MPC_XY_CRUISE": 6.5}, ["OLD_NAME"])


@pytest.mark.parametrize("text, words", [
    ("{not json", "Expecting"),
    ("[1, 2]", "expected a JSON object"),
    ('{"MPC_XY_CRUISE": "fast"}', "MPC_XY_CRUISE: expected a number"),
    ('{"MPC_XY_CRUISE": true}', "MPC_XY_CRUISE: expected a number"),
    ('{"MPC_XY_CRUISE": 1e9}', "MPC_XY_CRUISE=1000000000.0 outside"),
])
def test_a_bad_file_names_the_file_and_what_is_wrong(tmp_path, text, words):
    path = tmp_path / "ap.json"
    path.write_text(text)
    with pytest.raises(ValueError, match="parameters file") as exc:
        load_file(path, Params())
    assert words in str(exc.value) and str(path) in str(exc.value)


def test_an_older_copy_is_never_written_over_a_newer_one(tmp_path):
    """Two links (UDP, Zenoh) set parameters at once: each copies the values under the core lock and
    writes after it; whichever writes last, the file ends with the newest copy."""
    from services.autopilot.adapter import AutopilotAdapter, AutopilotSettings
    from services.common.zenoh_settings import ZenohSettings

    path = tmp_path / "ap.json"
    with ZenohSettings(mode="peer", connect=[], listen=[]).open() as session:
        a = AutopilotAdapter(session, AutopilotSettings(vehicle_id=0, udp=False, params_file=str(path)),
                             kept_params={"MPC_XY_CRUISE": 6.5})
        a._save_params(2, {"MPC_XY_CRUISE": 6.5, "MC_ROLL_P": 8.0, "MC_PITCH_P": 7.0})
        a._save_params(1, {"MPC_XY_CRUISE": 6.5, "MC_ROLL_P": 8.0})  # the older copy, late
        assert json.loads(path.read_text()) == {"_format": 2, "MPC_XY_CRUISE": 6.5, "MC_ROLL_P": 8.0, "MC_PITCH_P": 7.0}


def test_a_parameters_file_from_before_px4_enum_values_keeps_each_actions_meaning(tmp_path):
    """Files the launcher kept before GF_ACTION, COM_OBL_ACT and NAV_DLL_ACT took PX4's values (no _format):
    old 'hold', 'land', 'return' are read as PX4's values of the same actions; new files say their format."""
    import json
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"GF_ACTION": 1, "COM_OBL_ACT": 3, "NAV_DLL_ACT": 3}))
    p = Params()
    values, unknown = load_file(path, p)
    assert (p.GF_ACTION, p.COM_OBL_ACT, p.NAV_DLL_ACT) == (2.0, 2.0, 2.0) and unknown == []  # hold, return, return
    save_file(path, values)
    assert json.loads(path.read_text())["_format"] == 2
    q = Params()
    load_file(path, q)  # format 2: read as written
    assert (q.GF_ACTION, q.COM_OBL_ACT, q.NAV_DLL_ACT) == (2.0, 2.0, 2.0)
    path.write_text(json.dumps({"_format": 7}))
    with pytest.raises(ValueError, match="_format 7"):
        load_file(path, Params())
